//! IQL (Kostrikov, Nair & Levine, 2022), offline, with the authors' locomotion recipe (docs/methods.md):
//! the RM+IQL baseline (every transition relabelled with û) and the Oracle (true rewards). Its networks
//! and its value and actor steps also serve IPL (`ipl.rs`), which changes only the critic's loss.
//!
//! Per gradient step, in this order:
//! 1. V: expectile regression `|τ − 1(u < 0)| u²`, u = min(Q1_t, Q2_t)(s, a) − V(s);
//! 2. actor (AWR): `−mean(min(exp(β (min Q_t(s, a) − V(s))), 100) · log π(a|s))` with the new V;
//! 3. critics: `(Q_i − (r + γ · mask · V(s')))²`;
//! 4. targets: Polyak, τ = 0.005.
//!
//! Networks: 2 × 256 ReLU, orthogonal weights (gain √2; the actor's mean layer 1) and zero biases as in
//! the authors' code; the actor is a Gaussian with mean = tanh(linear) and a state-independent log-std
//! clipped to [−5, 2]; its deterministic action (the mean) is what evaluation plays. The actor's learning
//! rate decays to 0 on a cosine over the run.
//!
//! The networks train natively ([`crate::nn`]), every loss's gradient written out here; `iql_tch.rs` is
//! the same algorithm in libtorch's autograd, the reference the tests compare against.

use anyhow::{Result, bail};
use prc_common::data::D4rlDataset;
use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::policy::{LOG_STD_MAX, LOG_STD_MIN};
use rand::Rng;
use serde::Serialize;

use crate::algo::sac::{StateSlot, push_slots};
use crate::nn::init::orthogonal;
use crate::nn::{FlatAdam, FlushSubnormals, InitRng, Mlp, ParamGrads, Tape};
use prc_common::density::gaussian_log_density;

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
    /// Gradient steps over which the actor's rate decays to 0 on a cosine: the IQL authors' fixed
    /// 1e6 (`train_offline.py`: `max_steps`), whatever the run's length; CORL spans the run instead,
    /// which anneals a 20k-step run's actor to a standstill.
    pub schedule_steps: usize,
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
            schedule_steps: 1_000_000,
        }
    }
}

/// Offline transitions (s, a, r, s', mask = 1 − terminal), row-major.
pub struct Transitions {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub len: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub masks: Vec<f32>,
}

/// A minibatch of [`Transitions`], in buffers refilled in place.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub len: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub masks: Vec<f32>,
}

