//! A run's configuration (`config.toml`): what `prc-learner train` resolves from its flags, checked before
//! anything is written, and the step-1 models it names.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::wire::{Algo, MAX_ACTORS};
use serde::{Deserialize, Serialize};

use crate::algo::ppo::PpoConfig;
use crate::algo::sac::SacConfig;
use crate::run::eval::EvalModels;

/// The resolved configuration of a run, written first to `config.toml`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub env: String,
    pub algo: String,
    pub method: String,
    pub seed: u64,
    pub actors: usize,
    pub envs_per_actor: usize,
    /// Env steps in all (all actors together).
    pub env_steps: u64,
    pub eval_every: u64,
    pub eval_episodes: usize,
    pub checkpoint_every: u64,
    /// Also checkpoint when this many seconds passed since the last one, so that a `kill -9` loses at
    /// most about that much work (a Hopper SAC checkpoint costs a few ms: the replay log is appended, not
    /// rewritten).
    #[serde(default = "default_checkpoint_seconds")]
    pub checkpoint_seconds: u64,
    /// SAC: publish weights every this many updates.
    pub weights_every: u64,
    pub vector_steps_per_message: usize,
    pub spawn_actors: bool,
    /// Save the SAC policy at every evaluation to `snapshots/` (behaviour policies for `dataset generate`).
    #[serde(default)]
    pub snapshots: bool,
    /// PRC (method "prc") and the step-1 models: paths inside the run's `models/`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prc: Option<PrcSettings>,
    /// The naive and KL two-step baselines (methods "naive" and "kl", docs/methods.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub two_step: Option<TwoStepSettings>,
    pub sac: SacConfig,
    pub ppo: PpoConfig,
}

/// The constrained RL step of PRC: the agent acts in [-radius, radius]^N around the frozen clone, and
/// transitions are rewarded by the frozen reward model û.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrcSettings {
    pub clone: PathBuf,
    pub reward_model: PathBuf,
    pub radius: f32,
    /// The RL reward is û + offset. Bradley–Terry on sums of equal-length clips identifies û only up to a
    /// constant, yet in envs that terminate (Hopper, Walker2d) that constant decides whether living longer
    /// pays: with û mostly negative a hopper-medium PRC agent learned to fall sooner (episode length 358 →
    /// 200, true return 1049 → 607 in 40k steps). The default 1 makes the reward non-negative (û ∈ [-1, 1]).
    #[serde(default = "default_reward_offset")]
    pub reward_offset: f32,
    /// The agent starts at the clone: its actor's mean head is zero, so its deterministic action is
    /// a' = 0 and the executed one π_b⁰(s).
    #[serde(default)]
    pub start_at_clone: bool,
}

/// Naive and KL two-step (docs/methods.md): SAC on the whole action box, rewarded by the frozen û
/// (+ offset, as PRC), its actor initialised from the Gaussian behaviour clone π_b (same 3 × 64 network:
/// mean and log-std heads; SAC squashes the mean with tanh, which π_b's linear mean only approximates near
/// ±1). KL two-step also replaces SAC's entropy bonus by −α (log π − log π_b) with α = `kl_alpha`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwoStepSettings {
    pub reward_model: PathBuf,
    pub init_policy: PathBuf,
    #[serde(default = "default_reward_offset")]
    pub reward_offset: f32,
    /// KL two-step: weight of KL(π ‖ π_b); None: naive two-step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kl_alpha: Option<f64>,
}

/// What every method that learns from û adds to it (PRC, naive, KL, RM+IQL): one setting, one default.
pub const DEFAULT_REWARD_OFFSET: f32 = 1.0;

/// At most a minute of work at risk.
pub const DEFAULT_CHECKPOINT_SECONDS: u64 = 60;

fn default_checkpoint_seconds() -> u64 {
    DEFAULT_CHECKPOINT_SECONDS
}

fn default_reward_offset() -> f32 {
    DEFAULT_REWARD_OFFSET
}

