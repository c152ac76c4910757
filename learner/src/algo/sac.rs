//! Soft Actor-Critic (Haarnoja et al. 2018), one file: twin Q critics with Polyak targets, a tanh-squashed
//! Gaussian actor over the agent's box [-scale, scale]^N, automatic entropy tuning. Terminations are not
//! bootstrapped; truncations are (the replay row's `terminated` column only marks true terminations).
//!
//! The networks train natively ([`crate::nn`]): forward and backward passes are written out below, the
//! gradients of each loss by hand. `crate::algo::reference::sac` is the same algorithm in libtorch's autograd, kept as
//! the reference the tests compare this one against, update for update.

use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::policy::{LOG_STD_MAX, LOG_STD_MIN};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::nn::init::linear_default;
use crate::nn::pair::Pair;
use crate::nn::{FlatAdam, FlushSubnormals, InitRng, Mlp, ParamGrads, Tape};
use prc_common::density::{gaussian_log_density, tanh_log_jacobian};

/// SAC hyperparameters (the defaults of Stable-Baselines3 and rlkit, with the paper's 3 × 64 networks;
/// docs/methods.md gives the sources).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Adam learning rate of actor, critics and temperature. 1e-3 rather than the usual 3e-4: with the
    /// paper's small 3 × 64 networks, hopper-v5 seed 0 reached only 953 at 200k env steps with 3e-4, and
    /// ≥ 1000 on seeds 0–2 with 1e-3 (CleanRL's critic rate).
    pub lr: f64,
    /// The actor's own learning rate, when it differs from `lr` (CleanRL's SAC: 3e-4 for the actor, 1e-3
    /// for critics and temperature).
    #[serde(default)]
    pub actor_lr: Option<f64>,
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
    /// Target entropy = −scale × action dim (+ action dim × ln(action scale) when the density is
    /// measured on the scaled box, see `unit_box_entropy`).
    pub target_entropy_scale: f64,
    /// Initial temperature α.
    pub initial_alpha: f64,
    /// Updates at the start in which only the critics learn: the actor follows a critic fitted to the
    /// warm-up's data rather than its first random gradients.
    #[serde(default)]
    pub actor_delay: u64,
    /// The log-std head's starting value (its weights zero), e.g. −1 for std 0.37 in the pre-squash
    /// space; None: initialised as any layer (std ≈ 1, near uniform in the box after the squash).
    #[serde(default)]
    pub initial_log_std: Option<f64>,
    /// Measure log π of the agent's action in the unit box [-1, 1]^N, whatever the box it acts in (as
    /// Stable-Baselines3 does: its actions are rescaled from [-1, 1]). Off, log π is the density on the
    /// scaled box, N·ln(1/r) higher, which puts a constant −α·N·ln(1/r) into every critic target.
    pub unit_box_entropy: bool,
    /// Give the critics the agent's action in the unit box (a / scale), as Stable-Baselines3 does (its
    /// replay buffer holds actions rescaled to [-1, 1]); off, the action in the agent's box [-r, r]^N,
    /// where a PRC agent's ±0.2 is a faint input beside the observations.
    #[serde(default)]
    pub critic_unit_box: bool,
    /// The warm-up's actions come from the initial policy rather than uniformly from the box: a PRC
    /// agent started at the clone then fills the buffer around the clone's own actions.
    #[serde(default)]
    pub warmup_from_policy: bool,
    /// Pull of the actor's deterministic action towards the centre of its box (a' = 0: a PRC agent's
    /// clone): the actor's loss gains anchor · mean|Q| · mean Σ_d tanh(μ_d(s))², mean|Q| over the batch
    /// and held fixed, so that the weight is unitless as TD3+BC's is. 0: none (SAC as published).
    /// Left out of a config at 0, so that earlier runs' configs and stage records stay this one's.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub anchor: f64,
    /// Actor updates over which the anchor's weight falls linearly to 0 (0: it stays): the pull holds
    /// while the critics are young and lets go once they have seen the agent's own data.
    #[serde(default, skip_serializing_if = "is_zero_u64")]
    pub anchor_decay: u64,
    /// The anchor pulls towards the incumbent instead of the box's centre: Σ_d (tanh μ_d(s) −
    /// tanh μ_d^inc(s))². The incumbent is at first the initial policy; an evaluated policy whose
    /// learned-reward return matches or beats the incumbent's becomes it and halves the anchor's
    /// weight, and one below doubles it (up to `anchor`).
    #[serde(default, skip_serializing_if = "is_false")]
    pub anchor_follow: bool,
}

fn is_false(x: &bool) -> bool {
    !*x
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn is_zero_u64(x: &u64) -> bool {
    *x == 0
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            lr: 1e-3,
            actor_lr: None,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            hidden: vec![64, 64, 64],
            replay_capacity: 1_000_000,
            warmup_steps: 5_000,
            replay_ratio: 1.0,
            target_entropy_scale: 1.0,
            initial_alpha: 1.0,
            actor_delay: 0,
            initial_log_std: None,
            unit_box_entropy: true,
            critic_unit_box: false,
            warmup_from_policy: false,
            anchor: 0.0,
            anchor_decay: 0,
            anchor_follow: false,
        }
    }
}

/// The action at s′ in the critics' target.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NextAction {
    /// Drawn from the policy, with its entropy (or KL) term: SAC's own target.
    Policy,
    /// a' = 0, no entropy term: the value of the policy that always acts 0.
    Zero,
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

/// A minibatch of transitions, row-major, in buffers the replay buffer refills in place.
#[derive(Clone, Debug, Default)]
pub struct SacBatch {
    pub len: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminated: Vec<f32>,
}

impl SacBatch {
    pub fn new(len: usize, obs_dim: usize, act_dim: usize) -> SacBatch {
        SacBatch {
            len,
            obs: vec![0.0; len * obs_dim],
            actions: vec![0.0; len * act_dim],
            rewards: vec![0.0; len],
            next_obs: vec![0.0; len * obs_dim],
            terminated: vec![0.0; len],
        }
    }
}

/// The standard normal draws of one update: the reparameterisation noise of the target's next action and
/// of the actor loss's action (batch × act_dim each).
#[derive(Clone, Debug, Default)]
pub struct SacNoise {
    pub next: Vec<f32>,
    pub current: Vec<f32>,
}

impl SacNoise {
    pub fn new(len: usize, act_dim: usize) -> SacNoise {
        SacNoise {
            next: vec![0.0; len * act_dim],
            current: vec![0.0; len * act_dim],
        }
    }

    pub fn draw(&mut self, rng: &mut impl Rng) {
        for x in self.next.iter_mut().chain(self.current.iter_mut()) {
            *x = rng.sample(StandardNormal);
        }
    }
}

/// BRAC-style behaviour regularisation (the KL two-step baseline): SAC's entropy bonus −α log π(a|s)
/// becomes the reverse-KL penalty −α (log π(a|s) − log π_b(a|s)), in the critic target and the actor
/// loss, with α fixed.
struct BehaviourPrior {
    net: Mlp,
    tape: Tape,
    alpha: f32,
    /// A tanh-Gaussian (as the agent): log π − log π_b is then a difference of the two Gaussians at
    /// the agent's pre-squash sample u, the squash terms cancelling. Otherwise a Gaussian on a.
    squashed: bool,
}

/// The actor's sample for a batch: what the losses and their gradients need.
struct Sample {
    /// The agent's action a = scale · tanh(u), u = mean + std · ε (batch × A).
    action: Vec<f32>,
    /// u.
    u: Vec<f32>,
    /// tanh(u).
    t: Vec<f32>,
    /// exp(clamped log-std).
    std: Vec<f32>,
    /// 1 where the raw log-std lies inside its clamp range (the clamp passes gradient there).
    in_range: Vec<f32>,
    /// log π(a|s) per row.
    log_prob: Vec<f32>,
}

impl Sample {
    fn new(batch: usize, act_dim: usize) -> Sample {
        Sample {
            action: vec![0.0; batch * act_dim],
            u: vec![0.0; batch * act_dim],
            t: vec![0.0; batch * act_dim],
            std: vec![0.0; batch * act_dim],
            in_range: vec![0.0; batch * act_dim],
            log_prob: vec![0.0; batch],
        }
    }
}

/// Every buffer an update touches, allocated once.
struct Workspace {
    /// The actor's pass on the batch's observations (the actor step's, kept for its backward).
    actor: Tape,
    /// The actor's pass on the next observations (the critics' target).
    actor_next: Tape,
    q1: Tape,
    q2: Tape,
    q1_target: Tape,
    q2_target: Tape,
    /// Critic input [obs, action] (batch × (O + A)).
    sa: Vec<f32>,
    sample: Sample,
    sample_next: Sample,
    /// The penalised log-density: log π, or log π − log π_b (KL two-step).
    penalty: Vec<f32>,
    target: Vec<f32>,
    grad_q1: Vec<f32>,
    grad_q2: Vec<f32>,
    grad_sa1: Vec<f32>,
    grad_sa2: Vec<f32>,
    /// dL/d(action) of the actor loss (batch × A).
    grad_action: Vec<f32>,
    /// dL/d(actor output) = [dL/d mean, dL/d raw log-std] (batch × 2A).
    grad_actor: Vec<f32>,
}

