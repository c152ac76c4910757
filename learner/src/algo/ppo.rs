//! Proximal Policy Optimization (Schulman et al. 2017), one file: a Gaussian policy with a state-independent
//! log-std, a separate value network, GAE(λ), the clipped surrogate objective, minibatch epochs with
//! advantage normalisation and gradient-norm clipping (the defaults of Stable-Baselines3; sources in
//! docs/methods.md). Rounds are collected by the actors with one policy version; terminations cut the
//! bootstrap, truncations bootstrap from V(s').
//!
//! The networks train natively ([`crate::nn`]), the losses' gradients written out below;
//! `crate::algo::reference::ppo` is the same algorithm in libtorch's autograd, the reference the tests compare against.

use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::wire::RowLayout;
use rand::Rng;
use serde::{Deserialize, Serialize};
#[cfg(feature = "reference")]
use tch::Tensor;

use crate::algo::sac::{StateSlot, push_slots};
use crate::nn::init::linear_default;
use crate::nn::{FlatAdam, FlushSubnormals, InitRng, Mlp, ParamGrads, Tape};
use prc_common::density::{gaussian_entropy, gaussian_log_density};

/// PPO hyperparameters (Stable-Baselines3's defaults for MuJoCo).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    pub lr: f64,
    /// Vector steps each actor collects per round (rows per round = actors × envs × this).
    pub steps_per_env: usize,
    pub epochs: usize,
    pub minibatch_size: usize,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub clip: f64,
    pub entropy_coef: f64,
    pub value_coef: f64,
    pub max_grad_norm: f64,
    pub normalize_advantages: bool,
    /// Hidden layers of policy and value networks (tanh).
    pub hidden: Vec<usize>,
    pub initial_log_std: f64,
    /// Running observation normalisation (CleanRL's and the RL Zoo's for MuJoCo: Stable-Baselines3's
    /// `VecNormalize`, mean and variance over every observation seen, inputs clipped to ±10).
    #[serde(default)]
    pub normalize_observations: bool,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            lr: 3e-4,
            steps_per_env: 2048,
            epochs: 10,
            minibatch_size: 64,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            entropy_coef: 0.0,
            value_coef: 0.5,
            max_grad_norm: 0.5,
            normalize_advantages: true,
            hidden: vec![64, 64],
            initial_log_std: 0.0,
            normalize_observations: true,
        }
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct PpoStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub explained_variance: f64,
}

/// One round of rows from every actor, ordered (actor, vector step, env).
pub struct Rollout {
    pub layout: RowLayout,
    pub actors: usize,
    pub envs: usize,
    pub steps: usize,
    rows: Vec<Vec<f32>>,
    counts: Vec<usize>,
}

impl Rollout {
    pub fn new(layout: RowLayout, actors: usize, envs: usize, steps: usize) -> Self {
        let per_actor = envs * steps * layout.stride();
        Rollout {
            layout,
            actors,
            envs,
            steps,
            rows: vec![vec![0.0; per_actor]; actors],
            counts: vec![0; actors],
        }
    }

    pub fn rows_per_actor(&self) -> usize {
        self.envs * self.steps
    }

