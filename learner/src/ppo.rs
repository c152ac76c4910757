//! Proximal Policy Optimization (Schulman et al. 2017), one file: a Gaussian policy with a state-independent
//! log-std, a separate value network, GAE(λ), the clipped surrogate objective, minibatch epochs with
//! advantage normalisation and gradient-norm clipping (SPEC §6.2 defaults). Rounds are collected by the
//! actors with one policy version; terminations cut the bootstrap, truncations bootstrap from V(s').

use prc_common::nets::torch::{TchMlp, write_flat};
use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::wire::RowLayout;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, no_grad};

use crate::adam::{Adam, push_named};

/// PPO hyperparameters (SPEC §6.2).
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

pub struct Ppo {
    pub cfg: PpoConfig,
    pub act_dim: usize,
    pub policy_spec: MlpSpec,
    actor: TchMlp,
    log_std: Tensor,
    critic: TchMlp,
    opt: Adam,
    _stores: [nn::VarStore; 2],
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

    fn tensor(&self) -> Tensor {
        let stride = self.layout.stride() as i64;
        let parts: Vec<Tensor> = self
            .rows
            .iter()
            .map(|r| Tensor::from_slice(r).view([-1, stride]))
            .collect();
        Tensor::cat(&parts, 0)
    }
}

impl Ppo {
    pub fn new(cfg: PpoConfig, obs_dim: usize, act_dim: usize) -> Self {
        let policy_spec = MlpSpec::new(obs_dim, &cfg.hidden, act_dim, Hidden::Tanh, Output::Linear);
        let value_spec = MlpSpec::new(obs_dim, &cfg.hidden, 1, Hidden::Tanh, Output::Linear);
        let actor_vs = nn::VarStore::new(Device::Cpu);
        let critic_vs = nn::VarStore::new(Device::Cpu);
        let mut actor = TchMlp::new(&actor_vs.root(), &policy_spec);
        actor.shrink_output(0.01);
        let critic = TchMlp::new(&critic_vs.root(), &value_spec);
        let log_std = Tensor::full(
            [act_dim as i64],
            cfg.initial_log_std,
            (Kind::Float, Device::Cpu),
        )
        .set_requires_grad(true);
        let params: Vec<Tensor> = actor
            .params()
            .into_iter()
            .chain(std::iter::once(log_std.shallow_clone()))
            .chain(critic.params())
            .collect();
        let opt = Adam::new(params, cfg.lr);
        Ppo {
            cfg,
            act_dim,
            policy_spec,
            actor,
            log_std,
            critic,
            opt,
            _stores: [actor_vs, critic_vs],
        }
    }

    /// Flat policy vector: network parameters, then log_std (what [`prc_common::policy::Policy`] loads).
    pub fn num_policy_params(&self) -> usize {
        self.policy_spec.num_params() + self.act_dim
    }

    pub fn write_policy(&self, out: &mut [f32]) {
        let mut params = self.actor.params();
        params.push(self.log_std.shallow_clone());
        write_flat(&params, out).expect("buffer sized by num_policy_params");
    }

    fn log_prob_entropy(&self, obs: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
        let mean = self.actor.forward(obs);
        let log_std = self.log_std.expand_as(&mean);
        let z = (actions - &mean) / log_std.exp();
        let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let lp = (z.square().g_mul_scalar(-0.5) - &log_std).g_sub_scalar(half_ln_2pi);
        let entropy =
            (&log_std + 0.5 + half_ln_2pi).sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
        (
            lp.sum_dim_intlist([1i64].as_slice(), false, Kind::Float),
            entropy,
        )
    }