pub struct Sac {
    pub cfg: SacConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub action_scale: f64,
    /// [`critic_action_factor`] as f32.
    critic_factor: f32,
    pub actor_spec: MlpSpec,
    actor: Mlp,
    q1: Mlp,
    q2: Mlp,
    q1_target: Mlp,
    q2_target: Mlp,
    log_alpha: f32,
    actor_opt: FlatAdam,
    q1_opt: FlatAdam,
    q2_opt: FlatAdam,
    alpha_opt: FlatAdam,
    target_entropy: f64,
    behaviour_prior: Option<BehaviourPrior>,
    /// With `anchor_follow`: the policy the anchor pulls towards.
    incumbent: Option<Incumbent>,
    ws: Workspace,
    batch: SacBatch,
    noise: SacNoise,
    /// A helper thread that computes Q2 while this one computes Q1, and the actor's pass on s while
    /// this one makes its pass on s' ([`Sac::use_two_threads`]).
    pair: Option<Pair>,
}

/// The best policy so far by the learned-reward return of its evaluation, and the anchor's share of
/// its weight (`anchor_follow`).
struct Incumbent {
    net: Mlp,
    tape: Tape,
    /// The incumbent's learned-reward return: the best of an evaluation so far (NaN before the
    /// first).
    best: f64,
    factor: f64,
}

impl Incumbent {
    fn new(spec: &MlpSpec, params: &[f32], best: f64, batch: usize) -> Incumbent {
        let mut net = Mlp::new(spec);
        net.load_flat(params);
        Incumbent {
            tape: net.tape(batch),
            net,
            best,
            factor: 1.0,
        }
    }
}

/// A named, shaped view of one tensor of a learner's state, for checkpoints.
pub type StateSlot<'a> = (String, Vec<usize>, &'a mut [f32]);

/// Appends `tensors` to `out` named `PREFIX.000`, `PREFIX.001`, …: how checkpoints name a list of tensors.
pub fn push_slots<'a>(
    out: &mut Vec<StateSlot<'a>>,
    prefix: &str,
    tensors: impl IntoIterator<Item = (Vec<usize>, &'a mut [f32])>,
) {
    for (i, (shape, data)) in tensors.into_iter().enumerate() {
        out.push((format!("{prefix}.{i:03}"), shape, data));
    }
}

impl Sac {
    /// Networks initialised as PyTorch's `nn.Linear` is by default, drawn from `init`.
    pub fn new(
        cfg: SacConfig,
        obs_dim: usize,
        act_dim: usize,
        action_scale: f64,
        init: &mut InitRng,
    ) -> Self {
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
        let actor = linear_default(&actor_spec, init, None);
        let q1 = linear_default(&q_spec, init, None);
        let q2 = linear_default(&q_spec, init, None);
        let mut q1_target = Mlp::new(&q_spec);
        q1_target.load_flat(q1.params());
        let mut q2_target = Mlp::new(&q_spec);
        q2_target.load_flat(q2.params());
        let target_entropy = target_entropy(&cfg, act_dim, action_scale);
        let b = cfg.batch_size;
        let ws = Workspace {
            actor: actor.tape(b),
            actor_next: actor.tape(b),
            q1: q1.tape(b),
            q2: q2.tape(b),
            q1_target: q1_target.tape(b),
            q2_target: q2_target.tape(b),
            sa: vec![0.0; b * (obs_dim + act_dim)],
            sample: Sample::new(b, act_dim),
            sample_next: Sample::new(b, act_dim),
            penalty: vec![0.0; b],
            target: vec![0.0; b],
            grad_q1: vec![0.0; b],
            grad_q2: vec![0.0; b],
            grad_sa1: vec![0.0; b * (obs_dim + act_dim)],
            grad_sa2: vec![0.0; b * (obs_dim + act_dim)],
            grad_action: vec![0.0; b * act_dim],
            grad_actor: vec![0.0; b * 2 * act_dim],
        };
        Sac {
            obs_dim,
            act_dim,
            critic_factor: critic_action_factor(&cfg, action_scale) as f32,
            action_scale,
            actor_opt: FlatAdam::new(actor.num_params(), cfg.actor_lr.unwrap_or(cfg.lr)),
            q1_opt: FlatAdam::new(q1.num_params(), cfg.lr),
            q2_opt: FlatAdam::new(q2.num_params(), cfg.lr),
            alpha_opt: FlatAdam::new(1, cfg.lr),
            log_alpha: prc_common::math::ln64(cfg.initial_alpha) as f32,
            actor_spec,
            actor,
            q1,
            q2,
            q1_target,
            q2_target,
            target_entropy,
            behaviour_prior: None,
            incumbent: None,
            ws,
            batch: SacBatch::new(b, obs_dim, act_dim),
            noise: SacNoise::new(b, act_dim),
            pair: None,
            cfg,
        }
    }

    /// Computes the twin critics side by side from now on, Q2 on a helper thread, and the actor's two
    /// passes of an update: the same arithmetic (each network's products and sums in the same order),
    /// on two cores.
    pub fn use_two_threads(&mut self) {
        self.pair.get_or_insert_with(Pair::new);
    }

    /// Turns on the KL two-step penalty towards the frozen Gaussian clone `params` (of `spec`, output
    /// mean then log-std; a tanh-Gaussian when `squashed`) with weight `alpha`.
    pub fn set_behaviour_prior(
        &mut self,
        spec: &MlpSpec,
        params: &[f32],
        alpha: f64,
        squashed: bool,
    ) -> Result<(), prc_common::NetError> {
        if spec.num_params() != params.len() {
            return Err(prc_common::NetError::ParamCount {
                expected: spec.num_params(),
                got: params.len(),
            });
        }
        let mut net = Mlp::new(spec);
        net.load_flat(params);
        self.behaviour_prior = Some(BehaviourPrior {
            tape: net.tape(self.cfg.batch_size),
            net,
            alpha: alpha as f32,
            squashed,
        });
        Ok(())
    }

    /// The buffers the next update reads: fill them (the replay buffer samples into them), then call
    /// [`Sac::update_drawn`].
    pub fn batch_mut(&mut self) -> &mut SacBatch {
        &mut self.batch
    }

    /// One update on the batch in [`Sac::batch_mut`], with fresh noise from `rng`.
    pub fn update_drawn(&mut self, rng: &mut impl Rng) -> SacStats {
        self.drawn(rng, true, NextAction::Policy)
    }

    /// A critic-only update on the batch in [`Sac::batch_mut`], with fresh noise from `rng`: the
    /// targets bootstrap with the current policy's actions as in every update, but the actor and the
    /// temperature stay as they are (PRC's critic pre-fit).
    pub fn critic_update_drawn(&mut self, rng: &mut impl Rng) -> SacStats {
        self.drawn(rng, false, NextAction::Policy)
    }

    /// A critic-only update whose target takes a' = 0 at s′ with no entropy term: fitted Q evaluation
    /// of the policy that always acts 0 (PRC's clone π_b⁰). Noise is drawn as in every update.
    pub fn critic_update_at_zero_drawn(&mut self, rng: &mut impl Rng) -> SacStats {
        self.drawn(rng, false, NextAction::Zero)
    }

    fn drawn(&mut self, rng: &mut impl Rng, actor_may_learn: bool, next: NextAction) -> SacStats {
        self.noise.draw(rng);
        let (batch, noise) = (
            std::mem::take(&mut self.batch),
            std::mem::take(&mut self.noise),
        );
        let stats = self.update_with(&batch, &noise, actor_may_learn, next);
        (self.batch, self.noise) = (batch, noise);
        stats
    }

    /// One update: critics, then actor (on the updated critics), then temperature, then targets. For
    /// the first `actor_delay` updates only the critics learn (the actor and temperature wait).
    pub fn update(&mut self, b: &SacBatch, noise: &SacNoise) -> SacStats {
        self.update_with(b, noise, true, NextAction::Policy)
    }

    /// [`Sac::update`], the actor's and temperature's steps only where `actor_may_learn`.
    fn update_with(
        &mut self,
        b: &SacBatch,
        noise: &SacNoise,
        actor_may_learn: bool,
        next: NextAction,
    ) -> SacStats {
        assert_eq!(b.len, self.cfg.batch_size, "batch size");
        let _flush = FlushSubnormals::on();
        let alpha = match &self.behaviour_prior {
            Some(p) => p.alpha,
            None => prc_common::math::exp(self.log_alpha),
        };
        let critic_updates = self.q1_opt.step as u64;
        let actor_learns = actor_may_learn && critic_updates >= self.cfg.actor_delay;
        self.critic_target(b, noise, actor_learns, alpha, next);
        let (q_loss, q_mean) = self.critic_step(b);
        let (actor_loss, entropy) = if actor_learns {
            let (actor_loss, mean_log_prob) = self.actor_step(b, &noise.current, alpha);
            if self.behaviour_prior.is_none() {
                self.temperature_step(mean_log_prob);
            }
            (actor_loss, -mean_log_prob)
        } else {
            (0.0, f64::NAN)
        };
        let tau = self.cfg.tau as f32;
        let (q1, q2, q1_target, q2_target) =
            (&self.q1, &self.q2, &mut self.q1_target, &mut self.q2_target);
        both(
            self.pair.as_mut(),
            || q1_target.polyak_from(q1, tau),
            || q2_target.polyak_from(q2, tau),
        );
        SacStats {
            q_loss,
            actor_loss,
            alpha: alpha as f64,
            q_mean,
            entropy,
        }
    }

