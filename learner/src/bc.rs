//! Behaviour cloning of step 1 (SPEC §3.4).
//! - The deterministic clone π_b⁰(s): obs → 3 × 64 ReLU → tanh (inside the action box), fit with the
//!   paper's unsquared Euclidean loss Σ ‖π(s) − a‖₂ (a gradient-safe ε inside the root), or MSE.
//! - The Gaussian clone π_b: the same trunk, a linear mean head and a linear log-std head (clamped to
//!   [-5, 2]), fit by the negative log-likelihood of the dataset's actions (the KL baseline's π_b and the
//!   naive baseline's actor initialisation). By default a tanh-Gaussian (a = tanh(u), u ~ N(mean, std²),
//!   fit on actions clipped to ±(1 − 1e-5)): then its weights are exactly a SAC actor's, and the naive
//!   and KL agents start at π_b. The linear-mean Gaussian of the paper's text stays as an option; copied
//!   into a tanh-squashed actor its mean action becomes tanh(μ_b) (0.9 → 0.72).

use prc_common::nets::torch::TchMlp;
use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::policy::{LOG_STD_MAX, LOG_STD_MIN};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use crate::adam::Adam;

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

pub fn deterministic_loss(pred: &Tensor, actions: &Tensor, loss: BcLoss) -> Tensor {
    let sq = (pred - actions)
        .square()
        .sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
    match loss {
        BcLoss::L2 => (sq + NORM_EPS).sqrt().mean(Kind::Float),
        BcLoss::Mse => sq.mean(Kind::Float),
    }
}

/// Mean negative log-likelihood of `actions` under N(mean, exp(log_std)²), summed over dimensions.
pub fn gaussian_nll(mean: &Tensor, log_std: &Tensor, actions: &Tensor) -> Tensor {
    let log_std = log_std.clamp(LOG_STD_MIN as f64, LOG_STD_MAX as f64);
    let z = (actions - mean) / log_std.exp();
    let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    (z.square().g_mul_scalar(0.5) + &log_std)
        .g_add_scalar(half_ln_2pi)
        .sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
        .mean(Kind::Float)
}

pub struct DeterministicClone {
    pub spec: MlpSpec,
    net: TchMlp,
    _vs: nn::VarStore,
}

impl DeterministicClone {
    pub fn new(hidden: &[usize], obs_dim: usize, act_dim: usize) -> Self {
        let spec = MlpSpec::new(obs_dim, hidden, act_dim, Hidden::Relu, Output::Tanh);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TchMlp::new(&vs.root(), &spec);
        DeterministicClone { spec, net, _vs: vs }
    }

    pub fn forward(&self, obs: &Tensor) -> Tensor {
        self.net.forward(obs)
    }

    pub fn params(&self) -> Vec<Tensor> {
        self.net.params()
    }

    pub fn step(&self, opt: &mut Adam, obs: &Tensor, actions: &Tensor, loss: BcLoss) -> f64 {
        let l = deterministic_loss(&self.forward(obs), actions, loss);
        opt.zero_grad();
        l.backward();
        opt.step();
        l.double_value(&[])
    }
}

/// Mean negative log-likelihood of `actions` (inside (-1, 1)) under the tanh-Gaussian: u = atanh(a) is
/// N(mean, exp(log_std)²), and the change of variables adds Σ ln(1 − a²).
pub fn tanh_gaussian_nll(mean: &Tensor, log_std: &Tensor, actions: &Tensor) -> Tensor {
    let u = actions.atanh();
    let jacobian = (actions.square().neg() + 1.0)
        .log()
        .sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
        .mean(Kind::Float);
    gaussian_nll(mean, log_std, &u) + jacobian
}

/// Actions strictly inside (-1, 1), so that atanh is finite (the IQL and IPL authors' clip).
pub const SQUASH_CLIP: f64 = 1.0 - 1e-5;

pub struct GaussianClone {
    pub spec: MlpSpec,
    pub act_dim: usize,
    /// A tanh-Gaussian (the default) rather than a Gaussian with a linear mean.
    pub squashed: bool,
    net: TchMlp,
    _vs: nn::VarStore,
}

impl GaussianClone {
    /// Output 2 × act_dim: mean then log-std (the SAC actor's layout, so it can initialise one).
    pub fn new(hidden: &[usize], obs_dim: usize, act_dim: usize, squashed: bool) -> Self {
        let spec = MlpSpec::new(obs_dim, hidden, 2 * act_dim, Hidden::Relu, Output::Linear);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TchMlp::new(&vs.root(), &spec);
        GaussianClone {
            spec,
            act_dim,
            squashed,
            net,
            _vs: vs,
        }
    }

    /// The mean negative log-likelihood of `actions` (clipped to ±(1 − 1e-5) when squashed).
    pub fn nll(&self, obs: &Tensor, actions: &Tensor) -> Tensor {
        let (m, s) = self.mean_log_std(obs);
        if self.squashed {
            tanh_gaussian_nll(&m, &s, &actions.clamp(-SQUASH_CLIP, SQUASH_CLIP))
        } else {
            gaussian_nll(&m, &s, actions)
        }
    }

    pub fn mean_log_std(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let out = self.net.forward(obs);
        let a = self.act_dim as i64;
        (out.narrow(1, 0, a), out.narrow(1, a, a))
    }

    pub fn params(&self) -> Vec<Tensor> {
        self.net.params()
    }

