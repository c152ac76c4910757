//! The learner's loop of `prc-learner train`, as named parts:
//!
//! ```text
//! let mut run = OnlineRun::start(..)?;   // services, learner, evaluator, logs; resumed when asked
//! while !run.done() { run.tick()? }      // intake → learn → heartbeat → periodic work
//! run.finish()                           // stop the actors, final evaluation, checkpoint, summary
//! ```
//!
//! The learner (`learner.rs`: SAC or PPO behind one trait) makes the updates due; the intake
//! (`intake.rs`) drains transitions with the handshake, the ledger and the lag; the broadcast
//! (`broadcast.rs`) sends weights and the status; the schedule (`run/schedule.rs`) says when evaluation,
//! metrics and checkpoints are due. It runs on its own thread; the supervisor (actors, signals) runs
//! beside it (`supervisor.rs`).

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Result;
use prc_common::env::EnvId;
use prc_common::nets::file::TensorFile;
use prc_common::output::Existing;
use prc_common::resume::ActorResume;
use prc_common::wire::{
    ActorConfig, LearnerStatus, MAX_ACTORS, RowLayout, TransitionSubscriber, WIRE_VERSION, Wire,
    wait,
};
use serde::Serialize;

use crate::online::broadcast::Broadcast;
use crate::online::checkpoint::{self, Counters, ResumePoint};
use crate::online::config::{TrainConfig, load_models};
use crate::online::intake::{Intake, IntakeStart};
use crate::online::learner::{self, Learner, LearnerStats};
use crate::online::policies::PolicyFiles;
use crate::online::replay_log::ReplayMark;
use crate::online::summary::{Summary, summarise, write_plots};
use crate::run::eval::{EvalModels, EvalRequest, EvalResult, Evaluator};
use crate::run::eval_log::{EvalLog, EvalRecord};
use crate::run::progress::Bar;
use crate::run::report::{MetricsLog, write_json_atomic};
use crate::run::schedule::{EverySeconds, EverySteps};

/// When the online run evaluates, checkpoints and logs metrics.
pub struct Schedule {
    pub eval: EverySteps,
    pub checkpoint: EverySteps,
    pub checkpoint_clock: EverySeconds,
    pub metrics: EverySeconds,
}

impl Schedule {
    /// A fresh run evaluates first at step 0 (the untrained policy: the run's baseline); a run resumed
    /// at `resumed` env steps goes on from there.
    pub fn new(cfg: &TrainConfig, resumed: Option<u64>) -> Schedule {
        let done = resumed.unwrap_or(0);
        Schedule {
            eval: match resumed {
                Some(done) => EverySteps::after(done, cfg.eval_every),
                None => EverySteps::from(0, cfg.eval_every),
            },
            checkpoint: EverySteps::after(done, cfg.checkpoint_every),
            checkpoint_clock: EverySeconds::new(Duration::from_secs(cfg.checkpoint_seconds)),
            metrics: EverySeconds::new(Duration::from_secs(2)),
        }
    }
}

/// State shared between the training thread and the supervisor.
pub struct Shared {
    /// Set by a signal or a fatal supervisor error: finish gracefully.
    pub stop: AtomicBool,
    pub actor_restarts: AtomicU64,
    /// Set by the training thread when the run is over (actors may exit).
    pub finished: AtomicBool,
    /// Set by the training thread once the learner is built and its services are open: the actors start
    /// then, so that however long the learner takes to start (a critic pre-fit, a large replay log) no
    /// actor gives up waiting for its config.
    pub learner_ready: AtomicBool,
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
            learner_ready: AtomicBool::new(false),
            fatal: std::sync::Mutex::new(None),
            exit_tx,
            exit_rx,
        }
    }
}

/// One line of `metrics.jsonl`.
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
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    learner: Option<LearnerStats>,
}

/// Runs training to the budget (or until told to stop) and writes the run directory's outputs.
pub fn train(
    cfg: &TrainConfig,
    run_dir: &Path,
    run_id: &str,
    shared: Arc<Shared>,
    resume: bool,
) -> Result<Summary> {
    let mut run = OnlineRun::start(cfg, run_dir, run_id, shared.clone(), resume)?;
    shared.learner_ready.store(true, Ordering::Release);
    while !run.done() {
        run.tick()?;
    }
    run.finish()
}

