//! The training loop of `prc-learner train`: owns the iceoryx2 services of a run, drains transitions into
//! the replay buffer (SAC) or rollout storage (PPO), updates, broadcasts weights, paces the actors, asks
//! for evaluations and writes the run directory. It runs on its own thread; the supervisor (actors,
//! signals) runs beside it (see `supervisor.rs`).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use iceoryx2::port::update_connections::UpdateConnections;
use plotters::style::RGBColor;
use prc_common::env::EnvId;
use prc_common::nets::file::{MlpFile, ModelKind, TensorFile};
use prc_common::output::Existing;
use prc_common::policy::PolicyKind;
use prc_common::progress::{progress_path, read_progress};
use prc_common::wire::{
    ActorConfig, Algo, LearnerStatus, MAX_ACTORS, RowLayout, WIRE_VERSION, WeightsHeader, Wire,
    wait,
};
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use crate::algo::ppo::{Ppo, PpoConfig, PpoStats, Rollout};
use crate::algo::sac::{Sac, SacConfig, SacStats, StateSlot};
use crate::online::ledger::Ledger;
use crate::online::replay::ReplayBuffer;
use crate::online::replay_log::{ReplayLog, ReplayMark};
use crate::run::eval::{EvalModels, EvalRequest, EvalResult, Evaluator};
use crate::run::eval_log::{EvalLog, EvalRecord};
use crate::run::report::{MetricsLog, Series, line_plot, write_json_atomic};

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

fn nan() -> f64 {
    f64::NAN
}

/// What every method that learns from û adds to it (PRC, naive, KL, RM+IQL): one setting, one default.
pub const DEFAULT_REWARD_OFFSET: f32 = 1.0;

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
        if self.weights_every == 0
            || self.vector_steps_per_message == 0
            || self.ppo.steps_per_env == 0
        {
            bail!("--weights-every, --vector-steps-per-message and --ppo-steps must be positive");
        }
        Ok(())
    }
}

/// State shared between the training thread and the supervisor.
pub struct Shared {
    /// Set by a signal or a fatal supervisor error: finish gracefully.
    pub stop: AtomicBool,
    pub actor_restarts: AtomicU64,
    /// Set by the training thread when the run is over (actors may exit).
    pub finished: AtomicBool,
    pub fatal: std::sync::Mutex<Option<String>>,
    /// (actor id, incarnation) of actors the supervisor saw exit, for the ledger to close (a lock-free
    /// channel: the training loop polls it every iteration).
    pub exit_tx: crossbeam_channel::Sender<(usize, u32)>,
    exit_rx: crossbeam_channel::Receiver<(usize, u32)>,
}

impl Default for Shared {
    fn default() -> Self {
        let (exit_tx, exit_rx) = crossbeam_channel::unbounded();
        Shared {
            stop: AtomicBool::new(false),
            actor_restarts: AtomicU64::new(0),
            finished: AtomicBool::new(false),
            fatal: std::sync::Mutex::new(None),
            exit_tx,
            exit_rx,
        }
    }
}

/// One actor incarnation's rows, as `summary.json` lists them.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct IncarnationSummary {
    pub actor: usize,
    /// Its process id.
    pub incarnation: u32,
    /// Rows it wrote into messages (from its headers, and from its progress file once it exited).
    pub rows_written: u64,
    pub rows_received: u64,
    /// It exited while the run went on (killed, crashed or restarted).
    pub exited: bool,
}

/// `summary.json`. The evaluation figures are NaN (null in the file) for a run without evaluations.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    pub env: String,
    pub algo: String,
    pub method: String,
    pub seed: u64,
    pub actors: usize,
    pub env_steps: u64,
    pub updates: u64,
    pub policy_version: u64,
    pub wall_seconds: f64,
    pub env_steps_per_second: f64,
    pub updates_per_second: f64,
    #[serde(deserialize_with = "crate::run::report::f64_or_nan")]
    pub best_eval_return: f64,
    #[serde(deserialize_with = "crate::run::report::f64_or_nan")]
    pub final_eval_return: f64,
    #[serde(deserialize_with = "crate::run::report::f64_or_nan")]
    pub best_score: f64,
    #[serde(deserialize_with = "crate::run::report::f64_or_nan")]
    pub final_score: f64,
    /// The true return and score of the evaluation whose learned-reward return was highest (NaN for a
    /// run without a learned reward): the pick of a user who cannot see the true reward.
    #[serde(default = "nan", deserialize_with = "crate::run::report::f64_or_nan")]
    pub selected_eval_return: f64,
    #[serde(default = "nan", deserialize_with = "crate::run::report::f64_or_nan")]
    pub selected_score: f64,
    pub evaluations: usize,
    pub train_episodes: u64,
    pub transitions_lost: u64,
    pub actor_restarts: u64,
    pub mean_policy_lag: f64,
    /// This learner process's actor incarnations (a resumed run lists those since the resume).
    pub actor_incarnations: Vec<IncarnationSummary>,
    /// Stopped before its budget (signal or failure); `train --resume` continues it.
    pub stopped_early: bool,
    /// Why the run failed, when it did (the process then exits non-zero).
    pub failure: Option<String>,
}

#[derive(Serialize)]
struct MetricsLine {
    wall_seconds: f64,
    env_steps: u64,
    updates: u64,
    policy_version: u64,
    env_steps_per_second: f64,
    updates_per_second: f64,
    train_episodes: u64,
    train_true_return: Option<f64>,
    train_learned_return: Option<f64>,
    transitions_lost: u64,
    actor_restarts: u64,
    mean_policy_lag: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    sac: Option<SacStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    ppo: Option<PpoStats>,
}

enum Learner {
    Sac {
        sac: Box<Sac>,
        replay: ReplayBuffer,
        /// None until a fresh run creates it or a resume reopens it.
        replay_log: Option<ReplayLog>,
        last: SacStats,
    },
    Ppo {
        ppo: Box<Ppo>,
        rollout: Rollout,
        last: Option<PpoStats>,
    },
}

