//! IQL (Kostrikov, Nair & Levine, 2022), offline, as SPEC §5 gives the authors' locomotion recipe: the
//! RM+IQL baseline (every transition relabelled with û) and the Oracle (true rewards). Its networks also
//! serve IPL (`ipl.rs`), which changes only the critic's loss.
//!
//! Per gradient step, in this order:
//! 1. V: expectile regression `|τ − 1(u < 0)| u²`, u = min(Q1_t, Q2_t)(s, a) − V(s);
//! 2. actor (AWR): `−mean(min(exp(β (min Q_t(s, a) − V(s))), 100) · log π(a|s))` with the new V;
//! 3. critics: `(Q_i − (r + γ · mask · V(s')))²`;
//! 4. targets: Polyak, τ = 0.005.
//!
//! Networks: 2 × 256 ReLU, orthogonal weights (gain √2; the actor's mean layer 1) and zero biases as in
//! the authors' code; the actor is a
//! Gaussian with mean = tanh(linear) and a state-independent log-std clipped to [−5, 2]; its
//! deterministic action (the mean) is what evaluation plays. The actor's learning rate decays to 0 on a
//! cosine over the run.

use anyhow::{Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::nets::torch::{TchMlp, write_flat};
use prc_common::nets::{Hidden, MlpSpec, Output};
use serde::Serialize;
use tch::{Device, Kind, Tensor, nn, no_grad};

use crate::adam::{Adam, push_named};
use crate::sac_tch::gaussian_log_prob;

#[derive(Clone, Debug)]
pub struct IqlConfig {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub batch_size: usize,
    pub gamma: f64,
    pub expectile: f64,
    /// β of the advantage weights exp(β · A).
    pub temperature: f64,
    pub tau: f64,
    /// Gradient steps in all (the actor's cosine schedule spans them).
    pub steps: usize,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            hidden: vec![256, 256],
            lr: 3e-4,
            batch_size: 256,
            gamma: 0.99,
            expectile: 0.7,
            temperature: 3.0,
            tau: 0.005,
            steps: 1_000_000,
        }
    }
}

/// Offline transitions as tensors: (s, a, r, s', mask = 1 − terminal).
pub struct Transitions {
    pub obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_obs: Tensor,
    pub masks: Tensor,
    pub len: usize,
}

/// A minibatch of [`Transitions`].
pub struct Batch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_obs: Tensor,
    pub masks: Tensor,
}

impl Transitions {
    /// D4RL's `qlearning_dataset`: every step with a known successor (the stored `next_observations`, or
    /// the next row within the episode), dropping the last step of a truncated episode (its successor
    /// was never recorded); actions clipped to ±(1 − 1e-5). `rewards[i]` is the reward of step i.
    pub fn from_dataset(d: &D4rlDataset, rewards: &[f64]) -> Result<Self> {
        if rewards.len() != d.len {
            bail!("{} rewards for a dataset of {} steps", rewards.len(), d.len);
        }
        let (o, a) = (d.obs_dim, d.act_dim);
        let mut keep = Vec::with_capacity(d.len);
        for i in 0..d.len {
            let has_next = d.next_observations.is_some() || d.terminals[i] || i + 1 < d.len;
            if !d.timeouts[i] && has_next {
                keep.push(i);
            }
        }
        if keep.len() < 2 {
            bail!(
                "the dataset has {} usable transitions; IQL needs more",
                keep.len()
            );
        }
        let n = keep.len();
        let mut obs = Vec::with_capacity(n * o);
        let mut next = Vec::with_capacity(n * o);
        let mut act = Vec::with_capacity(n * a);
        let mut rew = Vec::with_capacity(n);
        let mut masks = Vec::with_capacity(n);
        const CLIP: f64 = 1.0 - 1e-5;
        for &i in &keep {
            obs.extend(d.observation(i).iter().map(|&x| x as f32));
            match &d.next_observations {
                Some(no) => next.extend(no[i * o..(i + 1) * o].iter().map(|&x| x as f32)),
                // A terminal last row has no successor row; its value is masked out anyway.
                None if i + 1 < d.len => {
                    next.extend(d.observation(i + 1).iter().map(|&x| x as f32))
                }
                None => next.extend(d.observation(i).iter().map(|&x| x as f32)),
            }
            act.extend(d.action(i).iter().map(|&x| x.clamp(-CLIP, CLIP) as f32));
            rew.push(rewards[i] as f32);
            masks.push(if d.terminals[i] { 0f32 } else { 1.0 });
        }
        if obs
            .iter()
            .chain(&next)
            .chain(&act)
            .chain(&rew)
            .any(|v| !v.is_finite())
        {
            bail!("the transitions hold NaN or infinite values");
        }
        let t = |v: &[f32], cols: usize| Tensor::from_slice(v).view([n as i64, cols as i64]);
        Ok(Transitions {
            obs: t(&obs, o),
            actions: t(&act, a),
            rewards: Tensor::from_slice(&rew),
            next_obs: t(&next, o),
            masks: Tensor::from_slice(&masks),
            len: n,
        })
    }