    pub fn step(&self, opt: &mut Adam, obs: &Tensor, actions: &Tensor) -> f64 {
        let l = self.nll(obs, actions);
        opt.zero_grad();
        l.backward();
        opt.step();
        l.double_value(&[])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn losses_match_hand_computation() {
        let _rng = crate::torch_rng_lock();
        let pred = Tensor::from_slice(&[0.0f32, 0.0, 1.0, 1.0]).view([2, 2]);
        let act = Tensor::from_slice(&[3.0f32, 4.0, 1.0, 1.0]).view([2, 2]);
        // Row norms 5 and 0 (√ε): mean (5 + 1e-4) / 2; MSE (25 + 0) / 2.
        let l2 = deterministic_loss(&pred, &act, BcLoss::L2).double_value(&[]);
        assert!((l2 - (5.0 + 1e-4) / 2.0).abs() < 1e-5, "{l2}");
        assert!(
            (deterministic_loss(&pred, &act, BcLoss::Mse).double_value(&[]) - 12.5).abs() < 1e-6
        );
        // NLL of a = 1 under N(0, e^0) in one dimension: 0.5 + 0.5 ln 2π.
        let nll = gaussian_nll(
            &Tensor::from_slice(&[0.0f32]).view([1, 1]),
            &Tensor::from_slice(&[0.0f32]).view([1, 1]),
            &Tensor::from_slice(&[1.0f32]).view([1, 1]),
        );
        assert!(
            (nll.double_value(&[]) - (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln())).abs() < 1e-6
        );
        // Tanh-Gaussian: a = tanh(1) under u ~ N(0, 1): 0.5 + 0.5 ln 2π + ln(1 − tanh²(1)).
        let a = 1f64.tanh();
        let nll = tanh_gaussian_nll(
            &Tensor::from_slice(&[0.0f32]).view([1, 1]),
            &Tensor::from_slice(&[0.0f32]).view([1, 1]),
            &Tensor::from_slice(&[a as f32]).view([1, 1]),
        );
        let want = 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + (1.0 - a * a).ln();
        assert!(
            (nll.double_value(&[]) - want).abs() < 1e-5,
            "{} vs {want}",
            nll.double_value(&[])
        );
    }

    #[test]
    fn the_unsquared_loss_has_a_gradient_at_zero_error() {
        let _rng = crate::torch_rng_lock();
        let pred = Tensor::from_slice(&[0.5f32, -0.5])
            .view([1, 2])
            .set_requires_grad(true);
        let act = Tensor::from_slice(&[0.5f32, -0.5]).view([1, 2]);
        deterministic_loss(&pred, &act, BcLoss::L2).backward();
        let g: Vec<f32> = Vec::try_from(pred.grad().flatten(0, 1)).unwrap();
        assert!(g.iter().all(|x| x.is_finite()), "{g:?}");
    }

    #[test]
    fn the_tanh_gaussian_clone_fits_a_squashed_behaviour() {
        let _rng = crate::torch_rng_lock();
        // a = tanh(u), u = 2 (s0 − s1) + noise: the mean action tanh(μ) follows tanh(2 (s0 − s1)).
        tch::manual_seed(1);
        let gauss = GaussianClone::new(&[32, 32], 2, 1, true);
        let mut opt = Adam::new(gauss.params(), 3e-3);
        for _ in 0..800 {
            let s = Tensor::rand([128, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
            let u = ((s.select(1, 0) - s.select(1, 1)) * 2.0).unsqueeze(1);
            gauss.step(&mut opt, &s, &(&u + u.randn_like() * 0.1).tanh());
        }
        let s = Tensor::rand([500, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let a = ((s.select(1, 0) - s.select(1, 1)) * 2.0)
            .tanh()
            .unsqueeze(1);
        let (m, _) = gauss.mean_log_std(&s);
        let err = (m.tanh() - &a).abs().mean(Kind::Float).double_value(&[]);
        assert!(err < 0.06, "tanh-gaussian clone mean-action error {err}");
    }

    #[test]
    fn clones_fit_a_linear_behaviour() {
        let _rng = crate::torch_rng_lock();
        // Behaviour a = 0.5 · tanh(s0 − s1), plus noise of std 0.1 for the Gaussian clone.
        tch::manual_seed(0);
        let det = DeterministicClone::new(&[32, 32], 2, 1);
        let gauss = GaussianClone::new(&[32, 32], 2, 1, false);
        let (mut o1, mut o2) = (
            Adam::new(det.params(), 3e-3),
            Adam::new(gauss.params(), 3e-3),
        );
        for _ in 0..600 {
            let s = Tensor::rand([128, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
            let a = ((s.select(1, 0) - s.select(1, 1)).tanh() * 0.5).unsqueeze(1);
            det.step(&mut o1, &s, &a, BcLoss::L2);
            gauss.step(&mut o2, &s, &(&a + a.randn_like() * 0.1));
        }
        let s = Tensor::rand([500, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let a = ((s.select(1, 0) - s.select(1, 1)).tanh() * 0.5).unsqueeze(1);
        let err = (det.forward(&s) - &a)
            .abs()
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(err < 0.05, "deterministic clone error {err}");
        let (m, ls) = gauss.mean_log_std(&s);
        let merr = (m - &a).abs().mean(Kind::Float).double_value(&[]);
        let std = ls.exp().mean(Kind::Float).double_value(&[]);
        assert!(
            merr < 0.06 && (std - 0.1).abs() < 0.05,
            "gaussian clone mean error {merr}, std {std}"
        );
    }
}