    /// Rows in a complete round.
    pub fn len(&self) -> usize {
        self.actors * self.rows_per_actor()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends rows of one actor; returns how many did not fit (never expected).
    pub fn insert(&mut self, actor: usize, data: &[f32], rows: usize) -> usize {
        let stride = self.layout.stride();
        let room = self.rows_per_actor() - self.counts[actor];
        let n = rows.min(room);
        let at = self.counts[actor] * stride;
        self.rows[actor][at..at + n * stride].copy_from_slice(&data[..n * stride]);
        self.counts[actor] += n;
        rows - n
    }

    /// Drops an actor's partial round (its process was replaced: the new one collects the round anew).
    pub fn reset_actor(&mut self, actor: usize) {
        self.counts[actor] = 0;
    }

    pub fn is_complete(&self) -> bool {
        self.counts.iter().all(|&c| c == self.rows_per_actor())
    }

    pub fn clear(&mut self) {
        self.counts.iter_mut().for_each(|c| *c = 0);
    }

    /// No rows of a round yet (between rounds).
    pub fn holds_none(&self) -> bool {
        self.counts.iter().all(|&c| c == 0)
    }

    /// Row `i` of the round (actor-major).
    fn row(&self, i: usize) -> &[f32] {
        let stride = self.layout.stride();
        let per = self.rows_per_actor();
        &self.rows[i / per][(i % per) * stride..(i % per + 1) * stride]
    }

    /// The round as one tensor (the reference learner's input).
    #[cfg(feature = "reference")]
    pub fn tensor(&self) -> Tensor {
        let stride = self.layout.stride() as i64;
        let parts: Vec<Tensor> = self
            .rows
            .iter()
            .map(|r| Tensor::from_slice(r).view([-1, stride]))
            .collect();
        Tensor::cat(&parts, 0)
    }
}

/// Running mean and variance of observations (the parallel update of Chan et al., as
/// Stable-Baselines3's `RunningMeanStd`), in f64.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

/// Normalised inputs are clipped to ±this (Stable-Baselines3's `clip_obs`).
pub const OBS_CLIP: f32 = 10.0;

impl RunningMeanStd {
    pub fn new(dim: usize) -> Self {
        // A tiny prior count, as Stable-Baselines3's epsilon, so the first batch dominates.
        RunningMeanStd {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    /// Folds in `rows` (row-major, `mean.len()` columns).
    pub fn update(&mut self, rows: &[f32]) {
        let d = self.mean.len();
        let n = (rows.len() / d) as f64;
        if n == 0.0 {
            return;
        }
        for j in 0..d {
            let col = rows.iter().skip(j).step_by(d).map(|&x| x as f64);
            let batch_mean = col.clone().sum::<f64>() / n;
            let batch_var = col.map(|x| (x - batch_mean).powi(2)).sum::<f64>() / n;
            let delta = batch_mean - self.mean[j];
            let total = self.count + n;
            let m2 =
                self.var[j] * self.count + batch_var * n + delta * delta * self.count * n / total;
            self.mean[j] += delta * n / total;
            self.var[j] = m2 / total;
        }
        self.count += n;
    }

    /// Per dimension: 1 / sqrt(var + 1e-8).
    pub fn scale(&self) -> impl Iterator<Item = f32> + '_ {
        self.var.iter().map(|v| (1.0 / (v + 1e-8).sqrt()) as f32)
    }

    /// clip((x − mean) · scale, ±10) of every row, in place.
    pub fn normalize(&self, rows: &mut [f32]) {
        let d = self.mean.len();
        for row in rows.chunks_exact_mut(d) {
            for (j, x) in row.iter_mut().enumerate() {
                let k = (1.0 / (self.var[j] + 1e-8).sqrt()) as f32;
                *x = ((*x - self.mean[j] as f32) * k).clamp(-OBS_CLIP, OBS_CLIP);
            }
        }
    }
}

/// A round's columns and what the epochs compute from them, sized once for the round.
struct RoundBuffers {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    actions: Vec<f32>,
    old_log_prob: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    values: Vec<f32>,
    value_tape: Tape,
}

/// One minibatch's gathered rows and gradients.
struct MinibatchBuffers {
    obs: Vec<f32>,
    actions: Vec<f32>,
    old_log_prob: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    grad_mean: Vec<f32>,
    grad_value: Vec<f32>,
    actor_tape: Tape,
    critic_tape: Tape,
}

pub struct Ppo {
    pub cfg: PpoConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub policy_spec: MlpSpec,
    actor: Mlp,
    log_std: Vec<f32>,
    log_std_grad: Vec<f32>,
    critic: Mlp,
    /// One Adam over actor, log-std and critic (three buffers with one step count).
    actor_opt: FlatAdam,
    log_std_opt: FlatAdam,
    critic_opt: FlatAdam,
    round: Option<RoundBuffers>,
    mb: MinibatchBuffers,
    perm: Vec<usize>,
    /// The observation statistics the current policy normalises with (see [`PpoConfig`]).
    pub obs_rms: RunningMeanStd,
    raw_obs: Vec<f32>,
}

impl Ppo {
    /// Networks initialised as PyTorch's `nn.Linear` is by default, drawn from `init`; the policy's
    /// output layer scaled by 0.01 with a zero bias, so that the first policy's mean is near 0.
    pub fn new(cfg: PpoConfig, obs_dim: usize, act_dim: usize, init: &mut InitRng) -> Self {
        let policy_spec = MlpSpec::new(obs_dim, &cfg.hidden, act_dim, Hidden::Tanh, Output::Linear);
        let value_spec = MlpSpec::new(obs_dim, &cfg.hidden, 1, Hidden::Tanh, Output::Linear);
        let actor = linear_default(&policy_spec, init, Some(0.01));
        let critic = linear_default(&value_spec, init, None);
        let mb_size = cfg.minibatch_size;
        let mb = MinibatchBuffers {
            obs: vec![0.0; mb_size * obs_dim],
            actions: vec![0.0; mb_size * act_dim],
            old_log_prob: vec![0.0; mb_size],
            advantages: vec![0.0; mb_size],
            returns: vec![0.0; mb_size],
            grad_mean: vec![0.0; mb_size * act_dim],
            grad_value: vec![0.0; mb_size],
            actor_tape: actor.tape(mb_size),
            critic_tape: critic.tape(mb_size),
        };
        Ppo {
            obs_dim,
            act_dim,
            actor_opt: FlatAdam::new(actor.num_params(), cfg.lr),
            log_std_opt: FlatAdam::new(act_dim, cfg.lr),
            critic_opt: FlatAdam::new(critic.num_params(), cfg.lr),
            log_std: vec![cfg.initial_log_std as f32; act_dim],
            log_std_grad: vec![0.0; act_dim],
            policy_spec,
            actor,
            critic,
            round: None,
            mb,
            perm: vec![],
            obs_rms: RunningMeanStd::new(obs_dim),
            raw_obs: vec![],
            cfg,
        }
    }

