//! The IQL learner as it was written in libtorch's autograd (tch), before the native one in `iql.rs`:
//! kept as the reference the equivalence tests and the `offline_update` bench compare against, with its
//! tensor form of the transitions. IPL's reference (`ipl_tch.rs`) shares its networks.

use prc_common::nets::torch::{TchMlp, write_flat};
use prc_common::nets::{Hidden, MlpSpec, Output};
use tch::{Device, Kind, Tensor, nn, no_grad};

use crate::algo::iql::{IqlConfig, IqlStats};
use crate::algo::reference::adam::{Adam, push_named};
use crate::algo::reference::sac::gaussian_log_prob;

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
    /// The native transitions as tensors.
    pub fn from_native(t: &crate::algo::iql::Transitions) -> Self {
        let (n, o, a) = (t.len as i64, t.obs_dim as i64, t.act_dim as i64);
        Transitions {
            obs: Tensor::from_slice(&t.obs).view([n, o]),
            actions: Tensor::from_slice(&t.actions).view([n, a]),
            rewards: Tensor::from_slice(&t.rewards),
            next_obs: Tensor::from_slice(&t.next_obs).view([n, o]),
            masks: Tensor::from_slice(&t.masks),
            len: t.len,
        }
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
        let progress = (self.step as f64 / c.schedule_steps.max(1) as f64).min(1.0);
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
