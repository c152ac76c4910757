//! The SAC learner as it was written in libtorch's autograd (tch), before the native one in `sac.rs`:
//! kept as the reference the equivalence test and the `sac_update` bench compare the native learner
//! against. Same algorithm, same state names, noise passed in so both can draw the same.

use prc_common::nets::torch::{TchMlp, read_flat, write_flat};
use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::policy::{LOG_STD_MAX, LOG_STD_MIN};
use tch::{Device, Kind, Tensor, nn, no_grad};

use crate::algo::reference::adam::{Adam, push_named};
use crate::algo::sac::{SacConfig, SacStats};
use prc_common::wire::RowLayout;

/// A minibatch as tensors (the reference learner's input), columns split out of the gathered rows.
pub struct Batch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_obs: Tensor,
    pub terminated: Tensor,
}

/// `batch` of the replay rows `stored` (of `layout`) drawn uniformly with replacement by torch's
/// generator, as tensors.
pub fn sample(stored: &[f32], layout: RowLayout, batch: usize) -> Batch {
    let stride = layout.stride();
    let len = stored.len() / stride;
    let idx = Tensor::randint(len as i64, [batch as i64], (Kind::Int64, Device::Cpu));
    // SAFETY: a view of `stored` (no copy of the whole buffer), read by index_select, which copies the
    // drawn rows, while `stored` is borrowed.
    let all = unsafe {
        Tensor::from_blob(
            stored.as_ptr() as *const u8,
            &[len as i64, stride as i64],
            &[],
            Kind::Float,
            Device::Cpu,
        )
    };
    let rows = all.index_select(0, &idx);
    let col = |start: usize, n: usize| rows.narrow(1, start as i64, n as i64);
    Batch {
        obs: col(layout.obs(), layout.obs_dim),
        actions: col(layout.action(), layout.act_dim),
        rewards: col(layout.reward(), 1).squeeze_dim(1),
        next_obs: col(layout.next_obs(), layout.obs_dim),
        terminated: col(layout.terminated(), 1).squeeze_dim(1),
    }
}

pub struct SacReference {
    pub cfg: SacConfig,
    pub act_dim: usize,
    pub action_scale: f64,
    pub actor_spec: MlpSpec,
    actor: TchMlp,
    q1: TchMlp,
    q2: TchMlp,
    q1_target: TchMlp,
    q2_target: TchMlp,
    log_alpha: Tensor,
    actor_opt: Adam,
    q_opt: Adam,
    alpha_opt: Adam,
    target_entropy: f64,
    /// KL two-step: a frozen Gaussian behaviour policy π_b and the fixed weight α of KL(π ‖ π_b).
    behaviour_prior: Option<BehaviourPrior>,
    // The VarStores own the parameters; kept alive with the modules.
    _stores: [nn::VarStore; 3],
}

/// BRAC-style behaviour regularisation (docs/methods.md): SAC's entropy bonus −α log π(a|s) becomes the
/// reverse-KL penalty −α (log π(a|s) − log π_b(a|s)), in the critic target and the actor loss, with α fixed.
struct BehaviourPrior {
    net: TchMlp,
    alpha: f64,
    _store: nn::VarStore,
}

/// log N(a; mean, exp(log_std)²) summed over the action dimensions (log-std clamped as the clones are).
pub fn gaussian_log_prob(mean: &Tensor, log_std: &Tensor, actions: &Tensor) -> Tensor {
    let log_std = log_std.clamp(LOG_STD_MIN as f64, LOG_STD_MAX as f64);
    let z = (actions - mean) / log_std.exp();
    let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    (z.square().g_mul_scalar(-0.5) - &log_std)
        .g_sub_scalar(half_ln_2pi)
        .sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
}

