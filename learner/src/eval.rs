//! Evaluation off the training thread: deterministic episodes on the true reward with a snapshot of the
//! policy, so that training never waits for it. Requests that arrive while one runs are dropped (the next
//! interval brings a newer policy anyway); the final evaluation is awaited.

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded, unbounded};
use prc_common::action_map::ActionMap;
use prc_common::env::{Env, EnvId};
use prc_common::nets::MlpSpec;
use prc_common::nets::file::MlpFile;
use prc_common::nets::inference::MlpForward;
use prc_common::policy::{Policy, PolicyKind};
use prc_common::score::normalized_score;
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::Serialize;

pub struct EvalRequest {
    pub version: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub params: Vec<f32>,
}

#[derive(Clone, Debug, Serialize)]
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
    pub results: Receiver<EvalResult>,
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
                let mut policy = Policy::new(kind, &spec, env.act_dim(), scale, 1);
                let mut env_ = Env::new(env, seed).expect("env was checked at start-up");
                let mut map = match &models.clone {
                    Some((clone, radius)) => {
                        ActionMap::constrained(&clone.spec, &clone.params, *radius, 1)
                            .expect("the clone was checked at start-up")
                    }
                    None => ActionMap::Identity,
                };
                let mut reward = models.reward_model.as_ref().map(|m| {
                    let mut net = MlpForward::new(&m.spec, 1);
                    net.load_flat(&m.params)
                        .expect("the reward model was checked at start-up");
                    net
                });
                for req in req_rx {
                    if policy.load_flat(&req.params).is_err() {
                        continue;
                    }
                    let result = evaluate(
                        &mut env_,
                        &mut policy,
                        &mut map,
                        reward.as_mut().map(|r| (r, models.reward_offset)),
                        episodes,
                        &req,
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
            handle: Some(handle),
        }
    }

    /// Queues an evaluation unless one is already waiting; returns whether it was queued.
    pub fn request(&self, req: EvalRequest) -> bool {
        match self.requests.as_ref().map(|tx| tx.try_send(req)) {
            Some(Ok(())) => true,
            Some(Err(TrySendError::Full(_))) | Some(Err(TrySendError::Disconnected(_))) | None => {
                false
            }
        }
    }

    /// Queues an evaluation, waiting for room.
    pub fn request_blocking(&self, req: EvalRequest) {
        if let Some(tx) = &self.requests {
            let _ = tx.send(req);
        }
    }

    /// Stops the thread after it has finished what was queued; returns the results not yet taken.
    pub fn finish(mut self) -> Vec<EvalResult> {
        self.requests.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
        self.results.try_iter().collect()
    }
}

fn evaluate(
    env: &mut Env,
    policy: &mut Policy,
    map: &mut ActionMap,
    mut reward: Option<(&mut MlpForward, f32)>,
    episodes: usize,
    req: &EvalRequest,
) -> EvalResult {
    let mut obs = vec![0f64; env.obs_dim()];
    let mut obs32 = vec![0f32; env.obs_dim()];
    let mut action = vec![0f32; env.act_dim()];
    let mut boxed = vec![0f32; env.act_dim()];
    let mut executed = vec![0f64; env.act_dim()];
    let mut sa = vec![0f32; env.obs_dim() + env.act_dim()];
    let mut learned_returns = vec![];
    let mut lp = [0f32; 1];
    let mut rng = StdRng::seed_from_u64(0);
    let (mut returns, mut lengths) = (vec![], vec![]);
    for _ in 0..episodes {
        env.reset();
        env.observe(&mut obs);
        let (mut ret, mut len, mut learned) = (0.0, 0usize, 0.0);
        loop {
            for (d, s) in obs32.iter_mut().zip(&obs) {
                *d = *s as f32;
            }
            policy.act(&obs32, 1, true, &mut rng, &mut action, &mut lp);
            for (x, &a) in boxed.iter_mut().zip(&action) {
                *x = policy.to_box(a);
            }
            map.apply(&obs32, 1, &boxed, &mut executed);
            if let Some((model, reward_offset)) = reward.as_mut() {
                let reward_offset = *reward_offset;
                let o = obs32.len();
                sa[..o].copy_from_slice(&obs32);
                for (d, &e) in sa[o..].iter_mut().zip(&executed) {
                    *d = e as f32;
                }
                learned += (model.forward(&sa, 1)[0] + reward_offset) as f64;
            }
            // A diverged policy (non-finite actions) ends its episode; the return so far stands.
            let Ok(out) = env.step(&executed, &mut obs) else {
                break;
            };
            ret += out.reward;
            len += 1;
            if out.done() {
                break;
            }
        }
        returns.push(ret);
        lengths.push(len as f64);
        learned_returns.push(learned);
    }
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    EvalResult {
        version: req.version,
        env_steps: req.env_steps,
        updates: req.updates,
        episodes,
        return_mean: mean,
        return_std: std,
        length_mean: lengths.iter().sum::<f64>() / n,
        score: normalized_score(env.id().task, mean),
        learned_return_mean: reward
            .is_some()
            .then(|| learned_returns.iter().sum::<f64>() / n),
    }
}

/// Plays `episodes` episodes with `act(obs, executed_action)` on the env's true reward; returns each
/// episode's (return, length). For one-off evaluations outside training: behaviour-policy snapshots,
/// the behaviour clone, offline baselines.
pub fn play_episodes(
    env: &mut Env,
    episodes: usize,
    mut act: impl FnMut(&[f32], &mut [f64]),
) -> Vec<(f64, usize)> {
    let mut obs = vec![0f64; env.obs_dim()];
    let mut obs32 = vec![0f32; env.obs_dim()];
    let mut executed = vec![0f64; env.act_dim()];
    let mut out = Vec::with_capacity(episodes);
    for _ in 0..episodes {
        env.reset();
        env.observe(&mut obs);
        let (mut ret, mut len) = (0.0, 0usize);
        loop {
            for (d, s) in obs32.iter_mut().zip(&obs) {
                *d = *s as f32;
            }
            act(&obs32, &mut executed);
            let Ok(step) = env.step(&executed, &mut obs) else {
                break;
            };
            ret += step.reward;
            len += 1;
            if step.done() {
                break;
            }
        }
        out.push((ret, len));
    }
    out
}