/// A run in progress: the learner and everything around it.
pub struct OnlineRun<'a> {
    cfg: &'a TrainConfig,
    run_dir: &'a Path,
    shared: Arc<Shared>,
    started: Instant,
    learner: Box<dyn Learner>,
    updates: u64,
    intake: Intake,
    transitions: TransitionSubscriber,
    wake_learner: iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>,
    out: Broadcast,
    evaluator: Evaluator,
    evals: Vec<EvalRecord>,
    eval_csv: EvalLog,
    policies: PolicyFiles,
    metrics: MetricsLog,
    schedule: Schedule,
    /// The policy's flat parameters as of the last evaluation or snapshot.
    flat: Vec<f32>,
    /// (time, env steps, updates) at the last metrics line: the rates of the next one.
    rate_window: (Instant, u64, u64),
    bar: Bar,
    stopped_early: bool,
    /// A checkpoint is due (taken at the next point the learner allows).
    checkpoint_due: bool,
    /// Kept last: the services above belong to its node.
    _wire: Wire,
}

impl<'a> OnlineRun<'a> {
    /// Opens the run's services, builds (or restores) the learner, publishes the config and the first
    /// weights, and opens the logs (appending to a resumed run's).
    pub fn start(
        cfg: &'a TrainConfig,
        run_dir: &'a Path,
        run_id: &str,
        shared: Arc<Shared>,
        resume: bool,
    ) -> Result<OnlineRun<'a>> {
        let started = Instant::now();
        let env = cfg.env_id()?;
        let models = load_models(cfg, env)?;
        let (learner, restored) = restore_or_begin(cfg, env, run_dir, &shared, resume)?;
        let (from, refill) = restored.as_ref().map_or((Counters::default(), false), |r| {
            (r.point.counters, r.refill)
        });
        let policies = open_policies(cfg, env, learner.as_ref(), &models, &restored, run_dir)?;
        let intake = open_intake(cfg, env, run_dir, from, restored.as_ref())?;
        let wire = Wire::new(run_id, "prc-learner")?;
        // The intake's ports first: an actor that gets the config can send at once.
        let transitions = wire.transition_subscriber()?;
        let wake_learner = wire.listener("wake-learner")?;
        let config = actor_config(cfg, env, run_id, learner.as_ref(), refill)?;
        let out = open_broadcast(
            &wire,
            &config,
            learner.as_ref(),
            from,
            intake.resume_base(),
            published_weights(&restored),
        )?;
        let evaluator = Evaluator::spawn(
            env,
            learner.policy_kind(),
            learner.policy_spec().clone(),
            config.action_scale,
            cfg.eval_episodes,
            cfg.seed ^ 0xe7a1,
            models,
        );
        let eval_path = run_dir.join("eval.csv");
        let (eval_csv, evals) = if resume {
            EvalLog::resume_at(&eval_path, "env_steps", from.env_steps)?
        } else {
            (EvalLog::create(&eval_path, "env_steps", false)?, vec![])
        };
        let label = run_dir.file_name().map_or_else(
            || cfg.method.name().into(),
            |n| n.to_string_lossy().into_owned(),
        );
        Ok(OnlineRun {
            flat: vec![0f32; learner.num_policy_params()],
            transitions,
            wake_learner,
            metrics: MetricsLog::create(
                &run_dir.join("metrics.jsonl"),
                // The evaluation at the checkpoint's step is kept; TensorBoard drops what came after.
                resume.then_some(from.env_steps + 1),
                "train",
                "env_steps",
            )?,
            eval_csv,
            policies,
            schedule: Schedule::new(cfg, resume.then_some(from.env_steps)),
            bar: Bar::drawn_only(label, cfg.env_steps, "env steps"),
            rate_window: (Instant::now(), 0, 0),
            cfg,
            run_dir,
            shared,
            started,
            learner,
            updates: from.updates,
            intake,
            out,
            evaluator,
            evals,
            stopped_early: false,
            checkpoint_due: false,
            _wire: wire,
        })
    }

    /// The budget is spent and every update due is made, or the run was told to stop.
    pub fn done(&mut self) -> bool {
        if self.budget_done() {
            return true;
        }
        if self.shared.stop.load(Ordering::Relaxed) {
            self.stopped_early = true;
            return true;
        }
        false
    }

    fn budget_done(&self) -> bool {
        let steps = self.intake.env_steps;
        steps >= self.cfg.env_steps && self.learner.caught_up(steps, self.updates)
    }

    /// One round: close exited actors, drain, learn, tell the actors, then whatever periodic work is
    /// due; waits briefly for the actors when there was nothing to do.
    pub fn tick(&mut self) -> Result<()> {
        self.intake.close_exited(&self.shared.exit_rx);
        let received = if self.cfg.lockstep {
            // Evaluations are taken exactly at their step, with every update before it made.
            let next_eval = self.schedule.eval.next();
            self.intake.drain_in_step(
                &self.transitions,
                self.learner.as_mut(),
                &mut self.out,
                &mut self.updates,
                if next_eval < self.cfg.env_steps {
                    next_eval
                } else {
                    u64::MAX
                },
            )?
        } else {
            self.intake
                .drain(&self.transitions, self.learner.as_mut(), &mut self.out)?
        };
        let learned = self.learner.learn(
            self.intake.env_steps,
            &mut self.updates,
            &mut self.out.weights,
        )?;
        if learned.new_round {
            self.out.new_round();
        }
        let (steps, updates) = (self.intake.env_steps, self.updates);
        let allowed = self.learner.allowed_steps_per_actor(steps, updates);
        let lockstep_rows = self.learner.lockstep_rows(steps, updates);
        // Lockstep: the allowance goes with the weights just published (sent before the status).
        let lockstep_version = if self.cfg.lockstep {
            self.out.weights.version()
        } else {
            0
        };
        self.out
            .set_pacing(allowed, lockstep_rows, lockstep_version);
        self.out.heartbeat(self.updates)?;
        self.periodic()?;
        if received == 0 && learned.updates == 0 && !self.budget_done() {
            wait(&self.wake_learner, Duration::from_millis(10));
        }
        Ok(())
    }

    /// Evaluation (with a snapshot), metrics and checkpoints, each when the schedule says so.
    fn periodic(&mut self) -> Result<()> {
        let steps = self.intake.env_steps;
        let follows = self.learner.follows_evaluations();
        if steps < self.cfg.env_steps && self.schedule.eval.due(steps) {
            self.evaluate(follows)?;
            if follows {
                // A learner that learns from its evaluations gets each at once, at its point of the
                // schedule: a lockstep run stays a function of its seed, and no evaluation is
                // outstanding at a checkpoint.
                self.take_evaluations()?;
            }
        }
        while let Some(r) = (!follows).then(|| self.evaluator.try_result()).flatten() {
            self.bar.note(format!("eval score {:.1}", r.score));
            self.record_eval(r)?;
        }
        self.bar.set(steps);
        if self.schedule.metrics.due() {
            self.log_metrics()?;
        }
        // The step schedule keeps its own pace; the clock counts from the last checkpoint.
        let by_steps = self.schedule.checkpoint.due(steps);
        if by_steps || self.schedule.checkpoint_clock.due() {
            self.checkpoint_due = true;
        }
        // A lockstep PPO run checkpoints between rounds, where its resume goes on as the
        // uninterrupted run (a partial round's rows are not kept).
        if self.checkpoint_due && (!self.cfg.lockstep || self.learner.between_rounds()) {
            self.checkpoint()?;
            self.checkpoint_due = false;
        }
        Ok(())
    }

    /// Queues an evaluation of the current policy (waiting for room when `blocking`), saving it first
    /// as a snapshot when the run keeps them.
    fn evaluate(&mut self, blocking: bool) -> Result<()> {
        self.learner.write_policy(&mut self.flat);
        let steps = self.intake.env_steps;
        if self.cfg.snapshots {
            self.policies
                .write_snapshot(&self.flat, steps, self.updates)?;
        }
        let request = EvalRequest {
            version: self.out.weights.version(),
            env_steps: steps,
            updates: self.updates,
            params: self.flat.clone(),
        };
        // Lockstep runs evaluate every time, however busy the evaluator is.
        if blocking || self.cfg.lockstep {
            self.evaluator.request_blocking(request);
        } else {
            self.evaluator.request(request);
        }
        Ok(())
    }

    fn counters(&self) -> Counters {
        Counters {
            env_steps: self.intake.env_steps,
            updates: self.updates,
            version: self.out.weights.version(),
            episodes: self.intake.episodes,
            lost: self.intake.ledger.lost(),
            actor_restarts: self.shared.actor_restarts.load(Ordering::Relaxed),
        }
    }

    /// Writes the checkpoint once every evaluation requested before it is in (so the best policy it
    /// keeps is the best of `eval.csv` up to its step).
    fn checkpoint(&mut self) -> Result<()> {
        let t = Instant::now();
        self.take_evaluations()?;
        let counters = self.counters();
        let intake = &self.intake;
        let lockstep = self.cfg.lockstep;
        save_checkpoint(
            self.run_dir,
            self.learner.as_mut(),
            counters,
            Some(&self.policies),
            |file| {
                file.tensors.push((
                    PUBLISHED.into(),
                    vec![self.out.weights.last().len()],
                    self.out.weights.last().to_vec(),
                ));
                if lockstep {
                    push_lockstep_state(file, intake);
                }
            },
        )?;
        self.schedule.checkpoint_clock.reset();
        tracing::debug!(
            env_steps = counters.env_steps,
            seconds = t.elapsed().as_secs_f64(),
            "checkpoint written"
        );
        Ok(())
    }

    fn log_metrics(&mut self) -> Result<()> {
        let (since, steps0, updates0) = self.rate_window;
        let dt = since.elapsed().as_secs_f64();
        let (steps, updates) = (self.intake.env_steps, self.updates);
        let (train_true, train_learned) = self.intake.recent_returns();
        let line = MetricsLine {
            wall_seconds: self.started.elapsed().as_secs_f64(),
            env_steps: steps,
            updates,
            policy_version: self.out.weights.version(),
            env_steps_per_second: (steps - steps0) as f64 / dt,
            updates_per_second: (updates - updates0) as f64 / dt,
            train_episodes: self.intake.episodes,
            train_true_return: train_true,
            train_learned_return: train_learned,
            transitions_lost: self.intake.ledger.lost(),
            actor_restarts: self.shared.actor_restarts.load(Ordering::Relaxed),
            mean_policy_lag: self.intake.mean_policy_lag(),
            learner: self.learner.stats(),
        };
        self.metrics.write(&line)?;
        if !self.bar.is_live() {
            let show = |v: Option<f64>| v.map_or_else(|| "-".into(), |r| format!("{r:.1}"));
            tracing::info!(
                "env steps {steps}/{} ({:.0}%), updates {updates}, {:.0} steps/s, {:.0} updates/s, train return {}, last eval {}",
                self.cfg.env_steps,
                100.0 * steps as f64 / self.cfg.env_steps as f64,
                line.env_steps_per_second,
                line.updates_per_second,
                show(train_true),
                show(self.evals.last().map(|e| e.return_mean)),
            );
        }
        self.rate_window = (Instant::now(), steps, updates);
        Ok(())
    }

    /// Stops the actors, evaluates the final policy, writes the last checkpoint, the plots and
    /// `summary.json`.
    pub fn finish(mut self) -> Result<Summary> {
        self.shared.finished.store(true, Ordering::Relaxed);
        self.out.stop_actors();
        // A run resumed at its end (killed after its final evaluation) has that evaluation already.
        let evaluated = self
            .evals
            .last()
            .is_some_and(|e| (e.steps, e.updates) == (self.intake.env_steps, Some(self.updates)));
        if !evaluated {
            self.evaluate(true)?;
        }
        for r in self.evaluator.finish() {
            self.record_eval(r)?;
        }
        // The last line: where the run ended (a short run may have had no other).
        self.log_metrics()?;
        self.checkpoint()?;
        // A run stopped early is resumed to its end; only that end is the final policy.
        if !self.stopped_early
            && let Some(last) = self.evals.last()
        {
            self.learner.write_policy(&mut self.flat);
            self.policies.write_final(&self.flat, last)?;
        }
        let summary = summarise(
            self.cfg,
            self.counters(),
            self.started.elapsed().as_secs_f64(),
            &self.evals,
            &self.intake,
            self.stopped_early,
            self.shared.fatal.lock().expect("fatal lock").clone(),
        );
        write_plots(self.run_dir, &self.evals, &self.intake.train_curve)?;
        write_json_atomic(
            &self.run_dir.join("summary.json"),
            &summary,
            Existing::Replace,
        )?;
        Ok(summary)
    }
}