/// The torch RNG seed of update `updates`: every update reseeds, so the generator's state is a function of
/// (seed, update count) and a resumed run draws exactly what the uninterrupted one would have.
pub fn update_seed(seed: u64, updates: u64) -> i64 {
    // splitmix64 of the pair: neighbouring updates get unrelated streams.
    let mut z = seed ^ updates.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (z ^ (z >> 31)) as i64
}

/// Runs training to the budget (or until told to stop) and writes the run directory's outputs.
pub fn train(
    cfg: &TrainConfig,
    run_dir: &Path,
    run_id: &str,
    shared: Arc<Shared>,
    resume: bool,
) -> Result<Summary> {
    let started = Instant::now();
    let resume_point = if resume {
        Some(load_checkpoint(run_dir)?)
    } else {
        None
    };
    let env_id = cfg.env_id()?;
    let algo = cfg.algo()?;
    let (obs_dim, act_dim) = (env_id.obs_dim(), env_id.act_dim());
    let layout = RowLayout::new(obs_dim, act_dim);
    let stride = layout.stride();
    let n_actors = cfg.actors;
    let b = cfg.envs_per_actor;
    let models = load_models(cfg, env_id)?;
    let action_scale = cfg.prc.as_ref().map_or(1.0, |p| p.radius);

    let mut learner = crate::nn::seeded_torch(cfg.seed, || match algo {
        Algo::Sac => Learner::Sac {
            sac: Box::new(Sac::new(
                cfg.sac.clone(),
                obs_dim,
                act_dim,
                action_scale as f64,
            )),
            replay: ReplayBuffer::new(
                layout,
                cfg.sac.replay_capacity.min(cfg.env_steps as usize + 1),
            ),
            replay_log: None,
            last: SacStats::default(),
        },
        Algo::Ppo => Learner::Ppo {
            // In the constrained box the exploration noise starts at the box's scale (std = r).
            ppo: Box::new(Ppo::new(
                PpoConfig {
                    initial_log_std: if cfg.prc.is_some() {
                        (action_scale as f64).ln()
                    } else {
                        cfg.ppo.initial_log_std
                    },
                    ..cfg.ppo.clone()
                },
                obs_dim,
                act_dim,
            )),
            rollout: Rollout::new(layout, n_actors, b, cfg.ppo.steps_per_env),
            last: None,
        },
    });
    let (policy_kind, policy_spec, num_params) = match &learner {
        Learner::Sac { sac, .. } => (
            PolicyKind::TanhGaussian,
            sac.actor_spec.clone(),
            sac.num_policy_params(),
        ),
        Learner::Ppo { ppo, .. } => (
            PolicyKind::Gaussian,
            ppo.policy_spec.clone(),
            ppo.num_policy_params(),
        ),
    };
    if let (Some(p), Learner::Sac { sac, .. }) = (&cfg.prc, &mut learner)
        && p.start_at_clone
    {
        sac.zero_mean_head();
    }
    if let (Some(v), Learner::Sac { sac, .. }) = (cfg.sac.initial_log_std, &mut learner) {
        sac.set_log_std_head(v as f32);
    }
    // Two-step baselines: the actor starts from π_b (a fresh run only; a resumed one has its own), and
    // KL's frozen prior π_b is not in the checkpoint, so it is set on resume too.
    if let (Some(n), Learner::Sac { sac, .. }) = (&cfg.two_step, &mut learner) {
        let clone = MlpFile::load_one_of(&n.init_policy, &GAUSSIAN_CLONES, env_id)?;
        if clone.spec != sac.actor_spec {
            bail!(
                "{}: a Gaussian clone of shape {:?}, the SAC actor is {:?} (use the same --hidden)",
                n.init_policy.display(),
                clone.spec,
                sac.actor_spec
            );
        }
        if resume_point.is_none() {
            sac.read_policy(&clone.params);
        }
        if let Some(alpha) = n.kl_alpha {
            let squashed = clone.kind == ModelKind::TanhGaussianClone;
            sac.set_behaviour_prior(&clone.spec, &clone.params, alpha, squashed)?;
        }
    }
    if let Some(point) = &resume_point {
        restore_learner(&mut learner, point, &run_dir.join("checkpoints"))?;
        shared
            .actor_restarts
            .store(point.actor_restarts, Ordering::Relaxed);
        tracing::info!(
            env_steps = point.env_steps,
            updates = point.updates,
            replay_rows = point.replay.map_or(0, |m| m.len),
            "resumed from {}",
            point.path.display()
        );
    } else if let Learner::Sac { replay_log, .. } = &mut learner {
        *replay_log = Some(ReplayLog::create(&run_dir.join("checkpoints"), stride)?);
    }
    // Without a replay log to restore (an earlier prc's checkpoint) the buffer refills from the policy.
    let refill = resume_point.as_ref().is_some_and(|p| p.replay.is_none());
    let resumed_steps = resume_point.as_ref().map_or(0, |p| p.env_steps);
    let mut flat = vec![0f32; num_params];
    let write_policy = |learner: &Learner, out: &mut [f32]| match learner {
        Learner::Sac { sac, .. } => sac.write_policy(out),
        Learner::Ppo { ppo, .. } => ppo.write_policy(out),
    };

    let wire = Wire::new(run_id, "prc-learner")?;
    let transitions = wire.transition_subscriber()?;
    let weights_pub = wire.weights_publisher(num_params)?;
    let status_pub = wire.status_publisher()?;
    let wake_actors = wire.notifier("wake-actors")?;
    let wake_learner = wire.listener("wake-learner")?;
    let actor_config = ActorConfig {
        wire_version: WIRE_VERSION,
        run_id: run_id.to_string(),
        env: env_id.to_string(),
        algo,
        num_actors: n_actors as u32,
        envs_per_actor: b as u32,
        seed: cfg.seed,
        policy_spec_json: serde_json::to_string(&policy_spec)?,
        action_scale,
        vector_steps_per_message: cfg.vector_steps_per_message as u32,
        // Counted with each actor id's base steps (the run before a resume included), so a resumed or
        // restarted actor warms up only what is left of the warm-up; a refilling buffer takes none.
        warmup_steps_per_actor: if refill || cfg.sac.warmup_from_policy {
            0
        } else {
            cfg.sac.warmup_steps.div_ceil(n_actors as u64)
        },
        ppo_steps_per_round: cfg.ppo.steps_per_env as u32,
        learner_pid: std::process::id(),
        clone_path: cfg
            .prc
            .as_ref()
            .map(|p| p.clone.display().to_string())
            .unwrap_or_default(),
        reward_model_path: cfg
            .prc
            .as_ref()
            .map(|p| &p.reward_model)
            .or(cfg.two_step.as_ref().map(|n| &n.reward_model))
            .map(|p| p.display().to_string())
            .unwrap_or_default(),
        reward_offset: cfg
            .prc
            .as_ref()
            .map(|p| p.reward_offset)
            .or(cfg.two_step.as_ref().map(|n| n.reward_offset))
            .unwrap_or(0.0),
    };
    let config_bytes = actor_config.to_bytes();
    let config_pub = wire.config_publisher(config_bytes.len())?;
    let mut sample = config_pub
        .loan_slice_uninit(config_bytes.len())
        .context("loan config")?;
    for (d, s) in sample.payload_mut().iter_mut().zip(&config_bytes) {
        d.write(*s);
    }
    // SAFETY: every byte was written above.
    unsafe { sample.assume_init() }
        .send()
        .context("publish config")?;

    let mut version = resume_point.as_ref().map_or(0, |p| p.version);
    write_policy(&learner, &mut flat);
    publish_flat(&weights_pub, &flat, &mut version)?;

    let mut status = LearnerStatus {
        num_actors: n_actors as u32,
        round_version: version,
        ..Default::default()
    };
    let slack = (cfg.vector_steps_per_message * b * 2) as u64;
    let budget_per_actor = cfg.env_steps.div_ceil(n_actors as u64);
    // Env steps each actor id may have taken since the run began (its base steps plus those of the
    // incarnation now connected): the replay ratio, plus the warm-up and some slack.
    let allowance = |updates: u64| -> u64 {
        let ratio = cfg.sac.replay_ratio;
        let refill_extra = if refill {
            cfg.sac.warmup_steps.max(cfg.sac.batch_size as u64)
        } else {
            0
        };
        // At least a batch before the first update, whatever the warm-up: a batch larger than the
        // warm-up would otherwise hold every actor back with no update ever starting.
        let first_update = cfg.sac.warmup_steps.max(cfg.sac.batch_size as u64);
        (first_update + (updates as f64 / ratio) as u64 + slack + refill_extra)
            .div_ceil(n_actors as u64)
            .min(budget_per_actor)
    };
    // Each actor id's share of the env steps before a resume.
    let resume_base = resumed_steps.div_ceil(n_actors as u64);
    status.base_steps = [resume_base; MAX_ACTORS];
    status.allowed_steps_per_actor = match algo {
        Algo::Sac => allowance(0),
        Algo::Ppo => u64::MAX,
    };
    let mut last_status = Instant::now() - Duration::from_secs(1);

    let evaluator = Evaluator::spawn(
        env_id,
        policy_kind,
        policy_spec.clone(),
        action_scale,
        cfg.eval_episodes,
        cfg.seed ^ 0xe7a1,
        models,
    );
    let mut metrics = MetricsLog::create(&run_dir.join("metrics.jsonl"), resume)?;
    let mut evals: Vec<EvalRecord> = if resume {
        crate::run::eval_log::read(&run_dir.join("eval.csv"))?
    } else {
        vec![]
    };
    let mut eval_csv = EvalLog::create(&run_dir.join("eval.csv"), "env_steps", resume)?;

    // The incarnation connected now, per actor id (0: none yet).
    let mut connected = [0u32; MAX_ACTORS];
    // The ledger starts from the loss the checkpoint recorded.
    let mut ledger = Ledger::with_earlier_loss(resume_point.as_ref().map_or(0, |p| p.lost));
    let mut env_steps = resumed_steps;
    let mut updates = resume_point.as_ref().map_or(0, |p| p.updates);
    let mut lag_sum = 0f64;
    let mut lag_count = 0u64;
    let mut episodes = resume_point.as_ref().map_or(0, |p| p.episodes);
    let mut recent_true: Vec<f64> = Vec::with_capacity(100);
    let mut recent_learned: Vec<f64> = Vec::with_capacity(100);
    // (env steps, true return, learned-reward return) of every finished training episode.
    let mut train_curve: Vec<(f64, f64, f64)> = vec![];
    // The first evaluation (at 0 env steps) measures the untrained policy: the baseline of the run.
    let mut next_eval = if resume {
        (resumed_steps / cfg.eval_every + 1) * cfg.eval_every
    } else {
        0
    };
    let mut next_checkpoint = (resumed_steps / cfg.checkpoint_every + 1) * cfg.checkpoint_every;
    let counters = |env_steps, updates, version, episodes, lost| Counters {
        env_steps,
        updates,
        version,
        episodes,
        lost,
        actor_restarts: shared.actor_restarts.load(Ordering::Relaxed),
    };
    let mut last_log = Instant::now();
    let (mut log_steps, mut log_updates, mut log_time) = (0u64, 0u64, Instant::now());
    let mut stopped_early = false;
    let label = run_dir
        .file_name()
        .map_or_else(|| cfg.method.clone(), |n| n.to_string_lossy().into_owned());
    let mut bar = crate::run::progress::Bar::drawn_only(label, cfg.env_steps, "env steps");

    let push_recent = |v: &mut Vec<f64>, x: f64| {
        if v.len() == 100 {
            v.remove(0);
        }
        v.push(x);
    };

    loop {
        if shared.stop.load(Ordering::Relaxed) {
            stopped_early = true;
            break;
        }
        // 1. Close the incarnations the supervisor saw exit: their progress files say what died in flight.
        while let Ok((id, incarnation)) = shared.exit_rx.try_recv() {
            close_incarnation(&mut ledger, run_dir, id, incarnation);
        }
        // 2. Drain every waiting message (receive() also connects new publishers).
        let mut received = 0usize;
        while let Some(msg) = transitions.receive().context("receive transitions")? {
            let h = *msg.user_header();
            let id = h.actor_id as usize;
            let rows = h.rows as usize;
            if id >= n_actors || h.stride as usize != stride || msg.payload().len() < rows * stride
            {
                tracing::warn!(
                    actor = h.actor_id,
                    stride = h.stride,
                    "message from an unknown actor or layout; ignored"
                );
                continue;
            }
            if h.seq == 0 {
                if connected[id] != h.incarnation {
                    // A predecessor not yet closed (actors restarted by something other than our
                    // supervisor) is gone now: close it from its progress file.
                    if connected[id] != 0 && !ledger.is_closed(id, connected[id]) {
                        close_incarnation(&mut ledger, run_dir, id, connected[id]);
                    }
                    tracing::info!(actor = id, incarnation = h.incarnation, "actor connected");
                    connected[id] = h.incarnation;
                    status.connected[id] = h.incarnation;
                    status.base_steps[id] = resume_base + ledger.received_before(id, h.incarnation);
                    if let Learner::Ppo { rollout, .. } = &mut learner {
                        rollout.reset_actor(id);
                    }
                    last_status = Instant::now() - Duration::from_secs(1);
                }
                continue;
            }
            // Rows of a predecessor that arrive after its successor connected were delivered all the
            // same: SAC keeps them; PPO drops them (they do not continue the successor's trajectories).
            ledger.on_message(id, h.incarnation, rows as u64, h.actor_env_steps);
            if h.incarnation != connected[id] {
                status.base_steps[id] += rows as u64;
            }
            let data = &msg.payload()[..rows * stride];
            lag_sum += version.saturating_sub(h.policy_version) as f64 * rows as f64;
            lag_count += rows as u64;
            match &mut learner {
                Learner::Sac { replay, .. } => replay.insert(data, rows),
                Learner::Ppo { rollout, .. } => {
                    if h.policy_version == version && h.incarnation == connected[id] {
                        rollout.insert(id, data, rows);
                    }
                }
            }
            env_steps += rows as u64;
            for row in data.chunks_exact(stride) {
                if row[layout.terminated()] > 0.5 || row[layout.truncated()] > 0.5 {
                    episodes += 1;
                    let ret = row[layout.episode_true_return()] as f64;
                    let learned = row[layout.episode_learned_return()] as f64;
                    push_recent(&mut recent_true, ret);
                    push_recent(&mut recent_learned, learned);
                    train_curve.push((env_steps as f64, ret, learned));
                }
            }
            received += 1;
        }

        // 3. Learn.
        let mut did_work = received > 0;
        match &mut learner {
            Learner::Sac {
                sac, replay, last, ..
            } => {
                let trainable = env_steps.saturating_sub(cfg.sac.warmup_steps);
                let target = (trainable as f64 * cfg.sac.replay_ratio) as u64;
                let mut n = 0;
                while updates < target && replay.len() >= cfg.sac.batch_size && n < 16 {
                    let mut rng = StdRng::seed_from_u64(update_seed(cfg.seed, updates) as u64);
                    replay.sample_into(&mut rng, sac.batch_mut());
                    *last = sac.update_drawn(&mut rng);
                    updates += 1;
                    n += 1;
                    if updates.is_multiple_of(cfg.weights_every) {
                        sac.write_policy(&mut flat);
                        publish_flat(&weights_pub, &flat, &mut version)?;
                    }
                }
                did_work |= n > 0;
                let allowed = allowance(updates);
                if allowed != status.allowed_steps_per_actor {
                    status.allowed_steps_per_actor = allowed;
                    last_status = Instant::now() - Duration::from_secs(1);
                }
            }
            Learner::Ppo { ppo, rollout, last } => {
                if rollout.is_complete() {
                    let mut rng = StdRng::seed_from_u64(update_seed(cfg.seed, updates) as u64);
                    *last = Some(ppo.update(rollout, &mut rng));
                    updates += 1;
                    rollout.clear();
                    ppo.write_policy(&mut flat);
                    publish_flat(&weights_pub, &flat, &mut version)?;
                    status.round_version = version;
                    last_status = Instant::now() - Duration::from_secs(1);
                    did_work = true;
                }
            }
        }

        // 4. Tell the actors (on change, and at least every 100 ms as a heartbeat).
        if last_status.elapsed() >= Duration::from_millis(100) {
            // Publishers hand their history (config, newest weights) to subscribers they have not met yet
            // only when they look for connections: do so with every heartbeat.
            let _ = config_pub.update_connections();
            let _ = weights_pub.update_connections();
            status.sequence += 1;
            status.updates = updates;
            status_pub.send_copy(status).context("publish status")?;
            let _ = wake_actors.notify();
            last_status = Instant::now();
        }

        // 5. Evaluate, log, checkpoint.
        if env_steps >= next_eval && env_steps < cfg.env_steps {
            next_eval += cfg.eval_every;
            write_policy(&learner, &mut flat);
            if cfg.snapshots {
                save_snapshot(run_dir, env_id, &policy_spec, &flat, env_steps)?;
            }
            evaluator.request(EvalRequest {
                version,
                env_steps,
                updates,
                params: flat.clone(),
            });
        }
        while let Ok(r) = evaluator.results.try_recv() {
            bar.note(format!("eval score {:.1}", r.score));
            record_eval(&mut eval_csv, &mut evals, r)?;
        }
        bar.set(env_steps);
        if last_log.elapsed() >= Duration::from_secs(2) {
            let dt = log_time.elapsed().as_secs_f64();
            let line = MetricsLine {
                wall_seconds: started.elapsed().as_secs_f64(),
                env_steps,
                updates,
                policy_version: version,
                env_steps_per_second: (env_steps - log_steps) as f64 / dt,
                updates_per_second: (updates - log_updates) as f64 / dt,
                train_episodes: episodes,
                train_true_return: mean(&recent_true),
                train_learned_return: mean(&recent_learned),
                transitions_lost: ledger.lost(),
                actor_restarts: shared.actor_restarts.load(Ordering::Relaxed),
                mean_policy_lag: if lag_count > 0 {
                    lag_sum / lag_count as f64
                } else {
                    0.0
                },
                sac: if let Learner::Sac { last, .. } = &learner {
                    Some(*last)
                } else {
                    None
                },
                ppo: if let Learner::Ppo { last, .. } = &learner {
                    *last
                } else {
                    None
                },
            };
            metrics.write(&line)?;
            if !bar.is_live() {
                tracing::info!(
                    "env steps {env_steps}/{} ({:.0}%), updates {updates}, {:.0} steps/s, {:.0} updates/s, train return {}, last eval {}",
                    cfg.env_steps,
                    100.0 * env_steps as f64 / cfg.env_steps as f64,
                    line.env_steps_per_second,
                    line.updates_per_second,
                    line.train_true_return
                        .map(|r| format!("{r:.1}"))
                        .unwrap_or_else(|| "-".into()),
                    evals
                        .last()
                        .map(|e| format!("{:.1}", e.return_mean))
                        .unwrap_or_else(|| "-".into()),
                );
            }
            (log_steps, log_updates, log_time) = (env_steps, updates, Instant::now());
            last_log = Instant::now();
        }
        if env_steps >= next_checkpoint {
            next_checkpoint += cfg.checkpoint_every;
            save_checkpoint(
                run_dir,
                &mut learner,
                counters(env_steps, updates, version, episodes, ledger.lost()),
            )?;
        }

        // 6. Done?
        let caught_up = match &learner {
            Learner::Sac { .. } => {
                updates
                    >= (env_steps.saturating_sub(cfg.sac.warmup_steps) as f64
                        * cfg.sac.replay_ratio) as u64
            }
            Learner::Ppo { .. } => true,
        };
        if env_steps >= cfg.env_steps && caught_up {
            break;
        }
        if !did_work {
            wait(&wake_learner, Duration::from_millis(10));
        }
    }

    // Stop the actors, then the final evaluation of the final policy.
    shared.finished.store(true, Ordering::Relaxed);
    status.stop = 1;
    status.sequence += 1;
    let _ = status_pub.send_copy(status);
    let _ = wake_actors.notify();
    write_policy(&learner, &mut flat);
    if cfg.snapshots {
        save_snapshot(run_dir, env_id, &policy_spec, &flat, env_steps)?;
    }
    evaluator.request_blocking(EvalRequest {
        version,
        env_steps,
        updates,
        params: flat.clone(),
    });
    for r in evaluator.finish() {
        record_eval(&mut eval_csv, &mut evals, r)?;
    }
    save_checkpoint(
        run_dir,
        &mut learner,
        counters(env_steps, updates, version, episodes, ledger.lost()),
    )?;

    let wall = started.elapsed().as_secs_f64();
    // Selected: what a user without the true reward would pick, the best learned return.
    let (best, last, selected) = crate::run::eval_log::best_final_selected(&evals);
    let summary = Summary {
        env: env_id.to_string(),
        algo: cfg.algo.clone(),
        method: cfg.method.clone(),
        seed: cfg.seed,
        actors: n_actors,
        env_steps,
        updates,
        policy_version: version,
        wall_seconds: wall,
        env_steps_per_second: env_steps as f64 / wall,
        updates_per_second: updates as f64 / wall,
        best_eval_return: best.map_or(f64::NAN, |e| e.return_mean),
        final_eval_return: last.map_or(f64::NAN, |e| e.return_mean),
        best_score: best.map_or(f64::NAN, |e| e.score),
        final_score: last.map_or(f64::NAN, |e| e.score),
        selected_eval_return: selected.map_or(f64::NAN, |e| e.return_mean),
        selected_score: selected.map_or(f64::NAN, |e| e.score),
        evaluations: evals.len(),
        train_episodes: episodes,
        transitions_lost: ledger.lost(),
        actor_restarts: shared.actor_restarts.load(Ordering::Relaxed),
        mean_policy_lag: if lag_count > 0 {
            lag_sum / lag_count as f64
        } else {
            0.0
        },
        actor_incarnations: ledger
            .rows()
            .map(
                |(actor, incarnation, rows_written, rows_received, exited)| IncarnationSummary {
                    actor,
                    incarnation,
                    rows_written,
                    rows_received,
                    exited,
                },
            )
            .collect(),
        stopped_early,
        failure: shared.fatal.lock().expect("fatal lock").clone(),
    };
    write_plots(run_dir, &evals, &train_curve)?;
    write_json_atomic(&run_dir.join("summary.json"), &summary, Existing::Replace)?;
    Ok(summary)
}