    /// `n` transitions drawn uniformly with replacement.
    pub fn sample(&self, n: usize) -> Batch {
        let idx = Tensor::randint(self.len as i64, [n as i64], (Kind::Int64, Device::Cpu));
        Batch {
            obs: self.obs.index_select(0, &idx),
            actions: self.actions.index_select(0, &idx),
            rewards: self.rewards.index_select(0, &idx),
            next_obs: self.next_obs.index_select(0, &idx),
            masks: self.masks.index_select(0, &idx),
        }
    }
}

/// IQL's locomotion reward scale: 1000 / (max − min) of the dataset's episode returns (episodes end at a
/// terminal, a timeout or the end of the arrays; no shift).
pub fn locomotion_reward_scale(rewards: &[f64], terminals: &[bool], timeouts: &[bool]) -> f64 {
    let mut returns = vec![];
    let mut ret = 0.0;
    for i in 0..rewards.len() {
        ret += rewards[i];
        if terminals[i] || timeouts[i] || i + 1 == rewards.len() {
            returns.push(ret);
            ret = 0.0;
        }
    }
    let max = returns.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let min = returns.iter().cloned().fold(f64::INFINITY, f64::min);
    if max > min { 1000.0 / (max - min) } else { 1.0 }
}

/// Expectile loss `mean(|τ − 1(u < 0)| u²)`.
pub fn expectile_loss(u: &Tensor, tau: f64) -> Tensor {
    let weight = u
        .lt(0.0)
        .to_kind(Kind::Float)
        .g_mul_scalar(-1.0)
        .g_add_scalar(tau)
        .abs();
    (weight * u.square()).mean(Kind::Float)
}

/// AWR weights `min(exp(β · adv), 100)` (no gradient flows through them).
pub fn awr_weights(adv: &Tensor, beta: f64) -> Tensor {
    adv.detach().g_mul_scalar(beta).exp().clamp_max(100.0)
}

/// The networks IQL and IPL share: twin critics with Polyak targets, a value net, the Gaussian actor.
pub struct Nets {
    pub q1: TchMlp,
    pub q2: TchMlp,
    q1_target: TchMlp,
    q2_target: TchMlp,
    pub v: TchMlp,
    pub actor: TchMlp,
    pub log_std: Tensor,
    pub actor_spec: MlpSpec,
    _stores: Vec<nn::VarStore>,
}

