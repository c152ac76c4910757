//! The PPO learner as it was written in libtorch's autograd (tch), before the native one in `ppo.rs`:
//! kept as the reference the equivalence test and the bench compare the native learner against. Same
//! algorithm, same state names; the minibatch permutations can be passed in so both draw the same.

use prc_common::nets::torch::{TchMlp, write_flat};
use prc_common::nets::{Hidden, MlpSpec, Output};
use tch::{Device, Kind, Tensor, nn, no_grad};

use crate::algo::ppo::{PpoConfig, PpoStats, Rollout};
use crate::algo::reference::adam::{Adam, push_named};

pub struct PpoReference {
    pub cfg: PpoConfig,
    pub act_dim: usize,
    pub policy_spec: MlpSpec,
    actor: TchMlp,
    log_std: Tensor,
    critic: TchMlp,
    opt: Adam,
    _stores: [nn::VarStore; 2],
}

impl PpoReference {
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
        PpoReference {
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

    /// One round's update with permutations drawn from torch's generator.
    pub fn update(&mut self, rollout: &Rollout) -> PpoStats {
        let m = (rollout.actors * rollout.rows_per_actor()) as i64;
        let perms: Vec<Vec<i64>> = (0..self.cfg.epochs)
            .map(|_| Vec::try_from(Tensor::randperm(m, (Kind::Int64, Device::Cpu))).unwrap())
            .collect();
        self.update_with_perms(rollout, &perms)
    }

    /// One round's update visiting the rows of epoch e in the order `perms[e]`.
    pub fn update_with_perms(&mut self, rollout: &Rollout, perms: &[Vec<i64>]) -> PpoStats {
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
        for perm in perms {
            let perm = Tensor::from_slice(perm);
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