/// Closes an incarnation in the ledger with the rows its progress file says it wrote.
fn close_incarnation(ledger: &mut Ledger, run_dir: &Path, id: usize, incarnation: u32) {
    let path = progress_path(run_dir, id as u32, incarnation);
    let written = match read_progress(&path) {
        Ok(p) => p
            .filter(|p| p.incarnation == incarnation)
            .map(|p| p.rows_written),
        Err(e) => {
            tracing::warn!("{e}: counting only the rows its messages reported");
            None
        }
    };
    ledger.close(id, incarnation, written);
    tracing::info!(
        actor = id,
        incarnation,
        rows_written = written,
        transitions_lost = ledger.lost(),
        "actor incarnation closed"
    );
}

fn publish_flat(
    weights_pub: &prc_common::wire::WeightsPublisher,
    flat: &[f32],
    version: &mut u64,
) -> Result<()> {
    *version += 1;
    let mut s = weights_pub
        .loan_slice_uninit(flat.len())
        .context("loan weights")?;
    for (d, v) in s.payload_mut().iter_mut().zip(flat) {
        d.write(*v);
    }
    *s.user_header_mut() = WeightsHeader {
        version: *version,
        num_params: flat.len() as u64,
    };
    // SAFETY: every element was written above.
    unsafe { s.assume_init() }
        .send()
        .context("publish weights")?;
    Ok(())
}