impl Nets {
    pub fn new(hidden: &[usize], obs_dim: usize, act_dim: usize) -> Self {
        let q_spec = MlpSpec::new(obs_dim + act_dim, hidden, 1, Hidden::Relu, Output::Linear);
        let v_spec = MlpSpec::new(obs_dim, hidden, 1, Hidden::Relu, Output::Linear);
        let actor_spec = MlpSpec::new(obs_dim, hidden, act_dim, Hidden::Relu, Output::Tanh);
        let mut stores = vec![];
        let sqrt2 = std::f64::consts::SQRT_2;
        let mut mlp = |spec: &MlpSpec, output_gain: f64| {
            let vs = nn::VarStore::new(Device::Cpu);
            let net = TchMlp::orthogonal(&vs.root(), spec, sqrt2, output_gain);
            stores.push(vs);
            net
        };
        let (q1, q2) = (mlp(&q_spec, sqrt2), mlp(&q_spec, sqrt2));
        let (q1_target, q2_target) = (mlp(&q_spec, sqrt2), mlp(&q_spec, sqrt2));
        let v = mlp(&v_spec, sqrt2);
        let actor = mlp(&actor_spec, 1.0);
        let log_std =
            Tensor::zeros([act_dim as i64], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        no_grad(|| {
            for (t, s) in q1_target
                .params()
                .iter_mut()
                .chain(q2_target.params().iter_mut())
                .zip(q1.params().iter().chain(q2.params().iter()))
            {
                t.copy_(s);
            }
        });
        Nets {
            q1,
            q2,
            q1_target,
            q2_target,
            v,
            actor,
            log_std,
            actor_spec,
            _stores: stores,
        }
    }

    fn sa(obs: &Tensor, actions: &Tensor) -> Tensor {
        Tensor::cat(&[obs, actions], 1)
    }

    /// (Q1, Q2)(s, a), each [B].
    pub fn q(&self, obs: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
        let sa = Self::sa(obs, actions);
        (
            self.q1.forward(&sa).squeeze_dim(1),
            self.q2.forward(&sa).squeeze_dim(1),
        )
    }

    /// min(Q1_t, Q2_t)(s, a), [B], without gradient.
    pub fn target_q(&self, obs: &Tensor, actions: &Tensor) -> Tensor {
        no_grad(|| {
            let sa = Self::sa(obs, actions);
            self.q1_target
                .forward(&sa)
                .minimum(&self.q2_target.forward(&sa))
                .squeeze_dim(1)
        })
    }

    pub fn value(&self, obs: &Tensor) -> Tensor {
        self.v.forward(obs).squeeze_dim(1)
    }

    /// log π(a|s), [B].
    pub fn log_prob(&self, obs: &Tensor, actions: &Tensor) -> Tensor {
        gaussian_log_prob(&self.actor.forward(obs), &self.log_std, actions)
    }

    pub fn critic_params(&self) -> Vec<Tensor> {
        let mut p = self.q1.params();
        p.extend(self.q2.params());
        p
    }

    pub fn actor_params(&self) -> Vec<Tensor> {
        let mut p = self.actor.params();
        p.push(self.log_std.shallow_clone());
        p
    }

    pub fn update_targets(&mut self, tau: f64) {
        no_grad(|| {
            for (mut t, s) in self
                .q1_target
                .params()
                .into_iter()
                .chain(self.q2_target.params())
                .zip(self.q1.params().into_iter().chain(self.q2.params()))
            {
                let _ = t.lerp_(&s, tau);
            }
        });
    }

    /// The deterministic policy (the actor's mean net) as a flat vector, the shared layout.
    pub fn write_policy(&self, out: &mut [f32]) {
        write_flat(&self.actor.params(), out).expect("the actor's size");
    }

    pub fn num_policy_params(&self) -> usize {
        self.actor_spec.num_params()
    }
}

/// Scalars of one update, for the progress log.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct IqlStats {
    pub value_loss: f64,
    pub actor_loss: f64,
    pub critic_loss: f64,
    pub q_mean: f64,
    pub adv_mean: f64,
}

/// The three optimisers of an IQL-family learner (IQL, IPL): value, actor, critics.
pub struct Optimizers {
    pub v: Adam,
    pub actor: Adam,
    pub q: Adam,
}