impl SacReference {
    pub fn new(cfg: SacConfig, obs_dim: usize, act_dim: usize, action_scale: f64) -> Self {
        let actor_spec = MlpSpec::new(
            obs_dim,
            &cfg.hidden,
            2 * act_dim,
            Hidden::Relu,
            Output::Linear,
        );
        let q_spec = MlpSpec::new(
            obs_dim + act_dim,
            &cfg.hidden,
            1,
            Hidden::Relu,
            Output::Linear,
        );
        let actor_vs = nn::VarStore::new(Device::Cpu);
        let q_vs = nn::VarStore::new(Device::Cpu);
        let target_vs = nn::VarStore::new(Device::Cpu);
        let actor = TchMlp::new(&actor_vs.root(), &actor_spec);
        let q1 = TchMlp::new(&(q_vs.root() / "q1"), &q_spec);
        let q2 = TchMlp::new(&(q_vs.root() / "q2"), &q_spec);
        let q1_target = TchMlp::new(&(target_vs.root() / "q1"), &q_spec);
        let q2_target = TchMlp::new(&(target_vs.root() / "q2"), &q_spec);
        no_grad(|| {
            for (t, s) in q1_target.params().iter_mut().zip(q1.params()) {
                t.copy_(&s);
            }
            for (t, s) in q2_target.params().iter_mut().zip(q2.params()) {
                t.copy_(&s);
            }
        });
        let log_alpha =
            Tensor::from_slice(&[cfg.initial_alpha.ln() as f32]).set_requires_grad(true);
        let actor_opt = Adam::new(actor.params(), cfg.lr);
        let q_opt = Adam::new(q1.params().into_iter().chain(q2.params()).collect(), cfg.lr);
        let alpha_opt = Adam::new(vec![log_alpha.shallow_clone()], cfg.lr);
        let base = -cfg.target_entropy_scale * act_dim as f64;
        let target_entropy = if cfg.unit_box_entropy {
            base
        } else {
            base + act_dim as f64 * action_scale.ln()
        };
        SacReference {
            cfg,
            act_dim,
            action_scale,
            actor_spec,
            actor,
            q1,
            q2,
            q1_target,
            q2_target,
            log_alpha,
            actor_opt,
            q_opt,
            alpha_opt,
            target_entropy,
            behaviour_prior: None,
            _stores: [actor_vs, q_vs, target_vs],
        }
    }

    /// Turns on the KL two-step penalty towards the frozen Gaussian clone `params` (of `spec`, output
    /// mean then log-std) with weight `alpha`.
    pub fn set_behaviour_prior(
        &mut self,
        spec: &MlpSpec,
        params: &[f32],
        alpha: f64,
    ) -> Result<(), prc_common::NetError> {
        let store = nn::VarStore::new(Device::Cpu);
        let net = TchMlp::new(&store.root(), spec);
        read_flat(&mut net.params(), params)?;
        for mut p in net.params() {
            let _ = p.requires_grad_(false);
        }
        self.behaviour_prior = Some(BehaviourPrior {
            net,
            alpha,
            _store: store,
        });
        Ok(())
    }

    /// log π_b(a|s) under the behaviour prior.
    fn prior_log_prob(
        prior: &BehaviourPrior,
        obs: &Tensor,
        act: &Tensor,
        act_dim: usize,
    ) -> Tensor {
        let out = prior.net.forward(obs);
        let a = act_dim as i64;
        gaussian_log_prob(&out.narrow(1, 0, a), &out.narrow(1, a, a), act)
    }

    /// Reparameterised sample of the agent's action and its log-density (tanh and scale corrected).
    fn sample(&self, obs: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
        let out = self.actor.forward(obs);
        let a = self.act_dim as i64;
        let mean = out.narrow(1, 0, a);
        let log_std = out
            .narrow(1, a, a)
            .clamp(LOG_STD_MIN as f64, LOG_STD_MAX as f64);
        let u = &mean + log_std.exp() * eps;
        let t = u.tanh();
        let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let gauss = (eps.square().g_mul_scalar(-0.5) - &log_std).g_sub_scalar(half_ln_2pi);
        let squash = (t
            .square()
            .neg()
            .g_add_scalar(1.0)
            .g_mul_scalar(if self.cfg.unit_box_entropy {
                1.0
            } else {
                self.action_scale
            })
            .g_add_scalar(1e-6))
        .log();
        let log_prob = (gauss - squash).sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
        (t.g_mul_scalar(self.action_scale), log_prob)
    }

    fn q(&self, net: &TchMlp, obs: &Tensor, act: &Tensor) -> Tensor {
        let act = act.g_mul_scalar(crate::algo::sac::critic_action_factor(
            &self.cfg,
            self.action_scale,
        ));
        net.forward(&Tensor::cat(&[obs, &act], 1)).squeeze_dim(1)
    }

    /// One update with noise drawn from torch's generator.
    pub fn update(&mut self, b: &Batch) -> SacStats {
        let shape = [b.obs.size()[0], self.act_dim as i64];
        let eps_next = Tensor::randn(shape, (Kind::Float, Device::Cpu));
        let eps_pi = Tensor::randn(shape, (Kind::Float, Device::Cpu));
        self.update_with_noise(b, &eps_next, &eps_pi)
    }