/// Writes the policy of `env_steps` as `snapshots/policy-STEPS.safetensors` (atomically).
fn save_snapshot(
    run_dir: &Path,
    env: EnvId,
    spec: &prc_common::nets::MlpSpec,
    flat: &[f32],
    env_steps: u64,
) -> Result<()> {
    let dir = run_dir.join("snapshots");
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    MlpFile {
        kind: ModelKind::SacPolicy,
        env: env.to_string(),
        obs_dim: env.obs_dim(),
        act_dim: env.act_dim(),
        spec: spec.clone(),
        params: flat.to_vec(),
    }
    .save(
        &dir.join(format!("policy-{env_steps:010}.safetensors")),
        Existing::Replace,
    )?;
    Ok(())
}

/// Loads (and so checks) the step-1 models a run names.
/// What the naive and KL baselines start from: the tanh-Gaussian clone (an exact start), or a Gaussian
/// clone with a linear mean (its mean squashed by the actor's tanh).
const GAUSSIAN_CLONES: [ModelKind; 2] = [ModelKind::TanhGaussianClone, ModelKind::GaussianClone];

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

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn record_eval(csv: &mut EvalLog, evals: &mut Vec<EvalRecord>, r: EvalResult) -> Result<()> {
    tracing::info!(
        "eval at {} env steps: return {:.1} ± {:.1}, length {:.0}, D4RL score {:.1}",
        r.env_steps,
        r.return_mean,
        r.return_std,
        r.length_mean,
        r.score
    );
    let record = EvalRecord {
        steps: r.env_steps,
        updates: Some(r.updates),
        policy_version: Some(r.version),
        episodes: r.episodes as u64,
        return_mean: r.return_mean,
        return_std: r.return_std,
        length_mean: r.length_mean,
        score: r.score,
        learned_return_mean: r.learned_return_mean.filter(|v| v.is_finite()),
    };
    csv.append(&record)?;
    evals.push(record);
    Ok(())
}