impl TrainConfig {
    /// Plain RL (`method` "rl") on the env's true reward with every default of `prc-learner train`:
    /// one actor with one env, 200k env steps for SAC and 1M for PPO, an evaluation of 10 episodes every
    /// 5k env steps, a checkpoint every 50k.
    pub fn new(env: EnvId, algo: Algo) -> TrainConfig {
        TrainConfig {
            env: env.to_string(),
            algo: match algo {
                Algo::Sac => "sac",
                Algo::Ppo => "ppo",
            }
            .into(),
            method: "rl".into(),
            prc: None,
            two_step: None,
            seed: 0,
            actors: 1,
            envs_per_actor: 1,
            env_steps: match algo {
                Algo::Sac => 200_000,
                Algo::Ppo => 1_000_000,
            },
            eval_every: 5_000,
            eval_episodes: 10,
            checkpoint_every: 50_000,
            checkpoint_seconds: DEFAULT_CHECKPOINT_SECONDS,
            weights_every: 10,
            vector_steps_per_message: 8,
            spawn_actors: true,
            snapshots: false,
            sac: SacConfig::default(),
            ppo: PpoConfig::default(),
        }
    }

    pub fn algo(&self) -> Result<Algo> {
        match self.algo.as_str() {
            "sac" => Ok(Algo::Sac),
            "ppo" => Ok(Algo::Ppo),
            other => bail!("algo '{other}': expected sac or ppo"),
        }
    }

    pub fn env_id(&self) -> Result<EnvId> {
        Ok(self.env.parse()?)
    }

    /// Checks ranges a typo could break; each error names the flag.
    pub fn validate(&self) -> Result<()> {
        self.env_id()?;
        self.algo()?;
        self.check_models_named()?;
        self.check_budgets()?;
        self.check_learner_settings()?;
        self.check_method_settings()
    }

    /// Every method that needs step-1 models names them.
    fn check_models_named(&self) -> Result<()> {
        let unset = |p: &Path| p.as_os_str().is_empty();
        if let Some(p) = &self.prc
            && (unset(&p.clone) || unset(&p.reward_model))
        {
            bail!(
                "--method prc needs --clone FILE and --reward-model FILE (from `prc-learner pretrain`)"
            );
        }
        if let Some(t) = &self.two_step
            && ((unset(&t.init_policy) && self.algo()? == Algo::Sac) || unset(&t.reward_model))
        {
            bail!(
                "--method {} needs --init-policy FILE (the Gaussian clone) and --reward-model FILE (from `prc-learner pretrain`)",
                self.method
            );
        }
        Ok(())
    }

    /// Actors, env steps, evaluations, checkpoints and the messages between them.
    fn check_budgets(&self) -> Result<()> {
        if self.actors == 0 || self.actors > MAX_ACTORS {
            bail!("--actors {}: expected 1..={MAX_ACTORS}", self.actors);
        }
        if self.envs_per_actor == 0 || self.envs_per_actor > 1024 {
            bail!(
                "--envs-per-actor {}: expected 1..=1024",
                self.envs_per_actor
            );
        }
        if self.env_steps == 0 {
            bail!("--env-steps must be positive");
        }
        if self.eval_episodes == 0 {
            bail!("--eval-episodes must be positive");
        }
        if self.eval_every == 0 {
            bail!("--eval-every 0: expected a positive number of env steps between evaluations");
        }
        if self.checkpoint_seconds == 0 {
            bail!(
                "--checkpoint-seconds 0: expected a positive number of seconds between checkpoints"
            );
        }
        if self.checkpoint_every == 0 {
            bail!(
                "--checkpoint-every 0: expected a positive number of env steps between checkpoints"
            );
        }
        if self.algo()? == Algo::Sac {
            if self.env_steps <= self.sac.warmup_steps {
                bail!(
                    "--env-steps {} is not above --warmup {}: the run would end before its first update",
                    self.env_steps,
                    self.sac.warmup_steps
                );
            }
            if self.env_steps < self.sac.batch_size as u64 {
                bail!(
                    "--batch-size {} is more than the run's {} env steps: the replay buffer would never hold a batch",
                    self.sac.batch_size,
                    self.env_steps
                );
            }
        }
        if self.weights_every == 0
            || self.vector_steps_per_message == 0
            || self.ppo.steps_per_env == 0
        {
            bail!("--weights-every, --vector-steps-per-message and --ppo-steps must be positive");
        }
        Ok(())
    }

