//! Evaluation off the training thread: deterministic episodes on the true reward with a snapshot of the
//! policy, so that training never waits for it. Requests that arrive while one runs are dropped (the next
//! interval brings a newer policy anyway); the final evaluation is awaited.

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded, unbounded};
use prc_common::action_map::ActionMap;
use prc_common::env::{Env, EnvId};
use prc_common::nets::MlpSpec;
use prc_common::nets::file::MlpFile;
use prc_common::nets::inference::MlpForward;
use prc_common::nets::policy_file::Player;
use prc_common::policy::{Policy, PolicyKind};
use prc_common::rng::ChaCha12Rng;
use prc_common::score::normalized_score;
use rand::SeedableRng;
use serde::Serialize;

pub struct EvalRequest {
    pub version: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub params: Vec<f32>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct EvalResult {
    pub version: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: usize,
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
    pub score: f64,
    /// Return under the learned reward û of the same episodes (when the run has one).
    pub learned_return_mean: Option<f64>,
    /// The policy evaluated (the request's flat parameters), for the run's policy files.
    #[serde(skip)]
    pub params: Vec<f32>,
}

/// The frozen step-1 models an evaluation uses: the clone of the constrained map (with the agent's box
/// radius) and the reward model whose return is logged beside the true one.
#[derive(Clone, Default)]
pub struct EvalModels {
    pub clone: Option<(MlpFile, f32)>,
    pub reward_model: Option<MlpFile>,
    /// Added to û per step (the RL reward the agent optimises).
    pub reward_offset: f32,
}

pub struct Evaluator {
    requests: Option<Sender<EvalRequest>>,
    results: Receiver<EvalResult>,
    /// Requests queued whose results have not been taken.
    pending: usize,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Evaluator {
    pub fn spawn(
        env: EnvId,
        kind: PolicyKind,
        spec: MlpSpec,
        scale: f32,
        episodes: usize,
        seed: u64,
        models: EvalModels,
    ) -> Self {
        let (req_tx, req_rx) = bounded::<EvalRequest>(1);
        let (res_tx, res_rx) = unbounded();
        let handle = std::thread::Builder::new()
            .name("eval".into())
            .spawn(move || {
                let map = match &models.clone {
                    Some((clone, radius)) => {
                        ActionMap::constrained(&clone.spec, &clone.params, *radius, 1)
                            .expect("the clone was checked at start-up")
                    }
                    None => ActionMap::Identity,
                };
                let policy = Policy::new(kind, &spec, env.act_dim(), scale, 1);
                let mut player =
                    Player::new(Some(policy), map).expect("a policy has an action size");
                let mut reward = models.reward_model.as_ref().map(|m| {
                    let mut net = MlpForward::new(&m.spec, 1);
                    net.load_flat(&m.params)
                        .expect("the reward model was checked at start-up");
                    net
                });
                for req in req_rx {
                    if player.load_agent(&req.params).is_err() {
                        continue;
                    }
                    let result = evaluate(
                        env,
                        seed,
                        &mut player,
                        reward.as_mut().map(|r| (r, models.reward_offset)),
                        episodes,
                        req,
                    );
                    if res_tx.send(result).is_err() {
                        break;
                    }
                }
            })
            .expect("spawn eval thread");
        Evaluator {
            requests: Some(req_tx),
            results: res_rx,
            pending: 0,
            handle: Some(handle),
        }
    }

    /// Queues an evaluation unless one is already waiting; returns whether it was queued.
    pub fn request(&mut self, req: EvalRequest) -> bool {
        match self.requests.as_ref().map(|tx| tx.try_send(req)) {
            Some(Ok(())) => {
                self.pending += 1;
                true
            }
            Some(Err(TrySendError::Full(_))) | Some(Err(TrySendError::Disconnected(_))) | None => {
                false
            }
        }
    }

    /// Queues an evaluation, waiting for room.
    pub fn request_blocking(&mut self, req: EvalRequest) {
        if let Some(tx) = &self.requests
            && tx.send(req).is_ok()
        {
            self.pending += 1;
        }
    }

    /// A result that has come in, if any.
    pub fn try_result(&mut self) -> Option<EvalResult> {
        let r = self.results.try_recv().ok()?;
        self.pending -= 1;
        Some(r)
    }

    /// Every result still to come, waiting for them (a checkpoint then covers every evaluation
    /// requested before it).
    pub fn wait_all(&mut self) -> Vec<EvalResult> {
        let mut out = vec![];
        while self.pending > 0 {
            match self.results.recv() {
                Ok(r) => {
                    self.pending -= 1;
                    out.push(r);
                }
                Err(_) => break,
            }
        }
        out
    }

    /// Stops the thread after it has finished what was queued; returns the results not yet taken.
    pub fn finish(&mut self) -> Vec<EvalResult> {
        self.requests.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
        let out: Vec<EvalResult> = self.results.try_iter().collect();
        self.pending = 0;
        out
    }
}

/// What one evaluation's episodes came to.
#[derive(Clone, Debug, Default)]
pub struct Played {
    pub returns: Vec<f64>,
    pub lengths: Vec<f64>,
    /// Per episode: the return under the learned reward, when one was given.
    pub learned: Vec<f64>,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

impl Played {
    pub fn return_mean(&self) -> f64 {
        mean(&self.returns)
    }