impl Optimizers {
    pub fn new(nets: &Nets, lr: f64) -> Self {
        Optimizers {
            v: Adam::new(nets.v.params(), lr),
            actor: Adam::new(nets.actor_params(), lr),
            q: Adam::new(nets.critic_params(), lr),
        }
    }

    /// The networks' tensors and then the optimisers' moments, named: all a checkpoint needs besides
    /// [`Optimizers::steps`] to continue exactly.
    pub fn state_tensors(&self, nets: &Nets) -> Vec<(String, Tensor)> {
        let mut out = vec![];
        push_named(&mut out, "q1", nets.q1.params());
        push_named(&mut out, "q2", nets.q2.params());
        push_named(&mut out, "q1_target", nets.q1_target.params());
        push_named(&mut out, "q2_target", nets.q2_target.params());
        push_named(&mut out, "v", nets.v.params());
        push_named(&mut out, "actor", nets.actor.params());
        push_named(&mut out, "log_std", vec![nets.log_std.shallow_clone()]);
        push_named(&mut out, "v_opt", self.v.state());
        push_named(&mut out, "actor_opt", self.actor.state());
        push_named(&mut out, "q_opt", self.q.state());
        out
    }

    /// Step counters (value, actor, critics), for Adam's bias correction after a resume.
    pub fn steps(&self) -> [i64; 3] {
        [self.v.step, self.actor.step, self.q.step]
    }

    pub fn set_steps(&mut self, [v, actor, q]: [i64; 3]) {
        (self.v.step, self.actor.step, self.q.step) = (v, actor, q);
    }
}

pub struct Iql {
    pub cfg: IqlConfig,
    pub nets: Nets,
    pub opt: Optimizers,
    /// Gradient steps taken (the actor's cosine schedule); a resumed run sets it.
    pub step: usize,
}

impl Iql {
    pub fn new(cfg: IqlConfig, obs_dim: usize, act_dim: usize) -> Self {
        let nets = Nets::new(&cfg.hidden, obs_dim, act_dim);
        Iql {
            opt: Optimizers::new(&nets, cfg.lr),
            nets,
            cfg,
            step: 0,
        }
    }