/// The learner of a fresh run (with its own files begun), or one restored from the run's checkpoint
/// (returned beside it: its counters, and no replay log where the buffer refills from the policy, a
/// checkpoint of an earlier prc).
fn restore_or_begin(
    cfg: &TrainConfig,
    env: EnvId,
    run_dir: &Path,
    shared: &Shared,
    resume: bool,
) -> Result<(Box<dyn Learner>, Option<Restored>)> {
    let ckpt_dir = run_dir.join("checkpoints");
    if !resume {
        let mut learner = learner::build(cfg, env, false, false)?;
        learner.begin(&ckpt_dir)?;
        return Ok((learner, None));
    }
    let point = checkpoint::load(run_dir)?;
    let replay = ReplayMark::read(&point.tensors, &point.path)?;
    // A checkpoint without a replay log (PPO's, or SAC's of an earlier prc): SAC refills its buffer.
    let refill = replay.is_none();
    let mut learner = learner::build(cfg, env, true, refill)?;
    learner.restore(&point, &ckpt_dir)?;
    let from = point.counters;
    shared
        .actor_restarts
        .store(from.actor_restarts, Ordering::Relaxed);
    tracing::info!(
        env_steps = from.env_steps,
        updates = from.updates,
        replay_rows = replay.map_or(0, |m| m.len),
        "resumed from {}",
        point.path.display()
    );
    Ok((learner, Some(Restored { point, refill })))
}