impl Batch {
    pub fn new(len: usize, obs_dim: usize, act_dim: usize) -> Batch {
        Batch {
            len,
            obs: vec![0.0; len * obs_dim],
            actions: vec![0.0; len * act_dim],
            rewards: vec![0.0; len],
            next_obs: vec![0.0; len * obs_dim],
            masks: vec![0.0; len],
        }
    }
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
        let mut t = Transitions {
            obs_dim: o,
            act_dim: a,
            len: n,
            obs: Vec::with_capacity(n * o),
            actions: Vec::with_capacity(n * a),
            rewards: Vec::with_capacity(n),
            next_obs: Vec::with_capacity(n * o),
            masks: Vec::with_capacity(n),
        };
        const CLIP: f64 = 1.0 - 1e-5;
        for &i in &keep {
            t.obs.extend(d.observation(i).iter().map(|&x| x as f32));
            match &d.next_observations {
                Some(no) => t
                    .next_obs
                    .extend(no[i * o..(i + 1) * o].iter().map(|&x| x as f32)),
                // A terminal last row has no successor row; its value is masked out anyway.
                None if i + 1 < d.len => t
                    .next_obs
                    .extend(d.observation(i + 1).iter().map(|&x| x as f32)),
                None => t
                    .next_obs
                    .extend(d.observation(i).iter().map(|&x| x as f32)),
            }
            t.actions
                .extend(d.action(i).iter().map(|&x| x.clamp(-CLIP, CLIP) as f32));
            t.rewards.push(rewards[i] as f32);
            t.masks.push(if d.terminals[i] { 0f32 } else { 1.0 });
        }
        if t.obs
            .iter()
            .chain(&t.next_obs)
            .chain(&t.actions)
            .chain(&t.rewards)
            .any(|v| !v.is_finite())
        {
            bail!("the transitions hold NaN or infinite values");
        }
        Ok(t)
    }

    /// Fills `out` (its `len` rows) with transitions drawn uniformly with replacement.
    pub fn sample_into(&self, rng: &mut impl Rng, out: &mut Batch) {
        let (o, a) = (self.obs_dim, self.act_dim);
        for k in 0..out.len {
            let i = rng.random_range(0..self.len);
            out.obs[k * o..(k + 1) * o].copy_from_slice(&self.obs[i * o..(i + 1) * o]);
            out.actions[k * a..(k + 1) * a].copy_from_slice(&self.actions[i * a..(i + 1) * a]);
            out.rewards[k] = self.rewards[i];
            out.next_obs[k * o..(k + 1) * o].copy_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            out.masks[k] = self.masks[i];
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

/// The expectile loss's weight |τ − 1(u < 0)| of a residual u.
pub fn expectile_weight(u: f32, tau: f32) -> f32 {
    if u < 0.0 {
        (tau - 1.0).abs()
    } else {
        tau.abs()
    }
}

/// AWR weight min(exp(β · adv), 100).
pub fn awr_weight(adv: f32, beta: f32) -> f32 {
    prc_common::math::exp(beta * adv).min(100.0)
}

/// The networks IQL and IPL share (twin critics with Polyak targets, a value net, the Gaussian actor),
/// with their optimisers and the buffers of a step.
pub struct Nets {
    pub q1: Mlp,
    pub q2: Mlp,
    q1_target: Mlp,
    q2_target: Mlp,
    pub v: Mlp,
    pub actor: Mlp,
    pub log_std: Vec<f32>,
    log_std_clamped: Vec<f32>,
    log_std_grad: Vec<f32>,
    pub actor_spec: MlpSpec,
    pub opt: Optimizers,
    pub obs_dim: usize,
    pub act_dim: usize,
    ws: Workspace,
}

/// The optimisers of an IQL-family learner: value, actor (with its log-std), critics.
pub struct Optimizers {
    v: FlatAdam,
    actor: FlatAdam,
    log_std: FlatAdam,
    q1: FlatAdam,
    q2: FlatAdam,
}

impl Optimizers {
    /// Step counters (value, actor, critics), for Adam's bias correction after a resume.
    pub fn steps(&self) -> [i64; 3] {
        [self.v.step, self.actor.step, self.q1.step]
    }

    pub fn set_steps(&mut self, [v, actor, q]: [i64; 3]) {
        self.v.step = v;
        self.actor.step = actor;
        self.log_std.step = actor;
        self.q1.step = q;
        self.q2.step = q;
    }
}

/// The buffers of one step, for up to `rows` rows.
struct Workspace {
    q1: Tape,
    q2: Tape,
    q1_target: Tape,
    q2_target: Tape,
    v: Tape,
    actor: Tape,
    sa: Vec<f32>,
    target_q: Vec<f32>,
    grad: Vec<f32>,
    grad2: Vec<f32>,
    grad_actor: Vec<f32>,
    adv: Vec<f32>,
}

impl Nets {
    /// Orthogonal weights and zero biases (the authors' initialisation), drawn from `init`; buffers for
    /// steps of up to `rows` rows.
    pub fn new(
        hidden: &[usize],
        obs_dim: usize,
        act_dim: usize,
        lr: f64,
        rows: usize,
        init: &mut InitRng,
    ) -> Self {
        let q_spec = MlpSpec::new(obs_dim + act_dim, hidden, 1, Hidden::Relu, Output::Linear);
        let v_spec = MlpSpec::new(obs_dim, hidden, 1, Hidden::Relu, Output::Linear);
        let actor_spec = MlpSpec::new(obs_dim, hidden, act_dim, Hidden::Relu, Output::Tanh);
        let sqrt2 = std::f64::consts::SQRT_2;
        let q1 = orthogonal(&q_spec, init, sqrt2, sqrt2);
        let q2 = orthogonal(&q_spec, init, sqrt2, sqrt2);
        let (mut q1_target, mut q2_target) = (Mlp::new(&q_spec), Mlp::new(&q_spec));
        q1_target.load_flat(q1.params());
        q2_target.load_flat(q2.params());
        let v = orthogonal(&v_spec, init, sqrt2, sqrt2);
        let actor = orthogonal(&actor_spec, init, sqrt2, 1.0);
        let ws = Workspace {
            q1: q1.tape(rows),
            q2: q2.tape(rows),
            q1_target: q1.tape(rows),
            q2_target: q2.tape(rows),
            v: v.tape(rows),
            actor: actor.tape(rows),
            sa: vec![0.0; rows * (obs_dim + act_dim)],
            target_q: vec![0.0; rows],
            grad: vec![0.0; rows],
            grad2: vec![0.0; rows],
            grad_actor: vec![0.0; rows * act_dim],
            adv: vec![0.0; rows],
        };
        Nets {
            opt: Optimizers {
                v: FlatAdam::new(v.num_params(), lr),
                actor: FlatAdam::new(actor.num_params(), lr),
                log_std: FlatAdam::new(act_dim, lr),
                q1: FlatAdam::new(q1.num_params(), lr),
                q2: FlatAdam::new(q2.num_params(), lr),
            },
            q1,
            q2,
            q1_target,
            q2_target,
            v,
            actor,
            log_std: vec![0.0; act_dim],
            log_std_clamped: vec![0.0; act_dim],
            log_std_grad: vec![0.0; act_dim],
            actor_spec,
            obs_dim,
            act_dim,
            ws,
        }
    }

    /// Fills the critics' input [s, a] of `n` rows and min(Q1_t, Q2_t)(s, a) into the target buffer.
    pub fn target_q(&mut self, obs: &[f32], actions: &[f32], n: usize) {
        let ws = &mut self.ws;
        concat_rows(
            obs,
            actions,
            self.obs_dim,
            self.act_dim,
            &mut ws.sa[..n * (self.obs_dim + self.act_dim)],
        );
        let sa = &ws.sa[..n * (self.obs_dim + self.act_dim)];
        let q1 = self.q1_target.forward(sa, n, &mut ws.q1_target);
        let q2 = self.q2_target.forward(sa, n, &mut ws.q2_target);
        for i in 0..n {
            ws.target_q[i] = q1[i].min(q2[i]);
        }
    }

    /// The value step: Σ_i coef_i · |τ − 1(u_i < 0)| u_i², u = target − V(s), on the targets of
    /// [`Nets::target_q`]; returns the loss.
    pub fn value_step(
        &mut self,
        obs: &[f32],
        n: usize,
        coef: impl Fn(usize) -> f32,
        tau: f32,
    ) -> f64 {
        let ws = &mut self.ws;
        let v = self.v.forward(obs, n, &mut ws.v);
        let mut loss = 0.0f64;
        for (i, (&vi, g)) in v.iter().zip(&mut ws.grad[..n]).enumerate() {
            let u = ws.target_q[i] - vi;
            let w = expectile_weight(u, tau) * coef(i);
            loss += (w * u * u) as f64;
            *g = -2.0 * w * u;
        }
        self.v
            .backward(obs, &mut ws.v, &ws.grad[..n], ParamGrads::Overwrite, None);
        let opt = &mut self.opt.v;
        self.v.update_params(|p, g| opt.apply(p, g));
        loss
    }

    /// V(x) of `n` rows into `out`.
    pub fn values(&mut self, x: &[f32], n: usize, out: &mut [f32]) {
        out[..n].copy_from_slice(self.v.forward(x, n, &mut self.ws.v));
    }

    /// The advantages target − V(s) (with the current V) into the advantage buffer; returns their sum.
    pub fn advantages(&mut self, obs: &[f32], n: usize) -> f64 {
        let v = self.v.forward(obs, n, &mut self.ws.v);
        let mut sum = 0.0f64;
        for ((adv, &t), &vi) in self.ws.adv.iter_mut().zip(&self.ws.target_q).zip(v) {
            *adv = t - vi;
            sum += *adv as f64;
        }
        sum
    }

    /// V(s) as the last [`Nets::advantages`] computed it (until the next V forward pass).
    pub fn advantage_values(&self) -> &[f32] {
        self.ws.v.output()
    }

    /// The AWR actor step: −Σ_i coef_i · min(exp(β adv_i), 100) · log π(a_i|s_i), on the advantages of
    /// [`Nets::advantages`], at learning rate `lr`; returns the loss.
    pub fn actor_step(
        &mut self,
        obs: &[f32],
        actions: &[f32],
        n: usize,
        beta: f32,
        coef: impl Fn(usize) -> f32,
        lr: f64,
    ) -> f64 {
        let a = self.act_dim;
        let ws = &mut self.ws;
        let mean = self.actor.forward(obs, n, &mut ws.actor);
        for (c, l) in self.log_std_clamped.iter_mut().zip(&self.log_std) {
            *c = l.clamp(LOG_STD_MIN, LOG_STD_MAX);
        }
        let log_std = &self.log_std_clamped;
        self.log_std_grad.fill(0.0);
        let mut loss = 0.0f64;
        for i in 0..n {
            let w = awr_weight(ws.adv[i], beta) * coef(i);
            let mut lp = 0.0f32;
            for d in 0..a {
                let std = prc_common::math::exp(log_std[d]);
                let z = (actions[i * a + d] - mean[i * a + d]) / std;
                lp += gaussian_log_density(z, log_std[d]);
                // d(−w lp)/d mean = −w z/σ; d/d log_std = −w (z² − 1).
                ws.grad_actor[i * a + d] = -w * z / std;
                self.log_std_grad[d] += -w * (z * z - 1.0);
            }
            loss -= (w * lp) as f64;
        }
        for (g, &raw) in self.log_std_grad.iter_mut().zip(&self.log_std) {
            if !(LOG_STD_MIN..=LOG_STD_MAX).contains(&raw) {
                *g = 0.0;
            }
        }
        self.actor.backward(
            obs,
            &mut ws.actor,
            &ws.grad_actor[..n * a],
            ParamGrads::Overwrite,
            None,
        );
        let (opt, opt_ls) = (&mut self.opt.actor, &mut self.opt.log_std);
        opt.lr = lr;
        opt_ls.lr = lr;
        self.actor.update_params(|p, g| opt.apply(p, g));
        opt_ls.apply(&mut self.log_std, &self.log_std_grad);
        loss
    }

    /// Q1 and Q2 of the [s, a] rows left by [`Nets::target_q`], into the two gradient buffers (for the
    /// caller to turn into dL/dQ and pass to [`Nets::critic_backward`]).
    pub fn critics(&mut self, n: usize) -> (&mut [f32], &mut [f32]) {
        let sa = &self.ws.sa[..n * (self.obs_dim + self.act_dim)];
        let q1 = self.q1.forward(sa, n, &mut self.ws.q1);
        self.ws.grad[..n].copy_from_slice(q1);
        let q2 = self.q2.forward(sa, n, &mut self.ws.q2);
        self.ws.grad2[..n].copy_from_slice(q2);
        (&mut self.ws.grad[..n], &mut self.ws.grad2[..n])
    }

    /// The critics' step with dL/dQ1 and dL/dQ2 left in the two buffers of [`Nets::critics`].
    pub fn critic_backward(&mut self, n: usize) {
        let sa = &self.ws.sa[..n * (self.obs_dim + self.act_dim)];
        for (net, tape, grad, opt) in [
            (
                &mut self.q1,
                &mut self.ws.q1,
                &self.ws.grad,
                &mut self.opt.q1,
            ),
            (
                &mut self.q2,
                &mut self.ws.q2,
                &self.ws.grad2,
                &mut self.opt.q2,
            ),
        ] {
            net.backward(sa, tape, &grad[..n], ParamGrads::Overwrite, None);
            net.update_params(|p, g| opt.apply(p, g));
        }
    }

    pub fn update_targets(&mut self, tau: f32) {
        self.q1_target.polyak_from(&self.q1, tau);
        self.q2_target.polyak_from(&self.q2, tau);
    }

    /// The deterministic policy (the actor's mean net) as a flat vector, the shared layout.
    pub fn write_policy(&self, out: &mut [f32]) {
        out.copy_from_slice(self.actor.params());
    }

    pub fn num_policy_params(&self) -> usize {
        self.actor_spec.num_params()
    }

    /// The networks' tensors and then the optimisers' moments, named as the libtorch learners named them:
    /// all a checkpoint needs besides [`Optimizers::steps`] to continue exactly. Call
    /// [`Nets::state_restored`] after writing them.
    pub fn state_slots(&mut self) -> Vec<StateSlot<'_>> {
        let Nets {
            q1,
            q2,
            q1_target,
            q2_target,
            v,
            actor,
            log_std,
            opt,
            act_dim,
            ..
        } = self;
        let a = *act_dim;
        let Optimizers {
            v: v_opt,
            actor: a_opt,
            log_std: l_opt,
            q1: q1_opt,
            q2: q2_opt,
        } = opt;
        let (vm, vv) = (v.split_tensors(&mut v_opt.m), v.split_tensors(&mut v_opt.v));
        let (am, av) = (
            actor.split_tensors(&mut a_opt.m),
            actor.split_tensors(&mut a_opt.v),
        );
        let (q1m, q1v) = (
            q1.split_tensors(&mut q1_opt.m),
            q1.split_tensors(&mut q1_opt.v),
        );
        let (q2m, q2v) = (
            q2.split_tensors(&mut q2_opt.m),
            q2.split_tensors(&mut q2_opt.v),
        );
        let mut out = vec![];
        push_slots(&mut out, "q1", q1.param_tensors_mut());
        push_slots(&mut out, "q2", q2.param_tensors_mut());
        push_slots(&mut out, "q1_target", q1_target.param_tensors_mut());
        push_slots(&mut out, "q2_target", q2_target.param_tensors_mut());
        push_slots(&mut out, "v", v.param_tensors_mut());
        push_slots(&mut out, "actor", actor.param_tensors_mut());
        push_slots(&mut out, "log_std", [(vec![a], log_std.as_mut_slice())]);
        push_slots(&mut out, "v_opt", vm.into_iter().chain(vv));
        let (lm, lv) = (
            (vec![a], l_opt.m.as_mut_slice()),
            (vec![a], l_opt.v.as_mut_slice()),
        );
        push_slots(
            &mut out,
            "actor_opt",
            am.into_iter().chain([lm]).chain(av).chain([lv]),
        );
        push_slots(
            &mut out,
            "q_opt",
            q1m.into_iter().chain(q2m).chain(q1v).chain(q2v),
        );
        out
    }

    pub fn state_restored(&mut self) {
        for net in [
            &mut self.q1,
            &mut self.q2,
            &mut self.q1_target,
            &mut self.q2_target,
            &mut self.v,
            &mut self.actor,
        ] {
            net.sync();
        }
    }
}

/// `out` rows = [left row, right row].
pub fn concat_rows(left: &[f32], right: &[f32], l: usize, r: usize, out: &mut [f32]) {
    for ((row, a), b) in out
        .chunks_exact_mut(l + r)
        .zip(left.chunks_exact(l))
        .zip(right.chunks_exact(r))
    {
        row[..l].copy_from_slice(a);
        row[l..].copy_from_slice(b);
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

pub struct Iql {
    pub cfg: IqlConfig,
    pub nets: Nets,
    /// Gradient steps taken (the actor's cosine schedule); a resumed run sets it.
    pub step: usize,
    batch: Batch,
    next_values: Vec<f32>,
}

impl Iql {
    pub fn new(cfg: IqlConfig, obs_dim: usize, act_dim: usize, init: &mut InitRng) -> Self {
        let b = cfg.batch_size;
        Iql {
            nets: Nets::new(&cfg.hidden, obs_dim, act_dim, cfg.lr, b, init),
            batch: Batch::new(b, obs_dim, act_dim),
            next_values: vec![0.0; b],
            cfg,
            step: 0,
        }
    }

    /// One gradient step on a minibatch drawn from `data` with `rng`.
    pub fn step(&mut self, data: &Transitions, rng: &mut impl Rng) -> IqlStats {
        let mut batch = std::mem::take(&mut self.batch);
        data.sample_into(rng, &mut batch);
        let stats = self.update(&batch);
        self.batch = batch;
        stats
    }

    pub fn update(&mut self, b: &Batch) -> IqlStats {
        let _flush = FlushSubnormals::on();
        let c = &self.cfg;
        let n = b.len;
        let inv_n = 1.0 / n as f32;
        let nets = &mut self.nets;
        // 1. Value: expectile of the target critics' minimum.
        nets.target_q(&b.obs, &b.actions, n);
        let q_mean = nets.ws.target_q[..n].iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let value_loss = nets.value_step(&b.obs, n, |_| inv_n, c.expectile as f32);

        // 2. Actor: advantage-weighted regression with the new V, its rate on a cosine to 0.
        let adv_mean = nets.advantages(&b.obs, n) / n as f64;
        let progress = (self.step as f64 / c.schedule_steps.max(1) as f64).min(1.0);
        let lr = c.lr * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        let actor_loss =
            nets.actor_step(&b.obs, &b.actions, n, c.temperature as f32, |_| inv_n, lr);

        // 3. Critics towards r + γ · mask · V(s').
        nets.values(&b.next_obs, n, &mut self.next_values);
        let gamma = c.gamma as f32;
        let (g1, g2) = nets.critics(n);
        let mut critic_loss = 0.0f64;
        for i in 0..n {
            let y = b.rewards[i] + self.next_values[i] * b.masks[i] * gamma;
            let (d1, d2) = (g1[i] - y, g2[i] - y);
            critic_loss += (d1 * d1 + d2 * d2) as f64;
            g1[i] = 2.0 * d1 * inv_n;
            g2[i] = 2.0 * d2 * inv_n;
        }
        nets.critic_backward(n);

        // 4. Targets.
        nets.update_targets(c.tau as f32);
        self.step += 1;
        IqlStats {
            value_loss,
            actor_loss,
            critic_loss: critic_loss / n as f64,
            q_mean,
            adv_mean,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    #[cfg(feature = "reference")]
    use tch::{Device, Kind, Tensor};

    #[test]
    fn expectile_and_awr_weights_match_hand_computation() {
        // τ = 0.7: residuals 2, −1, 0.5, −3 → weights 0.7, 0.3, 0.7, 0.3; loss (2.8 + 0.3 + 0.175 + 2.7)/4.
        let u = [2.0f32, -1.0, 0.5, -3.0];
        let loss: f32 = u
            .iter()
            .map(|&x| expectile_weight(x, 0.7) * x * x)
            .sum::<f32>()
            / 4.0;
        assert!((loss - 1.49375).abs() < 1e-6, "{loss}");
        // exp(3 · [0, 1, 2]) clipped at 100: [1, e³ = 20.0855, 100].
        let w: Vec<f32> = [0.0f32, 1.0, 2.0]
            .iter()
            .map(|&a| awr_weight(a, 3.0))
            .collect();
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

    #[cfg(feature = "reference")]
    pub(crate) fn random_batch(n: usize, o: usize, a: usize, seed: u64) -> Batch {
        use rand::SeedableRng;
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(seed);
        let mut b = Batch::new(n, o, a);
        for x in b.obs.iter_mut().chain(b.next_obs.iter_mut()) {
            *x = rng.random_range(-1.0..1.0);
        }
        for x in b.actions.iter_mut() {
            *x = rng.random_range(-0.99..0.99);
        }
        for x in b.rewards.iter_mut() {
            *x = rng.random_range(-1.0..2.0);
        }
        for x in b.masks.iter_mut() {
            *x = (rng.random::<f32>() > 0.1) as u8 as f32;
        }
        b
    }

    #[cfg(feature = "reference")]
    pub(crate) fn tensor_batch(
        b: &Batch,
        o: usize,
        a: usize,
    ) -> crate::algo::reference::iql::Batch {
        let n = b.len as i64;
        crate::algo::reference::iql::Batch {
            obs: Tensor::from_slice(&b.obs).view([n, o as i64]),
            actions: Tensor::from_slice(&b.actions).view([n, a as i64]),
            rewards: Tensor::from_slice(&b.rewards),
            next_obs: Tensor::from_slice(&b.next_obs).view([n, o as i64]),
            masks: Tensor::from_slice(&b.masks),
        }
    }

    #[cfg(feature = "reference")]
    /// Copies the reference's state into the native networks.
    pub(crate) fn synchronise(nets: &mut Nets, theirs: Vec<(String, Tensor)>) {
        for (name, _, slot) in nets.state_slots() {
            let (_, t) = theirs.iter().find(|(n, _)| *n == name).expect("same names");
            slot.copy_from_slice(&Vec::<f32>::try_from(t.detach().flatten(0, -1)).unwrap());
        }
        nets.state_restored();
    }

    #[cfg(feature = "reference")]
    /// The greatest ‖x − y‖ / ‖y‖ over the networks (parameters) of the two states.
    pub(crate) fn gap(nets: &mut Nets, theirs: Vec<(String, Tensor)>) -> (f64, String) {
        let mut sums: Vec<(String, f64, f64)> = vec![];
        for (name, _, ours) in nets.state_slots() {
            if name.contains("_opt") {
                continue;
            }
            let (_, t) = theirs.iter().find(|(n, _)| *n == name).unwrap();
            let t: Vec<f32> = Vec::try_from(t.detach().flatten(0, -1)).unwrap();
            let net = name.split('.').next().unwrap().to_string();
            let (sq, diff) = ours.iter().zip(&t).fold((0.0, 0.0), |(sq, d), (&x, &y)| {
                (sq + (y as f64).powi(2), d + (x as f64 - y as f64).powi(2))
            });
            match sums.iter_mut().find(|(n, _, _)| *n == net) {
                Some(e) => {
                    e.1 += sq;
                    e.2 += diff;
                }
                None => sums.push((net, sq, diff)),
            }
        }
        sums.into_iter()
            .map(|(net, sq, diff)| ((diff / sq.max(1e-30)).sqrt(), net))
            .fold((0.0, String::new()), |a, b| if b.0 > a.0 { b } else { a })
    }

    #[cfg(feature = "reference")]
    /// 30 steps of the native IQL and of the libtorch reference, each from the same state and batch:
    /// every network's parameters within 1e-5 (relative, as a vector), the losses within 1e-5.
    #[test]
    fn each_native_step_matches_the_libtorch_reference() {
        let _rng = crate::torch_rng_lock();
        let (o, a, n) = (11, 3, 64);
        let cfg = IqlConfig {
            hidden: vec![64, 64],
            batch_size: n,
            schedule_steps: 100,
            ..IqlConfig::default()
        };
        tch::manual_seed(5);
        let mut reference = crate::algo::reference::iql::Iql::new(cfg.clone(), o, a);
        let mut native = Iql::new(cfg, o, a, &mut InitRng::new(5));
        for step in 0..30 {
            synchronise(
                &mut native.nets,
                reference.opt.state_tensors(&reference.nets),
            );
            native.step = reference.step;
            let b = random_batch(n, o, a, step);
            let ours = native.update(&b);
            let theirs = reference.update(&tensor_batch(&b, o, a));
            for (x, y, what) in [
                (ours.value_loss, theirs.value_loss, "value loss"),
                (ours.actor_loss, theirs.actor_loss, "actor loss"),
                (ours.critic_loss, theirs.critic_loss, "critic loss"),
                (ours.q_mean, theirs.q_mean, "q mean"),
            ] {
                assert!(
                    (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                    "step {step}: {what} {x} vs {y}"
                );
            }
            let (g, name) = gap(
                &mut native.nets,
                reference.opt.state_tensors(&reference.nets),
            );
            assert!(g <= 1e-5, "step {step}: {name} differs by {g:e}");
        }
        native.update(&random_batch(n, o, a, 99));
        assert!(
            gap(
                &mut native.nets,
                reference.opt.state_tensors(&reference.nets)
            )
            .0 > 1e-4
        );
        let _ = (Kind::Float, Device::Cpu);
    }

    #[test]
    fn iql_fits_the_value_of_a_one_step_problem() {
        let mut init = InitRng::new(0);
        // Every transition terminates with reward r = a₀ (a ∈ {-0.5, 0.5}): Q(s, a) = a₀, V between the
        // two (the 0.7-expectile leans to the better action), and the actor's mean moves to +0.5.
        let n = 512usize;
        let a0: Vec<f32> = (0..n)
            .map(|i| if i % 2 == 0 { 0.5 } else { -0.5 })
            .collect();
        let t = Transitions {
            obs_dim: 2,
            act_dim: 1,
            len: n,
            obs: vec![0.0; 2 * n],
            actions: a0.clone(),
            rewards: a0,
            next_obs: vec![0.0; 2 * n],
            masks: vec![0.0; n],
        };
        let cfg = IqlConfig {
            hidden: vec![32, 32],
            lr: 3e-3,
            schedule_steps: 1500,
            tau: 0.05,
            batch_size: 128,
            ..IqlConfig::default()
        };
        let mut iql = Iql::new(cfg, 2, 1, &mut init);
        use rand::SeedableRng;
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
        for _ in 0..1500 {
            iql.step(&t, &mut rng);
        }
        let nets = &mut iql.nets;
        let mut tape = nets.q1.tape(2);
        let q = nets
            .q1
            .forward(&[0.0, 0.0, 0.5, 0.0, 0.0, -0.5], 2, &mut tape)
            .to_vec();
        let mut v = [0f32];
        nets.values(&[0.0, 0.0], 1, &mut v);
        assert!(
            (q[0] - 0.5).abs() < 0.05 && (q[1] + 0.5).abs() < 0.05,
            "{q:?}"
        );
        assert!(
            v[0] > 0.0 && v[0] < 0.5,
            "the 0.7-expectile of {{-0.5, 0.5}} is 0.2: {}",
            v[0]
        );
        let mut tape = nets.actor.tape(1);
        let mean = nets.actor.forward(&[0.0, 0.0], 1, &mut tape)[0];
        assert!(mean > 0.3, "the actor prefers the better action: {mean}");
    }
}