/// The run's counters as a checkpoint records them.
#[derive(Clone, Copy, Debug)]
struct Counters {
    env_steps: u64,
    updates: u64,
    version: u64,
    episodes: u64,
    lost: u64,
    actor_restarts: u64,
}

/// Writes the learner's tensors and counters to `checkpoints/` atomically (the previous one stays valid
/// until the new one is complete). SAC's replay rows go first into the replay log (synced), so the
/// checkpoint that names them is never in place before they are.
fn save_checkpoint(run_dir: &Path, learner: &mut Learner, c: Counters) -> Result<()> {
    let Counters {
        env_steps,
        updates,
        version,
        episodes,
        lost,
        actor_restarts,
    } = c;
    let dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let replay_mark = match learner {
        Learner::Sac {
            replay, replay_log, ..
        } => Some(
            replay_log
                .as_mut()
                .expect("a SAC learner has its replay log")
                .append(replay)?,
        ),
        Learner::Ppo { .. } => None,
    };
    let mut file = match learner {
        Learner::Sac { sac, .. } => slots_file(sac.state_slots()),
        Learner::Ppo { ppo, .. } => slots_file(ppo.state_slots()),
    };
    file.metadata
        .insert("prc.kind".into(), "learner-checkpoint".into());
    file.metadata
        .insert("prc.env_steps".into(), env_steps.to_string());
    file.metadata
        .insert("prc.updates".into(), updates.to_string());
    file.metadata
        .insert("prc.policy_version".into(), version.to_string());
    file.metadata
        .insert("prc.train_episodes".into(), episodes.to_string());
    file.metadata
        .insert("prc.transitions_lost".into(), lost.to_string());
    file.metadata
        .insert("prc.actor_restarts".into(), actor_restarts.to_string());
    if let Some(m) = replay_mark {
        let v = [m.generation, m.file_rows, m.len, m.next, m.inserted];
        file.metadata
            .insert("prc.replay".into(), v.map(|x| x.to_string()).join(","));
    }
    if let Learner::Ppo { ppo, .. } = learner {
        file.metadata.insert(
            "prc.ppo_obs_rms".into(),
            serde_json::to_string(&ppo.obs_rms).context("observation statistics")?,
        );
    }
    let opt_steps: Vec<String> = match learner {
        Learner::Sac { sac, .. } => sac.optimizer_steps().iter().map(i64::to_string).collect(),
        Learner::Ppo { ppo, .. } => vec![ppo.optimizer_step().to_string()],
    };
    file.metadata
        .insert("prc.optimizer_steps".into(), opt_steps.join(","));
    let path = dir.join("learner.safetensors");
    file.save(&path, Existing::Replace)?;
    if let Learner::Sac {
        replay_log: Some(log),
        ..
    } = learner
    {
        log.committed();
    }
    Ok(())
}

