//! The actor role: fetch the run's config from the learner, then step a vectorised env with the newest
//! policy weights, writing transitions straight into loaned iceoryx2 samples.
//!
//! Flow control: SAC actors stop when they have taken the env steps the learner allows (its replay
//! ratio); PPO actors collect one round per policy version. Both wait on the learner's wake-up event,
//! never spinning. An actor exits when the learner says stop, or when the learner process is gone.

use std::mem::MaybeUninit;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::ipc;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use prc_common::action_map::ActionMap;
use prc_common::env::{EnvId, VecEnv};
use prc_common::nets::MlpSpec;
use prc_common::nets::file::{MlpFile, ModelKind};
use prc_common::nets::inference::MlpForward;
use prc_common::policy::{Policy, PolicyKind};
use prc_common::progress::ProgressWriter;
use prc_common::resume::ActorResume;
use prc_common::rng::ChaCha12Rng;
use prc_common::wire::{
    ActorConfig, Algo, BatchHeader, LearnerStatus, RowLayout, StatusSubscriber,
    TransitionPublisher, WeightsSubscriber, Wire, lockstep_position, process_alive, run_id_for,
    wait,
};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// How long an actor waits for a learner's config before giving up.
const CONFIG_TIMEOUT: Duration = Duration::from_secs(60);
/// How often the actor checks that the learner process still exists.
const LIVENESS_PERIOD: Duration = Duration::from_millis(250);

/// `--run` is a run directory, or the name of one under `runs/`.
pub fn resolve_run_dir(run: &Path) -> PathBuf {
    if run.is_dir() {
        run.to_path_buf()
    } else {
        Path::new("runs").join(run)
    }
}

pub fn run(run: &Path, actor_id: u32) -> Result<()> {
    let run_dir = resolve_run_dir(run);
    check_run_dir(run, &run_dir)?;
    let run_id = run_id_for(&run_dir);
    let wire = Wire::new(&run_id, &format!("prc-actor-{actor_id}"))?;
    let config_sub = wire.config_subscriber()?;
    eprintln!(
        "actor {actor_id}: waiting up to {} s for the learner of {} (`prc-learner train --resume {} --no-spawn`, or one started with --no-spawn)",
        CONFIG_TIMEOUT.as_secs(),
        run_dir.display(),
        run_dir.display()
    );
    let config = await_config(&config_sub, &run_dir)?;
    if actor_id >= config.num_actors {
        bail!(
            "--actor-id {actor_id} is out of range: the learner runs {} actors (ids 0..{})",
            config.num_actors,
            config.num_actors
        );
    }
    let actor = Actor {
        wire: &wire,
        config: &config,
        id: actor_id,
        run_dir: &run_dir,
    };
    actor.run()
}

/// `run_dir` (what `run` names) is a run directory whose run is not finished.
fn check_run_dir(run: &Path, run_dir: &Path) -> Result<()> {
    if !run_dir.is_dir() {
        bail!(
            "run '{}': no such run directory (nor runs/{})",
            run.display(),
            run.display()
        );
    }
    if !run_dir.join("config.toml").is_file() {
        bail!(
            "{}: not a run directory (no config.toml; `prc-learner train --run-dir DIR` makes one)",
            run_dir.display()
        );
    }
    if let Ok(text) = std::fs::read_to_string(run_dir.join("summary.json")) {
        let stopped_early = serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|v| v["stopped_early"].as_bool())
            .unwrap_or(false);
        if !stopped_early {
            bail!(
                "{}: the run is finished (it has its summary.json); nothing to serve",
                run_dir.display()
            );
        }
    }
    Ok(())
}

