//! The utility (reward) model û(s, a) of step 1 (SPEC §3.3): an MLP on concat(s, a), 3 × 64 ReLU with a
//! tanh output (û ∈ [-1, 1]), fit to Bradley–Terry preference labels on 20-step clip sums:
//! L = BCE(σ(Σ_{τ1} û − Σ_{τ2} û), y), y = 1 when τ1 is preferred. A held-out share of the pairs gives
//! early stopping and the validation accuracy, reported next to the accuracy of the same predictor
//! built from the true rewards (the ceiling).

use prc_common::nets::torch::TchMlp;
use prc_common::nets::{Hidden, MlpSpec, Output};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, no_grad};

use crate::adam::Adam;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardModelConfig {
    pub hidden: Vec<usize>,
    pub lr: f64,
    /// Pairs per minibatch.
    pub batch_pairs: usize,
    /// Most gradient steps.
    pub max_steps: usize,
    /// Share of pairs held out for validation.
    pub holdout: f64,
    /// Validate every this many steps.
    pub eval_every: usize,
    /// Stop after this many validations without improvement of the held-out loss.
    pub patience: usize,
}

impl Default for RewardModelConfig {
    fn default() -> Self {
        RewardModelConfig {
            hidden: vec![64, 64, 64],
            lr: 3e-4,
            batch_pairs: 256,
            max_steps: 20_000,
            holdout: 0.1,
            eval_every: 500,
            patience: 8,
        }
    }
}

/// Mean Bradley–Terry cross-entropy of clip-sum logits `sum1 − sum2` against labels (1: clip 1 preferred).
pub fn bt_loss(sum1: &Tensor, sum2: &Tensor, labels: &Tensor) -> Tensor {
    (sum1 - sum2).binary_cross_entropy_with_logits::<Tensor>(
        labels,
        None,
        None,
        tch::Reduction::Mean,
    )
}

/// Share of pairs where the sign of `sum1 − sum2` agrees with the label.
pub fn accuracy(sum1: &Tensor, sum2: &Tensor, labels: &Tensor) -> f64 {
    no_grad(|| {
        (sum1 - sum2)
            .gt(0.0)
            .to_kind(Kind::Float)
            .eq_tensor(labels)
            .to_kind(Kind::Float)
            .mean(Kind::Float)
            .double_value(&[])
    })
}

pub struct RewardModel {
    pub spec: MlpSpec,
    net: TchMlp,
    _vs: nn::VarStore,
}

impl RewardModel {
    pub fn new(hidden: &[usize], obs_dim: usize, act_dim: usize) -> Self {
        let spec = MlpSpec::new(obs_dim + act_dim, hidden, 1, Hidden::Relu, Output::Tanh);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TchMlp::new(&vs.root(), &spec);
        RewardModel { spec, net, _vs: vs }
    }

    /// û over clips: `sa` is [pairs, clip_len, obs + act]; returns the clip sums [pairs].
    pub fn clip_sums(&self, sa: &Tensor) -> Tensor {
        let (p, t, d) = sa.size3().expect("[pairs, clip_len, features]");
        self.net
            .forward(&sa.view([p * t, d]))
            .view([p, t])
            .sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
    }

    pub fn params(&self) -> Vec<Tensor> {
        self.net.params()
    }

    /// One optimiser step on a minibatch; returns the loss.
    pub fn step(&self, opt: &mut Adam, sa1: &Tensor, sa2: &Tensor, labels: &Tensor) -> f64 {
        let loss = bt_loss(&self.clip_sums(sa1), &self.clip_sums(sa2), labels);
        opt.zero_grad();
        loss.backward();
        opt.step();
        loss.double_value(&[])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bt_loss_matches_hand_computation() {
        let _rng = crate::torch_rng_lock();
        // logits 0 and 2 with labels 1 and 0: (−ln σ(0) − ln(1 − σ(2))) / 2 = (0.693147 + 2.126928) / 2.
        let s1 = Tensor::from_slice(&[1.0f32, 3.0]);
        let s2 = Tensor::from_slice(&[1.0f32, 1.0]);
        let y = Tensor::from_slice(&[1.0f32, 0.0]);
        let expected = (std::f64::consts::LN_2 + (1.0 + 2f64.exp()).ln()) / 2.0;
        assert!((bt_loss(&s1, &s2, &y).double_value(&[]) - expected).abs() < 1e-6);
        assert_eq!(
            accuracy(&s1, &s2, &y),
            0.0,
            "a tie counts as 'clip 2', and clip 1 was preferred in pair 1"
        );
    }

    #[test]
    fn learns_a_reward_from_preferences() {
        let _rng = crate::torch_rng_lock();
        // True reward r(s, a) = s0: preferences between random clips are learnable, and the fitted û
        // orders clips as the true sums do.
        tch::manual_seed(0);
        let rm = RewardModel::new(&[32, 32], 2, 1);
        let mut opt = Adam::new(rm.params(), 3e-3);
        let make = |n: i64| {
            let sa1 = Tensor::rand([n, 20, 3], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
            let sa2 = Tensor::rand([n, 20, 3], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
            let r1 = sa1
                .select(2, 0)
                .sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
            let r2 = sa2
                .select(2, 0)
                .sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
            let y = (&r1 - &r2).gt(0.0).to_kind(Kind::Float);
            (sa1, sa2, y)
        };
        let (v1, v2, vy) = make(500);
        let before = accuracy(&rm.clip_sums(&v1), &rm.clip_sums(&v2), &vy);
        for _ in 0..300 {
            let (a, b, y) = make(64);
            rm.step(&mut opt, &a, &b, &y);
        }
        let after = no_grad(|| accuracy(&rm.clip_sums(&v1), &rm.clip_sums(&v2), &vy));
        assert!(
            after > 0.9 && after > before + 0.2,
            "held-out accuracy {before:.2} → {after:.2}"
        );
    }
}