    /// GAE(λ) advantages and returns of a round; rows are ordered (actor, step, env).
    pub fn advantages(&self, rollout: &Rollout, data: &Tensor) -> (Tensor, Tensor) {
        let l = rollout.layout;
        let col = |start: usize, n: usize| data.narrow(1, start as i64, n as i64);
        let (values, next_values) = no_grad(|| {
            (
                self.critic.forward(&col(l.obs(), l.obs_dim)).squeeze_dim(1),
                self.critic
                    .forward(&col(l.next_obs(), l.obs_dim))
                    .squeeze_dim(1),
            )
        });
        let v: Vec<f32> = Vec::try_from(&values).expect("float values");
        let nv: Vec<f32> = Vec::try_from(&next_values).expect("float values");
        let r: Vec<f32> = Vec::try_from(col(l.reward(), 1).squeeze_dim(1)).expect("rewards");
        let term: Vec<f32> = Vec::try_from(col(l.terminated(), 1).squeeze_dim(1)).expect("flags");
        let trunc: Vec<f32> = Vec::try_from(col(l.truncated(), 1).squeeze_dim(1)).expect("flags");
        let (gamma, lambda) = (self.cfg.gamma as f32, self.cfg.gae_lambda as f32);
        let mut adv = vec![0f32; v.len()];
        let (steps, envs) = (rollout.steps, rollout.envs);
        for actor in 0..rollout.actors {
            for env in 0..envs {
                let mut next_adv = 0f32;
                for t in (0..steps).rev() {
                    let i = actor * steps * envs + t * envs + env;
                    let not_term = 1.0 - term[i];
                    let delta = r[i] + gamma * nv[i] * not_term - v[i];
                    // The episode ends here (terminated or truncated): no advantage flows back across it.
                    let not_done = 1.0 - term[i].max(trunc[i]);
                    next_adv = delta + gamma * lambda * not_done * next_adv;
                    adv[i] = next_adv;
                }
            }
        }
        let adv = Tensor::from_slice(&adv);
        let returns = &adv + values;
        (adv, returns)
    }