    /// The critics' target into the workspace: r + γ (1 − term) (min Q_target(s', a') − α · penalty),
    /// a' ~ π(·|s') (with [`NextAction::Zero`]: a' = 0 and no penalty). When the actor learns this
    /// update, its pass on s (which the critics' step does not change) runs beside the one on s', for
    /// the actor step.
    fn critic_target(
        &mut self,
        b: &SacBatch,
        noise: &SacNoise,
        actor_learns: bool,
        alpha: f32,
        next_action: NextAction,
    ) {
        let (n, o_dim, a_dim) = (b.len, self.obs_dim, self.act_dim);
        let gamma = self.cfg.gamma as f32;
        let ws = &mut self.ws;
        let (actor, scale, unit_box) = (
            &self.actor,
            self.action_scale as f32,
            self.cfg.unit_box_entropy,
        );
        let (next_tape, next_sample) = (&mut ws.actor_next, &mut ws.sample_next);
        let mut next = || {
            sample(
                actor,
                &b.next_obs,
                &noise.next,
                n,
                scale,
                unit_box,
                next_tape,
                next_sample,
            )
        };
        if next_action == NextAction::Zero {
            debug_assert!(!actor_learns, "a' = 0 targets are for critic-only updates");
            ws.sample_next.action[..n * a_dim].fill(0.0);
        } else if actor_learns {
            let (tape, current) = (&mut ws.actor, &mut ws.sample);
            both(self.pair.as_mut(), next, || {
                sample(
                    actor,
                    &b.obs,
                    &noise.current,
                    n,
                    scale,
                    unit_box,
                    tape,
                    current,
                )
            });
        } else {
            next();
        }
        match next_action {
            NextAction::Zero => ws.penalty.fill(0.0),
            NextAction::Policy => penalty_at(self.behaviour_prior.as_mut(), b, ws, a_dim),
        }
        concat_rows(
            &b.next_obs,
            &ws.sample_next.action,
            o_dim,
            a_dim,
            &mut ws.sa,
        );
        scale_action_columns(
            &mut ws.sa[..n * (o_dim + a_dim)],
            o_dim,
            a_dim,
            self.critic_factor,
        );
        let (sa, q1_tape, q2_tape) = (&ws.sa, &mut ws.q1_target, &mut ws.q2_target);
        let (q1_net, q2_net) = (&self.q1_target, &self.q2_target);
        let (q1_next, q2_next) = both(
            self.pair.as_mut(),
            || q1_net.forward(sa, n, q1_tape),
            || q2_net.forward(sa, n, q2_tape),
        );
        for i in 0..n {
            let q_next = q1_next[i].min(q2_next[i]) - alpha * ws.penalty[i];
            ws.target[i] = b.rewards[i] + (1.0 - b.terminated[i]) * q_next * gamma;
        }
    }

    /// The critics' step on mean (Q_i(s, a) − target)², summed over the two; returns (loss, mean Q1).
    fn critic_step(&mut self, b: &SacBatch) -> (f64, f64) {
        let n = b.len;
        let ws = &mut self.ws;
        concat_rows(&b.obs, &b.actions, self.obs_dim, self.act_dim, &mut ws.sa);
        let width = self.obs_dim + self.act_dim;
        scale_action_columns(
            &mut ws.sa[..n * width],
            self.obs_dim,
            self.act_dim,
            self.critic_factor,
        );
        let (sa, target) = (&ws.sa[..n * width], &ws.target[..n]);
        let ((sq1, q1_sum), (sq2, _)) = both(
            self.pair.as_mut(),
            || {
                critic_descent(
                    &mut self.q1,
                    &mut self.q1_opt,
                    sa,
                    target,
                    &mut ws.q1,
                    &mut ws.grad_q1,
                )
            },
            || {
                critic_descent(
                    &mut self.q2,
                    &mut self.q2_opt,
                    sa,
                    target,
                    &mut ws.q2,
                    &mut ws.grad_q2,
                )
            },
        );
        (sq1 / n as f64 + sq2 / n as f64, q1_sum / n as f64)
    }

    /// The actor's step on mean(α · penalty(s, a) − min Q(s, a)), a ~ π(·|s) reparameterised; returns
    /// (loss, mean log π).
    fn actor_step(&mut self, b: &SacBatch, eps: &[f32], alpha: f32) -> (f64, f64) {
        let (n, o_dim, a_dim) = (b.len, self.obs_dim, self.act_dim);
        let anchor = self.anchor_weight();
        let ws = &mut self.ws;
        // The actor's pass on s was made beside the critics' target (`critic_target`).
        penalty(
            self.behaviour_prior.as_mut(),
            &b.obs,
            &ws.sample,
            n,
            a_dim,
            &mut ws.penalty,
        );
        concat_rows(&b.obs, &ws.sample.action, o_dim, a_dim, &mut ws.sa);
        scale_action_columns(
            &mut ws.sa[..n * (o_dim + a_dim)],
            o_dim,
            a_dim,
            self.critic_factor,
        );
        let (q1_net, q2_net, sa) = (&self.q1, &self.q2, &ws.sa);
        let (q1, q2) = both(
            self.pair.as_mut(),
            || q1_net.forward(sa, n, &mut ws.q1),
            || q2_net.forward(sa, n, &mut ws.q2),
        );
        let mut actor_loss = min_q_loss(
            alpha,
            &ws.penalty[..n],
            (q1, q2),
            (&mut ws.grad_q1[..n], &mut ws.grad_q2[..n]),
        );
        // The anchor's weight against the batch's mean |min Q| (held fixed), as TD3+BC scales its BC term.
        let anchor = if anchor > 0.0 {
            (anchor * mean_abs_min(q1, q2)) as f32
        } else {
            0.0
        };
        self.critics_input_backward(n);
        self.actor_output_gradient(n, eps, alpha);
        if anchor > 0.0 {
            actor_loss += if self.cfg.anchor_follow {
                self.incumbent_gradient(&b.obs, n, anchor)
            } else {
                self.anchor_gradient(n, anchor)
            };
        }
        let ws = &mut self.ws;
        self.actor.backward(
            &b.obs,
            &mut ws.actor,
            &ws.grad_actor,
            ParamGrads::Overwrite,
            None,
        );
        let actor_opt = &mut self.actor_opt;
        self.actor.update_params(|p, g| actor_opt.apply(p, g));
        let mean_log_prob = ws.sample.log_prob.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        (actor_loss, mean_log_prob)
    }

    /// The twin critics' backward passes to their inputs at the actor's actions (`ws.sa`, the
    /// gradients of the loss in `ws.grad_q1`, `ws.grad_q2`), then dL/d(action) from them.
    fn critics_input_backward(&mut self, n: usize) {
        let ws = &mut self.ws;
        let (q1_net, q2_net, sa) = (&mut self.q1, &mut self.q2, &ws.sa);
        let (grad_q1, grad_q2) = (&ws.grad_q1, &ws.grad_q2);
        both(
            self.pair.as_mut(),
            || {
                q1_net.backward(
                    sa,
                    &mut ws.q1,
                    grad_q1,
                    ParamGrads::Skip,
                    Some(&mut ws.grad_sa1),
                )
            },
            || {
                q2_net.backward(
                    sa,
                    &mut ws.q2,
                    grad_q2,
                    ParamGrads::Skip,
                    Some(&mut ws.grad_sa2),
                )
            },
        );
        self.critic_action_gradient(n);
    }

    /// dL/d(action) from the two critics' input gradients (their action columns, unscaled).
    fn critic_action_gradient(&mut self, n: usize) {
        let (o_dim, a_dim, ws) = (self.obs_dim, self.act_dim, &mut self.ws);
        let width = o_dim + a_dim;
        for i in 0..n {
            for d in 0..a_dim {
                let k = i * width + o_dim + d;
                ws.grad_action[i * a_dim + d] =
                    (ws.grad_sa1[k] + ws.grad_sa2[k]) * self.critic_factor;
            }
        }
    }

    /// dL/d(actor output) = [dL/d mean, dL/d raw log-std] from dL/d(action) (the critics' part, in the
    /// workspace) and the penalty's part, through the reparameterisation and the tanh squash.
    fn actor_output_gradient(&mut self, n: usize, eps: &[f32], alpha: f32) {
        let a_dim = self.act_dim;
        let ws = &mut self.ws;
        let g_lp = alpha / n as f32;
        // −α/n · d log π_b/d(a or u): a Gaussian prior on a, a tanh-Gaussian one on u (below).
        let mut prior_u = None;
        if let Some(p) = &self.behaviour_prior {
            let out = p.tape.output();
            if p.squashed {
                prior_u = Some(out);
            } else {
                for i in 0..n {
                    for d in 0..a_dim {
                        let mean = out[i * 2 * a_dim + d];
                        let log_std =
                            out[i * 2 * a_dim + a_dim + d].clamp(LOG_STD_MIN, LOG_STD_MAX);
                        let var = prc_common::math::exp(2.0 * log_std);
                        let k = i * a_dim + d;
                        ws.grad_action[k] += g_lp * (ws.sample.action[k] - mean) / var;
                    }
                }
            }
        }
        let s = &ws.sample;
        let scale = self.action_scale as f32;
        let squash_scale = if self.cfg.unit_box_entropy {
            1.0
        } else {
            scale
        };
        for i in 0..n {
            for d in 0..a_dim {
                let k = i * a_dim + d;
                let t = s.t[k];
                let one_minus_t2 = 1.0 - t * t;
                // u → a = scale·tanh(u); u → −ln(c·(1 − tanh²u) + 1e-6) in log π.
                let mut grad_u = ws.grad_action[k] * scale * one_minus_t2
                    + g_lp * 2.0 * t * squash_scale * one_minus_t2
                        / (squash_scale * one_minus_t2 + 1e-6);
                if let Some(out) = prior_u {
                    // −log π_b(a) = −log N(u; μ_b, σ_b) + ln(1 − t² + 1e-6): d/du.
                    let mean = out[i * 2 * a_dim + d];
                    let log_std = out[i * 2 * a_dim + a_dim + d].clamp(LOG_STD_MIN, LOG_STD_MAX);
                    grad_u += g_lp
                        * ((s.u[k] - mean) / prc_common::math::exp(2.0 * log_std)
                            - 2.0 * t * one_minus_t2 / (one_minus_t2 + 1e-6));
                }
                let row = i * 2 * a_dim;
                ws.grad_actor[row + d] = grad_u;
                // u = mean + exp(log_std)·ε, and log π holds −log_std directly.
                ws.grad_actor[row + a_dim + d] =
                    (grad_u * s.std[k] * eps[k] - g_lp) * s.in_range[k];
            }
        }
    }