    /// Population standard deviation of the returns.
    pub fn return_std(&self) -> f64 {
        let m = self.return_mean();
        (self.returns.iter().map(|r| (r - m).powi(2)).sum::<f64>()
            / self.returns.len().max(1) as f64)
            .sqrt()
    }

    pub fn length_mean(&self) -> f64 {
        mean(&self.lengths)
    }

    pub fn learned_mean(&self) -> Option<f64> {
        (!self.learned.is_empty()).then(|| mean(&self.learned))
    }
}

/// A per-step learned reward: `(obs, executed action, step of the episode) → û`.
pub type LearnedReward<'a> = &'a mut dyn FnMut(&[f32], &[f64], usize) -> f64;

/// The env seed every evaluation of a run with seed `seed` plays from: the same initial states for
/// every evaluation and every method of that seed (BC, PRC, the baselines), so that their returns differ
/// by the policy alone.
pub fn eval_env_seed(seed: u64) -> u64 {
    seed ^ 0xe7a1
}

/// The one evaluation routine: `episodes` episodes of `env_id` from the initial states of `seed`, each
/// step's executed action from `act(obs, executed)`, on the env's true reward; with `learned`, the return
/// under it (`learned(obs, executed, t)` per step t) is kept beside. A diverged policy (a non-finite action)
/// ends its episode; the return so far stands.
pub fn play(
    env_id: EnvId,
    seed: u64,
    episodes: usize,
    act: impl FnMut(&[f32], &mut [f64]),
    learned: Option<LearnedReward<'_>>,
) -> Result<Played, prc_common::EnvError> {
    play_watched(env_id, seed, episodes, act, learned, &mut ())
}

/// What [`play_watched`] shows: each episode's start (the env just reset) and each step (the env
/// after it, with the observation the policy saw and the action it took).
pub trait Watch {
    fn episode(&mut self, _env: &Env) {}
    fn step(&mut self, _env: &Env, _obs: &[f32], _executed: &[f64], _reward: f64) {}
}

impl Watch for () {}

impl<W: Watch> Watch for Option<W> {
    fn episode(&mut self, env: &Env) {
        if let Some(w) = self {
            w.episode(env);
        }
    }

    fn step(&mut self, env: &Env, obs: &[f32], executed: &[f64], reward: f64) {
        if let Some(w) = self {
            w.step(env, obs, executed, reward);
        }
    }
}

impl<A: Watch, B: Watch> Watch for (A, B) {
    fn episode(&mut self, env: &Env) {
        self.0.episode(env);
        self.1.episode(env);
    }

