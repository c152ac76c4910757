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
    pub algo: Algo,
    /// What the agent learns from and where it acts, with the method's settings (`[method]`).
    pub method: OnlineMethod,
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
    /// SAC: threads of one update, 1 or 2 (the second computes the second critic); unset, 2 where every
    /// training job of this process has two cores ([`crate::online::learner::two_learner_threads`]).
    /// The same arithmetic either way, so it is left out of `config.toml` unless given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner_threads: Option<usize>,
    /// Deterministic stepping (the default; `--async` turns it off): every actor steps each row under
    /// the newest weights the rows before it allow, and the learner takes rows one at a time in one
    /// order (vector steps round-robin by actor id), each followed by the updates it makes due, and
    /// evaluates exactly at its steps, so that the run is fixed by its seed (`online::pacing`). Always
    /// written; a `config.toml` without it is an asynchronous run of an earlier prc.
    #[serde(default)]
    pub lockstep: bool,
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
    /// SAC: fit the critics on the dataset before the run (see [`CriticPrefit`]); absent: they start
    /// from their initial weights and learn from the warm-up's rows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_prefit: Option<CriticPrefit>,
}

/// PRC's critic pre-fit (issue 29): before the first online update, `updates` critic-only SAC updates on
/// the dataset's transitions whose action lies in the box around π_b⁰ (as the agent's action
/// a' = a − π_b⁰(s)), rewarded by û + offset and bootstrapped at s′ as `value` says: the critics start
/// near the value of the policy the agent starts as (fitted Q evaluation), instead of fitting a few
/// thousand warm-up rows from random weights. The actor and temperature wait. Its updates count as
/// critic updates, towards `--actor-delay` too.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticPrefit {
    pub dataset: PathBuf,
    pub updates: u64,
    /// Whose value the critics learn (a run recorded before this setting: the initial policy's, which
    /// is left out of a config so that such runs' configs and records stay the same).
    #[serde(
        default = "PrefitValue::policy",
        skip_serializing_if = "PrefitValue::is_policy"
    )]
    pub value: PrefitValue,
}

/// The value a critic pre-fit bootstraps with at s′.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PrefitValue {
    /// The clone's: a' = 0 at s′, no entropy term (Q of π_b⁰ under û).
    Clone,
    /// The initial policy's soft value: a' drawn from it at s′, with SAC's entropy term.
    Policy,
}

impl PrefitValue {
    fn policy() -> Self {
        PrefitValue::Policy
    }

    fn is_policy(&self) -> bool {
        *self == PrefitValue::Policy
    }
}

/// Naive and KL two-step (docs/methods.md): SAC on the whole action box, rewarded by the frozen û
/// (+ offset, as PRC), its actor initialised from the Gaussian behaviour clone π_b (same 3 × 64 network:
/// mean and log-std heads; SAC squashes the mean with tanh, which π_b's linear mean only approximates near
/// ±1). Naive two-step with PPO (the paper's Figure 3) starts its policy afresh, without π_b.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwoStepSettings {
    pub reward_model: PathBuf,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_policy: Option<PathBuf>,
    #[serde(default = "default_reward_offset")]
    pub reward_offset: f32,
}

/// A run's method, each with its own settings: `kind = "rl" | "prc" | "naive" | "kl"` in `[method]`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum OnlineMethod {
    /// Plain RL on the env's true reward (a struct variant, so that a stray key in its table is refused).
    Rl {},
    /// PRC: the constrained action space around π_b⁰, rewarded by û.
    Prc(PrcSettings),
    /// Naive two-step: RL on û without pessimism.
    Naive(TwoStepSettings),
    /// KL two-step: naive with SAC's entropy bonus replaced by −α (log π − log π_b).
    Kl {
        /// The weight α of KL(π ‖ π_b).
        alpha: f64,
        two_step: TwoStepSettings,
    },
}