/// A learner's state slots copied into a [`TensorFile`].
pub fn slots_file(slots: Vec<StateSlot<'_>>) -> TensorFile {
    let mut file = TensorFile::default();
    for (name, shape, values) in slots {
        file.tensors.push((name, shape, values.to_vec()));
    }
    file
}

/// Named tensors as a [`TensorFile`] (values copied out, f32).
pub fn tensor_file(tensors: Vec<(String, tch::Tensor)>) -> Result<TensorFile> {
    Ok(slots_file(tch_slots(&tensors)?))
}

/// Slots viewing contiguous f32 CPU tensors in place (the libtorch learners' state).
fn tch_slots(tensors: &[(String, tch::Tensor)]) -> Result<Vec<StateSlot<'_>>> {
    tensors
        .iter()
        .map(|(name, t)| {
            if t.kind() != tch::Kind::Float || !t.is_contiguous() || t.device() != tch::Device::Cpu
            {
                anyhow::bail!("checkpoint tensor '{name}': not a contiguous f32 CPU tensor");
            }
            let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
            // SAFETY: the tensor is a contiguous f32 CPU tensor of numel elements whose storage outlives
            // the borrow of `tensors`; nothing else reads or writes it while the slot is alive.
            let data =
                unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, t.numel()) };
            Ok((name.clone(), shape, data))
        })
        .collect()
}

/// Copies `file`'s tensors into `targets` (every name and shape must match).
pub fn copy_tensors(
    targets: Vec<(String, tch::Tensor)>,
    file: &TensorFile,
    path: &Path,
) -> Result<()> {
    fill_slots(tch_slots(&targets)?, file, path)
}