    fn step(&mut self, env: &Env, obs: &[f32], executed: &[f64], reward: f64) {
        self.0.step(env, obs, executed, reward);
        self.1.step(env, obs, executed, reward);
    }
}

/// [`play`], showing every episode and step to `watch` (`evaluate --trace`).
pub fn play_watched(
    env_id: EnvId,
    seed: u64,
    episodes: usize,
    mut act: impl FnMut(&[f32], &mut [f64]),
    mut learned: Option<LearnedReward<'_>>,
    watch: &mut dyn Watch,
) -> Result<Played, prc_common::EnvError> {
    let mut env = Env::new(env_id, seed)?;
    let mut obs = vec![0f64; env.obs_dim()];
    let mut obs32 = vec![0f32; env.obs_dim()];
    let mut executed = vec![0f64; env.act_dim()];
    let mut played = Played::default();
    for _ in 0..episodes {
        env.reset();
        env.observe(&mut obs);
        watch.episode(&env);
        let (mut ret, mut len, mut learned_ret) = (0.0, 0usize, 0.0);
        loop {
            for (d, s) in obs32.iter_mut().zip(&obs) {
                *d = *s as f32;
            }
            act(&obs32, &mut executed);
            if let Some(f) = learned.as_mut() {
                learned_ret += f(&obs32, &executed, len);
            }
            let Ok(step) = env.step(&executed, &mut obs) else {
                break;
            };
            watch.step(&env, &obs32, &executed, step.reward);
            ret += step.reward;
            len += 1;
            if step.done() {
                break;
            }
        }
        played.returns.push(ret);
        played.lengths.push(len as f64);
        if learned.is_some() {
            played.learned.push(learned_ret);
        }
    }
    Ok(played)
}

/// Mean true return of the deterministic clone π_b⁰ in `file` (or a Gaussian clone's tanh mean) over `episodes` episodes from the
/// evaluation states of `seed`.
pub fn evaluate_clone(
    env_id: EnvId,
    file: &std::path::Path,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<f64> {
    let m = MlpFile::load_clone_centre(file, env_id)?;
    let mut net = MlpForward::new(&m.spec, 1);
    net.load_flat(&m.params)?;
    let played = play(
        env_id,
        eval_env_seed(seed),
        episodes,
        |obs, exec| {
            for (e, &x) in exec.iter_mut().zip(net.forward(obs, 1)) {
                *e = x.clamp(-1.0, 1.0) as f64;
            }
        },
        None,
    )?;
    Ok(played.return_mean())
}

/// One evaluation of the training thread's policy snapshot: deterministic actions through the run's
/// action map, the learned reward's return beside the true one.
fn evaluate(
    env_id: EnvId,
    seed: u64,
    player: &mut Player,
    reward: Option<(&mut MlpForward, f32)>,
    episodes: usize,
    req: EvalRequest,
) -> EvalResult {
    let mut sa = vec![0f32; env_id.obs_dim() + env_id.act_dim()];
    let mut rng = ChaCha12Rng::seed_from_u64(0);
    let mut learned = reward.map(|(model, offset)| {
        move |obs: &[f32], executed: &[f64], _t: usize| {
            let o = obs.len();
            sa[..o].copy_from_slice(obs);
            for (d, &e) in sa[o..].iter_mut().zip(executed) {
                *d = e as f32;
            }
            (model.forward(&sa, 1)[0] + offset) as f64
        }
    });
    let played = play(
        env_id,
        seed,
        episodes,
        |obs, executed| player.act(obs, true, &mut rng, executed),
        learned.as_mut().map(|f| f as LearnedReward<'_>),
    )
    .expect("the env was checked at start-up");
    let mean = played.return_mean();
    EvalResult {
        version: req.version,
        env_steps: req.env_steps,
        updates: req.updates,
        episodes,
        return_mean: mean,
        return_std: played.return_std(),
        length_mean: played.length_mean(),
        score: normalized_score(env_id.task, mean),
        learned_return_mean: played.learned_mean(),
        params: req.params,
    }
}