    pub fn update(&mut self, b: &Batch) -> IqlStats {
        let c = &self.cfg;
        let n = &self.nets;
        // 1. Value: expectile of the target critics' minimum.
        let target_q = n.target_q(&b.obs, &b.actions);
        let value_loss = expectile_loss(&(&target_q - n.value(&b.obs)), c.expectile);
        self.opt.v.zero_grad();
        value_loss.backward();
        self.opt.v.step();

        // 2. Actor: advantage-weighted regression with the new V.
        let adv = no_grad(|| &target_q - n.value(&b.obs));
        let w = awr_weights(&adv, c.temperature);
        let actor_loss = -(w * n.log_prob(&b.obs, &b.actions)).mean(Kind::Float);
        // Cosine decay of the actor's rate to 0 over the run.
        let progress = (self.step as f64 / c.steps.max(1) as f64).min(1.0);
        self.opt.actor.lr = c.lr * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.opt.actor.zero_grad();
        actor_loss.backward();
        self.opt.actor.step();

        // 3. Critics towards r + γ · mask · V(s').
        let y = no_grad(|| &b.rewards + n.value(&b.next_obs) * &b.masks * c.gamma);
        let (q1, q2) = n.q(&b.obs, &b.actions);
        let critic_loss = ((&q1 - &y).square() + (&q2 - &y).square()).mean(Kind::Float);
        self.opt.q.zero_grad();
        critic_loss.backward();
        self.opt.q.step();

        // 4. Targets.
        self.nets.update_targets(c.tau);
        self.step += 1;
        IqlStats {
            value_loss: value_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            critic_loss: critic_loss.double_value(&[]),
            q_mean: target_q.mean(Kind::Float).double_value(&[]),
            adv_mean: adv.mean(Kind::Float).double_value(&[]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expectile_and_awr_match_hand_computation() {
        let _rng = crate::torch_rng_lock();
        let u = Tensor::from_slice(&[2.0f32, -1.0, 0.5, -3.0]);
        // τ = 0.7: (0.7·4 + 0.3·1 + 0.7·0.25 + 0.3·9) / 4 = (2.8 + 0.3 + 0.175 + 2.7) / 4 = 1.49375.
        let l = expectile_loss(&u, 0.7).double_value(&[]);
        assert!((l - 1.49375).abs() < 1e-6, "{l}");
        // exp(3 · [0, 1, 2]) clipped at 100: [1, e³ = 20.0855, 100].
        let w: Vec<f32> =
            Vec::try_from(awr_weights(&Tensor::from_slice(&[0.0f32, 1.0, 2.0]), 3.0)).unwrap();
        assert!((w[0] - 1.0).abs() < 1e-6 && (w[1] - 20.085_537).abs() < 1e-3 && w[2] == 100.0);
    }

    #[test]
    fn the_reward_scale_spans_episode_returns() {
        // Episodes: [1, 2] (terminal), [3] (timeout), [4, 4] (array end): returns 3, 3, 8.
        let r = [1.0, 2.0, 3.0, 4.0, 4.0];
        let term = [false, true, false, false, false];
        let tout = [false, false, true, false, false];
        assert!((locomotion_reward_scale(&r, &term, &tout) - 200.0).abs() < 1e-9);
    }

    #[test]
    fn iql_fits_the_value_of_a_one_step_problem() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        // Every transition terminates with reward r = a₀ (a ∈ {-0.5, 0.5}): Q(s, a) = a₀, V between the
        // two (the 0.7-expectile leans to the better action), and the actor's mean moves to +0.5.
        let n = 512usize;
        let obs = Tensor::zeros([n as i64, 2], (Kind::Float, Device::Cpu));
        let a0: Vec<f32> = (0..n)
            .map(|i| if i % 2 == 0 { 0.5 } else { -0.5 })
            .collect();
        let actions = Tensor::from_slice(&a0).view([n as i64, 1]);
        let t = Transitions {
            obs: obs.shallow_clone(),
            actions: actions.shallow_clone(),
            rewards: Tensor::from_slice(&a0),
            next_obs: obs,
            masks: Tensor::zeros([n as i64], (Kind::Float, Device::Cpu)),
            len: n,
        };
        let cfg = IqlConfig {
            hidden: vec![32, 32],
            lr: 3e-3,
            steps: 1500,
            tau: 0.05,
            ..IqlConfig::default()
        };
        let mut iql = Iql::new(cfg, 2, 1);
        for _ in 0..1500 {
            iql.update(&t.sample(128));
        }
        let s = Tensor::zeros([1, 2], (Kind::Float, Device::Cpu));
        let (q_hi, _) = iql.nets.q(&s, &Tensor::from_slice(&[0.5f32]).view([1, 1]));
        let (q_lo, _) = iql.nets.q(&s, &Tensor::from_slice(&[-0.5f32]).view([1, 1]));
        let v = iql.nets.value(&s).double_value(&[0]);
        let (q_hi, q_lo) = (q_hi.double_value(&[0]), q_lo.double_value(&[0]));
        assert!(
            (q_hi - 0.5).abs() < 0.05 && (q_lo + 0.5).abs() < 0.05,
            "{q_hi} {q_lo}"
        );
        assert!(
            v > 0.0 && v < 0.5,
            "the 0.7-expectile of {{-0.5, 0.5}} is 0.2: {v}"
        );
        let mean = iql.nets.actor.forward(&s).double_value(&[0, 0]);
        assert!(mean > 0.3, "the actor prefers the better action: {mean}");
    }
}