    /// SAC's and PPO's optimiser settings.
    fn check_learner_settings(&self) -> Result<()> {
        if !(self.sac.initial_alpha > 0.0 && self.sac.initial_alpha.is_finite()) {
            bail!(
                "--initial-alpha {}: expected a finite temperature > 0",
                self.sac.initial_alpha
            );
        }
        if let Some(v) = self.sac.initial_log_std
            && !(-5.0..=2.0).contains(&v)
        {
            bail!("--initial-log-std {v}: expected a log-std in [-5, 2] (the actor's clamp)");
        }
        if self.sac.batch_size == 0 || self.ppo.minibatch_size == 0 {
            bail!("batch sizes must be positive");
        }
        if !(self.sac.lr > 0.0
            && self.sac.lr.is_finite()
            && self.ppo.lr > 0.0
            && self.ppo.lr.is_finite())
        {
            bail!("--lr: expected a positive learning rate");
        }
        if !self.sac.target_entropy_scale.is_finite() {
            bail!(
                "--target-entropy-scale {}: expected a finite number",
                self.sac.target_entropy_scale
            );
        }
        if let Some(lr) = self.sac.actor_lr
            && !(lr > 0.0 && lr.is_finite())
        {
            bail!("--actor-lr {lr}: expected a positive learning rate");
        }
        if !(self.sac.replay_ratio > 0.0 && self.sac.replay_ratio.is_finite()) {
            bail!(
                "--replay-ratio {}: expected a positive number",
                self.sac.replay_ratio
            );
        }
        Ok(())
    }

    /// PRC's and the two-step baselines' settings, and what each method runs with.
    fn check_method_settings(&self) -> Result<()> {
        let unset = |p: &Path| p.as_os_str().is_empty();
        if self.snapshots && self.algo()? != Algo::Sac {
            bail!(
                "--snapshots saves SAC policies (behaviour policies for `dataset generate`); use --algo sac"
            );
        }
        if let Some(t) = &self.two_step
            && (self.prc.is_some()
                || (self.algo()? != Algo::Sac && (t.kl_alpha.is_some() || !unset(&t.init_policy))))
        {
            bail!(
                "the KL two-step baseline runs with --algo sac (the actor starts from the Gaussian clone); \
                 naive two-step with --algo ppo starts its policy afresh, without --init-policy"
            );
        }
        if let Some(p) = &self.two_step
            && let Some(alpha) = p.kl_alpha
            && !(alpha > 0.0 && alpha.is_finite())
        {
            bail!("--kl-alpha {alpha}: expected a finite weight > 0");
        }
        if let Some(p) = &self.two_step
            && !p.reward_offset.is_finite()
        {
            bail!(
                "--reward-offset {}: expected a finite number",
                p.reward_offset
            );
        }
        if let Some(p) = &self.prc
            && !p.reward_offset.is_finite()
        {
            bail!(
                "--reward-offset {}: expected a finite number",
                p.reward_offset
            );
        }
        if let Some(p) = &self.prc
            && !(p.radius > 0.0 && p.radius <= 2.0)
        {
            bail!(
                "--radius {:?}: expected a radius in (0, 2] (at r = 0 the agent is the clone itself and has nothing to learn; from r = 2 on the box around any clone action covers [-1, 1] already)",
                p.radius
            );
        }
        Ok(())
    }
}

/// What the naive and KL baselines start from: the tanh-Gaussian clone (an exact start), or a Gaussian
/// clone with a linear mean (its mean squashed by the actor's tanh).
pub const GAUSSIAN_CLONES: [ModelKind; 2] =
    [ModelKind::TanhGaussianClone, ModelKind::GaussianClone];

/// Loads (and so checks) the step-1 models a run names.
pub fn load_models(cfg: &TrainConfig, env: EnvId) -> Result<EvalModels> {
    if let Some(n) = &cfg.two_step {
        let reward = MlpFile::load(&n.reward_model, ModelKind::RewardModel, env)?;
        if !n.init_policy.as_os_str().is_empty() {
            MlpFile::load_one_of(&n.init_policy, &GAUSSIAN_CLONES, env)?;
        }
        return Ok(EvalModels {
            clone: None,
            reward_model: Some(reward),
            reward_offset: n.reward_offset,
        });
    }
    let Some(p) = &cfg.prc else {
        return Ok(EvalModels::default());
    };
    let clone = MlpFile::load(&p.clone, ModelKind::DeterministicClone, env)?;
    let reward = MlpFile::load(&p.reward_model, ModelKind::RewardModel, env)?;
    Ok(EvalModels {
        clone: Some((clone, p.radius)),
        reward_model: Some(reward),
        reward_offset: p.reward_offset,
    })
}
