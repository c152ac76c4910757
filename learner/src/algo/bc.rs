//! Behaviour cloning of step 1 (the paper's §4.1; docs/methods.md), trained natively ([`crate::nn`]):
//! - The deterministic clone π_b⁰(s): obs → 3 × 64 ReLU → tanh (inside the action box), fit with the
//!   paper's unsquared Euclidean loss mean ‖π(s) − a‖₂ (a gradient-safe ε inside the root), or MSE.
//! - The Gaussian clone π_b: the same trunk, a linear mean head and a linear log-std head (clamped to
//!   [-5, 2]), fit by the negative log-likelihood of the dataset's actions (the KL baseline's π_b and the
//!   naive baseline's actor initialisation). By default a tanh-Gaussian (a = tanh(u), u ~ N(mean, std²),
//!   fit on actions clipped to ±(1 − 1e-5)): then its weights are exactly a SAC actor's, and the naive
//!   and KL agents start at π_b. The linear-mean Gaussian of the paper's text stays as an option; copied
//!   into a tanh-squashed actor its mean action becomes tanh(μ_b) (0.9 → 0.72).

use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::policy::{LOG_STD_MAX, LOG_STD_MIN};
use serde::{Deserialize, Serialize};

use crate::nn::init::linear_default;
use crate::nn::{FlatAdam, FlushSubnormals, InitRng, Mlp, ParamGrads, Tape};
use prc_common::density::gaussian_nll_f64;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BcLoss {
    /// mean over the batch of ‖π(s) − a‖₂ (the paper's loss).
    L2,
    /// mean over the batch of ‖π(s) − a‖₂².
    Mse,
}

/// ε inside the square root of the unsquared loss, so its gradient exists at π(s) = a.
const NORM_EPS: f64 = 1e-8;

/// Actions strictly inside (-1, 1), so that atanh is finite (the IQL and IPL authors' clip).
pub const SQUASH_CLIP: f32 = 1.0 - 1e-5;

/// The deterministic clone's loss of predictions `pred` (rows of `act_dim`) against `actions`, mean over
/// rows; with `grad`, d loss/d pred.
pub fn deterministic_loss(
    pred: &[f32],
    actions: &[f32],
    act_dim: usize,
    loss: BcLoss,
    mut grad: Option<&mut [f32]>,
) -> f64 {
    let rows = pred.len() / act_dim;
    let mut total = 0.0;
    for r in 0..rows {
        let (p, a) = (
            &pred[r * act_dim..][..act_dim],
            &actions[r * act_dim..][..act_dim],
        );
        let sq: f64 = p
            .iter()
            .zip(a)
            .map(|(&x, &y)| ((x - y) as f64).powi(2))
            .sum();
        let (value, dscale) = match loss {
            BcLoss::L2 => {
                let norm = (sq + NORM_EPS).sqrt();
                (norm, 1.0 / norm)
            }
            BcLoss::Mse => (sq, 2.0),
        };
        total += value;
        if let Some(g) = grad.as_deref_mut() {
            for ((g, &x), &y) in g[r * act_dim..][..act_dim].iter_mut().zip(p).zip(a) {
                *g = (dscale * (x - y) as f64 / rows as f64) as f32;
            }
        }
    }
    total / rows as f64
}

/// The Gaussian clone's mean negative log-likelihood: `out` rows are [mean (act_dim), raw log-std
/// (act_dim)], `actions` rows of act_dim; squashed, the actions are tanh of the Gaussian sample (the change
/// of variables adds Σ ln(1 − a²)) and clipped to ±(1 − 1e-5) first. With `grad`, d NLL/d out.
pub fn gaussian_nll(
    out: &[f32],
    actions: &[f32],
    act_dim: usize,
    squashed: bool,
    mut grad: Option<&mut [f32]>,
) -> f64 {
    let rows = actions.len() / act_dim;
    let mut total = 0.0;
    for r in 0..rows {
        for d in 0..act_dim {
            let mean = out[r * 2 * act_dim + d] as f64;
            let raw = out[r * 2 * act_dim + act_dim + d];
            let log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX) as f64;
            let a = actions[r * act_dim + d];
            let x = if squashed {
                let a = a.clamp(-SQUASH_CLIP, SQUASH_CLIP) as f64;
                total += prc_common::math::ln64(1.0 - a * a);
                prc_common::math::atanh64(a)
            } else {
                a as f64
            };
            let z = (x - mean) / prc_common::math::exp64(log_std);
            total += gaussian_nll_f64(z, log_std);
            if let Some(g) = grad.as_deref_mut() {
                g[r * 2 * act_dim + d] =
                    (-z / prc_common::math::exp64(log_std) / rows as f64) as f32;
                let in_range = (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw);
                g[r * 2 * act_dim + act_dim + d] = if in_range {
                    ((1.0 - z * z) / rows as f64) as f32
                } else {
                    0.0
                };
            }
        }
    }
    total / rows as f64
}