    /// One update whose reparameterisation noise is given (batch × act_dim each).
    pub fn update_with_noise(&mut self, b: &Batch, eps_next: &Tensor, eps_pi: &Tensor) -> SacStats {
        let alpha = match &self.behaviour_prior {
            Some(p) => Tensor::from_slice(&[p.alpha as f32]),
            None => self.log_alpha.exp().detach(),
        };
        // The penalised log-density: log π (entropy bonus) or log π − log π_b (KL two-step).
        let penalty = |obs: &Tensor, act: &Tensor, log_prob: Tensor| match &self.behaviour_prior {
            Some(p) => log_prob - Self::prior_log_prob(p, obs, act, self.act_dim),
            None => log_prob,
        };
        let target = no_grad(|| {
            let (next_a, next_lp) = self.sample(&b.next_obs, eps_next);
            let q_next = self
                .q(&self.q1_target, &b.next_obs, &next_a)
                .minimum(&self.q(&self.q2_target, &b.next_obs, &next_a))
                - &alpha * penalty(&b.next_obs, &next_a, next_lp);
            &b.rewards + (1.0 - &b.terminated) * q_next * self.cfg.gamma
        });
        let q1 = self.q(&self.q1, &b.obs, &b.actions);
        let q2 = self.q(&self.q2, &b.obs, &b.actions);
        let q_loss =
            (&q1 - &target).square().mean(Kind::Float) + (&q2 - &target).square().mean(Kind::Float);
        self.q_opt.zero_grad();
        q_loss.backward();
        self.q_opt.step();

        let (pi, log_prob) = self.sample(&b.obs, eps_pi);
        let q_pi = self
            .q(&self.q1, &b.obs, &pi)
            .minimum(&self.q(&self.q2, &b.obs, &pi));
        let actor_loss =
            (&alpha * penalty(&b.obs, &pi, log_prob.shallow_clone()) - q_pi).mean(Kind::Float);
        self.actor_opt.zero_grad();
        actor_loss.backward();
        self.actor_opt.step();

        if self.behaviour_prior.is_none() {
            let alpha_loss =
                -(&self.log_alpha * (log_prob.detach() + self.target_entropy)).mean(Kind::Float);
            self.alpha_opt.zero_grad();
            alpha_loss.backward();
            self.alpha_opt.step();
        }

        no_grad(|| {
            let tau = self.cfg.tau;
            for (net, target) in [(&self.q1, &self.q1_target), (&self.q2, &self.q2_target)] {
                for (mut t, s) in target.params().into_iter().zip(net.params()) {
                    let _ = t.lerp_(&s, tau);
                }
            }
        });
        SacStats {
            q_loss: q_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            alpha: alpha.double_value(&[0]),
            q_mean: q1.mean(Kind::Float).double_value(&[]),
            entropy: -log_prob.mean(Kind::Float).double_value(&[]),
        }
    }

    pub fn num_policy_params(&self) -> usize {
        self.actor_spec.num_params()
    }

    /// The actor's parameters in the shared flat layout (what actors receive).
    pub fn write_policy(&self, out: &mut [f32]) {
        write_flat(&self.actor.params(), out).expect("buffer sized by num_policy_params");
    }

    /// Every tensor of the learner's state (networks, targets, temperature, optimiser moments) with a
    /// stable name, for checkpoints.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![];
        push_named(&mut out, "actor", self.actor.params());
        push_named(&mut out, "q1", self.q1.params());
        push_named(&mut out, "q2", self.q2.params());
        push_named(&mut out, "q1_target", self.q1_target.params());
        push_named(&mut out, "q2_target", self.q2_target.params());
        push_named(&mut out, "log_alpha", vec![self.log_alpha.shallow_clone()]);
        push_named(&mut out, "actor_opt", self.actor_opt.state());
        push_named(&mut out, "q_opt", self.q_opt.state());
        push_named(&mut out, "alpha_opt", self.alpha_opt.state());
        out
    }

    /// Optimiser step counters (actor, q, alpha), for checkpoints.
    pub fn optimizer_steps(&self) -> [i64; 3] {
        [self.actor_opt.step, self.q_opt.step, self.alpha_opt.step]
    }

    pub fn set_optimizer_steps(&mut self, steps: [i64; 3]) {
        self.actor_opt.step = steps[0];
        self.q_opt.step = steps[1];
        self.alpha_opt.step = steps[2];
    }

    /// Loads the policy from a flat vector (tests, resumption).
    pub fn read_policy(&mut self, flat: &[f32]) {
        read_flat(&mut self.actor.params(), flat).expect("flat vector of the policy's size");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_log_prob_matches_a_hand_computation() {
        let _rng = crate::torch_rng_lock();
        // Dim 1: mean 0, std 1, a = 1 → −½ − ½ ln 2π = −1.418939. Dim 2: mean 0.5, log-std ln 2, a = −0.5
        // → z = −0.5: −0.125 − ln 2 − ½ ln 2π = −1.737086. Sum −3.156025.
        let mean = Tensor::from_slice(&[0.0f32, 0.5]).reshape([1, 2]);
        let log_std = Tensor::from_slice(&[0.0f32, 2f32.ln()]).reshape([1, 2]);
        let a = Tensor::from_slice(&[1.0f32, -0.5]).reshape([1, 2]);
        let lp = gaussian_log_prob(&mean, &log_std, &a).double_value(&[0]);
        assert!((lp - -3.156025).abs() < 1e-5, "{lp}");
    }
}