    pub fn update(&mut self, rollout: &Rollout) -> PpoStats {
        let data = rollout.tensor();
        let l = rollout.layout;
        let (adv, returns) = self.advantages(rollout, &data);
        let col = |start: usize, n: usize| data.narrow(1, start as i64, n as i64);
        let obs = col(l.obs(), l.obs_dim);
        let actions = col(l.action(), l.act_dim);
        let old_lp = col(l.log_prob(), 1).squeeze_dim(1);
        let m = data.size()[0];
        let mb = self.cfg.minibatch_size as i64;
        let mut stats = PpoStats::default();
        let mut batches = 0.0;
        for _ in 0..self.cfg.epochs {
            let perm = Tensor::randperm(m, (Kind::Int64, Device::Cpu));
            let mut start = 0;
            while start < m {
                let n = mb.min(m - start);
                let idx = perm.narrow(0, start, n);
                start += n;
                let (o, a, olp) = (
                    obs.index_select(0, &idx),
                    actions.index_select(0, &idx),
                    old_lp.index_select(0, &idx),
                );
                let mut ad = adv.index_select(0, &idx);
                if self.cfg.normalize_advantages && n > 1 {
                    ad = (&ad - ad.mean(Kind::Float)) / (ad.std(true) + 1e-8);
                }
                let ret = returns.index_select(0, &idx);
                let (lp, entropy) = self.log_prob_entropy(&o, &a);
                let log_ratio = &lp - &olp;
                let ratio = log_ratio.exp();
                let pg1 = -&ad * &ratio;
                let pg2 = -&ad * ratio.clamp(1.0 - self.cfg.clip, 1.0 + self.cfg.clip);
                let policy_loss = pg1.maximum(&pg2).mean(Kind::Float);
                let value = self.critic.forward(&o).squeeze_dim(1);
                let value_loss = (&value - &ret).square().mean(Kind::Float).g_mul_scalar(0.5);
                let entropy_mean = entropy.mean(Kind::Float);
                let loss = &policy_loss - entropy_mean.g_mul_scalar(self.cfg.entropy_coef)
                    + value_loss.g_mul_scalar(self.cfg.value_coef);
                self.opt.zero_grad();
                loss.backward();
                self.opt.clip_grad_norm(self.cfg.max_grad_norm);
                self.opt.step();
                no_grad(|| {
                    stats.policy_loss += policy_loss.double_value(&[]);
                    stats.value_loss += value_loss.double_value(&[]);
                    stats.entropy += entropy_mean.double_value(&[]);
                    stats.approx_kl += ((&ratio - 1.0) - &log_ratio)
                        .mean(Kind::Float)
                        .double_value(&[]);
                    stats.clip_fraction += (&ratio - 1.0)
                        .abs()
                        .gt(self.cfg.clip)
                        .to_kind(Kind::Float)
                        .mean(Kind::Float)
                        .double_value(&[]);
                });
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
        let values = no_grad(|| self.critic.forward(&obs).squeeze_dim(1));
        let var_ret = returns.var(true).double_value(&[]);
        stats.explained_variance = if var_ret > 0.0 {
            1.0 - (&returns - values).var(true).double_value(&[]) / var_ret
        } else {
            0.0
        };
        stats
    }

    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![];
        push_named(&mut out, "actor", self.actor.params());
        push_named(&mut out, "log_std", vec![self.log_std.shallow_clone()]);
        push_named(&mut out, "critic", self.critic.params());
        push_named(&mut out, "opt", self.opt.state());
        out
    }

    pub fn optimizer_step(&self) -> i64 {
        self.opt.step
    }

    pub fn set_optimizer_step(&mut self, step: i64) {
        self.opt.step = step;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout_with(rewards: &[f32], term: &[f32], trunc: &[f32]) -> (Rollout, Tensor) {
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
        let data = ro.tensor();
        (ro, data)
    }

    #[test]
    fn gae_matches_hand_computation_with_zero_values() {
        let _rng = crate::torch_rng_lock();
        // V ≡ 0 (zeroed critic): δ_t = r_t, A_t = r_t + γλ(1 − done_t) A_{t+1}.
        let mut ppo = Ppo::new(
            PpoConfig {
                gamma: 0.5,
                gae_lambda: 0.5,
                ..Default::default()
            },
            1,
            1,
        );
        no_grad(|| {
            for mut p in ppo.critic.params() {
                let _ = p.zero_();
            }
        });
        let _ = &mut ppo;
        let (ro, data) = rollout_with(
            &[1.0, 2.0, 3.0, 4.0],
            &[0.0, 1.0, 0.0, 0.0],
            &[0.0, 0.0, 0.0, 1.0],
        );
        let (adv, ret) = ppo.advantages(&ro, &data);
        let adv: Vec<f32> = Vec::try_from(adv).unwrap();
        // step 1 terminates, step 3 is truncated: A3 = 4, A2 = 3 + .25·4 = 4, A1 = 2, A0 = 1 + .25·2 = 1.5
        assert_eq!(adv, vec![1.5, 2.0, 4.0, 4.0]);
        assert_eq!(
            Vec::<f32>::try_from(ret).unwrap(),
            adv,
            "returns = A + V with V = 0"
        );
    }

    #[test]
    fn gaussian_log_prob_matches_closed_form() {
        let _rng = crate::torch_rng_lock();
        let ppo = Ppo::new(
            PpoConfig {
                initial_log_std: -0.5,
                ..Default::default()
            },
            3,
            2,
        );
        let obs = Tensor::from_slice(&[0.1f32, -0.3, 0.7]).view([1, 3]);
        let act = Tensor::from_slice(&[0.2f32, -0.4]).view([1, 2]);
        let (lp, ent) = ppo.log_prob_entropy(&obs, &act);
        let mean: Vec<f32> = Vec::try_from(ppo.actor.forward(&obs).flatten(0, 1)).unwrap();
        let s = (-0.5f64).exp();
        let expected: f64 = [0.2f64, -0.4]
            .iter()
            .zip(&mean)
            .map(|(a, m)| {
                -0.5 * ((a - *m as f64) / s).powi(2)
                    - (-0.5)
                    - 0.5 * (2.0 * std::f64::consts::PI).ln()
            })
            .sum();
        assert!((lp.double_value(&[0]) - expected).abs() < 1e-5);
        let expected_ent = 2.0 * (-0.5 + 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln());
        assert!((ent.double_value(&[0]) - expected_ent).abs() < 1e-5);
    }
}