/// The run's policy files, with a resumed run's best policy as its checkpoint has it.
fn open_policies(
    cfg: &TrainConfig,
    env: EnvId,
    learner: &dyn Learner,
    models: &EvalModels,
    restored: &Option<Restored>,
    run_dir: &Path,
) -> Result<PolicyFiles> {
    let clone = models.clone.as_ref().map(|(c, _)| c.clone());
    let mut policies = PolicyFiles::new(cfg, env, learner, clone, run_dir);
    if let Some(Restored { point, .. }) = restored {
        policies.restore(&point.tensors, &point.path)?;
    }
    Ok(policies)
}

/// A checkpoint a run resumes from, and whether its replay buffer refills from the policy.
struct Restored {
    point: ResumePoint,
    refill: bool,
}

/// Checkpoints `learner` with the run's counters (and its best policy so far). SAC's replay rows go
/// first into the replay log (synced), so the checkpoint that names them is never in place before they
/// are.
fn save_checkpoint(
    run_dir: &Path,
    learner: &mut dyn Learner,
    counters: Counters,
    policies: Option<&PolicyFiles>,
    run_state: impl FnOnce(&mut TensorFile),
) -> Result<()> {
    let mut state = learner.checkpoint_state()?;
    if let Some(p) = policies {
        p.save_state(&mut state);
    }
    run_state(&mut state);
    checkpoint::save(run_dir, state, counters)?;
    learner.checkpoint_committed();
    Ok(())
}