    /// The anchor's weight at this actor update: `anchor`, falling linearly to 0 over `anchor_decay`.
    fn anchor_weight(&self) -> f64 {
        let (w, decay) = (self.cfg.anchor, self.cfg.anchor_decay);
        if self.cfg.anchor_follow {
            return w * self.incumbent.as_ref().map_or(1.0, |i| i.factor);
        }
        if decay == 0 {
            return w;
        }
        w * (1.0 - self.actor_opt.step as f64 / decay as f64).max(0.0)
    }

    /// Adds the anchor's dL/d mean, weight · 2 tanh(μ)(1 − tanh²μ) / n, to the actor's output gradient;
    /// returns its loss, weight · mean Σ_d tanh(μ_d)².
    fn anchor_gradient(&mut self, n: usize, weight: f32) -> f64 {
        let a_dim = self.act_dim;
        let ws = &mut self.ws;
        let out = ws.actor.output();
        let mut loss = 0.0f64;
        for i in 0..n {
            for d in 0..a_dim {
                let row = i * 2 * a_dim;
                let t = prc_common::math::tanh(out[row + d]);
                loss += (t * t) as f64;
                ws.grad_actor[row + d] += weight * 2.0 * t * (1.0 - t * t) / n as f32;
            }
        }
        weight as f64 * loss / n as f64
    }

    /// Adds the pull towards the incumbent's deterministic action, weight · 2 (tanh μ − tanh μ_inc)
    /// (1 − tanh²μ) / n, to the actor's output gradient; returns its loss, weight · mean Σ_d (tanh μ_d −
    /// tanh μ_inc,d)². The incumbent is the current policy when no evaluation has named one.
    fn incumbent_gradient(&mut self, obs: &[f32], n: usize, weight: f32) -> f64 {
        let (a_dim, b) = (self.act_dim, self.cfg.batch_size);
        let (actor, spec) = (&self.actor, &self.actor_spec);
        let inc = self
            .incumbent
            .get_or_insert_with(|| Incumbent::new(spec, actor.params(), f64::NAN, b));
        let target = inc.net.forward(obs, n, &mut inc.tape);
        let ws = &mut self.ws;
        let out = ws.actor.output();
        let mut loss = 0.0f64;
        for i in 0..n {
            let row = i * 2 * a_dim;
            for d in 0..a_dim {
                let t = prc_common::math::tanh(out[row + d]);
                let diff = t - prc_common::math::tanh(target[row + d]);
                loss += (diff * diff) as f64;
                ws.grad_actor[row + d] += weight * 2.0 * diff * (1.0 - t * t) / n as f32;
            }
        }
        weight as f64 * loss / n as f64
    }

    /// An evaluation of the policy `params` with learned-reward return `learned` (`anchor_follow`):
    /// a policy that matches or beats the incumbent's return becomes the incumbent and halves the
    /// anchor's weight; a worse one doubles it (up to `anchor`). Called at points fixed by the run's
    /// schedule, so that a lockstep run stays a function of its seed.
    pub fn evaluated(&mut self, params: &[f32], learned: f64) {
        if !self.cfg.anchor_follow || !learned.is_finite() {
            return;
        }
        let b = self.cfg.batch_size;
        match &mut self.incumbent {
            None => self.incumbent = Some(Incumbent::new(&self.actor_spec, params, learned, b)),
            // The incumbent's own evaluation (before the actor's first step).
            Some(inc) if inc.net.params() == params => inc.best = inc.best.max(learned),
            Some(inc) if inc.best.is_nan() || learned >= inc.best => {
                inc.net.load_flat(params);
                inc.best = learned;
                inc.factor *= 0.5;
            }
            Some(inc) => inc.factor = (inc.factor * 2.0).min(1.0),
        }
        if let Some(inc) = &self.incumbent {
            tracing::debug!(
                learned,
                best = inc.best,
                factor = inc.factor,
                "anchor incumbent"
            );
        }
    }

    /// The best learned return so far and the anchor's share of its weight (`anchor_follow`; the
    /// incumbent's network is in [`Sac::state_slots`]), for a checkpoint.
    pub fn incumbent_numbers(&self) -> Option<[f64; 2]> {
        self.incumbent.as_ref().map(|i| [i.best, i.factor])
    }

    pub fn set_incumbent_numbers(&mut self, [best, factor]: [f64; 2]) {
        if let Some(inc) = &mut self.incumbent {
            (inc.best, inc.factor) = (best, factor);
        }
    }

    /// The temperature's step on −mean(log α · (log π + target entropy)).
    fn temperature_step(&mut self, mean_log_prob: f64) {
        let grad = [-(mean_log_prob + self.target_entropy) as f32];
        let mut param = [self.log_alpha];
        self.alpha_opt.apply(&mut param, &grad);
        self.log_alpha = param[0];
    }

    pub fn num_policy_params(&self) -> usize {
        self.actor_spec.num_params()
    }

    /// The actor's parameters in the shared flat layout (what actors receive).
    pub fn write_policy(&self, out: &mut [f32]) {
        out.copy_from_slice(self.actor.params());
    }

    /// The actor's parameters, borrowed.
    pub fn policy(&self) -> &[f32] {
        self.actor.params()
    }

    /// Sets the log-std head to `value` in every state (zero weights, bias `value`).
    pub fn set_log_std_head(&mut self, value: f32) {
        let a = self.act_dim;
        let mut last = self.actor.param_tensors_mut().into_iter().rev().take(2);
        let (_, bias) = last.next().expect("a bias");
        let (shape, weight) = last.next().expect("a weight");
        bias[a..].fill(value);
        weight[a * shape[1]..].fill(0.0);
        self.actor.sync();
    }

    /// Zeroes the weights and biases of the actor's mean outputs: its deterministic action is then
    /// scale · tanh(0) = 0 in every state (PRC's agent starts at the clone), its log-std head untouched.
    pub fn zero_mean_head(&mut self) {
        let a = self.act_dim;
        let last = self
            .actor
            .param_tensors_mut()
            .into_iter()
            .rev()
            .take(2)
            .collect::<Vec<_>>();
        // Reversed: the last layer's bias, then its weight (2A × hidden, mean rows first).
        let mut it = last.into_iter();
        let (_, bias) = it.next().expect("a bias");
        let (shape, weight) = it.next().expect("a weight");
        bias[..a].fill(0.0);
        weight[..a * shape[1]].fill(0.0);
        self.actor.sync();
    }

    /// Loads the policy from a flat vector (a clone's weights, tests).
    pub fn read_policy(&mut self, flat: &[f32]) {
        self.actor.load_flat(flat);
    }

    /// Every tensor of the learner's state (networks, targets, temperature, optimiser moments), named as
    /// the checkpoints of the libtorch learner named them. Call [`Sac::state_restored`] after writing.
    pub fn state_slots(&mut self) -> Vec<StateSlot<'_>> {
        let mut out = vec![];
        if self.cfg.anchor_follow {
            // Before the first actor step the incumbent is the actor as it stands.
            let (actor, spec, b) = (&self.actor, &self.actor_spec, self.cfg.batch_size);
            self.incumbent
                .get_or_insert_with(|| Incumbent::new(spec, actor.params(), f64::NAN, b));
        }
        let Sac {
            actor,
            q1,
            q2,
            q1_target,
            q2_target,
            log_alpha,
            actor_opt,
            q1_opt,
            q2_opt,
            alpha_opt,
            incumbent,
            ..
        } = self;
        let (a_m, a_v) = (
            actor.split_tensors(&mut actor_opt.m),
            actor.split_tensors(&mut actor_opt.v),
        );
        let (q1_m, q1_v) = (
            q1.split_tensors(&mut q1_opt.m),
            q1.split_tensors(&mut q1_opt.v),
        );
        let (q2_m, q2_v) = (
            q2.split_tensors(&mut q2_opt.m),
            q2.split_tensors(&mut q2_opt.v),
        );
        push_slots(&mut out, "actor", actor.param_tensors_mut());
        push_slots(&mut out, "q1", q1.param_tensors_mut());
        push_slots(&mut out, "q2", q2.param_tensors_mut());
        push_slots(&mut out, "q1_target", q1_target.param_tensors_mut());
        push_slots(&mut out, "q2_target", q2_target.param_tensors_mut());
        push_slots(
            &mut out,
            "log_alpha",
            [(vec![1], std::slice::from_mut(log_alpha))],
        );
        push_slots(&mut out, "actor_opt", a_m.into_iter().chain(a_v));
        if let Some(inc) = incumbent {
            push_slots(&mut out, "anchor_incumbent", inc.net.param_tensors_mut());
        }
        push_slots(
            &mut out,
            "q_opt",
            q1_m.into_iter().chain(q2_m).chain(q1_v).chain(q2_v),
        );
        let (m, v) = (&mut alpha_opt.m, &mut alpha_opt.v);
        push_slots(
            &mut out,
            "alpha_opt",
            [(vec![1], m.as_mut_slice()), (vec![1], v.as_mut_slice())],
        );
        out
    }

    /// Refreshes what is derived from the parameters after [`Sac::state_slots`] were written.
    pub fn state_restored(&mut self) {
        if let Some(inc) = &mut self.incumbent {
            inc.net.sync();
        }
        for net in [
            &mut self.actor,
            &mut self.q1,
            &mut self.q2,
            &mut self.q1_target,
            &mut self.q2_target,
        ] {
            net.sync();
        }
    }

    /// Optimiser step counters (actor, q, alpha), for checkpoints.
    pub fn optimizer_steps(&self) -> [i64; 3] {
        [self.actor_opt.step, self.q1_opt.step, self.alpha_opt.step]
    }

    pub fn set_optimizer_steps(&mut self, steps: [i64; 3]) {
        self.actor_opt.step = steps[0];
        self.q1_opt.step = steps[1];
        self.q2_opt.step = steps[1];
        self.alpha_opt.step = steps[2];
    }

    /// The deterministic action scale · tanh(mean) of each observation row (tests, evaluation).
    pub fn deterministic_actions(&mut self, obs: &[f32]) -> Vec<f32> {
        let n = obs.len() / self.obs_dim;
        let mut tape = self.actor.tape(n);
        let out = self.actor.forward(obs, n, &mut tape);
        let a = self.act_dim;
        (0..n * a)
            .map(|k| {
                self.action_scale as f32 * prc_common::math::tanh(out[(k / a) * 2 * a + k % a])
            })
            .collect()
    }
}

