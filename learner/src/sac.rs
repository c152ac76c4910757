//! Soft Actor-Critic (Haarnoja et al. 2018), one file: twin Q critics with Polyak targets, a tanh-squashed
//! Gaussian actor over the agent's box [-scale, scale]^N, automatic entropy tuning. Terminations are not
//! bootstrapped; truncations are (the replay row's `terminated` column only marks true terminations).

use prc_common::nets::torch::{TchMlp, read_flat, write_flat};
use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::policy::{LOG_STD_MAX, LOG_STD_MIN};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, no_grad};

use crate::adam::{Adam, push_named};
use crate::replay::Batch;

/// SAC hyperparameters (SPEC §6.1; networks 3 × 64 as in the paper's RL step).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Adam learning rate of actor, critics and temperature. 1e-3 rather than SPEC §6.1's 3e-4: with the
    /// paper's small 3 × 64 networks, hopper-v5 seed 0 reached only 953 at 200k env steps with 3e-4, and
    /// ≥ 1000 on seeds 0–2 with 1e-3 (CleanRL's critic rate).
    pub lr: f64,
    /// Minibatch size.
    pub batch_size: usize,
    pub gamma: f64,
    /// Polyak rate of the target critics (every update).
    pub tau: f64,
    /// Hidden layers of actor and critics.
    pub hidden: Vec<usize>,
    /// Replay capacity in transitions.
    pub replay_capacity: usize,
    /// Uniform-random env steps (all actors together) before updates start.
    pub warmup_steps: u64,
    /// Gradient updates per env step, enforced across all actors.
    pub replay_ratio: f64,
    /// Target entropy = −scale × action dim + action dim × ln(action scale).
    pub target_entropy_scale: f64,
    /// Initial temperature α.
    pub initial_alpha: f64,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            lr: 1e-3,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            hidden: vec![64, 64, 64],
            replay_capacity: 1_000_000,
            warmup_steps: 5_000,
            replay_ratio: 1.0,
            target_entropy_scale: 1.0,
            initial_alpha: 1.0,
        }
    }
}

/// Scalars of one update, for the metrics log.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct SacStats {
    pub q_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub q_mean: f64,
    pub entropy: f64,
}

pub struct Sac {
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

/// BRAC-style behaviour regularisation (SPEC §3.6.2): SAC's entropy bonus −α log π(a|s) becomes the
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

impl Sac {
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
        // Scaling the actions by r shifts every entropy by N·ln r: the target keeps the policy as spread
        // relative to its box [-r, r]^N as standard SAC's −N is in [-1, 1]^N. Unshifted, a PRC agent with
        // r = 0.2 was pushed to near-uniform noise in its box (uniform there has entropy 3·ln 0.4 ≈ −2.7).
        let target_entropy =
            -cfg.target_entropy_scale * act_dim as f64 + act_dim as f64 * action_scale.ln();
        Sac {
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
    fn sample(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let out = self.actor.forward(obs);
        let a = self.act_dim as i64;
        let mean = out.narrow(1, 0, a);
        let log_std = out
            .narrow(1, a, a)
            .clamp(LOG_STD_MIN as f64, LOG_STD_MAX as f64);
        let eps = mean.randn_like();
        let u = &mean + log_std.exp() * &eps;
        let t = u.tanh();
        let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let gauss = (eps.square().g_mul_scalar(-0.5) - &log_std).g_sub_scalar(half_ln_2pi);
        let squash = (t
            .square()
            .neg()
            .g_add_scalar(1.0)
            .g_mul_scalar(self.action_scale)
            .g_add_scalar(1e-6))
        .log();
        let log_prob = (gauss - squash).sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
        (t.g_mul_scalar(self.action_scale), log_prob)
    }

    fn q(net: &TchMlp, obs: &Tensor, act: &Tensor) -> Tensor {
        net.forward(&Tensor::cat(&[obs, act], 1)).squeeze_dim(1)
    }

    pub fn update(&mut self, b: &Batch) -> SacStats {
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
            let (next_a, next_lp) = self.sample(&b.next_obs);
            let q_next = Self::q(&self.q1_target, &b.next_obs, &next_a).minimum(&Self::q(
                &self.q2_target,
                &b.next_obs,
                &next_a,
            )) - &alpha * penalty(&b.next_obs, &next_a, next_lp);
            &b.rewards + (1.0 - &b.terminated) * q_next * self.cfg.gamma
        });
        let q1 = Self::q(&self.q1, &b.obs, &b.actions);
        let q2 = Self::q(&self.q2, &b.obs, &b.actions);
        let q_loss =
            (&q1 - &target).square().mean(Kind::Float) + (&q2 - &target).square().mean(Kind::Float);
        self.q_opt.zero_grad();
        q_loss.backward();
        self.q_opt.step();

        let (pi, log_prob) = self.sample(&b.obs);
        let q_pi = Self::q(&self.q1, &b.obs, &pi).minimum(&Self::q(&self.q2, &b.obs, &pi));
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
    use prc_common::policy::{Policy, PolicyKind};
    use rand::SeedableRng;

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