/// Copies `file`'s tensors (read from `path`) into `targets`: every name and shape must match.
pub fn fill_slots(targets: Vec<StateSlot<'_>>, file: &TensorFile, path: &Path) -> Result<()> {
    let bad = |why: String| anyhow::anyhow!("{}: {why}", path.display());
    if targets.len() != file.tensors.len() {
        return Err(bad(format!(
            "holds {} tensors, this run's learner has {} (another algorithm or network size?)",
            file.tensors.len(),
            targets.len()
        )));
    }
    for (name, want, slot) in targets {
        let (shape, values) = file
            .tensor(&name)
            .ok_or_else(|| bad(format!("tensor '{name}' is missing")))?;
        if shape != want.as_slice() {
            return Err(bad(format!(
                "tensor '{name}' has shape {shape:?}, this run's learner expects {want:?}"
            )));
        }
        slot.copy_from_slice(values);
    }
    Ok(())
}

/// A checkpoint read back: the learner's tensors and the run's counters.
pub struct ResumePoint {
    pub path: PathBuf,
    pub env_steps: u64,
    pub updates: u64,
    pub version: u64,
    pub episodes: u64,
    pub lost: u64,
    pub actor_restarts: u64,
    /// SAC: where the replay log stands (None: a checkpoint of an earlier prc, without one).
    pub replay: Option<ReplayMark>,
    pub optimizer_steps: Vec<i64>,
    pub tensors: TensorFile,
}

/// Reads `checkpoints/learner.safetensors`; a missing, corrupt or foreign file is an error naming it.
pub fn load_checkpoint(run_dir: &Path) -> Result<ResumePoint> {
    let path = run_dir.join("checkpoints").join("learner.safetensors");
    if !path.is_file() {
        bail!(
            "{}: no checkpoint to resume from (the run stopped before its first checkpoint?)",
            path.display()
        );
    }
    let tensors = TensorFile::load(&path)?;
    if tensors.metadata.get("prc.kind").map(String::as_str) != Some("learner-checkpoint") {
        bail!("{}: not a learner checkpoint", path.display());
    }
    let num = |key: &str| -> Result<u64> {
        tensors
            .require(&path, key)?
            .parse()
            .with_context(|| format!("{}: metadata {key} is not a number", path.display()))
    };
    let optimizer_steps = tensors
        .require(&path, "prc.optimizer_steps")?
        .split(',')
        .map(|x| x.parse::<i64>())
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("{}: metadata prc.optimizer_steps", path.display()))?;
    let replay = match tensors.metadata.get("prc.replay") {
        None => None,
        Some(v) => {
            let x: Vec<u64> = v
                .split(',')
                .map(|x| x.parse::<u64>())
                .collect::<Result<_, _>>()
                .ok()
                .filter(|x: &Vec<u64>| x.len() == 5)
                .with_context(|| {
                    format!(
                        "{}: metadata prc.replay is not 5 numbers: {v}",
                        path.display()
                    )
                })?;
            Some(ReplayMark {
                generation: x[0],
                file_rows: x[1],
                len: x[2],
                next: x[3],
                inserted: x[4],
            })
        }
    };
    Ok(ResumePoint {
        actor_restarts: tensors
            .metadata
            .get("prc.actor_restarts")
            .map_or(Ok(0), |v| v.parse())
            .with_context(|| format!("{}: metadata prc.actor_restarts", path.display()))?,
        replay,
        env_steps: num("prc.env_steps")?,
        updates: num("prc.updates")?,
        version: num("prc.policy_version")?,
        episodes: num("prc.train_episodes")?,
        lost: num("prc.transitions_lost")?,
        optimizer_steps,
        tensors,
        path,
    })
}

/// Copies a checkpoint's tensors into the learner's (every name and shape must match) and, for SAC,
/// refills the replay buffer from the log it names.
fn restore_learner(learner: &mut Learner, point: &ResumePoint, ckpt_dir: &Path) -> Result<()> {
    match learner {
        Learner::Sac { sac, .. } => {
            fill_slots(sac.state_slots(), &point.tensors, &point.path)?;
            sac.state_restored();
        }
        Learner::Ppo { ppo, .. } => {
            fill_slots(ppo.state_slots(), &point.tensors, &point.path)?;
            ppo.state_restored();
            if let Some(json) = point.tensors.metadata.get("prc.ppo_obs_rms") {
                ppo.obs_rms = serde_json::from_str(json)
                    .with_context(|| format!("{}: prc.ppo_obs_rms", point.path.display()))?;
            }
        }
    }
    let bad = |why: String| anyhow::anyhow!("{}: {why}", point.path.display());
    match learner {
        Learner::Sac {
            sac,
            replay,
            replay_log,
            ..
        } => {
            *replay_log = Some(match point.replay {
                Some(mark) => ReplayLog::resume(ckpt_dir, mark, replay)?,
                None => {
                    tracing::warn!(
                        "{}: no replay log (a checkpoint of an earlier prc): the buffer refills from the restored policy",
                        point.path.display()
                    );
                    ReplayLog::create(ckpt_dir, replay.layout().stride())?
                }
            });
            let s: [i64; 3] = point
                .optimizer_steps
                .as_slice()
                .try_into()
                .map_err(|_| bad("expected 3 optimizer step counts (SAC)".into()))?;
            sac.set_optimizer_steps(s);
        }
        Learner::Ppo { ppo, .. } => {
            let [s] = point.optimizer_steps.as_slice() else {
                return Err(bad("expected 1 optimizer step count (PPO)".into()));
            };
            ppo.set_optimizer_step(*s);
        }
    }
    Ok(())
}