/// −N·scale, shifted by N·ln r when log π is measured on the r-scaled box (so that the policy is as
/// spread relative to its box as standard SAC's −N is in [-1, 1]^N).
fn target_entropy(cfg: &SacConfig, act_dim: usize, action_scale: f64) -> f64 {
    let base = -cfg.target_entropy_scale * act_dim as f64;
    if cfg.unit_box_entropy {
        base
    } else {
        base + act_dim as f64 * prc_common::math::ln64(action_scale)
    }
}

/// `out` rows = [left row, right row].
/// What the critics' action input is multiplied by: 1 / scale with `critic_unit_box`, else 1.
pub fn critic_action_factor(cfg: &SacConfig, action_scale: f64) -> f64 {
    if cfg.critic_unit_box {
        1.0 / action_scale
    } else {
        1.0
    }
}

/// Multiplies the action columns (after the first `o` of each row of `o + a`) of `sa` by `factor`.
fn scale_action_columns(sa: &mut [f32], o: usize, a: usize, factor: f32) {
    if factor != 1.0 {
        for row in sa.chunks_exact_mut(o + a) {
            row[o..].iter_mut().for_each(|x| *x *= factor);
        }
    }
}

/// Runs `first` and `second`, on two threads when a helper is given.
fn both<A, B: Send>(
    pair: Option<&mut Pair>,
    first: impl FnOnce() -> A,
    second: impl FnOnce() -> B + Send,
) -> (A, B) {
    match pair {
        Some(pair) => pair.join(first, second),
        None => (first(), second()),
    }
}

/// One critic's step on mean (Q(s, a) − target)²: returns (Σ squared error, Σ Q).
fn critic_descent(
    net: &mut Mlp,
    opt: &mut FlatAdam,
    sa: &[f32],
    target: &[f32],
    tape: &mut Tape,
    grad: &mut [f32],
) -> (f64, f64) {
    let n = target.len();
    let q = net.forward(sa, n, tape);
    let mut sq = 0.0f64;
    for ((g, &qi), &t) in grad.iter_mut().zip(q).zip(target) {
        let d = qi - t;
        sq += (d * d) as f64;
        *g = 2.0 * d / n as f32;
    }
    let q_sum = q.iter().map(|&x| x as f64).sum();
    net.backward(sa, tape, grad, ParamGrads::Overwrite, None);
    net.update_params(|p, g| opt.apply(p, g));
    (sq, q_sum)
}

/// The actor's loss mean(α · penalty − min(q1, q2)) over the batch, and its gradient in q1 and q2
/// (d(−min)/dq, split evenly on a tie as libtorch's `minimum` does).
fn min_q_loss(
    alpha: f32,
    penalty: &[f32],
    (q1, q2): (&[f32], &[f32]),
    (grad_q1, grad_q2): (&mut [f32], &mut [f32]),
) -> f64 {
    let n = penalty.len();
    let g = -1.0 / n as f32;
    let mut loss = 0.0f64;
    for i in 0..n {
        loss += (alpha * penalty[i] - q1[i].min(q2[i])) as f64;
        (grad_q1[i], grad_q2[i]) = match q1[i].partial_cmp(&q2[i]) {
            Some(std::cmp::Ordering::Less) => (g, 0.0),
            Some(std::cmp::Ordering::Greater) => (0.0, g),
            _ => (0.5 * g, 0.5 * g),
        };
    }
    loss / n as f64
}

/// Mean over rows of |min(q1, q2)|.
fn mean_abs_min(q1: &[f32], q2: &[f32]) -> f64 {
    let sum: f64 = q1.iter().zip(q2).map(|(a, b)| a.min(*b).abs() as f64).sum();
    sum / q1.len().max(1) as f64
}

fn concat_rows(left: &[f32], right: &[f32], l: usize, r: usize, out: &mut [f32]) {
    for ((row, a), b) in out
        .chunks_exact_mut(l + r)
        .zip(left.chunks_exact(l))
        .zip(right.chunks_exact(r))
    {
        row[..l].copy_from_slice(a);
        row[l..].copy_from_slice(b);
    }
}

/// The reparameterised sample a = scale · tanh(mean + std · ε) of `obs` and its log-density (on the unit
/// box or on the scaled one), the actor's activations left on `tape` for its backward pass.
#[allow(clippy::too_many_arguments)]
fn sample(
    actor: &Mlp,
    obs: &[f32],
    eps: &[f32],
    n: usize,
    scale: f32,
    unit_box: bool,
    tape: &mut Tape,
    s: &mut Sample,
) {
    let out = actor.forward(obs, n, tape);
    let a = eps.len() / n;
    let squash_scale = if unit_box { 1.0 } else { scale };
    for i in 0..n {
        let row = &out[i * 2 * a..(i + 1) * 2 * a];
        let mut lp = 0.0f32;
        for d in 0..a {
            let k = i * a + d;
            let raw = row[a + d];
            let log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX);
            s.in_range[k] = (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw) as u8 as f32;
            let std = prc_common::math::exp(log_std);
            let u = row[d] + std * eps[k];
            // Within an ulp (not the layers' rational tanh): 1 − t² near saturation needs every bit of t.
            let t = prc_common::math::tanh(u);
            s.std[k] = std;
            s.u[k] = u;
            s.t[k] = t;
            s.action[k] = scale * t;
            lp += gaussian_log_density(eps[k], log_std) - tanh_log_jacobian(t, squash_scale);
        }
        s.log_prob[i] = lp;
    }
}

/// log π(a|s) − log π_b(a|s) under the behaviour prior, or log π(a|s) without one.
/// [`penalty`] of the next observations' sampled actions, into the workspace.
fn penalty_at(prior: Option<&mut BehaviourPrior>, b: &SacBatch, ws: &mut Workspace, a: usize) {
    penalty(
        prior,
        &b.next_obs,
        &ws.sample_next,
        b.len,
        a,
        &mut ws.penalty,
    );
}