    #[test]
    fn the_kl_penalty_pulls_the_actor_towards_the_behaviour_prior() {
        let _rng = crate::torch_rng_lock();
        // A prior whose mean is +0.8 everywhere (zero weights, bias 0.8; log-std −2), reward 0: the only
        // signal is the KL term, so the actor's deterministic action must move towards tanh⁻¹-space 0.8.
        tch::manual_seed(1);
        let (o, a) = (3, 1);
        let mut sac = Sac::new(
            SacConfig {
                hidden: vec![16],
                ..SacConfig::default()
            },
            o,
            a,
            1.0,
        );
        let prior_spec = sac.actor_spec.clone();
        let mut prior = vec![0f32; prior_spec.num_params()];
        let n = prior.len();
        prior[n - 2] = 0.8; // output bias: mean
        prior[n - 1] = -2.0; // output bias: log-std
        sac.set_behaviour_prior(&prior_spec, &prior, 0.1).unwrap();
        let obs = Tensor::randn([256, o as i64], (Kind::Float, Device::Cpu));
        let batch = Batch {
            obs: obs.shallow_clone(),
            actions: Tensor::zeros([256, a as i64], (Kind::Float, Device::Cpu)),
            rewards: Tensor::zeros([256], (Kind::Float, Device::Cpu)),
            next_obs: obs.shallow_clone(),
            terminated: Tensor::ones([256], (Kind::Float, Device::Cpu)),
        };
        let mean_action = |sac: &Sac| {
            sac.actor
                .forward(&obs)
                .narrow(1, 0, 1)
                .tanh()
                .mean(Kind::Float)
                .double_value(&[])
        };
        let before = mean_action(&sac);
        for _ in 0..300 {
            sac.update(&batch);
        }
        let after = mean_action(&sac);
        assert!(
            (after - 0.8).abs() < 0.1 && (before - 0.8).abs() > 0.3,
            "before {before}, after {after}"
        );
    }

    #[test]
    fn tch_and_native_policies_agree_on_the_deterministic_action() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let sac = Sac::new(SacConfig::default(), 11, 3, 0.3);
        let mut flat = vec![0f32; sac.num_policy_params()];
        sac.write_policy(&mut flat);
        let mut native = Policy::new(PolicyKind::TanhGaussian, &sac.actor_spec, 3, 0.3, 4);
        native.load_flat(&flat).unwrap();
        let obs: Vec<f32> = (0..44).map(|i| (i as f32 * 0.37).sin()).collect();
        let (mut a, mut lp) = (vec![0f32; 12], vec![0f32; 4]);
        native.act(
            &obs,
            4,
            true,
            &mut rand::rngs::StdRng::seed_from_u64(0),
            &mut a,
            &mut lp,
        );
        let out = sac.actor.forward(&Tensor::from_slice(&obs).view([4, 11]));
        let mean: Vec<f32> =
            Vec::try_from(out.narrow(1, 0, 3).tanh().g_mul_scalar(0.3).flatten(0, 1)).unwrap();
        for (x, y) in a.iter().zip(&mean) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
            assert!(x.abs() <= 0.3);
        }
    }

    #[test]
    fn log_prob_matches_the_change_of_variables() {
        let _rng = crate::torch_rng_lock();
        // One dimension, scale s: a = s tanh(u), u ~ N(μ, σ). log p(a) = log N(u) − log(s (1 − tanh²u)).
        tch::manual_seed(1);
        let sac = Sac::new(SacConfig::default(), 2, 1, 0.5);
        let obs = Tensor::from_slice(&[0.3f32, -0.2]).view([1, 2]);
        tch::manual_seed(7);
        let (a, lp) = sac.sample(&obs);
        let out = sac.actor.forward(&obs);
        let mu = out.double_value(&[0, 0]);
        let log_std = out.double_value(&[0, 1]).clamp(-5.0, 2.0);
        let a = a.double_value(&[0]);
        let u = (a / 0.5).atanh();
        let z = (u - mu) / log_std.exp();
        let expected = -0.5 * z * z
            - log_std
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (0.5 * (1.0 - (a / 0.5).powi(2)) + 1e-6).ln();
        assert!(
            (lp.double_value(&[0]) - expected).abs() < 1e-3,
            "{} vs {expected}",
            lp.double_value(&[0])
        );
    }

    #[test]
    fn terminations_are_not_bootstrapped() {
        let _rng = crate::torch_rng_lock();
        // With zero critics the target is r + γ (1 − term) (−α log π): compare two identical batches that
        // differ only in the terminated flag through the q-loss they produce at q = 0.
        tch::manual_seed(3);
        let mut sac = Sac::new(
            SacConfig {
                batch_size: 1,
                ..Default::default()
            },
            2,
            1,
            1.0,
        );
        no_grad(|| {
            for net in [&sac.q1, &sac.q2, &sac.q1_target, &sac.q2_target] {
                for mut p in net.params() {
                    let _ = p.zero_();
                }
            }
        });
        let batch = |term: f32| Batch {
            obs: Tensor::from_slice(&[0.1f32, 0.2]).view([1, 2]),
            actions: Tensor::from_slice(&[0.5f32]).view([1, 1]),
            rewards: Tensor::from_slice(&[2.0f32]),
            next_obs: Tensor::from_slice(&[0.3f32, 0.4]).view([1, 2]),
            terminated: Tensor::from_slice(&[term]),
        };
        let terminal = sac.update(&batch(1.0));
        // q = 0 before the step, so q_loss = 2 · (0 − 2)² = 8 exactly when the next value is cut.
        assert!((terminal.q_loss - 8.0).abs() < 1e-6, "{}", terminal.q_loss);
    }
}
