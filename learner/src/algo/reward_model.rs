//! The utility (reward) model û(s, a) of step 1 (the paper's §4.1; docs/methods.md): an MLP on
//! concat(s, a), 3 × 64 ReLU with a tanh output (û ∈ [-1, 1]), fit to Bradley–Terry preference labels on
//! clip sums: L = BCE(σ(Σ_{τ1} û − Σ_{τ2} û), y), y = 1 when τ1 is preferred. A held-out share of the
//! pairs gives early stopping and the validation accuracy, reported next to the accuracy of the same
//! predictor built from the true rewards (the ceiling). Trained natively ([`crate::nn`]).

use prc_common::nets::{Hidden, MlpSpec, Output};
use serde::{Deserialize, Serialize};

use crate::nn::init::linear_default;
use crate::nn::{FlatAdam, FlushSubnormals, InitRng, Mlp, ParamGrads, Tape};

/// What every method that learns from û adds to it (PRC, naive, KL, RM+IQL): one setting, one default.
/// Bradley–Terry fixes û only up to a constant (docs/methods.md).
pub const DEFAULT_REWARD_OFFSET: f32 = 1.0;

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

/// softplus(x) = ln(1 + eˣ), stable for large |x|.
fn softplus(x: f64) -> f64 {
    x.max(0.0) + prc_common::math::ln_1p64(prc_common::math::exp64(-x.abs()))
}

/// Mean Bradley–Terry cross-entropy of the logits `sum1 − sum2` against labels (1: clip 1 preferred,
/// 0: clip 2, ½: equal, a soft label), and, when `grad` is given, d loss/d logit per pair into it.
pub fn bt_loss(sum1: &[f32], sum2: &[f32], labels: &[f32], grad: Option<&mut [f32]>) -> f64 {
    let n = labels.len() as f64;
    let mut loss = 0.0;
    let mut grad = grad;
    for (i, ((&a, &b), &y)) in sum1.iter().zip(sum2).zip(labels).enumerate() {
        let z = (a - b) as f64;
        loss += softplus(z) - y as f64 * z;
        if let Some(g) = grad.as_deref_mut() {
            g[i] = ((1.0 / (1.0 + prc_common::math::exp64(-z)) - y as f64) / n) as f32;
        }
    }
    loss / n
}

/// Of the pairs with a preference (label 0 or 1; "equal" pairs have no right answer), how many there
/// are and how many the sign of `sum1 − sum2` agrees with (equal sums count as clip 2).
pub fn agreement(sum1: &[f32], sum2: &[f32], labels: &[f32]) -> (usize, usize) {
    let strict = || labels.iter().filter(|&&y| y != 0.5);
    let right = sum1
        .iter()
        .zip(sum2)
        .zip(labels)
        .filter(|((a, b), y)| **y != 0.5 && ((a > b) as u8 as f32) == **y)
        .count();
    (right, strict().count())
}

/// Mean of (u − y)²; with `grad`, d/du = 2 (u − y) / n.
pub fn mse(u: &[f32], y: &[f32], grad: Option<&mut [f32]>) -> f64 {
    let n = y.len().max(1) as f64;
    if let Some(g) = grad {
        for ((g, &u), &y) in g.iter_mut().zip(u).zip(y) {
            *g = (2.0 * (u as f64 - y as f64) / n) as f32;
        }
    }
    u.iter()
        .zip(y)
        .map(|(&u, &y)| (u as f64 - y as f64).powi(2))
        .sum::<f64>()
        / n
}

pub struct RewardModel {
    pub spec: MlpSpec,
    net: Mlp,
    opt: FlatAdam,
    tape: Tape,
    /// Per pair of the last pass: clip 1's sum, then clip 2's (2 × pairs).
    sums: Vec<f32>,
    grad_logit: Vec<f32>,
    grad_rows: Vec<f32>,
}