impl OnlineMethod {
    pub fn name(&self) -> &'static str {
        match self {
            OnlineMethod::Rl {} => "rl",
            OnlineMethod::Prc(_) => "prc",
            OnlineMethod::Naive(_) => "naive",
            OnlineMethod::Kl { .. } => "kl",
        }
    }

    pub fn prc(&self) -> Option<&PrcSettings> {
        match self {
            OnlineMethod::Prc(p) => Some(p),
            _ => None,
        }
    }

    /// The two-step baselines' settings (naive, KL).
    pub fn two_step(&self) -> Option<&TwoStepSettings> {
        match self {
            OnlineMethod::Naive(t) | OnlineMethod::Kl { two_step: t, .. } => Some(t),
            _ => None,
        }
    }

    pub fn kl_alpha(&self) -> Option<f64> {
        match self {
            OnlineMethod::Kl { alpha, .. } => Some(*alpha),
            _ => None,
        }
    }

    /// The agent's actions are scaled to [-radius, radius] (PRC's box) or the whole box [-1, 1].
    pub fn action_scale(&self) -> f32 {
        self.prc().map_or(1.0, |p| p.radius)
    }

    /// The reward model û and the offset added to it (None: the env's true reward).
    pub fn learned_reward(&self) -> Option<(&Path, f32)> {
        match self {
            OnlineMethod::Rl {} => None,
            OnlineMethod::Prc(p) => Some((&p.reward_model, p.reward_offset)),
            OnlineMethod::Naive(t) | OnlineMethod::Kl { two_step: t, .. } => {
                Some((&t.reward_model, t.reward_offset))
            }
        }
    }

    /// Every model file the method reads, with the name a run keeps its copy under.
    pub fn model_files_mut(&mut self) -> Vec<(&mut PathBuf, &'static str)> {
        match self {
            OnlineMethod::Rl {} => vec![],
            OnlineMethod::Prc(p) => vec![
                (&mut p.clone, "clone.safetensors"),
                (&mut p.reward_model, "reward_model.safetensors"),
            ],
            OnlineMethod::Naive(t) | OnlineMethod::Kl { two_step: t, .. } => {
                let mut files = vec![(&mut t.reward_model, "reward_model.safetensors")];
                if let Some(p) = t.init_policy.as_mut() {
                    files.push((p, "gaussian_clone.safetensors"));
                }
                files
            }
        }
    }
}