/// What a clone fits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CloneKind {
    Deterministic(BcLoss),
    /// A Gaussian policy; `squashed`: a tanh-Gaussian.
    Gaussian {
        squashed: bool,
    },
}

pub struct BehaviourClone {
    pub spec: MlpSpec,
    pub kind: CloneKind,
    act_dim: usize,
    net: Mlp,
    opt: FlatAdam,
    tape: Tape,
    grad: Vec<f32>,
}

impl BehaviourClone {
    /// For minibatches of up to `max_rows`; initialised as PyTorch's `nn.Linear` is by default, from
    /// `init`.
    pub fn new(
        kind: CloneKind,
        hidden: &[usize],
        obs_dim: usize,
        act_dim: usize,
        lr: f64,
        max_rows: usize,
        init: &mut InitRng,
    ) -> Self {
        let spec = match kind {
            CloneKind::Deterministic(_) => {
                MlpSpec::new(obs_dim, hidden, act_dim, Hidden::Relu, Output::Tanh)
            }
            // Output 2 × act_dim: mean then log-std (the SAC actor's layout, so it can initialise one).
            CloneKind::Gaussian { .. } => {
                MlpSpec::new(obs_dim, hidden, 2 * act_dim, Hidden::Relu, Output::Linear)
            }
        };
        let net = linear_default(&spec, init, None);
        BehaviourClone {
            opt: FlatAdam::new(net.num_params(), lr),
            tape: net.tape(max_rows),
            grad: vec![0.0; max_rows * spec.output],
            act_dim,
            kind,
            spec,
            net,
        }
    }

    pub fn params(&self) -> &[f32] {
        self.net.params()
    }

    fn loss(&self, out: &[f32], actions: &[f32], grad: Option<&mut [f32]>) -> f64 {
        match self.kind {
            CloneKind::Deterministic(l) => deterministic_loss(out, actions, self.act_dim, l, grad),
            CloneKind::Gaussian { squashed } => {
                gaussian_nll(out, actions, self.act_dim, squashed, grad)
            }
        }
    }

    /// One optimiser step on `n` rows; returns the training loss.
    pub fn step(&mut self, obs: &[f32], actions: &[f32], n: usize) -> f64 {
        let _flush = FlushSubnormals::on();
        let out = self.net.forward(obs, n, &mut self.tape).to_vec();
        let width = self.spec.output;
        let mut grad = std::mem::take(&mut self.grad);
        let loss = self.loss(&out, actions, Some(&mut grad[..n * width]));
        self.net.backward(
            obs,
            &mut self.tape,
            &grad[..n * width],
            ParamGrads::Overwrite,
            None,
        );
        self.grad = grad;
        let opt = &mut self.opt;
        self.net.update_params(|w, g| opt.apply(w, g));
        loss
    }

    /// The held-out figure on all rows of `obs`/`actions`, in minibatch-sized chunks: the Euclidean
    /// error for a deterministic clone (whatever its training loss), the NLL for a Gaussian one.
    pub fn heldout(&mut self, obs: &[f32], actions: &[f32]) -> f64 {
        let (o, a) = (self.spec.input, self.act_dim);
        let rows = actions.len() / a;
        let chunk = self.grad.len() / self.spec.output;
        let mut total = 0.0;
        for first in (0..rows).step_by(chunk) {
            let n = chunk.min(rows - first);
            let out = self
                .net
                .forward(&obs[first * o..(first + n) * o], n, &mut self.tape);
            let acts = &actions[first * a..(first + n) * a];
            total += n as f64
                * match self.kind {
                    CloneKind::Deterministic(_) => {
                        deterministic_loss(out, acts, a, BcLoss::L2, None)
                    }
                    CloneKind::Gaussian { squashed } => gaussian_nll(out, acts, a, squashed, None),
                };
        }
        total / rows as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn losses_match_hand_computation() {
        let pred = [0.0f32, 0.0, 1.0, 1.0];
        let act = [3.0f32, 4.0, 1.0, 1.0];
        // Row norms 5 and 0 (√ε): mean (5 + 1e-4) / 2; MSE (25 + 0) / 2.
        let l2 = deterministic_loss(&pred, &act, 2, BcLoss::L2, None);
        assert!((l2 - (5.0 + 1e-4) / 2.0).abs() < 1e-5, "{l2}");
        assert!((deterministic_loss(&pred, &act, 2, BcLoss::Mse, None) - 12.5).abs() < 1e-6);
        // NLL of a = 1 under N(0, e^0) in one dimension: 0.5 + 0.5 ln 2π.
        let nll = gaussian_nll(&[0.0, 0.0], &[1.0], 1, false, None);
        assert!((nll - (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln())).abs() < 1e-6);
        // Tanh-Gaussian: a = tanh(1) under u ~ N(0, 1): 0.5 + 0.5 ln 2π + ln(1 − tanh²(1)).
        let a = 1f64.tanh();
        let nll = gaussian_nll(&[0.0, 0.0], &[a as f32], 1, true, None);
        let want = 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + (1.0 - a * a).ln();
        assert!((nll - want).abs() < 1e-5, "{nll} vs {want}");
    }

    /// The analytic gradients against finite differences of the losses.
    #[test]
    fn loss_gradients_match_finite_differences() {
        let out = [0.3f32, -0.2, -0.5, 0.4];
        let act = [0.6f32, -0.9];
        type Loss<'a> = &'a dyn Fn(&[f32], Option<&mut [f32]>) -> f64;
        let check = |f: Loss<'_>, x: &[f32]| {
            let mut g = vec![0f32; x.len()];
            f(x, Some(&mut g));
            for k in 0..x.len() {
                let (mut p, mut m) = (x.to_vec(), x.to_vec());
                p[k] += 1e-3;
                m[k] -= 1e-3;
                let fd = (f(&p, None) - f(&m, None)) / 2e-3;
                assert!(
                    (fd - g[k] as f64).abs() < 1e-3,
                    "element {k}: {} vs {fd}",
                    g[k]
                );
            }
        };
        for squashed in [false, true] {
            check(&|o, g| gaussian_nll(o, &act, 1, squashed, g), &out);
        }
        for loss in [BcLoss::L2, BcLoss::Mse] {
            check(&|p, g| deterministic_loss(p, &act, 1, loss, g), &out[..2]);
        }
    }