    /// Flat policy vector (what [`prc_common::policy::Policy`] loads): network parameters, log_std, and
    /// the observation normalisation (mean, scale, clip; the identity when it is off).
    pub fn num_policy_params(&self) -> usize {
        self.policy_spec.num_params() + self.act_dim + 2 * self.obs_dim + 1
    }

    pub fn write_policy(&self, out: &mut [f32]) {
        let (n, a, o) = (self.actor.num_params(), self.act_dim, self.obs_dim);
        out[..n].copy_from_slice(self.actor.params());
        out[n..n + a].copy_from_slice(&self.log_std);
        if self.cfg.normalize_observations {
            for (d, &m) in out[n + a..n + a + o].iter_mut().zip(&self.obs_rms.mean) {
                *d = m as f32;
            }
            for (d, k) in out[n + a + o..n + a + 2 * o]
                .iter_mut()
                .zip(self.obs_rms.scale())
            {
                *d = k;
            }
            out[n + a + 2 * o] = OBS_CLIP;
        } else {
            out[n + a..n + a + o].fill(0.0);
            out[n + a + o..n + a + 2 * o].fill(1.0);
            out[n + a + 2 * o] = f32::INFINITY;
        }
    }

    /// Fills the round's columns and GAE(λ) advantages and returns; rows are ordered (actor, step, env).
    fn prepare_round(&mut self, rollout: &Rollout) {
        let (o, a, m) = (self.obs_dim, self.act_dim, rollout.len());
        if self
            .round
            .as_ref()
            .is_none_or(|r| r.old_log_prob.len() != m)
        {
            self.round = Some(RoundBuffers {
                obs: vec![0.0; m * o],
                next_obs: vec![0.0; m * o],
                actions: vec![0.0; m * a],
                old_log_prob: vec![0.0; m],
                advantages: vec![0.0; m],
                returns: vec![0.0; m],
                values: vec![0.0; m],
                value_tape: self.critic.tape(m),
            });
            self.perm = (0..m).collect();
            self.raw_obs = vec![0.0; m * o];
        }
        let r = self.round.as_mut().expect("just made");
        let l = rollout.layout;
        for i in 0..m {
            let row = rollout.row(i);
            r.obs[i * o..(i + 1) * o].copy_from_slice(&row[l.obs()..l.obs() + o]);
            r.next_obs[i * o..(i + 1) * o].copy_from_slice(&row[l.next_obs()..l.next_obs() + o]);
            r.actions[i * a..(i + 1) * a].copy_from_slice(&row[l.action()..l.action() + a]);
            r.old_log_prob[i] = row[l.log_prob()];
        }
        if self.cfg.normalize_observations {
            // With the statistics the round's policy acted with; they take in the round after it.
            self.obs_rms.normalize(&mut r.obs);
            self.obs_rms.normalize(&mut r.next_obs);
        }
        r.returns
            .copy_from_slice(self.critic.forward(&r.next_obs, m, &mut r.value_tape));
        let next_values = &mut r.returns; // reused: overwritten below
        r.values
            .copy_from_slice(self.critic.forward(&r.obs, m, &mut r.value_tape));
        let (gamma, lambda) = (self.cfg.gamma as f32, self.cfg.gae_lambda as f32);
        let (steps, envs) = (rollout.steps, rollout.envs);
        for actor in 0..rollout.actors {
            for env in 0..envs {
                let mut next_adv = 0f32;
                for t in (0..steps).rev() {
                    let i = actor * steps * envs + t * envs + env;
                    let row = rollout.row(i);
                    let (term, trunc) = (row[l.terminated()], row[l.truncated()]);
                    let delta =
                        row[l.reward()] + gamma * next_values[i] * (1.0 - term) - r.values[i];
                    // The episode ends here (terminated or truncated): no advantage flows back across it.
                    let not_done = 1.0 - term.max(trunc);
                    next_adv = delta + gamma * lambda * not_done * next_adv;
                    r.advantages[i] = next_adv;
                }
            }
        }
        for i in 0..m {
            r.returns[i] = r.advantages[i] + r.values[i];
        }
    }

