//! The learner side of an online run, one implementation per algorithm behind one trait, so that the loop
//! in `run.rs` never asks which algorithm it drives. SAC learns off-policy from a replay buffer, paced by
//! a sample-to-insert ratio (`pacing.rs`); PPO learns on-policy from rounds of rollouts, which pace the
//! actors by themselves.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result, bail};
use prc_common::env::EnvId;
use prc_common::nets::MlpSpec;
use prc_common::nets::file::{MlpFile, ModelKind, TensorFile};
use prc_common::policy::PolicyKind;
use prc_common::rng::ChaCha12Rng;
use prc_common::wire::{Algo, RowLayout};
use rand::SeedableRng;
use serde::Serialize;

use crate::algo::ppo::{Ppo, PpoConfig, PpoStats, Rollout};
use crate::algo::sac::{Sac, SacStats};
use crate::nn::InitRng;
use crate::online::broadcast::WeightsOut;
use crate::online::checkpoint::ResumePoint;
use crate::online::config::{GAUSSIAN_CLONES, TrainConfig};
use crate::online::pacing::RateLimiter;
use crate::online::replay::ReplayBuffer;
use crate::online::replay_log::{ReplayLog, ReplayMark};
use crate::run::checkpoint::{fill_slots, numbers, slots_file, update_seed};

/// Training jobs this process runs at once (the pipeline's and a local sweep's `--jobs`).
static CONCURRENT_JOBS: AtomicUsize = AtomicUsize::new(1);

/// Tells SAC learners how many training jobs this process runs at once from now on.
pub fn set_concurrent_jobs(jobs: usize) {
    CONCURRENT_JOBS.store(jobs.max(1), Ordering::Relaxed);
}

/// Whether a SAC learner computes its second critic on a helper thread: as asked, or else where every
/// training job of this process has two cores. With one actor on a 2-core machine the actor leaves most
/// of the second core idle, and the update ran 1.53× faster on two in `sac_update`. Where other
/// processes take the cores after all, the pair falls back to one thread by itself (`nn::pair`).
pub fn two_learner_threads(asked: Option<usize>) -> bool {
    asked.map_or_else(
        || {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            cores >= 2 * CONCURRENT_JOBS.load(Ordering::Relaxed)
        },
        |n| n >= 2,
    )
}

/// What one call of [`Learner::learn`] did.
#[derive(Clone, Copy, Debug, Default)]
pub struct Learned {
    /// Updates made.
    pub updates: u64,
    /// A PPO round ended: the actors may collect the next one under the weights just published.
    pub new_round: bool,
}

/// The last update's statistics, as a metrics line shows them (`"sac": {…}` or `"ppo": {…}`).
#[derive(Clone, Copy, Debug, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LearnerStats {
    Sac(SacStats),
    Ppo(PpoStats),
}

/// The checkpoint metadata key of the optimisers' step counts (SAC: actor, critics, temperature; PPO: one).
const OPTIMIZER_STEPS: &str = "prc.optimizer_steps";
/// SAC's anchor that follows the best policy: the best learned return so far and the weight share.
const ANCHOR_INCUMBENT: &str = "prc.anchor_incumbent";