    #[test]
    fn the_unsquared_loss_has_a_gradient_at_zero_error() {
        let mut g = [0f32; 2];
        deterministic_loss(&[0.5, -0.5], &[0.5, -0.5], 2, BcLoss::L2, Some(&mut g));
        assert!(g.iter().all(|x| x.is_finite()), "{g:?}");
    }

    fn fit(
        kind: CloneKind,
        behaviour: impl Fn(f32, f32, &mut prc_common::rng::ChaCha12Rng) -> f32,
    ) -> BehaviourClone {
        let mut init = InitRng::new(0);
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
        let mut clone = BehaviourClone::new(kind, &[32, 32], 2, 1, 3e-3, 128, &mut init);
        for _ in 0..800 {
            let s: Vec<f32> = (0..256).map(|_| rng.random_range(-1.0..1.0)).collect();
            let a: Vec<f32> = s
                .chunks(2)
                .map(|x| behaviour(x[0], x[1], &mut rng))
                .collect();
            clone.step(&s, &a, 128);
        }
        clone
    }

    #[test]
    fn clones_fit_their_behaviours() {
        // Deterministic: a = 0.5 tanh(s0 − s1). Gaussian: the same plus noise of std 0.1. Tanh-Gaussian:
        // a = tanh(2 (s0 − s1) + noise).
        let grid: Vec<f32> = (0..400)
            .map(|i| ((i * 37) % 200) as f32 / 100.0 - 1.0)
            .collect();
        let target = |s: &[f32]| 0.5 * (s[0] - s[1]).tanh();
        let det = fit(CloneKind::Deterministic(BcLoss::L2), |a, b, _| {
            0.5 * (a - b).tanh()
        });
        let mut tape = det.net.tape(200);
        let out = det.net.forward(&grid, 200, &mut tape).to_vec();
        let err: f32 = grid
            .chunks(2)
            .zip(&out)
            .map(|(s, &p)| (p - target(s)).abs())
            .sum::<f32>()
            / 200.0;
        assert!(err < 0.05, "deterministic clone error {err}");
        let gauss = fit(CloneKind::Gaussian { squashed: false }, |a, b, r| {
            0.5 * (a - b).tanh() + 0.1 * r.sample::<f32, _>(rand_distr::StandardNormal)
        });
        let mut tape = gauss.net.tape(200);
        let out = gauss.net.forward(&grid, 200, &mut tape).to_vec();
        let merr: f32 = grid
            .chunks(2)
            .zip(out.chunks(2))
            .map(|(s, o)| (o[0] - target(s)).abs())
            .sum::<f32>()
            / 200.0;
        let std: f32 = out.chunks(2).map(|o| o[1].exp()).sum::<f32>() / 200.0;
        assert!(
            merr < 0.06 && (std - 0.1).abs() < 0.05,
            "gaussian clone mean error {merr}, std {std}"
        );
        let squashed = fit(CloneKind::Gaussian { squashed: true }, |a, b, r| {
            (2.0 * (a - b) + 0.1 * r.sample::<f32, _>(rand_distr::StandardNormal)).tanh()
        });
        let out = squashed.net.forward(&grid, 200, &mut tape).to_vec();
        let err: f32 = grid
            .chunks(2)
            .zip(out.chunks(2))
            .map(|(s, o)| (o[0].tanh() - (2.0 * (s[0] - s[1])).tanh()).abs())
            .sum::<f32>()
            / 200.0;
        assert!(err < 0.06, "tanh-gaussian clone mean-action error {err}");
    }
}