/// The learner's config message, waited for up to [`CONFIG_TIMEOUT`].
fn await_config(
    config_sub: &prc_common::wire::ConfigSubscriber,
    run_dir: &Path,
) -> Result<ActorConfig> {
    let started = Instant::now();
    loop {
        if let Some(sample) = config_sub.receive().context("receive config")? {
            return Ok(ActorConfig::from_bytes(sample.payload())?);
        }
        if started.elapsed() > CONFIG_TIMEOUT {
            bail!(
                "no config from a learner for run {} within {} s: is `prc-learner train` running for it?",
                run_dir.display(),
                CONFIG_TIMEOUT.as_secs()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

struct Actor<'a> {
    wire: &'a Wire,
    config: &'a ActorConfig,
    id: u32,
    run_dir: &'a Path,
}

/// The services an actor talks to its learner over.
struct Ports {
    publisher: TransitionPublisher,
    weights: WeightsSubscriber,
    status: StatusSubscriber,
    wake_learner: Notifier<ipc::Service>,
    wake_actors: Listener<ipc::Service>,
}

impl Actor<'_> {
    /// Connects, then steps and publishes until the learner says stop ([`Actor::serve`]).
    fn run(&self) -> Result<()> {
        let c = self.config;
        let env_id: EnvId = c.env.parse()?;
        let b = c.envs_per_actor as usize;
        let layout = RowLayout::new(env_id.obs_dim(), env_id.act_dim());
        let stride = layout.stride();
        let policy = self.policy(env_id.act_dim(), b)?;
        let seed = c.seed.wrapping_add(1_000_003 * (self.id as u64 + 1));
        let venv = VecEnv::new(env_id, b, seed)?;
        let rng = ChaCha12Rng::seed_from_u64(seed ^ 0xac70);

        let steps_per_message = c.vector_steps_per_message.max(1) as usize;
        let ports = Ports {
            publisher: self
                .wire
                .transition_publisher(steps_per_message * b * stride)?,
            weights: self.wire.weights_subscriber()?,
            status: self.wire.status_subscriber()?,
            wake_learner: self.wire.notifier("wake-learner")?,
            wake_actors: self.wire.listener("wake-actors")?,
        };
        let incarnation = std::process::id();

        let Some(status) = self.handshake(
            &ports.publisher,
            &ports.status,
            &ports.wake_learner,
            &ports.wake_actors,
            incarnation,
            stride,
        )?
        else {
            return Ok(());
        };
        tracing::info!(actor = self.id, env = %env_id, copies = b, "connected to the learner");
        let progress = ProgressWriter::create(self.run_dir, self.id, incarnation)
            .context("this actor's progress file")?;
        let mut stepper = self.stepper(venv, policy, rng, layout)?;
        if let Some(resume) = self.resume_point(&status, stride) {
            // Only SAC warms up (`Actor::pacing`).
            let warmup = if c.algo == Algo::Sac {
                c.warmup_steps_per_actor
            } else {
                0
            };
            match stepper.resume(&resume, warmup) {
                Ok(steps) => tracing::info!(
                    actor = self.id,
                    vector_steps = steps,
                    "replayed to the checkpoint: the envs and the generator stand where they stood"
                ),
                Err(e) => {
                    tracing::warn!(actor = self.id, "{e:#}; its envs start afresh");
                    let venv = VecEnv::new(env_id, b, seed)?;
                    let rng = ChaCha12Rng::seed_from_u64(seed ^ 0xac70);
                    stepper = self.stepper(venv, self.policy(env_id.act_dim(), b)?, rng, layout)?;
                }
            }
        }
        let outbox = Outbox::new(self.id, incarnation, stride).with_progress(progress);
        self.serve(&ports, status, stepper, outbox, steps_per_message)
    }

    /// The loop, in the order it reads: newest weights and status, stop, liveness, pacing, one vector
    /// step, rows into the loaned sample, send when full.
    fn serve(
        &self,
        ports: &Ports,
        mut status: LearnerStatus,
        mut stepper: Stepper,
        mut outbox: Outbox,
        steps_per_message: usize,
    ) -> Result<()> {
        let c = self.config;
        let b = c.envs_per_actor as usize;
        let Ports {
            publisher,
            weights,
            status: status_sub,
            wake_learner,
            wake_actors,
        } = ports;
        // The version of the newest weights received; none before the first.
        let mut version: Option<u64> = None;
        let mut steps = 0u64;
        let mut round_version = u64::MAX;
        let mut round_steps = 0usize;
        let mut last_liveness = Instant::now();
        loop {
            take_newest(
                status_sub,
                weights,
                &mut status,
                &mut stepper.policy,
                &mut version,
            )?;
            if status.stop != 0 {
                outbox.send(wake_learner, steps, version.unwrap_or(0))?;
                tracing::info!(actor = self.id, steps, "learner says stop");
                return Ok(());
            }
            if last_liveness.elapsed() > LIVENESS_PERIOD {
                last_liveness = Instant::now();
                if !process_alive(c.learner_pid) {
                    bail!("the learner (pid {}) is gone; exiting", c.learner_pid);
                }
            }
            let (may_step, warmup) = self.pacing(
                &status,
                steps,
                version,
                &mut round_version,
                &mut round_steps,
            );
            if !may_step {
                outbox.send(wake_learner, steps, version.unwrap_or(0))?;
                wait(wake_actors, Duration::from_millis(10));
                continue;
            }

            stepper.step(warmup)?;
            round_steps += 1;

            if outbox.pending.is_none() {
                let vector_steps = match c.algo {
                    Algo::Sac => steps_per_message,
                    Algo::Ppo => {
                        steps_per_message.min(c.ppo_steps_per_round as usize - round_steps + 1)
                    }
                };
                outbox.loan(publisher, vector_steps * b)?;
            }
            let (sample, rows, capacity) = outbox.pending.as_mut().expect("a sample is loaned");
            stepper.write_rows(sample.payload_mut(), *rows);
            *rows += b;
            steps += b as u64;
            let full = *rows == *capacity;
            outbox.record_written(steps);
            if full {
                outbox.send(wake_learner, steps, version.unwrap_or(0))?;
            }
        }
    }

    /// The policy network the learner's weights load into.
    fn policy(&self, act_dim: usize, copies: usize) -> Result<Policy> {
        let c = self.config;
        let spec: MlpSpec =
            serde_json::from_str(&c.policy_spec_json).context("policy spec in the config")?;
        let kind = match c.algo {
            Algo::Sac => PolicyKind::TanhGaussian,
            Algo::Ppo => PolicyKind::Gaussian,
        };
        if !(c.action_scale > 0.0 && c.action_scale.is_finite()) {
            anyhow::bail!(
                "config from the learner: action scale {} (the PRC radius), expected a finite value > 0",
                c.action_scale
            );
        }
        Ok(Policy::new(kind, &spec, act_dim, c.action_scale, copies))
    }

    /// Whether this actor may take a vector step now, and whether it is a warm-up step. SAC: within the
    /// learner's allowance (in lockstep also within the rows of all actors it allows, in its order, and
    /// under the weights the allowance was given for); PPO:
    /// within the round of the newest weights (`version`, once any arrived), a new round starting when
    /// the learner opens one for them.
    fn pacing(
        &self,
        status: &LearnerStatus,
        steps: u64,
        version: Option<u64>,
        round_version: &mut u64,
        round_steps: &mut usize,
    ) -> (bool, bool) {
        let c = self.config;
        // Steps of this actor id before this incarnation (predecessors, the run before a resume) count
        // towards the allowance and the warm-up: a restarted actor neither runs ahead nor warms up
        // again. The learner raises it when a predecessor's late rows arrive.
        let base = status.base_steps[self.id as usize];
        let warmup = c.algo == Algo::Sac && base + steps < c.warmup_steps_per_actor;
        let may_step = match (c.algo, version) {
            (Algo::Sac, v) => {
                let local = base + steps;
                // Lockstep: this vector step's place in the learner's order of rows must be
                // within what all actors together may have stepped.
                let position = lockstep_position(
                    local,
                    self.id as u64,
                    c.num_actors as u64,
                    c.envs_per_actor as u64,
                );
                local < status.allowed_steps_per_actor
                    && position < status.lockstep_rows
                    && (warmup || v.is_some_and(|v| v >= status.lockstep_version))
            }
            (Algo::Ppo, None) => false,
            (Algo::Ppo, Some(v)) => {
                if v == status.round_version && *round_version != v {
                    *round_version = v;
                    *round_steps = 0;
                }
                *round_version == v && *round_steps < c.ppo_steps_per_round as usize
            }
        };
        (may_step, warmup)
    }

    /// Says hello until the learner's status confirms this incarnation; returns that status, or `None`
    /// when the learner says stop first.
    fn handshake(
        &self,
        publisher: &TransitionPublisher,
        status_sub: &StatusSubscriber,
        wake_learner: &Notifier<ipc::Service>,
        wake_actors: &Listener<ipc::Service>,
        incarnation: u32,
        stride: usize,
    ) -> Result<Option<LearnerStatus>> {
        // Handshake: the learner's subscriber connects to a new publisher only when it receives, so hello
        // messages repeat until the learner's status confirms it saw this incarnation. Nothing real is
        // sent before, so nothing can be lost to a connection not yet made.
        let mut status = LearnerStatus::default();
        let started = Instant::now();
        loop {
            let mut hello = publisher.loan_slice_uninit(0).context("loan hello")?;
            *hello.user_header_mut() = BatchHeader {
                actor_id: self.id,
                incarnation,
                stride: stride as u32,
                ..Default::default()
            };
            // SAFETY: a zero-length payload has nothing to initialise.
            unsafe { hello.assume_init() }
                .send()
                .context("send hello")?;
            let _ = wake_learner.notify();
            wait(wake_actors, Duration::from_millis(20));
            while let Some(s) = status_sub.receive()? {
                status = *s.payload();
            }
            if status.connected[self.id as usize] == incarnation {
                return Ok(Some(status));
            }
            if status.stop != 0 {
                return Ok(None);
            }
            if !process_alive(self.config.learner_pid) {
                bail!("the learner (pid {}) is gone", self.config.learner_pid);
            }
            if started.elapsed() > CONFIG_TIMEOUT {
                bail!(
                    "the learner did not acknowledge actor {} within {} s",
                    self.id,
                    CONFIG_TIMEOUT.as_secs()
                );
            }
        }
    }

    /// The place a resumed run's learner wrote for this actor (`prc_common::resume`), when this is the
    /// first incarnation after the resume (its base steps are the file's; a restarted actor's are
    /// more, and it starts afresh).
    fn resume_point(&self, status: &LearnerStatus, stride: usize) -> Option<ActorResume> {
        let path = ActorResume::path(self.run_dir, self.id);
        if !path.is_file() {
            return None;
        }
        match ActorResume::load(&path, stride) {
            Ok(r) if r.base_steps == status.base_steps[self.id as usize] => Some(r),
            Ok(_) => None,
            Err(e) => {
                tracing::warn!(actor = self.id, "{e}; its envs start afresh");
                None
            }
        }
    }

    /// The actor's stepper, with the frozen models of the run's method: the clone's constrained action map
    /// (PRC) and the reward model û (PRC, naive, KL); the identity map and the env's reward otherwise.
    fn stepper(
        &self,
        venv: VecEnv,
        policy: Policy,
        rng: ChaCha12Rng,
        layout: RowLayout,
    ) -> Result<Stepper> {
        let c = self.config;
        let (env_id, b) = (venv.id(), venv.num_envs());
        let action_map = if c.clone_path.is_empty() {
            ActionMap::Identity
        } else {
            let clone = MlpFile::load_clone_centre(Path::new(&c.clone_path), env_id)?;
            ActionMap::constrained(&clone.spec, &clone.params, c.action_scale, b)?
        };
        let reward_model = if c.reward_model_path.is_empty() {
            None
        } else {
            let m = MlpFile::load(
                Path::new(&c.reward_model_path),
                ModelKind::RewardModel,
                env_id,
            )?;
            let mut net = MlpForward::new(&m.spec, b);
            net.load_flat(&m.params)?;
            Some(net)
        };
        Ok(Stepper::new(
            venv,
            policy,
            action_map,
            reward_model,
            rng,
            layout,
            c.action_scale,
        )
        .with_reward_offset(c.reward_offset))
    }
}

/// Takes what the learner published since the last call: its newest status, and the newest weights
/// (loaded into `policy`, their version in `version`).
fn take_newest(
    status_sub: &StatusSubscriber,
    weights: &WeightsSubscriber,
    status: &mut LearnerStatus,
    policy: &mut Policy,
    version: &mut Option<u64>,
) -> Result<()> {
    while let Some(s) = status_sub.receive()? {
        *status = *s.payload();
    }
    while let Some(w) = weights.receive()? {
        policy
            .load_flat(w.payload())
            .context("policy weights from the learner")?;
        *version = Some(w.user_header().version);
    }
    Ok(())
}

/// The per-step work of an actor: observations to f32, policy (or warm-up uniform) actions, the env
/// step, and the transition rows written into a message payload. Buffers are allocated once.
pub struct Stepper {
    pub venv: VecEnv,
    pub policy: Policy,
    action_map: ActionMap,
    /// û(s, a) over [obs | executed action] rows; None: the env's reward.
    reward_model: Option<MlpForward>,
    sa: Vec<f32>,
    rewards: Vec<f32>,
    boxed: Vec<f32>,
    rng: ChaCha12Rng,
    layout: RowLayout,
    scale: f32,
    obs32: Vec<f32>,
    agent_actions: Vec<f32>,
    executed: Vec<f64>,
    log_probs: Vec<f32>,
    learned_returns: Vec<f64>,
    reward_offset: f32,
}

impl Stepper {
    /// The RL reward is û + `offset` (PRC; no effect on the env reward).
    pub fn with_reward_offset(mut self, offset: f32) -> Self {
        self.reward_offset = offset;
        self
    }

    pub fn new(
        venv: VecEnv,
        policy: Policy,
        action_map: ActionMap,
        reward_model: Option<MlpForward>,
        rng: ChaCha12Rng,
        layout: RowLayout,
        scale: f32,
    ) -> Self {
        let (b, o, a) = (venv.num_envs(), venv.obs_dim(), venv.act_dim());
        Stepper {
            venv,
            policy,
            action_map,
            reward_model,
            sa: vec![0.0; b * (o + a)],
            rewards: vec![0.0; b],
            boxed: vec![0.0; b * a],
            rng,
            layout,
            scale,
            obs32: vec![0.0; b * o],
            agent_actions: vec![0.0; b * a],
            executed: vec![0.0; b * a],
            log_probs: vec![0.0; b],
            learned_returns: vec![0.0; b],
            reward_offset: 0.0,
        }
    }

    /// One vector step; `warmup` draws uniform actions from the agent's box instead of the policy.
    pub fn step(&mut self, warmup: bool) -> Result<()> {
        let b = self.venv.num_envs();
        for (dst, src) in self.obs32.iter_mut().zip(self.venv.observations()) {
            *dst = *src as f32;
        }
        if warmup {
            let s = self.scale;
            let uniform_log_prob = -(self.venv.act_dim() as f32) * (2.0 * s).ln();
            self.agent_actions.iter_mut().for_each(|x| {
                *x = if s > 0.0 {
                    self.rng.random_range(-s..s)
                } else {
                    0.0
                }
            });
            self.log_probs
                .iter_mut()
                .for_each(|x| *x = uniform_log_prob);
        } else {
            self.policy.act(
                &self.obs32,
                b,
                false,
                &mut self.rng,
                &mut self.agent_actions,
                &mut self.log_probs,
            );
        }
        // The row keeps the agent's own sample (PPO's log-prob is of it); the env gets it boxed and mapped.
        for (x, &a) in self.boxed.iter_mut().zip(&self.agent_actions) {
            *x = self.policy.to_box(a);
        }
        self.action_map
            .apply(&self.obs32, b, &self.boxed, &mut self.executed);
        self.venv.step(&self.executed)?;
        let (o, a) = (self.venv.obs_dim(), self.venv.act_dim());
        match self.reward_model.as_mut() {
            // The reward of the executed action: û(s, f(s, a')).
            Some(model) => {
                for i in 0..b {
                    let row = &mut self.sa[i * (o + a)..(i + 1) * (o + a)];
                    row[..o].copy_from_slice(&self.obs32[i * o..(i + 1) * o]);
                    for (d, &e) in row[o..].iter_mut().zip(&self.executed[i * a..(i + 1) * a]) {
                        *d = e as f32;
                    }
                }
                let off = self.reward_offset;
                for (r, &u) in self.rewards.iter_mut().zip(model.forward(&self.sa, b)) {
                    *r = u + off;
                }
            }
            None => {
                for (r, out) in self.rewards.iter_mut().zip(self.venv.outcomes()) {
                    *r = out.reward as f32;
                }
            }
        }
        Ok(())
    }

    /// The generator's draws of one vector step, without acting: what [`Stepper::step`] draws, B ×
    /// act_dim uniforms in the warm-up and B × act_dim standard normals in the policy's sampling
    /// (`Policy::act`), whatever the weights.
    fn skip_draws(&mut self, warmup: bool) {
        let n = self.agent_actions.len();
        if warmup {
            let s = self.scale;
            if s > 0.0 {
                for _ in 0..n {
                    let _: f32 = self.rng.random_range(-s..s);
                }
            }
        } else {
            for _ in 0..n {
                let _: f32 = self.rng.sample(StandardNormal);
            }
        }
    }

    /// Puts the stepper where the uninterrupted run's actor stood at `resume` (a resumed run): each copy
    /// replayed, its resets and then its current episode's actions as the rows have them, boxed and
    /// mapped as [`Stepper::step`] maps them; the learned returns summed from the rows as
    /// [`Stepper::write_rows`] sums them; the generator's draws of every vector step before, the first
    /// `warmup_steps` rows' uniform. Every replayed observation is checked against the rows' to the
    /// bit. Returns the vector steps replayed.
    pub fn resume(&mut self, resume: &ActorResume, warmup_steps: u64) -> Result<u64> {
        let l = self.layout;
        let (b, o, a) = (self.venv.num_envs(), l.obs_dim, l.act_dim);
        if resume.envs.len() != b || resume.stride != l.stride() {
            bail!(
                "the resume file has {} copies of rows of {} values, expected {b} of {}",
                resume.envs.len(),
                resume.stride,
                l.stride()
            );
        }
        let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
        for (i, env) in resume.envs.iter().enumerate() {
            let rows: Vec<&[f32]> = env.rows.chunks_exact(l.stride()).collect();
            let (policy, map) = (&self.policy, &mut self.action_map);
            let (mut obs32, mut boxed) = (vec![0f32; o], vec![0f32; a]);
            let mut diverged = None;
            self.venv
                .replay_copy(i, env.resets, rows.len(), |s, obs, executed| {
                    for (d, &x) in obs32.iter_mut().zip(obs) {
                        *d = x as f32;
                    }
                    if diverged.is_none() && bits(&obs32) != bits(&rows[s][l.obs()..l.obs() + o]) {
                        diverged = Some(s);
                    }
                    let agent = &rows[s][l.action()..l.action() + a];
                    for (x, &act) in boxed.iter_mut().zip(agent) {
                        *x = policy.to_box(act);
                    }
                    map.apply(&obs32, 1, &boxed, executed);
                })
                .with_context(|| format!("replaying copy {i}"))?;
            if let Some(last) = rows.last() {
                let now: Vec<f32> = self.venv.observations()[i * o..(i + 1) * o]
                    .iter()
                    .map(|&x| x as f32)
                    .collect();
                if bits(&now) != bits(&last[l.next_obs()..l.next_obs() + o]) {
                    diverged = diverged.or(Some(rows.len()));
                }
            }
            if let Some(s) = diverged {
                bail!(
                    "copy {i}: the replayed observation after {s} of {} actions is not the row's",
                    rows.len()
                );
            }
            // Summed in the rows' order from zero, as `write_rows` does.
            self.learned_returns[i] = rows.iter().fold(0.0, |sum, r| sum + r[l.reward()] as f64);
        }
        let vector_steps = resume.base_steps / b as u64;
        for t in 0..vector_steps {
            self.skip_draws(t * (b as u64) < warmup_steps);
        }
        Ok(vector_steps)
    }

    /// Writes the last step's B transitions as rows `first_row..first_row + B` of `payload`.
    pub fn write_rows(&mut self, payload: &mut [MaybeUninit<f32>], first_row: usize) {
        let l = self.layout;
        let stride = l.stride();
        let (o, a) = (l.obs_dim, l.act_dim);
        for i in 0..self.venv.num_envs() {
            let row = &mut payload[(first_row + i) * stride..(first_row + i + 1) * stride];
            let out = self.venv.outcomes()[i];
            let reward = self.rewards[i];
            self.learned_returns[i] += reward as f64;
            let put = |row: &mut [MaybeUninit<f32>], at: usize, v: f32| {
                row[at].write(v);
            };
            for k in 0..o {
                put(row, l.obs() + k, self.obs32[i * o + k]);
            }
            for k in 0..a {
                put(row, l.action() + k, self.agent_actions[i * a + k]);
            }
            put(row, l.reward(), reward);
            put(row, l.true_reward(), out.reward as f32);
            for (k, &v) in self.venv.next_observation(i).iter().enumerate() {
                put(row, l.next_obs() + k, v as f32);
            }
            put(row, l.terminated(), out.terminated as u8 as f32);
            put(row, l.truncated(), out.truncated as u8 as f32);
            put(row, l.log_prob(), self.log_probs[i]);
            put(row, l.env_index(), i as f32);
            let (true_ret, len) = self.venv.finished_episode(i).unwrap_or((0.0, 0));
            put(row, l.episode_true_return(), true_ret as f32);
            put(
                row,
                l.episode_learned_return(),
                self.learned_returns[i] as f32,
            );
            put(row, l.episode_length(), len as f32);
            if out.done() {
                self.learned_returns[i] = 0.0;
            }
        }
    }
}

type TransitionSample = SampleMutUninit<ipc::Service, [MaybeUninit<f32>], BatchHeader>;

/// The transitions message being filled: (loaned sample, rows written, row capacity).
pub struct Outbox {
    id: u32,
    incarnation: u32,
    stride: usize,
    seq: u64,
    pub pending: Option<(TransitionSample, usize, usize)>,
    rows_sent: u64,
    progress: Option<ProgressWriter>,
}

impl Outbox {
    /// Loans the next message from `publisher`, room for `rows` transition rows.
    pub fn loan(&mut self, publisher: &TransitionPublisher, rows: usize) -> Result<()> {
        let sample = publisher
            .loan_slice_uninit(rows * self.stride)
            .context("loan transitions")?;
        self.pending = Some((sample, 0, rows));
        Ok(())
    }

    pub fn new(id: u32, incarnation: u32, stride: usize) -> Self {
        Outbox {
            id,
            incarnation,
            stride,
            seq: 0,
            pending: None,
            rows_sent: 0,
            progress: None,
        }
    }

    /// Mirrors the row counts into this incarnation's progress file.
    pub fn with_progress(mut self, progress: ProgressWriter) -> Self {
        self.progress = Some(progress);
        self
    }

    /// `rows` rows have been written into messages so far (sent or in the one being filled).
    pub fn record_written(&self, rows: u64) {
        if let Some(p) = &self.progress {
            p.set_written(rows);
        }
    }

    /// Sends the message being filled, if any (a partial one is zero-padded; its header says how many
    /// rows are real), and wakes the learner.
    pub fn send(
        &mut self,
        wake_learner: &Notifier<ipc::Service>,
        steps: u64,
        version: u64,
    ) -> Result<()> {
        let Some((mut sample, rows, capacity)) = self.pending.take() else {
            return Ok(());
        };
        for v in &mut sample.payload_mut()[rows * self.stride..capacity * self.stride] {
            v.write(0.0);
        }
        self.seq += 1;
        *sample.user_header_mut() = BatchHeader {
            actor_id: self.id,
            incarnation: self.incarnation,
            seq: self.seq,
            policy_version: version,
            actor_env_steps: steps,
            rows: rows as u32,
            stride: self.stride as u32,
        };
        // SAFETY: every element was written (rows by the actor loop, the tail zero-filled above).
        let delivered = unsafe { sample.assume_init() }
            .send()
            .context("send transitions")?;
        self.rows_sent += rows as u64;
        if let Some(p) = &self.progress {
            p.set_sent(self.rows_sent);
        }
        if delivered == 0 {
            bail!("the learner's subscriber is gone");
        }
        let _ = wake_learner.notify();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prc_common::nets::{Hidden, Output};

    /// A SAC stepper of PRC on hopper with `b` copies: random policy and clone weights, radius 0.3.
    fn stepper(b: usize) -> Stepper {
        let env: EnvId = "hopper-v5".parse().unwrap();
        let (o, a) = (env.obs_dim(), env.act_dim());
        let mut init = ChaCha12Rng::seed_from_u64(3);
        let mut random =
            |n: usize| -> Vec<f32> { (0..n).map(|_| init.random_range(-0.3..0.3)).collect() };
        let spec = MlpSpec::new(o, &[16], 2 * a, Hidden::Relu, Output::Linear);
        let mut policy = Policy::new(PolicyKind::TanhGaussian, &spec, a, 0.3, b);
        policy.load_flat(&random(policy.num_params())).unwrap();
        let clone_spec = MlpSpec::new(o, &[16], a, Hidden::Relu, Output::Tanh);
        let map =
            ActionMap::constrained(&clone_spec, &random(clone_spec.num_params()), 0.3, b).unwrap();
        Stepper::new(
            VecEnv::new(env, b, 11).unwrap(),
            policy,
            map,
            None,
            ChaCha12Rng::seed_from_u64(11 ^ 0xac70),
            RowLayout::new(o, a),
            0.3,
        )
    }

    /// `steps` vector steps of `s` (the first `warmup` rows uniform), their rows appended to `rows`.
    fn run(s: &mut Stepper, steps: usize, warmup: usize, rows: &mut Vec<f32>) {
        let (b, stride) = (s.venv.num_envs(), s.layout.stride());
        let mut payload = vec![MaybeUninit::new(0f32); b * stride];
        for _ in 0..steps {
            let done = rows.len() / stride;
            s.step(done < warmup).unwrap();
            s.write_rows(&mut payload, 0);
            rows.extend(payload.iter().map(|x| unsafe { x.assume_init() }));
        }
    }

    #[test]
    fn a_resumed_stepper_makes_the_rows_of_the_uninterrupted_one() {
        let b = 2;
        let (mut live, mut rows) = (stepper(b), vec![]);
        // 60 vector steps: 40 warm-up rows, then the policy's samples; hopper's episodes end in both.
        run(&mut live, 60, 40, &mut rows);
        let layout = live.layout;
        let place = ActorResume::from_rows(&[&rows], layout, 1, b)
            .unwrap()
            .remove(0);
        assert_eq!(place.base_steps, 120);
        assert!(
            place.envs.iter().all(|e| e.resets > 0),
            "{:?}",
            place.envs.iter().map(|e| e.resets).collect::<Vec<_>>()
        );
        let mut resumed = stepper(b);
        assert_eq!(resumed.resume(&place, 40).unwrap(), 60);
        assert_eq!(resumed.learned_returns, live.learned_returns);
        let (mut after_live, mut after_resumed) = (vec![], vec![]);
        run(&mut live, 40, 0, &mut after_live);
        run(&mut resumed, 40, 0, &mut after_resumed);
        let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
        assert_eq!(bits(&after_resumed), bits(&after_live));

        // Rows that are not this stepper's (another observation) are refused, naming the copy.
        let mut other = place.clone();
        let obs = layout.obs();
        other.envs[1].rows[obs] += 1.0;
        let e = stepper(b).resume(&other, 40).unwrap_err().to_string();
        assert!(e.contains("copy 1") && e.contains("not the row's"), "{e}");
    }
}