/// The evaluations a run already logged (for a resumed run's best and final).
fn write_plots(run_dir: &Path, evals: &[EvalRecord], train: &[(f64, f64, f64)]) -> Result<()> {
    let plots = run_dir.join("plots");
    std::fs::create_dir_all(&plots)
        .with_context(|| format!("{}: cannot create", plots.display()))?;
    let eval_points: Vec<(f64, f64)> = evals
        .iter()
        .map(|e| (e.steps as f64, e.return_mean))
        .collect();
    let mut series = vec![Series {
        name: "true return",
        points: eval_points,
        color: RGBColor(31, 119, 180),
        dashed: false,
    }];
    // PRC runs: the same evaluation episodes scored by the learned reward (the paper's Figure 1).
    let learned_points: Vec<(f64, f64)> = evals
        .iter()
        .filter_map(|e| Some((e.steps as f64, e.learned_return_mean?)))
        .filter(|(_, v)| v.is_finite())
        .collect();
    if !learned_points.is_empty() {
        series.push(Series {
            name: "learned-reward return",
            points: learned_points,
            color: RGBColor(44, 160, 44),
            dashed: false,
        });
    }
    line_plot(
        &plots.join("eval_return.svg"),
        "Evaluation return (deterministic policy)",
        "env steps",
        "return",
        &series,
    )?;
    // Training episodes, each curve a moving mean over 20 episodes.
    let smooth = |pick: fn(&(f64, f64, f64)) -> f64| -> Vec<(f64, f64)> {
        let w = 20.min(train.len().max(1));
        train
            .windows(w)
            .map(|win| (win[w - 1].0, win.iter().map(pick).sum::<f64>() / w as f64))
            .collect()
    };
    line_plot(
        &plots.join("train_return.svg"),
        "Training episode return (moving mean of 20 episodes)",
        "env steps",
        "return",
        &[
            Series {
                name: "true return",
                points: smooth(|p| p.1),
                color: RGBColor(214, 39, 40),
                dashed: false,
            },
            Series {
                name: "learned-reward return",
                points: smooth(|p| p.2),
                color: RGBColor(44, 160, 44),
                dashed: false,
            },
        ],
    )?;
    Ok(())
}

/// The run directory must be new or empty: a run is never written over another.
pub fn prepare_run_dir(dir: &Path) -> Result<PathBuf> {
    if dir.exists() {
        let mut entries = std::fs::read_dir(dir)
            .with_context(|| format!("--run-dir {}: cannot read", dir.display()))?;
        if entries.next().is_some() {
            bail!(
                "--run-dir {}: already holds files (a previous run?); choose a new directory",
                dir.display()
            );
        }
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("--run-dir {}: cannot create", dir.display()))?;
    let probe = dir.join(".write-probe");
    std::fs::write(&probe, b"")
        .with_context(|| format!("--run-dir {}: not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(std::fs::canonicalize(dir)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sac_learner(layout: RowLayout, capacity: usize) -> Learner {
        let cfg = SacConfig {
            hidden: vec![16, 16],
            batch_size: 32,
            ..SacConfig::default()
        };
        Learner::Sac {
            sac: Box::new(Sac::new(cfg, layout.obs_dim, layout.act_dim, 1.0)),
            replay: ReplayBuffer::new(layout, capacity),
            replay_log: None,
            last: SacStats::default(),
        }
    }

    /// Inserts `n` random rows (finite, terminated ∈ {0, 1}) drawn from `rng`.
    fn feed(learner: &mut Learner, n: usize, rng: &mut impl rand::Rng) {
        let Learner::Sac { replay, .. } = learner else {
            unreachable!()
        };
        let l = replay.layout();
        let mut rows = vec![0f32; n * l.stride()];
        for row in rows.chunks_exact_mut(l.stride()) {
            for v in row.iter_mut() {
                *v = rng.random_range(-1.0..1.0);
            }
            row[l.terminated()] = (rng.random::<f32>() < 0.05) as u8 as f32;
        }
        replay.insert(&rows, n);
    }

    fn updates(learner: &mut Learner, from: u64, n: u64) {
        let Learner::Sac { sac, replay, .. } = learner else {
            unreachable!()
        };
        for u in from..from + n {
            let mut rng = StdRng::seed_from_u64(update_seed(7, u) as u64);
            replay.sample_into(&mut rng, sac.batch_mut());
            sac.update_drawn(&mut rng);
        }
    }

    fn policy(learner: &Learner) -> Vec<f32> {
        let Learner::Sac { sac, .. } = learner else {
            unreachable!()
        };
        let mut out = vec![0f32; sac.num_policy_params()];
        sac.write_policy(&mut out);
        out
    }

    #[test]
    fn a_resumed_sac_learner_makes_bit_for_bit_the_updates_of_the_uninterrupted_one() {
        let _rng = crate::torch_rng_lock();
        use rand::SeedableRng;
        let dir = tempfile::tempdir().unwrap();
        let layout = RowLayout::new(5, 2);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let mut a = sac_learner(layout, 300);
        if let Learner::Sac { replay_log, .. } = &mut a {
            *replay_log =
                Some(ReplayLog::create(&dir.path().join("checkpoints"), layout.stride()).unwrap());
        }
        // Two checkpoints, the buffer wrapping between them.
        feed(&mut a, 200, &mut rng);
        updates(&mut a, 0, 10);
        let counters = |updates| Counters {
            env_steps: 0,
            updates,
            version: 3,
            episodes: 4,
            lost: 5,
            actor_restarts: 2,
        };
        save_checkpoint(dir.path(), &mut a, counters(10)).unwrap();
        feed(&mut a, 150, &mut rng);
        updates(&mut a, 10, 10);
        save_checkpoint(dir.path(), &mut a, counters(20)).unwrap();
        let mut after = rng.clone();
        // The uninterrupted learner goes on...
        feed(&mut a, 40, &mut rng);
        updates(&mut a, 20, 15);

        // ...and one resumed from the second checkpoint does the same.
        let point = load_checkpoint(dir.path()).unwrap();
        assert_eq!(
            (point.updates, point.actor_restarts, point.lost),
            (20, 2, 5)
        );
        let mut b = sac_learner(layout, 300);
        restore_learner(&mut b, &point, &dir.path().join("checkpoints")).unwrap();
        if let (Learner::Sac { replay: ra, .. }, Learner::Sac { replay: rb, .. }) = (&a, &b) {
            assert_eq!(rb.len(), 300);
            assert_eq!(rb.inserted(), 350);
            assert_eq!(ra.inserted(), 390);
        }
        feed(&mut b, 40, &mut after);
        updates(&mut b, 20, 15);
        let (pa, pb) = (policy(&a), policy(&b));
        assert!(pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits()));
        // A fresh learner differs (the comparison can fail).
        assert_ne!(policy(&sac_learner(layout, 300)), pa);
    }
}