pub trait Learner {
    /// How the actors and the evaluator rebuild the policy from its flat parameters.
    fn policy_kind(&self) -> PolicyKind;
    fn policy_spec(&self) -> &MlpSpec;
    fn num_policy_params(&self) -> usize;
    fn write_policy(&self, out: &mut [f32]);
    /// A new incarnation of actor `id` connected.
    fn actor_connected(&mut self, id: usize);
    /// `n` rows of one message from actor `id`; `current` when they come from its connected incarnation
    /// acting under the newest weights.
    fn insert(&mut self, id: usize, rows: &[f32], n: usize, current: bool);
    /// Makes the updates due after `env_steps` (counting `updates` on), publishing weights as the
    /// algorithm does.
    fn learn(
        &mut self,
        env_steps: u64,
        updates: &mut u64,
        weights: &mut WeightsOut,
    ) -> Result<Learned>;
    /// Whether no rows wait for an update (PPO: between rounds); a checkpoint taken then loses none.
    fn between_rounds(&self) -> bool {
        true
    }
    /// Env steps each actor id may have taken once `env_steps` rows arrived and `updates` updates
    /// were made.
    fn allowed_steps_per_actor(&self, env_steps: u64, updates: u64) -> u64;
    /// Lockstep: the rows all actors together may have stepped, in the learner's order (u64::MAX:
    /// no such limit).
    fn lockstep_rows(&self, env_steps: u64, updates: u64) -> u64;
    /// No update is due at `env_steps`.
    fn caught_up(&self, env_steps: u64, updates: u64) -> bool;
    /// The last update's statistics (None before the first).
    fn stats(&self) -> Option<LearnerStats>;
    /// A fresh run: creates the learner's own files in `ckpt_dir` (SAC's replay log).
    fn begin(&mut self, ckpt_dir: &Path) -> Result<()>;
    /// The learner's tensors with its metadata, for a checkpoint; SAC first appends the replay rows new
    /// since the last one to its log (synced), so no checkpoint names rows that are not on disk.
    fn checkpoint_state(&mut self) -> Result<TensorFile>;
    /// The checkpoint of the last [`Learner::checkpoint_state`] is in place.
    fn checkpoint_committed(&mut self);
    /// Copies a checkpoint's state in (every name and shape must match); SAC also refills its buffer
    /// from the replay log the checkpoint names.
    fn restore(&mut self, point: &ResumePoint, ckpt_dir: &Path) -> Result<()>;
    /// Whether the learner learns from evaluations (SAC's anchor that follows the best policy); the
    /// run then hands each one over at the next evaluation's point, where a lockstep run is the same
    /// every time.
    fn follows_evaluations(&self) -> bool {
        false
    }
    fn evaluated(&mut self, _r: &crate::run::eval::EvalResult) {}
}

/// The learner `cfg` asks for, its networks drawn from the run's seed. `resume`: the actor's weights
/// will come from a checkpoint (a two-step actor is then not set from the clone); `refill`: the
/// checkpoint has no replay log and the buffer refills from the policy.
pub fn build(
    cfg: &TrainConfig,
    env: EnvId,
    resume: bool,
    refill: bool,
) -> Result<Box<dyn Learner>> {
    Ok(match cfg.algo {
        Algo::Sac => Box::new(SacLearner::new(cfg, env, resume, refill)?),
        Algo::Ppo => Box::new(PpoLearner::new(cfg, env)),
    })
}

pub struct SacLearner {
    pub sac: Box<Sac>,
    pub replay: ReplayBuffer,
    /// None until a fresh run creates it or a resume reopens it.
    replay_log: Option<ReplayLog>,
    limiter: RateLimiter,
    seed: u64,
    batch_size: usize,
    weights_every: u64,
    last: Option<SacStats>,
}