/// The checkpoint's copy of the newest weights the actors had.
const PUBLISHED: &str = "prc.published_policy";

/// A resumed run's newest weights at its checkpoint (none in one of an earlier prc).
fn published_weights(restored: &Option<Restored>) -> Option<&[f32]> {
    restored
        .as_ref()
        .and_then(|r| r.point.tensors.tensor(PUBLISHED))
        .map(|(_, p)| p)
}

/// The intake, its counters going on from `from`; a resumed lockstep run also gets its training
/// episodes back, and its actors their places (`resume_places`).
fn open_intake(
    cfg: &TrainConfig,
    env: EnvId,
    run_dir: &Path,
    from: Counters,
    restored: Option<&Restored>,
) -> Result<Intake> {
    let layout = RowLayout::new(env.obs_dim(), env.act_dim());
    let mut intake = Intake::new(
        layout,
        (cfg.actors, cfg.envs_per_actor),
        run_dir,
        IntakeStart {
            env_steps: from.env_steps,
            episodes: from.episodes,
            lost: from.lost,
        },
    );
    if let Some(r) = restored {
        resume_places(cfg, run_dir, &mut intake, &r.point, layout.stride())?;
    }
    Ok(intake)
}

/// The checkpoint's training curve: (env steps, true return, learned return) per finished episode,
/// in f32 (exact: env steps below 2^24, returns from f32 rows).
const TRAIN_CURVE: &str = "prc.train_curve";

