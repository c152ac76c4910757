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
use prc_common::policy::PolicyKind;
use prc_common::wire::{
    ActorConfig, Algo, LearnerStatus, MAX_ACTORS, RowLayout, WIRE_VERSION, WeightsHeader, Wire,
    wait,
};
use serde::{Deserialize, Serialize};

use crate::eval::{EvalModels, EvalRequest, EvalResult, Evaluator};
use crate::ppo::{Ppo, PpoConfig, PpoStats, Rollout};
use crate::replay::ReplayBuffer;
use crate::report::{EvalCsv, MetricsLog, Series, line_plot, write_json_atomic};
use crate::sac::{Sac, SacConfig, SacStats};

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
    /// The naive and KL two-step baselines (methods "naive" and "kl", SPEC §3.6.1–2).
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
}

/// Naive and KL two-step (SPEC §3.6.1–2): SAC on the whole action box, rewarded by the frozen û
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

fn default_reward_offset() -> f32 {
    1.0
}

impl TrainConfig {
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
        if self.two_step.is_some() && (self.prc.is_some() || self.algo()? != Algo::Sac) {
            bail!(
                "the naive and KL two-step baselines run with --algo sac (the actor starts from the Gaussian clone)"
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
            && !(p.radius > 0.0 && p.radius.is_finite())
        {
            bail!(
                "--radius {}: expected a finite radius > 0 (at r = 0 the agent is the clone itself and has nothing to learn)",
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
#[derive(Default)]
pub struct Shared {
    /// Set by a signal or a fatal supervisor error: finish gracefully.
    pub stop: AtomicBool,
    pub actor_restarts: AtomicU64,
    /// Set by the training thread when the run is over (actors may exit).
    pub finished: AtomicBool,
    pub fatal: std::sync::Mutex<Option<String>>,
}

#[derive(Clone, Debug, Serialize)]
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
    pub best_eval_return: f64,
    pub final_eval_return: f64,
    pub best_score: f64,
    pub final_score: f64,
    pub evaluations: usize,
    pub train_episodes: u64,
    pub transitions_lost: u64,
    pub actor_restarts: u64,
    pub mean_policy_lag: f64,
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
        last: SacStats,
    },
    Ppo {
        ppo: Box<Ppo>,
        rollout: Rollout,
        last: Option<PpoStats>,
    },
}

/// Per actor: the incarnation seen and the next expected sequence number.
#[derive(Clone, Copy, Default)]
struct Peer {
    incarnation: u32,
    next_seq: u64,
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
    tch::manual_seed(cfg.seed as i64);
    let models = load_models(cfg, env_id)?;
    let action_scale = cfg.prc.as_ref().map_or(1.0, |p| p.radius);

    let mut learner = match algo {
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
    };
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
    // Two-step baselines: the actor starts from π_b (a fresh run only; a resumed one has its own), and
    // KL's frozen prior π_b is not in the checkpoint, so it is set on resume too.
    if let (Some(n), Learner::Sac { sac, .. }) = (&cfg.two_step, &mut learner) {
        let clone = MlpFile::load(&n.init_policy, ModelKind::GaussianClone, env_id)?;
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
            sac.set_behaviour_prior(&clone.spec, &clone.params, alpha)?;
        }
    }
    if let Some(point) = &resume_point {
        restore_learner(&mut learner, point)?;
        // RNG streams are re-derived from the seed and the update count (not restored bit for bit).
        tch::manual_seed((cfg.seed ^ point.updates.wrapping_mul(0x9e37_79b9)) as i64);
        tracing::info!(
            env_steps = point.env_steps,
            updates = point.updates,
            "resumed from {}",
            point.path.display()
        );
    }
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
        // A resumed run's actors act with the restored policy from their first step.
        warmup_steps_per_actor: if resume_point.is_some() {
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
    // Actors count their steps from their own start; after a resume the replay buffer refills (up to
    // `warmup` steps ahead of the updates) before the ratio binds again.
    let allowance = |updates: u64| -> u64 {
        let ratio = cfg.sac.replay_ratio;
        let total = (cfg.sac.warmup_steps + (updates as f64 / ratio) as u64 + slack)
            .saturating_sub(resumed_steps)
            + if resumed_steps > 0 {
                cfg.sac.warmup_steps.max(cfg.sac.batch_size as u64)
            } else {
                0
            };
        total
            .div_ceil(n_actors as u64)
            .min(budget_per_actor.saturating_sub(resumed_steps.div_ceil(n_actors as u64)))
    };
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
    let mut evals: Vec<EvalResult> = if resume {
        read_eval_csv(&run_dir.join("eval.csv"))?
    } else {
        vec![]
    };
    let mut eval_csv = EvalCsv::create(&run_dir.join("eval.csv"), resume)?;

    let mut peers = [Peer::default(); MAX_ACTORS];
    let mut env_steps = resumed_steps;
    let mut updates = resume_point.as_ref().map_or(0, |p| p.updates);
    let mut lost = resume_point.as_ref().map_or(0, |p| p.lost);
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
    let mut last_log = Instant::now();
    let (mut log_steps, mut log_updates, mut log_time) = (0u64, 0u64, Instant::now());
    let mut stopped_early = false;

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
        // 1. Drain every waiting message (receive() also connects new publishers).
        let mut received = 0usize;
        while let Some(msg) = transitions.receive().context("receive transitions")? {
            let h = *msg.user_header();
            let id = h.actor_id as usize;
            if id >= n_actors || h.stride as usize != stride {
                tracing::warn!(
                    actor = h.actor_id,
                    stride = h.stride,
                    "message from an unknown actor or layout; ignored"
                );
                continue;
            }
            let peer = &mut peers[id];
            if h.seq == 0 {
                if peer.incarnation != h.incarnation {
                    tracing::info!(actor = id, incarnation = h.incarnation, "actor connected");
                    *peer = Peer {
                        incarnation: h.incarnation,
                        next_seq: 1,
                    };
                    status.connected[id] = h.incarnation;
                    if let Learner::Ppo { rollout, .. } = &mut learner {
                        rollout.reset_actor(id);
                    }
                    last_status = Instant::now() - Duration::from_secs(1);
                }
                continue;
            }
            if h.incarnation != peer.incarnation {
                continue; // a late message of a replaced incarnation
            }
            if h.seq > peer.next_seq {
                lost += h.seq - peer.next_seq;
            }
            peer.next_seq = h.seq + 1;
            let rows = h.rows as usize;
            let data = &msg.payload()[..rows * stride];
            lag_sum += version.saturating_sub(h.policy_version) as f64 * rows as f64;
            lag_count += rows as u64;
            match &mut learner {
                Learner::Sac { replay, .. } => replay.insert(data, rows),
                Learner::Ppo { rollout, .. } => {
                    if h.policy_version == version {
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

        // 2. Learn.
        let mut did_work = received > 0;
        match &mut learner {
            Learner::Sac { sac, replay, last } => {
                let trainable = env_steps.saturating_sub(cfg.sac.warmup_steps);
                let target = (trainable as f64 * cfg.sac.replay_ratio) as u64;
                let mut n = 0;
                while updates < target && replay.len() >= cfg.sac.batch_size && n < 16 {
                    *last = sac.update(&replay.sample(cfg.sac.batch_size));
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
                    *last = Some(ppo.update(rollout));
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

        // 3. Tell the actors (on change, and at least every 100 ms as a heartbeat).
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

        // 4. Evaluate, log, checkpoint.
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
            record_eval(&mut eval_csv, &mut evals, r)?;
        }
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
                transitions_lost: lost,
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
            (log_steps, log_updates, log_time) = (env_steps, updates, Instant::now());
            last_log = Instant::now();
        }
        if env_steps >= next_checkpoint {
            next_checkpoint += cfg.checkpoint_every;
            save_checkpoint(
                run_dir,
                &learner,
                [env_steps, updates, version, episodes, lost],
            )?;
        }

        // 5. Done?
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
        &learner,
        [env_steps, updates, version, episodes, lost],
    )?;

    let wall = started.elapsed().as_secs_f64();
    let best = evals
        .iter()
        .max_by(|a, b| a.return_mean.total_cmp(&b.return_mean));
    let last = evals.last();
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
        evaluations: evals.len(),
        train_episodes: episodes,
        transitions_lost: lost,
        actor_restarts: shared.actor_restarts.load(Ordering::Relaxed),
        mean_policy_lag: if lag_count > 0 {
            lag_sum / lag_count as f64
        } else {
            0.0
        },
        stopped_early,
        failure: shared.fatal.lock().expect("fatal lock").clone(),
    };
    write_plots(run_dir, &evals, &train_curve)?;
    write_json_atomic(&run_dir.join("summary.json"), &summary)?;
    Ok(summary)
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
    .save(&dir.join(format!("policy-{env_steps:010}.safetensors")))?;
    Ok(())
}

/// Loads (and so checks) the step-1 models a run names.
pub fn load_models(cfg: &TrainConfig, env: EnvId) -> Result<EvalModels> {
    if let Some(n) = &cfg.two_step {
        let reward = MlpFile::load(&n.reward_model, ModelKind::RewardModel, env)?;
        MlpFile::load(&n.init_policy, ModelKind::GaussianClone, env)?;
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

fn record_eval(csv: &mut EvalCsv, evals: &mut Vec<EvalResult>, r: EvalResult) -> Result<()> {
    tracing::info!(
        "eval at {} env steps: return {:.1} ± {:.1}, length {:.0}, D4RL score {:.1}",
        r.env_steps,
        r.return_mean,
        r.return_std,
        r.length_mean,
        r.score
    );
    csv.write(&r, r.learned_return_mean.filter(|v| v.is_finite()))?;
    evals.push(r);
    Ok(())
}

/// Writes the learner's tensors and counters to `checkpoints/` atomically (the previous one stays valid
/// until the new one is complete).
fn save_checkpoint(run_dir: &Path, learner: &Learner, counters: [u64; 5]) -> Result<()> {
    let [env_steps, updates, version, episodes, lost] = counters;
    let dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let tensors = match learner {
        Learner::Sac { sac, .. } => sac.state_tensors(),
        Learner::Ppo { ppo, .. } => ppo.state_tensors(),
    };
    let mut file = TensorFile::default();
    for (name, t) in tensors {
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let values: Vec<f32> =
            Vec::try_from(t.detach().flatten(0, -1)).context("checkpoint tensor")?;
        file.tensors.push((name, shape, values));
    }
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
    let opt_steps: Vec<String> = match learner {
        Learner::Sac { sac, .. } => sac.optimizer_steps().iter().map(i64::to_string).collect(),
        Learner::Ppo { ppo, .. } => vec![ppo.optimizer_step().to_string()],
    };
    file.metadata
        .insert("prc.optimizer_steps".into(), opt_steps.join(","));
    let path = dir.join("learner.safetensors");
    file.save(&path)?;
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
    Ok(ResumePoint {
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

/// Copies a checkpoint's tensors into the learner's (every name and shape must match).
fn restore_learner(learner: &mut Learner, point: &ResumePoint) -> Result<()> {
    let targets = match learner {
        Learner::Sac { sac, .. } => sac.state_tensors(),
        Learner::Ppo { ppo, .. } => ppo.state_tensors(),
    };
    let bad = |why: String| anyhow::anyhow!("{}: {why}", point.path.display());
    if targets.len() != point.tensors.tensors.len() {
        return Err(bad(format!(
            "holds {} tensors, this run's learner has {} (another algo or network size?)",
            point.tensors.tensors.len(),
            targets.len()
        )));
    }
    for (name, mut t) in targets {
        let (shape, values) = point
            .tensors
            .tensor(&name)
            .ok_or_else(|| bad(format!("tensor '{name}' is missing")))?;
        let want: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        if shape != want.as_slice() {
            return Err(bad(format!(
                "tensor '{name}' has shape {shape:?}, this run's learner expects {want:?}"
            )));
        }
        let src = tch::Tensor::from_slice(values).reshape(t.size());
        tch::no_grad(|| t.copy_(&src));
    }
    match learner {
        Learner::Sac { sac, .. } => {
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
fn read_eval_csv(path: &Path) -> Result<Vec<EvalResult>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let mut out = vec![];
    for (i, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let bad = || {
            anyhow::anyhow!(
                "{}: line {} is not an eval row: {line}",
                path.display(),
                i + 1
            )
        };
        if f.len() != 9 {
            return Err(bad());
        }
        let u = |k: usize| f[k].parse::<u64>().map_err(|_| bad());
        let x = |k: usize| f[k].parse::<f64>().map_err(|_| bad());
        out.push(EvalResult {
            env_steps: u(0)?,
            updates: u(1)?,
            version: u(2)?,
            episodes: u(3)? as usize,
            return_mean: x(4)?,
            return_std: x(5)?,
            length_mean: x(6)?,
            score: x(7)?,
            learned_return_mean: if f[8].is_empty() { None } else { Some(x(8)?) },
        });
    }
    Ok(out)
}

fn write_plots(run_dir: &Path, evals: &[EvalResult], train: &[(f64, f64, f64)]) -> Result<()> {
    let plots = run_dir.join("plots");
    std::fs::create_dir_all(&plots)
        .with_context(|| format!("{}: cannot create", plots.display()))?;
    let eval_points: Vec<(f64, f64)> = evals
        .iter()
        .map(|e| (e.env_steps as f64, e.return_mean))
        .collect();
    let mut series = vec![Series {
        name: "true return",
        points: eval_points,
        color: RGBColor(31, 119, 180),
    }];
    // PRC runs: the same evaluation episodes scored by the learned reward (the paper's Figure 1).
    let learned_points: Vec<(f64, f64)> = evals
        .iter()
        .filter_map(|e| Some((e.env_steps as f64, e.learned_return_mean?)))
        .filter(|(_, v)| v.is_finite())
        .collect();
    if !learned_points.is_empty() {
        series.push(Series {
            name: "learned-reward return",
            points: learned_points,
            color: RGBColor(44, 160, 44),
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
            },
            Series {
                name: "learned-reward return",
                points: smooth(|p| p.2),
                color: RGBColor(44, 160, 44),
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