impl SacLearner {
    /// SAC with `cfg.sac` in PRC's box (radius r) or the whole action box; PRC can start at the clone,
    /// and the two-step baselines start from the Gaussian clone (KL also keeps it as its prior).
    pub fn new(cfg: &TrainConfig, env: EnvId, resume: bool, refill: bool) -> Result<SacLearner> {
        let (obs_dim, act_dim) = (env.obs_dim(), env.act_dim());
        let action_scale = cfg.method.action_scale();
        let mut sac = Sac::new(
            cfg.sac.clone(),
            obs_dim,
            act_dim,
            action_scale as f64,
            &mut InitRng::new(cfg.seed),
        );
        if let Some(p) = cfg.method.prc()
            && p.start_at_clone
        {
            sac.zero_mean_head();
        }
        if two_learner_threads(cfg.learner_threads) {
            sac.use_two_threads();
            tracing::info!("SAC learner: 2 threads (the second critic on a helper)");
        }
        if let Some(v) = cfg.sac.initial_log_std {
            sac.set_log_std_head(v as f32);
        }
        // A resumed run's critics come from its checkpoint, pre-fit included.
        if let Some((p, prefit)) = cfg
            .method
            .prc()
            .and_then(|p| Some((p, p.critic_prefit.as_ref()?)))
            && !resume
        {
            let (rows, considered) = crate::online::prefit::rows(p, prefit, env)?;
            tracing::info!(
                "critic pre-fit on {}: {} of {considered} transitions within the box, {} updates",
                prefit.dataset.display(),
                rows.len(),
                prefit.updates
            );
            crate::online::prefit::fit(&mut sac, &rows, prefit.updates, prefit.value, cfg.seed);
        }
        // KL's frozen prior π_b is not in the checkpoint, so it is set on resume too.
        if let Some(init) = cfg.method.two_step().and_then(|t| t.init_policy.as_ref()) {
            let clone = MlpFile::load_one_of(init, &GAUSSIAN_CLONES, env)?;
            if clone.spec != sac.actor_spec {
                bail!(
                    "{}: a Gaussian clone of shape {:?}, the SAC actor is {:?} (use the same --hidden)",
                    init.display(),
                    clone.spec,
                    sac.actor_spec
                );
            }
            if !resume {
                sac.read_policy(&clone.params);
            }
            if let Some(alpha) = cfg.method.kl_alpha() {
                let squashed = clone.kind == ModelKind::TanhGaussianClone;
                sac.set_behaviour_prior(&clone.spec, &clone.params, alpha, squashed)?;
            }
        }
        let layout = RowLayout::new(obs_dim, act_dim);
        Ok(SacLearner {
            sac: Box::new(sac),
            replay: ReplayBuffer::new(
                layout,
                cfg.sac.replay_capacity.min(cfg.env_steps as usize + 1),
            ),
            replay_log: None,
            limiter: RateLimiter::new(cfg, refill),
            seed: cfg.seed,
            batch_size: cfg.sac.batch_size,
            weights_every: cfg.weights_every,
            last: None,
        })
    }

    /// Update number `updates`: a batch drawn from the replay buffer and one gradient step, both from
    /// the update's own RNG stream.
    pub fn update(&mut self, updates: u64) -> SacStats {
        let mut rng = ChaCha12Rng::seed_from_u64(update_seed(self.seed, updates));
        self.replay.sample_into(&mut rng, self.sac.batch_mut());
        self.sac.update_drawn(&mut rng)
    }
}

impl Learner for SacLearner {
    fn policy_kind(&self) -> PolicyKind {
        PolicyKind::TanhGaussian
    }

    fn policy_spec(&self) -> &MlpSpec {
        &self.sac.actor_spec
    }

    fn num_policy_params(&self) -> usize {
        self.sac.num_policy_params()
    }

    fn write_policy(&self, out: &mut [f32]) {
        self.sac.write_policy(out)
    }

    fn actor_connected(&mut self, _id: usize) {}

    /// Off-policy: every delivered row is kept, a predecessor's late rows and stale ones included.
    fn insert(&mut self, _id: usize, rows: &[f32], n: usize, _current: bool) {
        self.replay.insert(rows, n);
    }

    fn learn(
        &mut self,
        env_steps: u64,
        updates: &mut u64,
        weights: &mut WeightsOut,
    ) -> Result<Learned> {
        let target = self.limiter.updates_due(env_steps);
        let mut n = 0;
        // At most 16 updates between two drains, so the intake and the heartbeat keep their pace.
        while *updates < target && self.replay.len() >= self.batch_size && n < 16 {
            self.last = Some(self.update(*updates));
            *updates += 1;
            n += 1;
            if updates.is_multiple_of(self.weights_every) {
                let sac = &self.sac;
                weights.publish(|out| sac.write_policy(out))?;
            }
        }
        Ok(Learned {
            updates: n,
            new_round: false,
        })
    }

    fn allowed_steps_per_actor(&self, _env_steps: u64, updates: u64) -> u64 {
        self.limiter.allowed(updates)
    }

    fn lockstep_rows(&self, env_steps: u64, updates: u64) -> u64 {
        self.limiter
            .lockstep_rows(env_steps, updates, self.replay.len() as u64)
    }

    fn caught_up(&self, env_steps: u64, updates: u64) -> bool {
        updates >= self.limiter.updates_due(env_steps)
    }

    fn stats(&self) -> Option<LearnerStats> {
        // A metrics line before the first update shows zeros, as it always has.
        Some(LearnerStats::Sac(self.last.unwrap_or_default()))
    }