impl RewardModel {
    /// For minibatches of up to `max_pairs` pairs of clips of up to `max_clip_len` steps; initialised
    /// as PyTorch's `nn.Linear` is by default, from `init`.
    pub fn new(
        cfg: &RewardModelConfig,
        obs_dim: usize,
        act_dim: usize,
        max_clip_len: usize,
        max_pairs: usize,
        init: &mut InitRng,
    ) -> Self {
        let spec = MlpSpec::new(
            obs_dim + act_dim,
            &cfg.hidden,
            1,
            Hidden::Relu,
            Output::Tanh,
        );
        let net = linear_default(&spec, init, None);
        let rows = 2 * max_pairs * max_clip_len;
        RewardModel {
            opt: FlatAdam::new(net.num_params(), cfg.lr),
            tape: net.tape(rows),
            sums: vec![0.0; 2 * max_pairs],
            grad_logit: vec![0.0; max_pairs],
            grad_rows: vec![0.0; rows],
            spec,
            net,
        }
    }

    pub fn params(&self) -> &[f32] {
        self.net.params()
    }

    /// û of `rows` (clip 1 of every pair, then clip 2 of every pair, pair k's clips `lens[k]` rows of
    /// [s, a] each), summed per clip into `self.sums`; returns the number of rows.
    fn clip_sums(&mut self, rows: &[f32], lens: &[u32]) -> usize {
        let p = lens.len();
        let n = 2 * lens.iter().map(|&l| l as usize).sum::<usize>();
        let u = self.net.forward(rows, n, &mut self.tape);
        let mut at = 0;
        for (k, s) in self.sums[..2 * p].iter_mut().enumerate() {
            let len = lens[k % p] as usize;
            *s = u[at..at + len].iter().sum();
            at += len;
        }
        n
    }

    /// One optimiser step on a minibatch (`rows` and `lens` as [`RewardModel::clip_sums`] has them,
    /// `labels` the targets P(clip 1 ≻ clip 2)); returns the loss.
    pub fn step(&mut self, rows: &[f32], lens: &[u32], labels: &[f32]) -> f64 {
        let _flush = FlushSubnormals::on();
        let p = labels.len();
        let n = self.clip_sums(rows, lens);
        let (s1, s2) = self.sums[..2 * p].split_at(p);
        let loss = bt_loss(s1, s2, labels, Some(&mut self.grad_logit[..p]));
        // z = Σ clip 1 − Σ clip 2: every row of clip 1 gets dL/dz, of clip 2 −dL/dz.
        let mut at = 0;
        for k in 0..2 * p {
            let len = lens[k % p] as usize;
            let d = if k < p {
                self.grad_logit[k]
            } else {
                -self.grad_logit[k - p]
            };
            self.grad_rows[at..at + len].fill(d);
            at += len;
        }
        self.net.backward(
            rows,
            &mut self.tape,
            &self.grad_rows[..n],
            ParamGrads::Overwrite,
            None,
        );
        let opt = &mut self.opt;
        self.net.update_params(|w, g| opt.apply(w, g));
        loss
    }

    /// One optimiser step of regression on per-step targets (Figure 3's reward model fitted to the true
    /// rewards): mean squared error of û(rows) against `targets`; returns the loss. At most
    /// 2 × max_pairs × clip_len rows.
    pub fn regress_step(&mut self, rows: &[f32], targets: &[f32]) -> f64 {
        let _flush = FlushSubnormals::on();
        let n = targets.len();
        let u = self.net.forward(rows, n, &mut self.tape);
        let loss = mse(u, targets, Some(&mut self.grad_rows[..n]));
        self.net.backward(
            rows,
            &mut self.tape,
            &self.grad_rows[..n],
            ParamGrads::Overwrite,
            None,
        );
        let opt = &mut self.opt;
        self.net.update_params(|w, g| opt.apply(w, g));
        loss
    }

    /// Mean squared error of û on held-out rows against `targets`, in chunks of the tape's size.
    pub fn regression_error(&mut self, rows: &[f32], targets: &[f32]) -> f64 {
        let width = self.spec.input;
        let chunk = self.grad_rows.len();
        let mut total = 0.0;
        for (r, y) in rows.chunks(chunk * width).zip(targets.chunks(chunk)) {
            let u = self.net.forward(r, y.len(), &mut self.tape);
            total += mse(u, y, None) * y.len() as f64;
        }
        total / targets.len().max(1) as f64
    }