/// What a lockstep run's checkpoint keeps for its resume to go on as the uninterrupted run: every
/// actor's place in the rows taken and the training curve.
fn push_lockstep_state(file: &mut TensorFile, intake: &Intake) {
    prc_common::resume::push_places(file, intake.places());
    let curve: Vec<f32> = intake
        .train_curve
        .iter()
        .flat_map(|&(s, r, l)| [s as f32, r as f32, l as f32])
        .collect();
    file.tensors
        .push((TRAIN_CURVE.into(), vec![curve.len() / 3, 3], curve));
}

/// A resumed lockstep run: the places and training curve its checkpoint kept go back into the intake,
/// and each actor gets its place (`RUN/actors/resume-ID.safetensors`) to replay, so that it makes the
/// uninterrupted run's rows. Without them (an asynchronous run, a checkpoint of an earlier prc, one
/// inside an actor's vector step) the actors start their envs afresh, as the log says. Stale places
/// are removed either way.
fn resume_places(
    cfg: &TrainConfig,
    run_dir: &Path,
    intake: &mut Intake,
    point: &ResumePoint,
    stride: usize,
) -> Result<()> {
    for id in 0..cfg.actors {
        let _ = std::fs::remove_file(ActorResume::path(run_dir, id as u32));
    }
    let afresh = |why: &str| tracing::info!("the actors start their envs afresh: {why}");
    let places = match prc_common::resume::read_places(&point.tensors, &point.path, stride)? {
        Some(p) if cfg.lockstep => p,
        _ => {
            afresh("the checkpoint keeps no places (an asynchronous run, or an earlier prc)");
            return Ok(());
        }
    };
    let b = cfg.envs_per_actor as u64;
    let fits = places.len() == cfg.actors
        && places.iter().enumerate().all(|(id, p)| {
            p.base_steps == intake.resume_base()[id]
                && p.base_steps.is_multiple_of(b)
                && p.envs.len() == cfg.envs_per_actor
        });
    if !fits {
        afresh("the checkpoint is inside an actor's vector step");
        return Ok(());
    }
    for (id, place) in places.iter().enumerate() {
        place.save(&ActorResume::path(run_dir, id as u32))?;
    }
    let curve = point
        .tensors
        .tensor(TRAIN_CURVE)
        .map(|(_, v)| {
            v.chunks_exact(3)
                .map(|c| (c[0] as f64, c[1] as f64, c[2] as f64))
                .collect()
        })
        .unwrap_or_default();
    intake.restore(places, curve);
    Ok(())
}