    /// One round's update, the minibatch order of each epoch drawn from `rng`.
    pub fn update(&mut self, rollout: &Rollout, rng: &mut impl Rng) -> PpoStats {
        let m = rollout.len();
        let mut perms = vec![];
        for _ in 0..self.cfg.epochs {
            let mut p: Vec<usize> = (0..m).collect();
            // Fisher–Yates.
            for i in (1..m).rev() {
                p.swap(i, rng.random_range(0..=i));
            }
            perms.push(p);
        }
        self.update_with_perms(rollout, &perms)
    }

    /// One round's update visiting the rows of epoch e in the order `perms[e]`.
    pub fn update_with_perms(&mut self, rollout: &Rollout, perms: &[Vec<usize>]) -> PpoStats {
        let _flush = FlushSubnormals::on();
        self.prepare_round(rollout);
        let m = rollout.len();
        let mb = self.cfg.minibatch_size;
        let mut stats = PpoStats::default();
        let mut batches = 0.0;
        for perm in perms {
            self.perm.copy_from_slice(perm);
            let mut start = 0;
            while start < m {
                let n = mb.min(m - start);
                self.minibatch_step(start, n, &mut stats);
                start += n;
                batches += 1.0;
            }
        }
        for x in [
            &mut stats.policy_loss,
            &mut stats.value_loss,
            &mut stats.entropy,
            &mut stats.approx_kl,
            &mut stats.clip_fraction,
        ] {
            *x /= batches;
        }
        let r = self.round.as_mut().expect("prepared");
        let values = self.critic.forward(&r.obs, m, &mut r.value_tape);
        let var = |v: &mut dyn Iterator<Item = f64>| {
            let v: Vec<f64> = v.collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0)
        };
        let var_ret = var(&mut r.returns.iter().map(|&x| x as f64));
        stats.explained_variance = if var_ret > 0.0 {
            let resid = var(&mut r.returns.iter().zip(values).map(|(&y, &v)| (y - v) as f64));
            1.0 - resid / var_ret
        } else {
            0.0
        };
        if self.cfg.normalize_observations {
            let (o, l) = (self.obs_dim, rollout.layout);
            for i in 0..m {
                let row = rollout.row(i);
                self.raw_obs[i * o..(i + 1) * o].copy_from_slice(&row[l.obs()..l.obs() + o]);
            }
            self.obs_rms.update(&self.raw_obs[..m * o]);
        }
        stats
    }

    /// The gradient step on rows perm[start..start + n] of the prepared round, in CleanRL's order
    /// (`ppo_continuous_action.py`): the clipped surrogate with the entropy bonus, the value loss, one
    /// global-norm-clipped Adam step.
    fn minibatch_step(&mut self, start: usize, n: usize, stats: &mut PpoStats) {
        self.gather_minibatch(start, n);
        let entropy: f32 = self.log_std.iter().map(|&ls| gaussian_entropy(ls)).sum();
        let (policy_loss, kl, clipped) = self.policy_gradient(n);
        let value_loss = self.value_gradient(n);
        let b = &mut self.mb;
        let obs = &b.obs[..n * self.obs_dim];
        self.actor.backward(
            obs,
            &mut b.actor_tape,
            &b.grad_mean[..n * self.act_dim],
            ParamGrads::Overwrite,
            None,
        );
        self.critic.backward(
            obs,
            &mut b.critic_tape,
            &b.grad_value[..n],
            ParamGrads::Overwrite,
            None,
        );
        self.clipped_adam_step();
        stats.policy_loss += policy_loss / n as f64;
        stats.value_loss += value_loss;
        stats.entropy += entropy as f64;
        stats.approx_kl += kl / n as f64;
        stats.clip_fraction += clipped / n as f64;
    }