    /// (loss, accuracy) on held-out pairs of clips of `lens` steps, `gather(first, count, rows)`
    /// filling the rows of pairs first..first + count, in minibatch-sized chunks. The accuracy is over
    /// the pairs with a preference (NaN when every label is "equal").
    pub fn evaluate(
        &mut self,
        lens: &[u32],
        labels: &[f32],
        mut gather: impl FnMut(usize, usize, &mut Vec<f32>),
    ) -> (f64, f64) {
        let pairs = labels.len();
        let chunk = self.grad_logit.len();
        let (mut loss, mut right, mut strict) = (0.0, 0, 0);
        let mut rows = vec![];
        for first in (0..pairs).step_by(chunk) {
            let count = chunk.min(pairs - first);
            gather(first, count, &mut rows);
            self.clip_sums(&rows, &lens[first..first + count]);
            let (s1, s2) = self.sums[..2 * count].split_at(count);
            let y = &labels[first..first + count];
            loss += bt_loss(s1, s2, y, None) * count as f64;
            let (r, n) = agreement(s1, s2, y);
            (right, strict) = (right + r, strict + n);
        }
        let accuracy = if strict == 0 {
            f64::NAN
        } else {
            right as f64 / strict as f64
        };
        (loss / pairs as f64, accuracy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mse_matches_hand_computation() {
        // ((0.5 − 1)² + (−1 − 1)²) / 2 = (0.25 + 4) / 2; d/du = 2 (u − y) / 2 = u − y.
        let mut g = [0f32; 2];
        assert!((mse(&[0.5, -1.0], &[1.0, 1.0], Some(&mut g)) - 2.125).abs() < 1e-12);
        assert_eq!(g, [-0.5, -2.0]);
    }

    #[test]
    fn bt_loss_matches_hand_computation() {
        // logits 0 and 2 with labels 1 and 0: (−ln σ(0) − ln(1 − σ(2))) / 2 = (0.693147 + 2.126928) / 2.
        let (s1, s2, y) = ([1.0f32, 3.0], [1.0f32, 1.0], [1.0f32, 0.0]);
        let expected = (std::f64::consts::LN_2 + (1.0 + 2f64.exp()).ln()) / 2.0;
        let mut g = [0f32; 2];
        assert!((bt_loss(&s1, &s2, &y, Some(&mut g)) - expected).abs() < 1e-6);
        // d/dz = (σ(z) − y)/n: (0.5 − 1)/2, (σ(2) − 0)/2.
        assert!(
            (g[0] + 0.25).abs() < 1e-6 && (g[1] as f64 - 0.880797 / 2.0).abs() < 1e-5,
            "{g:?}"
        );
        assert_eq!(
            agreement(&s1, &s2, &y),
            (0, 2),
            "a tie counts as 'clip 2', and clip 1 was preferred in pair 1"
        );
    }

    #[test]
    fn an_equal_label_is_a_soft_target_of_one_half() {
        // Logits 0 and 2, both pairs "equal": loss −½ ln σ(z) − ½ ln σ(−z) = ½ softplus(−z) + ½ softplus(z):
        // ln 2 at z = 0; ½ (0.126928 + 2.126928) at z = 2. d/dz = (σ(z) − ½)/n: 0 and (0.880797 − ½)/2.
        let (s1, s2, y) = ([1.0f32, 3.0], [1.0f32, 1.0], [0.5f32, 0.5]);
        let sp = |x: f64| (1.0 + x.exp()).ln();
        let expected = (std::f64::consts::LN_2 + 0.5 * (sp(-2.0) + sp(2.0))) / 2.0;
        let mut g = [0f32; 2];
        let loss = bt_loss(&s1, &s2, &y, Some(&mut g));
        assert!((loss - expected).abs() < 1e-6, "{loss} against {expected}");
        assert!(
            g[0].abs() < 1e-7 && (g[1] as f64 - (0.880797 - 0.5) / 2.0).abs() < 1e-5,
            "{g:?}"
        );
        // A tie has no right answer: accuracy counts the other pairs only.
        assert_eq!(
            agreement(&[2.0, 0.0, 1.0], &[1.0, 1.0, 1.0], &[1.0, 0.5, 1.0]),
            (1, 2)
        );
    }

    #[test]
    fn pairs_of_different_clip_lengths_train_as_each_would_alone() {
        // One batch of two pairs with clips of 3 and 5 steps gives the loss and the sums that the two
        // pairs give as batches of their own, with their own lengths.
        use rand::{Rng, SeedableRng};
        let cfg = RewardModelConfig {
            hidden: vec![8],
            ..RewardModelConfig::default()
        };
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(1);
        let row = |rng: &mut prc_common::rng::ChaCha12Rng| -> Vec<f32> {
            (0..3).map(|_| rng.random_range(-1.0..1.0)).collect()
        };
        let clip = |rng: &mut prc_common::rng::ChaCha12Rng, len: usize| -> Vec<f32> {
            (0..len).flat_map(|_| row(rng)).collect()
        };
        let (a1, b1) = (clip(&mut rng, 3), clip(&mut rng, 3));
        let (a2, b2) = (clip(&mut rng, 5), clip(&mut rng, 5));
        let model = || RewardModel::new(&cfg, 2, 1, 5, 2, &mut InitRng::new(4));
        let mut both = model();
        let rows: Vec<f32> = [&a1, &a2, &b1, &b2]
            .into_iter()
            .flatten()
            .copied()
            .collect();
        let (loss, _) = both.evaluate(&[3, 5], &[1.0, 0.0], |_, _, out| out.clone_from(&rows));
        let sums = both.sums[..4].to_vec();
        let mut alone = model();
        let one = |m: &mut RewardModel, a: &[f32], b: &[f32], len: u32, y: f32| {
            let rows: Vec<f32> = a.iter().chain(b).copied().collect();
            let (l, _) = m.evaluate(&[len], &[y], |_, _, out| out.clone_from(&rows));
            (l, m.sums[0], m.sums[1])
        };
        let (l1, s11, s12) = one(&mut alone, &a1, &b1, 3, 1.0);
        let (l2, s21, s22) = one(&mut alone, &a2, &b2, 5, 0.0);
        assert_eq!(sums, vec![s11, s21, s12, s22]);
        assert!(
            (loss - (l1 + l2) / 2.0).abs() < 1e-12,
            "{loss} against {l1}, {l2}"
        );
        // And a step on the mixed batch moves the model (its gradient reaches every row).
        let before = both.params().to_vec();
        let step_loss = both.step(&rows, &[3, 5], &[1.0, 0.0]);
        assert!((step_loss - loss).abs() < 1e-12);
        assert_ne!(both.params(), &before[..]);
    }

    #[test]
    fn learns_a_reward_from_preferences() {
        // True reward r(s, a) = s0: preferences between random clips are learnable, and the fitted û
        // orders clips as the true sums do.
        use rand::{Rng, SeedableRng};
        let mut init = InitRng::new(0);
        let mut rng = prc_common::rng::ChaCha12Rng::seed_from_u64(0);
        let cfg = RewardModelConfig {
            hidden: vec![32, 32],
            lr: 3e-3,
            ..RewardModelConfig::default()
        };
        let mut rm = RewardModel::new(&cfg, 2, 1, 20, 500, &mut init);
        let mut make = |n: usize| {
            let rows: Vec<f32> = (0..2 * n * 20 * 3)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let sum = |clip: usize| (0..20).map(|t| rows[(clip * 20 + t) * 3]).sum::<f32>();
            let y: Vec<f32> = (0..n).map(|p| (sum(p) > sum(n + p)) as u8 as f32).collect();
            (rows, y)
        };
        let (vrows, vy) = make(500);
        let held = |rm: &mut RewardModel| {
            rm.evaluate(&[20; 500], &vy, |first, count, out| {
                // Pairs first..first + count of the held-out set, clip 1s then clip 2s.
                out.clear();
                for half in 0..2 {
                    for p in first..first + count {
                        let clip = half * 500 + p;
                        out.extend_from_slice(&vrows[clip * 60..(clip + 1) * 60]);
                    }
                }
            })
            .1
        };
        let before = held(&mut rm);
        for _ in 0..300 {
            let (rows, y) = make(64);
            rm.step(&rows, &[20; 64], &y);
        }
        let after = held(&mut rm);
        assert!(
            after > 0.9 && after > before + 0.2,
            "held-out accuracy {before:.2} → {after:.2}"
        );
    }
}