/// Publishes the config and the first weights (versions going on from a resumed run's), with the
/// status that paces the actors from where the run stands. A resumed SAC run publishes the weights its
/// checkpoint says the actors had, again as that version (the learner's own may be a few updates on).
fn open_broadcast(
    wire: &Wire,
    config: &ActorConfig,
    learner: &dyn Learner,
    from: Counters,
    resume_base: [u64; MAX_ACTORS],
    published: Option<&[f32]>,
) -> Result<Broadcast> {
    let status = LearnerStatus {
        num_actors: config.num_actors,
        allowed_steps_per_actor: learner.allowed_steps_per_actor(from.env_steps, from.updates),
        lockstep_rows: learner.lockstep_rows(from.env_steps, from.updates),
        base_steps: resume_base,
        ..Default::default()
    };
    let published =
        published.filter(|p| p.len() == learner.num_policy_params() && from.version > 0);
    let mut out = Broadcast::open(
        wire,
        config,
        learner.num_policy_params(),
        from.version - published.is_some() as u64,
        status,
    )?;
    match published {
        Some(p) => out.weights.publish(|w| w.copy_from_slice(p))?,
        None => out.weights.publish(|w| learner.write_policy(w))?,
    }
    // PPO's first round is collected under these first weights.
    out.new_round();
    Ok(out)
}

/// What every actor of the run is told once, on the config service.
fn actor_config(
    cfg: &TrainConfig,
    env: EnvId,
    run_id: &str,
    learner: &dyn Learner,
    refill: bool,
) -> Result<ActorConfig> {
    let path_of = |p: Option<&Path>| p.map(|p| p.display().to_string());
    Ok(ActorConfig {
        wire_version: WIRE_VERSION,
        run_id: run_id.to_string(),
        env: env.to_string(),
        algo: cfg.algo,
        num_actors: cfg.actors as u32,
        envs_per_actor: cfg.envs_per_actor as u32,
        seed: cfg.seed,
        policy_spec_json: serde_json::to_string(learner.policy_spec())?,
        action_scale: cfg.method.action_scale(),
        vector_steps_per_message: cfg.vector_steps_per_message as u32,
        // Counted with each actor id's base steps (the run before a resume included), so a resumed or
        // restarted actor warms up only what is left of the warm-up; a refilling buffer takes none.
        warmup_steps_per_actor: if refill || cfg.sac.warmup_from_policy {
            0
        } else {
            cfg.sac.warmup_steps.div_ceil(cfg.actors as u64)
        },
        ppo_steps_per_round: cfg.ppo.steps_per_env as u32,
        learner_pid: std::process::id(),
        clone_path: path_of(cfg.method.prc().map(|p| p.clone.as_path())).unwrap_or_default(),
        reward_model_path: path_of(cfg.method.learned_reward().map(|(p, _)| p)).unwrap_or_default(),
        reward_offset: cfg.method.learned_reward().map_or(0.0, |(_, o)| o),
    })
}