fn penalty(
    prior: Option<&mut BehaviourPrior>,
    obs: &[f32],
    s: &Sample,
    n: usize,
    a: usize,
    out: &mut [f32],
) {
    out.copy_from_slice(&s.log_prob);
    if let Some(p) = prior {
        let net_out = p.net.forward(obs, n, &mut p.tape);
        for i in 0..n {
            let mut lp_b = 0.0f32;
            for d in 0..a {
                let k = i * a + d;
                let mean = net_out[i * 2 * a + d];
                let log_std = net_out[i * 2 * a + a + d].clamp(LOG_STD_MIN, LOG_STD_MAX);
                if p.squashed {
                    let t = s.t[k];
                    let z = (s.u[k] - mean) / prc_common::math::exp(log_std);
                    lp_b += gaussian_log_density(z, log_std) - tanh_log_jacobian(t, 1.0);
                } else {
                    let z = (s.action[k] - mean) / prc_common::math::exp(log_std);
                    lp_b += gaussian_log_density(z, log_std);
                }
            }
            out[i] -= lp_b;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(feature = "reference")]
    use crate::algo::reference::sac::SacReference;
    #[cfg(feature = "reference")]
    use tch::Tensor;

    fn random_batch(n: usize, o: usize, a: usize, seed: u64) -> SacBatch {
        use rand::SeedableRng;
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(seed);
        let mut b = SacBatch::new(n, o, a);
        for x in b.obs.iter_mut().chain(b.next_obs.iter_mut()) {
            *x = rng.random_range(-1.0..1.0);
        }
        for x in b.actions.iter_mut() {
            *x = rng.random_range(-0.99..0.99);
        }
        for x in b.rewards.iter_mut() {
            *x = rng.random_range(-1.0..2.0);
        }
        for x in b.terminated.iter_mut() {
            *x = (rng.random::<f32>() < 0.1) as u8 as f32;
        }
        b
    }

    #[cfg(feature = "reference")]
    fn tensors(b: &SacBatch, o: usize, a: usize) -> crate::algo::reference::sac::Batch {
        let n = b.len as i64;
        crate::algo::reference::sac::Batch {
            obs: Tensor::from_slice(&b.obs).view([n, o as i64]),
            actions: Tensor::from_slice(&b.actions).view([n, a as i64]),
            rewards: Tensor::from_slice(&b.rewards),
            next_obs: Tensor::from_slice(&b.next_obs).view([n, o as i64]),
            terminated: Tensor::from_slice(&b.terminated),
        }
    }

    #[cfg(feature = "reference")]
    /// The greatest ‖x − y‖ / ‖y‖ over the networks of the two learners' states (each network's
    /// parameters as one vector: actor, critics, targets, temperature; or each optimiser's moments),
    /// with the network's name. A network as a whole, because a single ReLU input within rounding of 0
    /// sends one row's gradient down the other branch in one of the two, which moves a handful of
    /// entries by a step's size: visible in a 64-entry bias, not in the network.
    fn state_gap(native: &mut Sac, reference: &SacReference, moments: bool) -> (f64, String) {
        let theirs = reference.state_tensors();
        let mut sums: Vec<(String, f64, f64)> = vec![];
        for (name, _, ours) in native.state_slots() {
            if name.contains("_opt") != moments {
                continue;
            }
            let (_, t) = theirs.iter().find(|(n, _)| *n == name).expect("same names");
            let t: Vec<f32> = Vec::try_from(t.detach().flatten(0, -1)).unwrap();
            let net = name.split('.').next().unwrap().to_string();
            let (sq, diff) = ours
                .iter()
                .zip(&t)
                .fold((0.0, 0.0), |(sq, diff), (&x, &y)| {
                    (
                        sq + (y as f64).powi(2),
                        diff + (x as f64 - y as f64).powi(2),
                    )
                });
            match sums.iter_mut().find(|(n, _, _)| *n == net) {
                Some(entry) => {
                    entry.1 += sq;
                    entry.2 += diff;
                }
                None => sums.push((net, sq, diff)),
            }
        }
        sums.into_iter()
            .map(|(net, sq, diff)| ((diff / sq.max(1e-30)).sqrt(), net))
            .fold((0.0, String::new()), |a, b| if b.0 > a.0 { b } else { a })
    }

    #[cfg(feature = "reference")]
    /// Copies the reference's whole state into the native learner.
    fn synchronise(native: &mut Sac, reference: &SacReference) {
        let theirs = reference.state_tensors();
        for (name, _, slot) in native.state_slots() {
            let (_, t) = theirs.iter().find(|(n, _)| *n == name).unwrap();
            slot.copy_from_slice(&Vec::<f32>::try_from(t.detach().flatten(0, -1)).unwrap());
        }
        native.state_restored();
    }

    fn config(unit_box: bool, n: usize) -> SacConfig {
        SacConfig {
            batch_size: n,
            unit_box_entropy: unit_box,
            critic_unit_box: unit_box,
            ..SacConfig::default()
        }
    }

    /// A fixed prior for the KL penalty's tests.
    fn prior(spec: &MlpSpec) -> Vec<f32> {
        (0..spec.num_params())
            .map(|i| ((i % 17) as f32 - 8.0) * 0.02)
            .collect()
    }

    /// SAC on 11-dimensional observations and 3-dimensional actions, with the KL penalty towards
    /// [`prior`] when `kl`.
    fn native(scale: f64, unit_box: bool, kl: bool, n: usize) -> Sac {
        let mut native = Sac::new(config(unit_box, n), 11, 3, scale, &mut InitRng::new(11));
        if kl {
            let spec = native.actor_spec.clone();
            native
                .set_behaviour_prior(&spec, &prior(&spec), 0.1, false)
                .unwrap();
        }
        native
    }

    /// [`native`] and the reference, holding the same state.
    #[cfg(feature = "reference")]
    fn pair(scale: f64, unit_box: bool, kl: bool, n: usize) -> (Sac, SacReference) {
        let mut native = native(scale, unit_box, kl, n);
        tch::manual_seed(11);
        let mut reference = SacReference::new(config(unit_box, n), 11, 3, scale);
        synchronise(&mut native, &reference);
        if kl {
            let spec = native.actor_spec.clone();
            reference
                .set_behaviour_prior(&spec, &prior(&spec), 0.1)
                .unwrap();
        }
        (native, reference)
    }

    #[cfg(feature = "reference")]
    fn step_both(
        native: &mut Sac,
        reference: &mut SacReference,
        u: u64,
        noise: &SacNoise,
    ) -> (SacStats, SacStats) {
        let (o, a, n) = (native.obs_dim, native.act_dim, native.cfg.batch_size);
        let b = random_batch(n, o, a, u);
        let ours = native.update(&b, noise);
        let theirs = reference.update_with_noise(
            &tensors(&b, o, a),
            &Tensor::from_slice(&noise.next).view([n as i64, a as i64]),
            &Tensor::from_slice(&noise.current).view([n as i64, a as i64]),
        );
        (ours, theirs)
    }

    /// The twin critics on two threads compute exactly what one thread does: after each of 40 updates
    /// (the actor's among them) every parameter, moment and reported loss is bit for bit the same, plain
    /// and with the KL penalty.
    #[test]
    fn two_threads_compute_exactly_what_one_does() {
        for kl in [false, true] {
            let mut one = native(1.0, false, kl, 64);
            let mut two = native(1.0, false, kl, 64);
            two.use_two_threads();
            let mut rng = <prc_common::rng::ChaCha12Rng as rand::SeedableRng>::seed_from_u64(5);
            let mut noise = SacNoise::new(64, 3);
            for u in 0..40 {
                noise.draw(&mut rng);
                let b = random_batch(64, 11, 3, u);
                let (s1, s2) = (one.update(&b, &noise), two.update(&b, &noise));
                let bits = |s: &SacStats| {
                    [s.q_loss, s.actor_loss, s.q_mean, s.entropy, s.alpha].map(f64::to_bits)
                };
                assert_eq!(bits(&s1), bits(&s2), "update {u}, kl {kl}: losses");
                let theirs: Vec<(String, Vec<f32>)> = two
                    .state_slots()
                    .into_iter()
                    .map(|(name, _, data)| (name, data.to_vec()))
                    .collect();
                for ((name, _, ours), (_, twin)) in one.state_slots().into_iter().zip(&theirs) {
                    let same = ours
                        .iter()
                        .zip(twin)
                        .all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(same, "update {u}, kl {kl}: {name} differs");
                }
            }
            assert!(
                one.optimizer_steps()[0] > 0,
                "the actor learned in these updates"
            );
        }
    }

    #[cfg(feature = "reference")]
    /// 60 updates of the native learner and of the libtorch reference, each from the same state, batch
    /// and noise: after every update each network's parameters (actor, critics, targets, temperature)
    /// are within 1e-5 of the reference's (relative, as a vector) and each reported loss within 1e-5.
    /// The optimisers' moments carry the raw gradients, which a flipped ReLU branch (see `state_gap`)
    /// changes by more: within 1e-4 but for at most 3 of the 60 updates, and within 1e-2 always. Plain SAC, PRC's box of radius 0.2 (both entropy conventions), and the
    /// KL two-step penalty.
    #[test]
    fn each_native_update_matches_the_libtorch_reference() {
        let _rng = crate::torch_rng_lock();
        use rand::SeedableRng;
        for (scale, unit_box, kl) in [
            (1.0, false, false),
            (0.2, false, false),
            (0.2, true, false),
            (1.0, false, true),
        ] {
            let (mut native, mut reference) = pair(scale, unit_box, kl, 64);
            let mut noise = SacNoise::new(64, 3);
            let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(3);
            let mut flipped = 0;
            for u in 0..60 {
                synchronise(&mut native, &reference);
                noise.draw(&mut rng);
                let (ours, theirs) = step_both(&mut native, &mut reference, u, &noise);
                let what = format!("scale {scale}, unit box {unit_box}, kl {kl}, update {u}");
                for (x, y, name) in [
                    (ours.q_loss, theirs.q_loss, "q loss"),
                    (ours.actor_loss, theirs.actor_loss, "actor loss"),
                    (ours.entropy, theirs.entropy, "entropy"),
                ] {
                    assert!(
                        (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                        "{what}: {name} {x} vs {y}"
                    );
                }
                let (gap, name) = state_gap(&mut native, &reference, false);
                assert!(gap <= 1e-5, "{what}: {name} differs by {gap:e}");
                let (gap, name) = state_gap(&mut native, &reference, true);
                assert!(gap <= 1e-2, "{what}: {name} differs by {gap:e}");
                flipped += (gap > 1e-4) as usize;
            }
            assert!(
                flipped <= 3,
                "{flipped} of 60 updates moved an optimiser's moments by > 1e-4"
            );
            // The comparison can fail: one more update on one side only shows up.
            native.update(&random_batch(64, 11, 3, 99), &noise);
            assert!(state_gap(&mut native, &reference, false).0 > 1e-4);
        }
    }

    #[cfg(feature = "reference")]
    /// 60 consecutive updates of both learners from one start: every network's parameters stay within
    /// 1e-5 of the reference's.
    #[test]
    fn sixty_native_updates_in_a_row_follow_the_libtorch_reference() {
        let _rng = crate::torch_rng_lock();
        use rand::SeedableRng;
        let (mut native, mut reference) = pair(1.0, false, false, 64);
        let mut noise = SacNoise::new(64, 3);
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(3);
        for u in 0..60 {
            noise.draw(&mut rng);
            step_both(&mut native, &mut reference, u, &noise);
        }
        let (gap, name) = state_gap(&mut native, &reference, false);
        assert!(gap <= 1e-5, "{name} differs by {gap:e}");
    }

    #[test]
    fn the_kl_penalty_pulls_the_actor_towards_the_behaviour_prior() {
        // A prior whose mean action is 0.8 everywhere (zero weights; bias 0.8 for a Gaussian, atanh 0.8
        // for a tanh-Gaussian; log-std −2), reward 0: the only signal is the KL term, so the actor's
        // deterministic action must move towards 0.8.
        for squashed in [false, true] {
            let mut init = InitRng::new(1);
            let (o, a) = (3, 1);
            let mut sac = Sac::new(
                SacConfig {
                    hidden: vec![16],
                    ..SacConfig::default()
                },
                o,
                a,
                1.0,
                &mut init,
            );
            let prior_spec = sac.actor_spec.clone();
            let mut prior = vec![0f32; prior_spec.num_params()];
            let n = prior.len();
            prior[n - 2] = if squashed { 0.8f32.atanh() } else { 0.8 }; // output bias: mean
            prior[n - 1] = -2.0; // output bias: log-std
            sac.set_behaviour_prior(&prior_spec, &prior, 0.1, squashed)
                .unwrap();
            use rand::SeedableRng;
            let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
            let mut batch = SacBatch::new(256, o, a);
            for x in batch.obs.iter_mut() {
                *x = rng.sample(StandardNormal);
            }
            batch.next_obs = batch.obs.clone();
            batch.terminated.fill(1.0);
            let obs = batch.obs.clone();
            let mean_action = |sac: &mut Sac| {
                let acts = sac.deterministic_actions(&obs);
                acts.iter().sum::<f32>() / acts.len() as f32
            };
            let before = mean_action(&mut sac);
            *sac.batch_mut() = batch;
            for _ in 0..600 {
                sac.update_drawn(&mut rng);
            }
            let after = mean_action(&mut sac);
            assert!(
                (after - 0.8).abs() < 0.1 && (before - 0.8).abs() > 0.3,
                "squashed {squashed}: before {before}, after {after}"
            );
        }
    }

    /// With the actor equal to a tanh-Gaussian prior, log π − log π_b is 0 for every sample (the squash
    /// terms cancel): the KL penalty of the critic target and of the actor loss vanishes.
    #[test]
    fn a_tanh_gaussian_prior_equal_to_the_actor_costs_nothing() {
        let mut init = InitRng::new(4);
        let mut sac = Sac::new(SacConfig::default(), 11, 3, 1.0, &mut init);
        let spec = sac.actor_spec.clone();
        let params = sac.policy().to_vec();
        sac.set_behaviour_prior(&spec, &params, 0.5, true).unwrap();
        let n = sac.cfg.batch_size;
        let mut noise = SacNoise::new(n, 3);
        use rand::SeedableRng;
        noise.draw(&mut prc_common::rng::ChaCha12Rng::seed_from_u64(2));
        let b = random_batch(n, 11, 3, 5);
        let ws = &mut sac.ws;
        sample(
            &sac.actor,
            &b.obs,
            &noise.current,
            n,
            1.0,
            false,
            &mut ws.actor,
            &mut ws.sample,
        );
        penalty(
            sac.behaviour_prior.as_mut(),
            &b.obs,
            &ws.sample,
            n,
            3,
            &mut ws.penalty,
        );
        let worst = ws.penalty.iter().fold(0f32, |m, p| m.max(p.abs()));
        assert!(worst < 1e-4, "penalty {worst}");
        // A prior elsewhere costs something.
        let mut other = params.clone();
        let k = other.len() - 1;
        other[k] += 1.0;
        sac.set_behaviour_prior(&spec, &other, 0.5, true).unwrap();
        let ws = &mut sac.ws;
        penalty(
            sac.behaviour_prior.as_mut(),
            &b.obs,
            &ws.sample,
            n,
            3,
            &mut ws.penalty,
        );
        assert!(ws.penalty.iter().any(|p| p.abs() > 1e-2));
    }

    /// An actor initialised from a tanh-Gaussian clone's weights plays its mean action tanh(μ_b(s))
    /// (within 1e-5), and PRC's zeroed mean head plays a' = 0 exactly.
    #[test]
    fn actors_start_at_the_clones_they_are_initialised_from() {
        let mut init = InitRng::new(8);
        let mut sac = Sac::new(SacConfig::default(), 11, 3, 1.0, &mut init);
        let spec = sac.actor_spec.clone();
        let clone: Vec<f32> = (0..spec.num_params())
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.004)
            .collect();
        sac.read_policy(&clone);
        let obs: Vec<f32> = (0..55).map(|i| (i as f32 * 0.23).cos()).collect();
        let mut net = prc_common::nets::inference::MlpForward::new(&spec, 5);
        net.load_flat(&clone).unwrap();
        let out = net.forward(&obs, 5).to_vec();
        for (k, a) in sac.deterministic_actions(&obs).iter().enumerate() {
            let want = out[(k / 3) * 6 + k % 3].tanh();
            assert!((a - want).abs() < 1e-5, "{a} vs {want}");
        }
        let mut prc = Sac::new(SacConfig::default(), 11, 3, 0.2, &mut init);
        prc.zero_mean_head();
        assert!(prc.deterministic_actions(&obs).iter().all(|&a| a == 0.0));
    }

    #[test]
    fn native_policy_and_actor_agree_on_the_deterministic_action() {
        use prc_common::policy::{Policy, PolicyKind};
        use rand::SeedableRng;
        let mut init = InitRng::new(0);
        let mut sac = Sac::new(SacConfig::default(), 11, 3, 0.3, &mut init);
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
            &mut prc_common::rng::ChaCha12Rng::seed_from_u64(0),
            &mut a,
            &mut lp,
        );
        let ours = sac.deterministic_actions(&obs);
        for (x, y) in a.iter().zip(&ours) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
            assert!(x.abs() <= 0.3);
        }
    }

    #[test]
    fn log_prob_matches_the_change_of_variables() {
        // One dimension, scale s: a = s tanh(u), u ~ N(μ, σ). On the scaled box
        // log p(a) = log N(u) − log(s (1 − tanh²u)); on the unit box the s drops out.
        let mut init = InitRng::new(1);
        for unit_box in [false, true] {
            let sac = Sac::new(SacConfig::default(), 2, 1, 0.5, &mut init);
            let obs = [0.3f32, -0.2];
            let mut tape = sac.actor.tape(1);
            let mut s = Sample::new(1, 1);
            sample(
                &sac.actor,
                &obs,
                &[0.7],
                1,
                0.5,
                unit_box,
                &mut tape,
                &mut s,
            );
            let out = tape.output();
            let (mu, log_std) = (out[0] as f64, (out[1] as f64).clamp(-5.0, 2.0));
            let a = s.action[0] as f64;
            let u = (a / 0.5).atanh();
            let z = (u - mu) / log_std.exp();
            let c = if unit_box { 1.0 } else { 0.5 };
            let expected = -0.5 * z * z
                - log_std
                - 0.5 * (2.0 * std::f64::consts::PI).ln()
                - (c * (1.0 - (a / 0.5).powi(2)) + 1e-6).ln();
            assert!(
                (s.log_prob[0] as f64 - expected).abs() < 1e-3,
                "{} vs {expected}",
                s.log_prob[0]
            );
        }
    }

    #[test]
    fn terminations_are_not_bootstrapped() {
        // With zero critics the target of a terminal row is r: q = 0 before the step, so
        // q_loss = 2 · (0 − 2)² = 8 exactly when the next value is cut.
        let mut init = InitRng::new(3);
        let cfg = SacConfig {
            batch_size: 1,
            ..Default::default()
        };
        let mut sac = Sac::new(cfg, 2, 1, 1.0, &mut init);
        for net in [
            &mut sac.q1,
            &mut sac.q2,
            &mut sac.q1_target,
            &mut sac.q2_target,
        ] {
            net.update_params(|p, _| p.fill(0.0));
        }
        let batch = |term: f32| SacBatch {
            len: 1,
            obs: vec![0.1, 0.2],
            actions: vec![0.5],
            rewards: vec![2.0],
            next_obs: vec![0.3, 0.4],
            terminated: vec![term],
        };
        let noise = SacNoise {
            next: vec![0.3],
            current: vec![-0.1],
        };
        let terminal = sac.update(&batch(1.0), &noise);
        assert!((terminal.q_loss - 8.0).abs() < 1e-6, "{}", terminal.q_loss);
        // The same row not terminated bootstraps −α log π of the next action: another loss.
        for net in [
            &mut sac.q1,
            &mut sac.q2,
            &mut sac.q1_target,
            &mut sac.q2_target,
        ] {
            net.update_params(|p, _| p.fill(0.0));
        }
        let open = sac.update(&batch(0.0), &noise);
        assert!((open.q_loss - 8.0).abs() > 1e-3, "{}", open.q_loss);
    }

    /// The pre-fit's target at a' = 0: r + γ (1 − term) min(Q1_target, Q2_target)(s′, 0), no entropy
    /// term, the actor untouched; SAC's own target on the same rows is another.
    #[test]
    fn a_zero_action_target_is_the_value_of_always_acting_zero() {
        let (o, a, n) = (5, 2, 8);
        let cfg = SacConfig {
            batch_size: n,
            hidden: vec![16, 16],
            ..Default::default()
        };
        let mut sac = Sac::new(cfg, o, a, 0.5, &mut InitRng::new(9));
        let b = random_batch(n, o, a, 4);
        let noise = SacNoise {
            next: vec![0.7; n * a],
            current: vec![-0.2; n * a],
        };
        let mut sa = vec![0f32; n * (o + a)];
        for i in 0..n {
            sa[i * (o + a)..i * (o + a) + o].copy_from_slice(&b.next_obs[i * o..(i + 1) * o]);
        }
        let (mut t1, mut t2) = (sac.q1_target.tape(n), sac.q2_target.tape(n));
        let q1 = sac.q1_target.forward(&sa, n, &mut t1).to_vec();
        let q2 = sac.q2_target.forward(&sa, n, &mut t2).to_vec();
        let gamma = sac.cfg.gamma as f32;
        let expected: Vec<f32> = (0..n)
            .map(|i| b.rewards[i] + (1.0 - b.terminated[i]) * q1[i].min(q2[i]) * gamma)
            .collect();
        let actor = sac.policy().to_vec();
        sac.update_with(&b, &noise, false, NextAction::Zero);
        assert_eq!(sac.ws.target[..n], expected[..]);
        assert_eq!(sac.policy(), &actor[..], "the actor waits");
        let mut soft = Sac::new(sac.cfg.clone(), o, a, 0.5, &mut InitRng::new(9));
        soft.update_with(&b, &noise, false, NextAction::Policy);
        assert_ne!(soft.ws.target[..n], expected[..]);
    }

    /// The anchor's term on its own: loss w · mean Σ_d tanh(μ_d)², gradient w · 2 tanh μ (1 − tanh²μ) / n
    /// on each mean output and none on the log-std outputs.
    #[test]
    fn the_anchor_term_matches_hand_computation() {
        let (o, a, n) = (4, 2, 16);
        let cfg = SacConfig {
            batch_size: n,
            hidden: vec![16, 16],
            ..Default::default()
        };
        let mut sac = Sac::new(cfg, o, a, 0.5, &mut InitRng::new(5));
        let b = random_batch(n, o, a, 8);
        let out = sac.actor.forward(&b.obs, n, &mut sac.ws.actor).to_vec();
        sac.ws.grad_actor.fill(0.0);
        let loss = sac.anchor_gradient(n, 0.3);
        let mut expected = 0.0f64;
        for i in 0..n {
            for d in 0..a {
                let t = (out[i * 2 * a + d] as f64).tanh();
                expected += t * t;
                let g = 0.3 * 2.0 * t * (1.0 - t * t) / n as f64;
                assert!((sac.ws.grad_actor[i * 2 * a + d] as f64 - g).abs() < 1e-7);
                assert_eq!(sac.ws.grad_actor[i * 2 * a + a + d], 0.0);
            }
        }
        assert!(expected > 1e-3, "a random actor is off centre");
        assert!((loss - 0.3 * expected / n as f64).abs() < 1e-6, "{loss}");
    }

    /// The pull towards the incumbent on its own: loss w · mean Σ_d (tanh μ_d − tanh μ_inc,d)²,
    /// gradient w · 2 (tanh μ − tanh μ_inc)(1 − tanh²μ) / n on the means only.
    #[test]
    fn the_pull_towards_the_incumbent_matches_hand_computation() {
        let (o, a, n) = (4, 2, 16);
        let cfg = SacConfig {
            batch_size: n,
            hidden: vec![16, 16],
            anchor: 1.0,
            anchor_follow: true,
            ..Default::default()
        };
        let mut sac = Sac::new(cfg, o, a, 0.5, &mut InitRng::new(5));
        let other = Sac::new(sac.cfg.clone(), o, a, 0.5, &mut InitRng::new(6));
        sac.evaluated(other.policy(), 100.0);
        let b = random_batch(n, o, a, 8);
        let out = sac.actor.forward(&b.obs, n, &mut sac.ws.actor).to_vec();
        let mut inc_tape = other.actor.tape(n);
        let inc = other.actor.forward(&b.obs, n, &mut inc_tape).to_vec();
        sac.ws.grad_actor.fill(0.0);
        let loss = sac.incumbent_gradient(&b.obs, n, 0.3);
        let mut expected = 0.0f64;
        for i in 0..n {
            for d in 0..a {
                let k = i * 2 * a + d;
                let (t, ti) = ((out[k] as f64).tanh(), (inc[k] as f64).tanh());
                expected += (t - ti).powi(2);
                let g = 0.3 * 2.0 * (t - ti) * (1.0 - t * t) / n as f64;
                assert!((sac.ws.grad_actor[k] as f64 - g).abs() < 1e-7);
                assert_eq!(sac.ws.grad_actor[k + a], 0.0);
            }
        }
        assert!(expected > 1e-3, "two random actors differ");
        assert!((loss - 0.3 * expected / n as f64).abs() < 1e-6, "{loss}");
    }

    /// A policy that matches or beats the incumbent's learned return becomes it and the weight halves;
    /// a worse one doubles the weight up to the anchor's and the incumbent stays.
    #[test]
    fn the_incumbent_follows_the_evaluations_that_match_or_beat_it() {
        let (o, a) = (3, 2);
        let cfg = |anchor: f64| SacConfig {
            batch_size: 8,
            hidden: vec![8],
            anchor,
            anchor_follow: anchor > 0.0,
            ..Default::default()
        };
        let mut sac = Sac::new(cfg(2.0), o, a, 0.5, &mut InitRng::new(1));
        let p = |seed| {
            Sac::new(cfg(0.0), o, a, 0.5, &mut InitRng::new(seed))
                .policy()
                .to_vec()
        };
        let initial = sac.policy().to_vec();
        sac.evaluated(&initial, 1000.0);
        // Its own evaluation again: nothing moves.
        sac.evaluated(&initial, 990.0);
        assert_eq!(sac.incumbent_numbers(), Some([1000.0, 1.0]));
        assert_eq!(sac.anchor_weight(), 2.0);
        // As good: taken, weight halved; better: taken, halved again.
        sac.evaluated(&p(2), 1000.0);
        assert_eq!(sac.incumbent_numbers(), Some([1000.0, 0.5]));
        assert_eq!(
            sac.incumbent.as_ref().unwrap().net.params(),
            p(2).as_slice()
        );
        sac.evaluated(&p(3), 1100.0);
        assert_eq!(sac.incumbent_numbers(), Some([1100.0, 0.25]));
        assert_eq!(sac.anchor_weight(), 0.5);
        // Worse (by however little): refused, the weight doubling back to the anchor's and no further.
        for expected in [0.5, 1.0, 1.0] {
            sac.evaluated(&p(4), 1099.9);
            assert_eq!(sac.incumbent_numbers(), Some([1100.0, expected]));
        }
        assert_eq!(
            sac.incumbent.as_ref().unwrap().net.params(),
            p(3).as_slice()
        );
        // No learned return (a run without one): nothing changes.
        sac.evaluated(&p(5), f64::NAN);
        assert_eq!(sac.incumbent_numbers(), Some([1100.0, 1.0]));
    }

    /// Through a whole update the anchor changes the actor's step alone (the critics' is the same),
    /// and pulls the deterministic action towards the centre of the box.
    #[test]
    fn the_anchor_pulls_the_deterministic_action_towards_the_centre() {
        let (o, a, n) = (4, 2, 16);
        let make = |anchor: f64| {
            let cfg = SacConfig {
                batch_size: n,
                hidden: vec![16, 16],
                anchor,
                ..Default::default()
            };
            Sac::new(cfg, o, a, 0.5, &mut InitRng::new(5))
        };
        let b = random_batch(n, o, a, 8);
        let noise = SacNoise {
            next: vec![0.4; n * a],
            current: vec![-0.3; n * a],
        };
        let squared_centre = |sac: &Sac| -> f64 {
            let mut tape = sac.actor.tape(n);
            let out = sac.actor.forward(&b.obs, n, &mut tape);
            (0..n * a)
                .map(|k| {
                    let t = prc_common::math::tanh(out[(k / a) * 2 * a + k % a]);
                    (t * t) as f64
                })
                .sum::<f64>()
                / n as f64
        };
        let (mut plain, mut anchored) = (make(0.0), make(50.0));
        let before = squared_centre(&anchored);
        let (p, q) = (plain.update(&b, &noise), anchored.update(&b, &noise));
        assert_eq!((p.q_loss, p.q_mean), (q.q_loss, q.q_mean));
        assert!(
            q.actor_loss > p.actor_loss,
            "{} {}",
            q.actor_loss,
            p.actor_loss
        );
        let after = (squared_centre(&plain), squared_centre(&anchored));
        assert!(
            after.1 < after.0 && after.1 < before,
            "{before} → {after:?}"
        );
    }

    #[test]
    fn the_anchor_lets_go_over_its_decay() {
        let cfg = SacConfig {
            anchor: 2.0,
            anchor_decay: 100,
            ..Default::default()
        };
        let mut sac = Sac::new(cfg, 3, 1, 0.5, &mut InitRng::new(0));
        let mut at = |step: i64| {
            sac.actor_opt.step = step;
            sac.anchor_weight()
        };
        assert_eq!((at(0), at(50), at(100), at(150)), (2.0, 1.0, 0.0, 0.0));
    }
}