    /// Rows perm[start..start + n] of the round into the minibatch buffers, advantages normalised
    /// within the minibatch (with `normalize_advantages`).
    fn gather_minibatch(&mut self, start: usize, n: usize) {
        let (o, a) = (self.obs_dim, self.act_dim);
        let r = self.round.as_ref().expect("prepared");
        let b = &mut self.mb;
        for (k, &i) in self.perm[start..start + n].iter().enumerate() {
            b.obs[k * o..(k + 1) * o].copy_from_slice(&r.obs[i * o..(i + 1) * o]);
            b.actions[k * a..(k + 1) * a].copy_from_slice(&r.actions[i * a..(i + 1) * a]);
            b.old_log_prob[k] = r.old_log_prob[i];
            b.advantages[k] = r.advantages[i];
            b.returns[k] = r.returns[i];
        }
        if self.cfg.normalize_advantages && n > 1 {
            let ad = &mut b.advantages[..n];
            let mean = ad.iter().sum::<f32>() / n as f32;
            let std =
                (ad.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / (n - 1) as f32).sqrt();
            for x in ad.iter_mut() {
                *x = (*x - mean) / (std + 1e-8);
            }
        }
    }

    /// The clipped surrogate's gradient: dL/d mean into the minibatch's `grad_mean`, dL/d log_std (the
    /// entropy bonus included) into `log_std_grad`; returns Σ loss, Σ approximate KL and the count of
    /// clipped ratios over the minibatch.
    fn policy_gradient(&mut self, n: usize) -> (f64, f64, f64) {
        let a = self.act_dim;
        let c = &self.cfg;
        let b = &mut self.mb;
        let mean = self
            .actor
            .forward(&b.obs[..n * self.obs_dim], n, &mut b.actor_tape);
        let (lo, hi) = ((1.0 - c.clip) as f32, (1.0 + c.clip) as f32);
        let inv_n = 1.0 / n as f32;
        let (mut policy_loss, mut kl, mut clipped) = (0.0f64, 0.0f64, 0.0f64);
        self.log_std_grad.fill(0.0);
        for k in 0..n {
            let mut lp = 0.0f32;
            for d in 0..a {
                let z = (b.actions[k * a + d] - mean[k * a + d])
                    / prc_common::math::exp(self.log_std[d]);
                lp += gaussian_log_density(z, self.log_std[d]);
            }
            let log_ratio = lp - b.old_log_prob[k];
            let ratio = prc_common::math::exp(log_ratio);
            let ad = b.advantages[k];
            let (pg1, pg2) = (-ad * ratio, -ad * ratio.clamp(lo, hi));
            policy_loss += pg1.max(pg2) as f64;
            kl += ((ratio - 1.0) - log_ratio) as f64;
            clipped += ((ratio - 1.0).abs() > c.clip as f32) as u8 as f64;
            // d max(pg1, pg2)/d ratio, split evenly on a tie as libtorch's `maximum` does; the clamp
            // passes gradient only inside [lo, hi].
            let through_clamp = if (lo..=hi).contains(&ratio) { -ad } else { 0.0 };
            let d_ratio = match pg1.partial_cmp(&pg2) {
                Some(std::cmp::Ordering::Greater) => -ad,
                Some(std::cmp::Ordering::Less) => through_clamp,
                _ => 0.5 * (-ad + through_clamp),
            };
            let d_lp = d_ratio * ratio * inv_n;
            for d in 0..a {
                let std = prc_common::math::exp(self.log_std[d]);
                let z = (b.actions[k * a + d] - mean[k * a + d]) / std;
                // lp = Σ −½ z² − log_std − c: d/d mean = z/σ, d/d log_std = z² − 1.
                b.grad_mean[k * a + d] = d_lp * z / std;
                self.log_std_grad[d] += d_lp * (z * z - 1.0);
            }
        }
        for g in self.log_std_grad.iter_mut() {
            *g -= c.entropy_coef as f32;
        }
        (policy_loss, kl, clipped)
    }