    fn begin(&mut self, ckpt_dir: &Path) -> Result<()> {
        self.replay_log = Some(ReplayLog::create(ckpt_dir, self.replay.layout().stride())?);
        Ok(())
    }

    fn checkpoint_state(&mut self) -> Result<TensorFile> {
        let m: ReplayMark = self
            .replay_log
            .as_mut()
            .expect("a SAC learner has its replay log")
            .append(&self.replay)?;
        let mut file = slots_file(self.sac.state_slots());
        m.write(&mut file);
        let steps: Vec<String> = self
            .sac
            .optimizer_steps()
            .iter()
            .map(i64::to_string)
            .collect();
        file.metadata
            .insert(OPTIMIZER_STEPS.into(), steps.join(","));
        if let Some([best, factor]) = self.sac.incumbent_numbers() {
            // Rust prints an f64 so that it parses back to the same bits.
            file.metadata
                .insert(ANCHOR_INCUMBENT.into(), format!("{best},{factor}"));
        }
        Ok(file)
    }

    fn checkpoint_committed(&mut self) {
        if let Some(log) = &mut self.replay_log {
            log.committed();
        }
    }

    fn restore(&mut self, point: &ResumePoint, ckpt_dir: &Path) -> Result<()> {
        fill_slots(self.sac.state_slots(), &point.tensors, &point.path)?;
        self.sac.state_restored();
        self.replay_log = Some(match ReplayMark::read(&point.tensors, &point.path)? {
            Some(mark) => ReplayLog::resume(ckpt_dir, mark, &mut self.replay)?,
            None => {
                tracing::warn!(
                    "{}: no replay log (a checkpoint of an earlier prc): the buffer refills from the restored policy",
                    point.path.display()
                );
                ReplayLog::create(ckpt_dir, self.replay.layout().stride())?
            }
        });
        let steps: Vec<i64> = numbers(&point.tensors, &point.path, OPTIMIZER_STEPS)?;
        let steps: [i64; 3] = steps.as_slice().try_into().map_err(|_| {
            anyhow::anyhow!(
                "{}: expected 3 optimizer step counts (SAC)",
                point.path.display()
            )
        })?;
        self.sac.set_optimizer_steps(steps);
        if self.sac.cfg.anchor_follow {
            let v: Vec<f64> = numbers(&point.tensors, &point.path, ANCHOR_INCUMBENT)?;
            let v: [f64; 2] = v.as_slice().try_into().map_err(|_| {
                anyhow::anyhow!(
                    "{}: expected the anchor's best learned return and weight share",
                    point.path.display()
                )
            })?;
            self.sac.set_incumbent_numbers(v);
        }
        Ok(())
    }

    fn follows_evaluations(&self) -> bool {
        self.sac.cfg.anchor_follow
    }

    fn evaluated(&mut self, r: &crate::run::eval::EvalResult) {
        self.sac
            .evaluated(&r.params, r.learned_return_mean.unwrap_or(f64::NAN));
    }
}

pub struct PpoLearner {
    ppo: Box<Ppo>,
    rollout: Rollout,
    seed: u64,
    last: Option<PpoStats>,
}

impl PpoLearner {
    /// PPO with `cfg.ppo`; in PRC's box the exploration noise starts at the box's scale (std = r).
    pub fn new(cfg: &TrainConfig, env: EnvId) -> PpoLearner {
        let (obs_dim, act_dim) = (env.obs_dim(), env.act_dim());
        let ppo_cfg = PpoConfig {
            initial_log_std: match cfg.method.prc() {
                Some(p) => prc_common::math::ln64(p.radius as f64),
                None => cfg.ppo.initial_log_std,
            },
            ..cfg.ppo.clone()
        };
        let ppo = Ppo::new(ppo_cfg, obs_dim, act_dim, &mut InitRng::new(cfg.seed));
        PpoLearner {
            ppo: Box::new(ppo),
            rollout: Rollout::new(
                RowLayout::new(obs_dim, act_dim),
                cfg.actors,
                cfg.envs_per_actor,
                cfg.ppo.steps_per_env,
            ),
            seed: cfg.seed,
            last: None,
        }
    }
}

impl Learner for PpoLearner {
    fn policy_kind(&self) -> PolicyKind {
        PolicyKind::Gaussian
    }