use crate::algo::reward_model::DEFAULT_REWARD_OFFSET;
use crate::run::checkpoint::DEFAULT_CHECKPOINT_SECONDS;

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
            algo,
            method: OnlineMethod::Rl {},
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
            learner_threads: None,
            lockstep: true,
            sac: SacConfig::default(),
            ppo: PpoConfig::default(),
        }
    }

    pub fn env_id(&self) -> Result<EnvId> {
        Ok(self.env.parse()?)
    }

    /// Checks ranges a typo could break; each error names the flag.
    pub fn validate(&self) -> Result<()> {
        self.env_id()?;
        self.check_models_named()?;
        self.check_budgets()?;
        self.check_learner_settings()?;
        self.check_method_settings()
    }

    /// Every method that needs step-1 models names them.
    fn check_models_named(&self) -> Result<()> {
        let unset = |p: &Path| p.as_os_str().is_empty();
        match &self.method {
            OnlineMethod::Prc(p) if unset(&p.clone) || unset(&p.reward_model) => bail!(
                "--method prc needs --clone FILE and --reward-model FILE (from `prc-learner pretrain`)"
            ),
            OnlineMethod::Naive(t) | OnlineMethod::Kl { two_step: t, .. }
                if unset(&t.reward_model)
                    || (self.algo == Algo::Sac && t.init_policy.as_deref().is_none_or(unset)) =>
            {
                bail!(
                    "--method {} needs --init-policy FILE (the Gaussian clone) and --reward-model FILE (from `prc-learner pretrain`)",
                    self.method.name()
                )
            }
            _ => Ok(()),
        }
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
        // config.toml stores signed 64-bit integers: a larger value would fail only when it is written.
        for (flag, value) in [
            ("--seed", self.seed),
            ("--env-steps", self.env_steps),
            ("--eval-every", self.eval_every),
            ("--checkpoint-every", self.checkpoint_every),
            ("--checkpoint-seconds", self.checkpoint_seconds),
            ("--weights-every", self.weights_every),
        ] {
            if value > i64::MAX as u64 {
                bail!("{flag} {value}: expected at most {}", i64::MAX);
            }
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
        if self.algo == Algo::Sac {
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
        if let Some(n) = self.learner_threads
            && !(1..=2).contains(&n)
        {
            bail!("--learner-threads {n}: expected 1 or 2");
        }
        if self.learner_threads == Some(2) && self.algo != Algo::Sac {
            bail!(
                "--learner-threads 2: SAC only (PPO's update runs on one thread); leave it out with --algo ppo"
            );
        }
        if !(self.sac.anchor >= 0.0 && self.sac.anchor.is_finite()) {
            bail!("--anchor {}: expected a finite weight ≥ 0", self.sac.anchor);
        }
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
        if self.snapshots && self.algo != Algo::Sac {
            bail!(
                "--snapshots saves SAC policies (behaviour policies for `dataset generate`); use --algo sac"
            );
        }
        let sac = self.algo == Algo::Sac;
        if let Some(alpha) = self.method.kl_alpha() {
            if !sac {
                bail!(
                    "the KL two-step baseline runs with --algo sac (the actor starts from the Gaussian clone)"
                );
            }
            if !(alpha > 0.0 && alpha.is_finite()) {
                bail!("--kl-alpha {alpha}: expected a finite weight > 0");
            }
        }
        if let Some(t) = self.method.two_step()
            && !sac
            && t.init_policy.is_some()
        {
            bail!(
                "naive two-step with --algo ppo starts its policy afresh, without --init-policy (only SAC's actor starts from the Gaussian clone)"
            );
        }
        if let Some((_, offset)) = self.method.learned_reward()
            && !offset.is_finite()
        {
            bail!("--reward-offset {offset}: expected a finite number");
        }
        if let Some(f) = self.method.prc().and_then(|p| p.critic_prefit.as_ref()) {
            if !sac {
                bail!("--critic-prefit-updates pre-fits SAC's critics; use --algo sac");
            }
            if f.updates == 0 {
                bail!("--critic-prefit-updates 0: expected at least 1 (or leave the pre-fit out)");
            }
        }
        if let Some(p) = self.method.prc()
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
    match &cfg.method {
        OnlineMethod::Rl {} => Ok(EvalModels::default()),
        OnlineMethod::Prc(p) => Ok(EvalModels {
            clone: Some((MlpFile::load_clone_centre(&p.clone, env)?, p.radius)),
            reward_model: Some(MlpFile::load(&p.reward_model, ModelKind::RewardModel, env)?),
            reward_offset: p.reward_offset,
        }),
        OnlineMethod::Naive(t) | OnlineMethod::Kl { two_step: t, .. } => {
            let reward = MlpFile::load(&t.reward_model, ModelKind::RewardModel, env)?;
            if let Some(p) = &t.init_policy {
                MlpFile::load_one_of(p, &GAUSSIAN_CLONES, env)?;
            }
            Ok(EvalModels {
                clone: None,
                reward_model: Some(reward),
                reward_offset: t.reward_offset,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prc_common::env::{Task, Variant};

    fn config(method: OnlineMethod) -> TrainConfig {
        let mut cfg = TrainConfig::new(EnvId::new(Task::Hopper, Variant::V5), Algo::Sac);
        cfg.method = method;
        cfg
    }

    fn two_step(init: Option<&str>) -> TwoStepSettings {
        TwoStepSettings {
            reward_model: "rm.safetensors".into(),
            init_policy: init.map(PathBuf::from),
            reward_offset: 1.0,
        }
    }

    #[test]
    fn every_method_round_trips_through_its_toml_and_a_stray_key_is_refused() {
        let methods = [
            OnlineMethod::Rl {},
            OnlineMethod::Prc(PrcSettings {
                clone: "c.safetensors".into(),
                reward_model: "rm.safetensors".into(),
                radius: 0.5,
                reward_offset: 1.0,
                start_at_clone: true,
                critic_prefit: None,
            }),
            OnlineMethod::Naive(two_step(Some("g.safetensors"))),
            OnlineMethod::Kl {
                alpha: 0.1,
                two_step: two_step(Some("g.safetensors")),
            },
        ];
        for m in methods {
            let text = toml::to_string(&config(m.clone())).unwrap();
            assert!(text.contains(&format!("kind = \"{}\"", m.name())), "{text}");
            let back: TrainConfig = toml::from_str(&text).unwrap();
            assert_eq!(back.method.name(), m.name());
            assert_eq!(
                back.method
                    .learned_reward()
                    .map(|(p, o)| (p.to_path_buf(), o)),
                m.learned_reward().map(|(p, o)| (p.to_path_buf(), o))
            );
            assert_eq!(back.method.kl_alpha(), m.kl_alpha());
            back.validate().unwrap();
            let stray = text.replace("[method]\n", "[method]\nradius_typo = 3\n");
            assert!(toml::from_str::<TrainConfig>(&stray).is_err(), "{stray}");
        }
        let unknown = toml::to_string(&config(OnlineMethod::Rl {}))
            .unwrap()
            .replace("kind = \"rl\"", "kind = \"bcq\"");
        assert!(toml::from_str::<TrainConfig>(&unknown).is_err());
    }

    #[test]
    fn method_settings_that_cannot_run_are_refused_naming_the_flag() {
        let err = |cfg: TrainConfig| cfg.validate().unwrap_err().to_string();
        // SAC's naive two-step starts from the Gaussian clone; PPO's starts afresh.
        assert!(err(config(OnlineMethod::Naive(two_step(None)))).contains("--init-policy"));
        let mut ppo = config(OnlineMethod::Naive(two_step(Some("g.safetensors"))));
        ppo.algo = Algo::Ppo;
        assert!(err(ppo.clone()).contains("--init-policy"));
        ppo.method = OnlineMethod::Naive(two_step(None));
        ppo.validate().unwrap();
        let kl = |alpha| OnlineMethod::Kl {
            alpha,
            two_step: two_step(Some("g.safetensors")),
        };
        assert!(err(config(kl(0.0))).contains("--kl-alpha 0"));
        let mut kl_ppo = config(kl(0.1));
        kl_ppo.algo = Algo::Ppo;
        assert!(err(kl_ppo).contains("--algo sac"));
    }

    #[test]
    fn learner_threads_are_one_or_two_and_stay_out_of_the_toml_unless_given() {
        let mut cfg = config(OnlineMethod::Rl {});
        assert!(!toml::to_string(&cfg).unwrap().contains("learner_threads"));
        for (n, ok) in [(0, false), (1, true), (2, true), (3, false)] {
            cfg.learner_threads = Some(n);
            match cfg.validate() {
                Ok(()) => assert!(ok, "{n} accepted"),
                Err(e) => {
                    assert!(!ok, "{n} refused: {e}");
                    assert_eq!(
                        e.to_string(),
                        format!("--learner-threads {n}: expected 1 or 2")
                    );
                }
            }
        }
        cfg.learner_threads = Some(2);
        let back: TrainConfig = toml::from_str(&toml::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back.learner_threads, Some(2));
    }

    #[test]
    fn lockstep_is_the_default_for_every_algorithm_and_actor_count_and_is_always_written() {
        let mut cfg = config(OnlineMethod::Rl {});
        assert!(cfg.lockstep);
        assert!(toml::to_string(&cfg).unwrap().contains("lockstep = true"));
        for (algo, actors) in [(Algo::Sac, 2), (Algo::Ppo, 1), (Algo::Ppo, 3)] {
            cfg.algo = algo;
            cfg.actors = actors;
            cfg.validate().unwrap();
        }
        cfg.lockstep = false;
        let text = toml::to_string(&cfg).unwrap();
        assert!(text.contains("lockstep = false"), "{text}");
        // An earlier prc's config.toml has no such key: its runs were asynchronous.
        let old = text.replace("lockstep = false\n", "");
        assert!(!old.contains("lockstep"));
        let back: TrainConfig = toml::from_str(&old).unwrap();
        assert!(!back.lockstep);
    }
}