impl OnlineRun<'_> {
    /// Waits for every evaluation requested and records each.
    fn take_evaluations(&mut self) -> Result<()> {
        for r in self.evaluator.wait_all() {
            self.bar.note(format!("eval score {:.1}", r.score));
            self.record_eval(r)?;
        }
        Ok(())
    }

    /// Logs an evaluation, appends it to `eval.csv` (and TensorBoard's `eval/*`) and keeps its policy
    /// when it is the best.
    fn record_eval(&mut self, r: EvalResult) -> Result<()> {
        self.learner.evaluated(&r);
        self.policies.evaluated(&r)?;
        record_eval(&mut self.eval_csv, &mut self.evals, r)?;
        let last = self.evals.last().expect("just recorded");
        self.metrics.scalars("eval", "steps", last)
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::sac::SacConfig;
    use crate::online::learner::SacLearner;
    use prc_common::env::{Task, Variant};
    use prc_common::wire::Algo;

    /// With the anchor that follows evaluations, the incumbent (network, best return, weight share)
    /// is in the checkpoint: a resumed learner makes the same updates.
    #[test]
    fn a_resumed_learner_keeps_the_anchors_incumbent() {
        use rand::SeedableRng;
        let dir = tempfile::tempdir().unwrap();
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(2);
        let follow = |a: &mut SacLearner| {
            a.sac.cfg.anchor = 1.0;
            a.sac.cfg.anchor_follow = true;
        };
        let mut a = sac_learner(300);
        follow(&mut a);
        a.begin(&dir.path().join("checkpoints")).unwrap();
        feed(&mut a, 200, &mut rng);
        let eval = |a: &mut SacLearner, learned: f64| {
            let params = policy(a);
            a.evaluated(&crate::run::eval::EvalResult {
                params,
                learned_return_mean: Some(learned),
                ..Default::default()
            });
        };
        eval(&mut a, 50.0);
        updates(&mut a, 0, 10);
        eval(&mut a, 49.0);
        updates(&mut a, 10, 10);
        eval(&mut a, 10.0);
        let counters = Counters {
            env_steps: 0,
            updates: 20,
            version: 1,
            episodes: 0,
            lost: 0,
            actor_restarts: 0,
        };
        save_checkpoint(dir.path(), &mut a, counters, None, |_| {}).unwrap();
        assert_eq!(a.sac.incumbent_numbers(), Some([50.0, 1.0]));
        let mut after = rng.clone();
        feed(&mut a, 40, &mut rng);
        updates(&mut a, 20, 15);

        let point = checkpoint::load(dir.path()).unwrap();
        let mut b = sac_learner(300);
        follow(&mut b);
        b.restore(&point, &dir.path().join("checkpoints")).unwrap();
        assert_eq!(b.sac.incumbent_numbers(), Some([50.0, 1.0]));
        feed(&mut b, 40, &mut after);
        updates(&mut b, 20, 15);
        let (pa, pb) = (policy(&a), policy(&b));
        assert!(pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits()));
    }

    fn sac_learner(capacity: usize) -> SacLearner {
        let env = EnvId::new(Task::Hopper, Variant::V5);
        let mut cfg = TrainConfig::new(env, Algo::Sac);
        cfg.seed = 7;
        cfg.env_steps = capacity as u64 - 1;
        cfg.sac = SacConfig {
            hidden: vec![16, 16],
            batch_size: 32,
            ..SacConfig::default()
        };
        SacLearner::new(&cfg, env, false, false).unwrap()
    }

    /// Inserts `n` random rows (finite, terminated ∈ {0, 1}) drawn from `rng`.
    fn feed(learner: &mut SacLearner, n: usize, rng: &mut impl rand::Rng) {
        let l = learner.replay.layout();
        let mut rows = vec![0f32; n * l.stride()];
        for row in rows.chunks_exact_mut(l.stride()) {
            for v in row.iter_mut() {
                *v = rng.random_range(-1.0..1.0);
            }
            row[l.terminated()] = (rng.random::<f32>() < 0.05) as u8 as f32;
        }
        learner.insert(0, &rows, n, true);
    }

    fn updates(learner: &mut SacLearner, from: u64, n: u64) {
        for u in from..from + n {
            learner.update(u);
        }
    }

    fn policy(learner: &SacLearner) -> Vec<f32> {
        let mut out = vec![0f32; learner.num_policy_params()];
        learner.write_policy(&mut out);
        out
    }

    #[test]
    fn a_resumed_sac_learner_makes_bit_for_bit_the_updates_of_the_uninterrupted_one() {
        use rand::SeedableRng;
        let dir = tempfile::tempdir().unwrap();
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(1);
        let mut a = sac_learner(300);
        a.begin(&dir.path().join("checkpoints")).unwrap();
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
        save_checkpoint(dir.path(), &mut a, counters(10), None, |_| {}).unwrap();
        feed(&mut a, 150, &mut rng);
        updates(&mut a, 10, 10);
        save_checkpoint(dir.path(), &mut a, counters(20), None, |_| {}).unwrap();
        let mut after = rng.clone();
        // The uninterrupted learner goes on...
        feed(&mut a, 40, &mut rng);
        updates(&mut a, 20, 15);

        // ...and one resumed from the second checkpoint does the same.
        let point = checkpoint::load(dir.path()).unwrap();
        assert_eq!(point.counters, counters(20));
        let mut b = sac_learner(300);
        b.restore(&point, &dir.path().join("checkpoints")).unwrap();
        assert_eq!(b.replay.len(), 300);
        assert_eq!(b.replay.inserted(), 350);
        assert_eq!(a.replay.inserted(), 390);
        feed(&mut b, 40, &mut after);
        updates(&mut b, 20, 15);
        let (pa, pb) = (policy(&a), policy(&b));
        assert!(pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits()));
        // A fresh learner differs (the comparison can fail).
        assert_ne!(policy(&sac_learner(300)), pa);
    }
}