    fn policy_spec(&self) -> &MlpSpec {
        &self.ppo.policy_spec
    }

    fn num_policy_params(&self) -> usize {
        self.ppo.num_policy_params()
    }

    fn write_policy(&self, out: &mut [f32]) {
        self.ppo.write_policy(out)
    }

    /// The new incarnation's trajectories start over.
    fn actor_connected(&mut self, id: usize) {
        self.rollout.reset_actor(id);
    }

    /// On-policy: rows of an earlier policy, or of a predecessor arriving after its successor
    /// connected, do not continue this round's trajectories and are dropped.
    fn insert(&mut self, id: usize, rows: &[f32], n: usize, current: bool) {
        if current {
            self.rollout.insert(id, rows, n);
        }
    }

    fn learn(
        &mut self,
        _env_steps: u64,
        updates: &mut u64,
        weights: &mut WeightsOut,
    ) -> Result<Learned> {
        if !self.rollout.is_complete() {
            return Ok(Learned::default());
        }
        let mut rng = ChaCha12Rng::seed_from_u64(update_seed(self.seed, *updates));
        self.last = Some(self.ppo.update(&self.rollout, &mut rng));
        *updates += 1;
        self.rollout.clear();
        let ppo = &self.ppo;
        weights.publish(|out| ppo.write_policy(out))?;
        Ok(Learned {
            updates: 1,
            new_round: true,
        })
    }

    fn between_rounds(&self) -> bool {
        self.rollout.holds_none()
    }

    /// Unlimited: the rounds pace the actors.
    fn allowed_steps_per_actor(&self, _env_steps: u64, _updates: u64) -> u64 {
        u64::MAX
    }

    /// A round is collected under one policy: in lockstep the learner only takes its rows in order.
    fn lockstep_rows(&self, _env_steps: u64, _updates: u64) -> u64 {
        u64::MAX
    }

    fn caught_up(&self, _env_steps: u64, _updates: u64) -> bool {
        true
    }

    fn stats(&self) -> Option<LearnerStats> {
        self.last.map(LearnerStats::Ppo)
    }

    fn begin(&mut self, _ckpt_dir: &Path) -> Result<()> {
        Ok(())
    }

    fn checkpoint_state(&mut self) -> Result<TensorFile> {
        let mut file = slots_file(self.ppo.state_slots());
        file.metadata.insert(
            "prc.ppo_obs_rms".into(),
            serde_json::to_string(&self.ppo.obs_rms).context("observation statistics")?,
        );
        file.metadata.insert(
            OPTIMIZER_STEPS.into(),
            self.ppo.optimizer_step().to_string(),
        );
        Ok(file)
    }

    fn checkpoint_committed(&mut self) {}

    fn restore(&mut self, point: &ResumePoint, _ckpt_dir: &Path) -> Result<()> {
        fill_slots(self.ppo.state_slots(), &point.tensors, &point.path)?;
        self.ppo.state_restored();
        if let Some(json) = point.tensors.metadata.get("prc.ppo_obs_rms") {
            self.ppo.obs_rms = serde_json::from_str(json)
                .with_context(|| format!("{}: prc.ppo_obs_rms", point.path.display()))?;
        }
        let steps: Vec<i64> = numbers(&point.tensors, &point.path, OPTIMIZER_STEPS)?;
        let [s] = steps.as_slice() else {
            bail!(
                "{}: expected 1 optimizer step count (PPO)",
                point.path.display()
            );
        };
        self.ppo.set_optimizer_step(*s);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flag decides; unset, two threads only where every concurrent job has two cores. (Other tests
    /// running meanwhile may see the raised job count: it changes their threads, not their results.)
    #[test]
    fn learner_threads_follow_the_flag_or_the_cores_per_job() {
        assert!(!two_learner_threads(Some(1)));
        assert!(two_learner_threads(Some(2)));
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        set_concurrent_jobs(1);
        assert_eq!(two_learner_threads(None), cores >= 2);
        set_concurrent_jobs(cores);
        assert!(!two_learner_threads(None), "one core per job is too few");
        assert!(two_learner_threads(Some(2)), "the flag still decides");
        set_concurrent_jobs(1);
    }
}