    /// The value loss ½ mean (V − return)² and its gradient (× value_coef) into `grad_value`.
    fn value_gradient(&mut self, n: usize) -> f64 {
        let c = &self.cfg;
        let b = &mut self.mb;
        let value = self
            .critic
            .forward(&b.obs[..n * self.obs_dim], n, &mut b.critic_tape);
        let inv_n = 1.0 / n as f32;
        let mut value_loss = 0.0f64;
        for ((g, &v), &ret) in b.grad_value.iter_mut().zip(value).zip(&b.returns[..n]) {
            let d = v - ret;
            value_loss += (d * d) as f64;
            *g = c.value_coef as f32 * d * inv_n;
        }
        value_loss * (0.5 / n as f64)
    }

    /// Global gradient-norm clipping over actor, log_std and critic, then one Adam step of each.
    fn clipped_adam_step(&mut self) {
        let max = self.cfg.max_grad_norm;
        let sq = |g: &[f32]| g.iter().map(|&x| (x * x) as f64).sum::<f64>();
        let norm =
            (sq(self.actor.grads()) + sq(&self.log_std_grad) + sq(self.critic.grads())).sqrt();
        let scale = if norm > max {
            (max / (norm + 1e-6)) as f32
        } else {
            1.0
        };
        let (actor_opt, critic_opt) = (&mut self.actor_opt, &mut self.critic_opt);
        self.actor
            .update_params(|p, g| actor_opt.apply_scaled(p, g, scale));
        self.critic
            .update_params(|p, g| critic_opt.apply_scaled(p, g, scale));
        self.log_std_opt
            .apply_scaled(&mut self.log_std, &self.log_std_grad, scale);
    }

    /// Every tensor of the learner's state, named as the libtorch learner's checkpoints named them.
    pub fn state_slots(&mut self) -> Vec<StateSlot<'_>> {
        let mut out = vec![];
        let Ppo {
            actor,
            log_std,
            critic,
            actor_opt,
            log_std_opt,
            critic_opt,
            act_dim,
            ..
        } = self;
        let a = *act_dim;
        let (am, av) = (
            actor.split_tensors(&mut actor_opt.m),
            actor.split_tensors(&mut actor_opt.v),
        );
        let (cm, cv) = (
            critic.split_tensors(&mut critic_opt.m),
            critic.split_tensors(&mut critic_opt.v),
        );
        push_slots(&mut out, "actor", actor.param_tensors_mut());
        push_slots(&mut out, "log_std", [(vec![a], log_std.as_mut_slice())]);
        push_slots(&mut out, "critic", critic.param_tensors_mut());
        // The reference's one optimiser over [actor…, log_std, critic…]: all first moments, then all second.
        let lm = (vec![a], log_std_opt.m.as_mut_slice());
        let lv = (vec![a], log_std_opt.v.as_mut_slice());
        push_slots(
            &mut out,
            "opt",
            am.into_iter()
                .chain([lm])
                .chain(cm)
                .chain(av)
                .chain([lv])
                .chain(cv),
        );
        out
    }

    /// Refreshes what is derived from the parameters after [`Ppo::state_slots`] were written.
    pub fn state_restored(&mut self) {
        self.actor.sync();
        self.critic.sync();
    }

    pub fn optimizer_step(&self) -> i64 {
        self.actor_opt.step
    }

    pub fn set_optimizer_step(&mut self, step: i64) {
        for opt in [
            &mut self.actor_opt,
            &mut self.log_std_opt,
            &mut self.critic_opt,
        ] {
            opt.step = step;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(feature = "reference")]
    use crate::algo::reference::ppo::PpoReference;
    use prc_common::density::HALF_LN_2PI;

    fn rollout_with(rewards: &[f32], term: &[f32], trunc: &[f32]) -> Rollout {
        let layout = RowLayout::new(1, 1);
        let stride = layout.stride();
        let mut ro = Rollout::new(layout, 1, 1, rewards.len());
        let mut rows = vec![0f32; rewards.len() * stride];
        for (t, row) in rows.chunks_exact_mut(stride).enumerate() {
            row[layout.reward()] = rewards[t];
            row[layout.terminated()] = term[t];
            row[layout.truncated()] = trunc[t];
        }
        ro.insert(0, &rows, rewards.len());
        ro
    }

    #[test]
    fn gae_matches_hand_computation_with_zero_values() {
        // V ≡ 0 (zeroed critic): δ_t = r_t, A_t = r_t + γλ(1 − done_t) A_{t+1}.
        let mut ppo = Ppo::new(
            PpoConfig {
                gamma: 0.5,
                gae_lambda: 0.5,
                ..Default::default()
            },
            1,
            1,
            &mut InitRng::new(0),
        );
        ppo.critic.update_params(|p, _| p.fill(0.0));
        let ro = rollout_with(
            &[1.0, 2.0, 3.0, 4.0],
            &[0.0, 1.0, 0.0, 0.0],
            &[0.0, 0.0, 0.0, 1.0],
        );
        ppo.prepare_round(&ro);
        let r = ppo.round.as_ref().unwrap();
        // step 1 terminates, step 3 is truncated: A3 = 4, A2 = 3 + .25·4 = 4, A1 = 2, A0 = 1 + .25·2 = 1.5
        assert_eq!(r.advantages, vec![1.5, 2.0, 4.0, 4.0]);
        assert_eq!(r.returns, r.advantages, "returns = A + V with V = 0");
    }

    #[cfg(feature = "reference")]
    /// A round of rows from a deterministic pseudo-random source: 2 actors × 4 envs × 32 steps.
    fn random_rollout(o: usize, a: usize, seed: u64) -> Rollout {
        use rand::SeedableRng;
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(seed);
        let layout = RowLayout::new(o, a);
        let mut ro = Rollout::new(layout, 2, 4, 32);
        let stride = layout.stride();
        for actor in 0..2 {
            let mut rows = vec![0f32; 128 * stride];
            for row in rows.chunks_exact_mut(stride) {
                for v in row.iter_mut() {
                    *v = rng.random_range(-1.0..1.0);
                }
                row[layout.terminated()] = (rng.random::<f32>() < 0.05) as u8 as f32;
                row[layout.truncated()] = (rng.random::<f32>() < 0.02) as u8 as f32;
                row[layout.log_prob()] = rng.random_range(-4.0..-1.0);
            }
            ro.insert(actor, &rows, 128);
        }
        ro
    }

    /// Three rounds (10 epochs of 64-row minibatches each) of the native learner and of the libtorch
    /// reference from the same networks, rows and permutations: every parameter and moment vector stays
    /// within 1e-5 of the reference's (relative), and the statistics agree.
    #[cfg(feature = "reference")]
    #[test]
    fn native_rounds_match_the_libtorch_reference() {
        let _rng = crate::torch_rng_lock();
        let (o, a) = (11, 3);
        let cfg = PpoConfig {
            entropy_coef: 0.01,
            normalize_observations: false,
            ..PpoConfig::default()
        };
        tch::manual_seed(4);
        let mut reference = PpoReference::new(cfg.clone(), o, a);
        let mut native = Ppo::new(cfg, o, a, &mut InitRng::new(4));
        let theirs = reference.state_tensors();
        for (name, _, slot) in native.state_slots() {
            let (_, t) = theirs.iter().find(|(n, _)| *n == name).unwrap();
            slot.copy_from_slice(&Vec::<f32>::try_from(t.detach().flatten(0, -1)).unwrap());
        }
        native.state_restored();
        use rand::SeedableRng;
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(9);
        for round in 0..3 {
            let ro = random_rollout(o, a, round);
            let perms: Vec<Vec<usize>> = (0..10)
                .map(|_| {
                    let mut p: Vec<usize> = (0..256).collect();
                    for i in (1..256).rev() {
                        p.swap(i, rng.random_range(0..=i));
                    }
                    p
                })
                .collect();
            let ours = native.update_with_perms(&ro, &perms);
            let as_i64: Vec<Vec<i64>> = perms
                .iter()
                .map(|p| p.iter().map(|&i| i as i64).collect())
                .collect();
            let theirs = reference.update_with_perms(&ro, &as_i64);
            for (x, y, name) in [
                (ours.policy_loss, theirs.policy_loss, "policy loss"),
                (ours.value_loss, theirs.value_loss, "value loss"),
                (ours.entropy, theirs.entropy, "entropy"),
                (ours.approx_kl, theirs.approx_kl, "approx kl"),
                (
                    ours.explained_variance,
                    theirs.explained_variance,
                    "explained variance",
                ),
            ] {
                assert!(
                    (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                    "round {round}: {name} {x} vs {y}"
                );
            }
            assert!(
                (ours.clip_fraction - theirs.clip_fraction).abs() <= 1e-3,
                "round {round}: clip fraction {} vs {}",
                ours.clip_fraction,
                theirs.clip_fraction
            );
        }
        let theirs = reference.state_tensors();
        for (name, _, ours) in native.state_slots() {
            let (_, t) = theirs.iter().find(|(n, _)| *n == name).unwrap();
            let t: Vec<f32> = Vec::try_from(t.detach().flatten(0, -1)).unwrap();
            let norm = t.iter().map(|&y| (y as f64).powi(2)).sum::<f64>().sqrt();
            let diff = ours
                .iter()
                .zip(&t)
                .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(
                diff <= 1e-5 * norm + 1e-9,
                "{name}: relative gap {:e}",
                diff / norm
            );
        }
    }

    #[test]
    fn running_statistics_match_a_hand_computation_and_reach_the_policy() {
        // Two batches of one column: {1, 3} then {5}: mean 3, population variance 8/3 (prior count 1e-4).
        let mut rms = RunningMeanStd::new(1);
        rms.update(&[1.0, 3.0]);
        rms.update(&[5.0]);
        assert!(
            (rms.mean[0] - 3.0).abs() < 1e-3 && (rms.var[0] - 8.0 / 3.0).abs() < 1e-2,
            "{rms:?}"
        );
        assert!((rms.count - 3.0).abs() < 1e-3);
        let mut x = [3.0f32, 3.0 + 100.0];
        rms.normalize(&mut x);
        assert!(x[0].abs() < 1e-3 && x[1] == OBS_CLIP, "{x:?}");
        // The learner's flat policy carries them; the actors' Policy applies them.
        let mut init = InitRng::new(0);
        let mut ppo = Ppo::new(PpoConfig::default(), 1, 1, &mut init);
        ppo.obs_rms = rms.clone();
        let mut flat = vec![0f32; ppo.num_policy_params()];
        ppo.write_policy(&mut flat);
        let mut policy = prc_common::policy::Policy::new(
            prc_common::policy::PolicyKind::Gaussian,
            &ppo.policy_spec,
            1,
            1.0,
            1,
        );
        policy.load_flat(&flat).unwrap();
        let (mut a, mut lp) = ([0f32], [0f32]);
        use rand::SeedableRng;
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
        policy.act(&[3.0], 1, true, &mut rng, &mut a, &mut lp);
        let mut tape = ppo.actor.tape(1);
        let want = ppo.actor.forward(&[0.0], 1, &mut tape)[0];
        assert!(
            (a[0] - want).abs() < 1e-4,
            "{} vs {want}: the mean of the normalised input 0",
            a[0]
        );
    }

    #[test]
    fn log_prob_gradient_step_moves_the_mean_towards_an_advantaged_action() {
        // One row whose action +0.5 had a positive advantage: after an update the policy's mean for its
        // observation moves towards +0.5 (the clipped objective's gradient at ratio 1 is −A ∂ log π).
        let mut init = InitRng::new(2);
        let cfg = PpoConfig {
            epochs: 1,
            minibatch_size: 8,
            normalize_advantages: false,
            lr: 1e-2,
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::new(cfg, 2, 1, &mut init);
        let layout = RowLayout::new(2, 1);
        let mut ro = Rollout::new(layout, 1, 1, 8);
        let mut rows = vec![0f32; 8 * layout.stride()];
        for row in rows.chunks_exact_mut(layout.stride()) {
            row[layout.obs()] = 0.3;
            row[layout.action()] = 0.5;
            row[layout.reward()] = 1.0;
            row[layout.truncated()] = 1.0;
            row[layout.log_prob()] = -0.5 * 0.25 - HALF_LN_2PI; // ≈ log π at mean 0
        }
        ro.insert(0, &rows, 8);
        let mean = |ppo: &mut Ppo| {
            let mut tape = ppo.actor.tape(1);
            ppo.actor.forward(&[0.3, 0.0], 1, &mut tape)[0]
        };
        let before = mean(&mut ppo);
        use rand::SeedableRng;
        ppo.update(&ro, &mut prc_common::rng::ChaCha12Rng::seed_from_u64(0));
        let after = mean(&mut ppo);
        assert!(after > before + 1e-3, "mean {before} → {after}");
    }
}
