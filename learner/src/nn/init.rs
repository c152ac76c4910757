//! Initial weights, drawn natively from the program's own seeded generator ([`InitRng`]) from the
//! distributions PyTorch uses, so that no libtorch is needed to start a network:
//! - [`linear_default`]: `nn.Linear`'s default, weights and biases uniform on ±1/√fan_in (its
//!   Kaiming-uniform with a = √5 has exactly that bound);
//! - [`orthogonal`]: `nn.init.orthogonal_` (the Q of a Gaussian matrix's QR decomposition, the signs of
//!   R's diagonal taken out) times a gain, zero biases: the IQL / IPL authors' flax initialisation.
//!
//! Layers are drawn in layout order (each layer's weight, then its bias), f32 values rounded from f64
//! draws. The values differ from libtorch's for the same seed (another generator); the distributions
//! are the same, which the tests check.

use prc_common::nets::MlpSpec;
use prc_common::rng::ChaCha12Rng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use super::Mlp;

/// The generator initial weights are drawn from: ChaCha12 seeded with the run's seed, on a stream of
/// its own, so that the weights are independent of every other draw made from the same seed
/// (minibatches, exploration noise, evaluation episodes).
pub struct InitRng(ChaCha12Rng);

impl InitRng {
    /// ChaCha's stream number for initial weights ("init" in ASCII); other uses of a seed draw from
    /// stream 0.
    const STREAM: u64 = 0x696e_6974;

    pub fn new(seed: u64) -> InitRng {
        let mut rng = ChaCha12Rng::seed_from_u64(seed);
        rng.set_stream(Self::STREAM);
        InitRng(rng)
    }

    fn uniform(&mut self, bound: f64) -> f32 {
        (self.0.random_range(-bound..bound)) as f32
    }

    fn normal(&mut self) -> f64 {
        self.0.sample(StandardNormal)
    }
}

/// An MLP initialised as PyTorch's `nn.Linear` is by default; `shrink_output` scales the output layer's
/// weights and zeroes its bias (a policy head that starts near 0).
pub fn linear_default(spec: &MlpSpec, rng: &mut InitRng, shrink_output: Option<f32>) -> Mlp {
    let layers = spec.layers();
    let last = layers.len() - 1;
    let mut flat = Vec::with_capacity(spec.num_params());
    for (l, &(fan_in, fan_out)) in layers.iter().enumerate() {
        let bound = 1.0 / (fan_in as f64).sqrt();
        let start = flat.len();
        flat.extend((0..fan_in * fan_out).map(|_| rng.uniform(bound)));
        let weights_end = flat.len();
        flat.extend((0..fan_out).map(|_| rng.uniform(bound)));
        if let (true, Some(factor)) = (l == last, shrink_output) {
            flat[start..weights_end]
                .iter_mut()
                .for_each(|w| *w *= factor);
            flat[weights_end..].iter_mut().for_each(|b| *b = 0.0);
        }
    }
    let mut mlp = Mlp::new(spec);
    mlp.load_flat(&flat);
    mlp
}

/// An MLP with orthogonal weights (the hidden layers' gain `hidden_gain`, the output layer's
/// `output_gain`) and zero biases.
pub fn orthogonal(spec: &MlpSpec, rng: &mut InitRng, hidden_gain: f64, output_gain: f64) -> Mlp {
    let layers = spec.layers();
    let last = layers.len() - 1;
    let mut flat = Vec::with_capacity(spec.num_params());
    for (l, &(fan_in, fan_out)) in layers.iter().enumerate() {
        let gain = if l == last { output_gain } else { hidden_gain };
        let w = orthogonal_matrix(fan_out, fan_in, rng);
        flat.extend(w.iter().map(|&x| (gain * x) as f32));
        flat.extend(std::iter::repeat_n(0.0, fan_out));
    }
    let mut mlp = Mlp::new(spec);
    mlp.load_flat(&flat);
    mlp
}

/// A `rows × cols` matrix (row-major) with orthonormal rows or columns, whichever are fewer, as
/// `nn.init.orthogonal_` draws it: a Gaussian matrix with at least as many rows as columns (transposed
/// when not), the Q of its QR decomposition with R's diagonal made positive, transposed back.
fn orthogonal_matrix(rows: usize, cols: usize, rng: &mut InitRng) -> Vec<f64> {
    let (tall, wide) = (rows.max(cols), rows.min(cols));
    // Drawn in `rows × cols` row-major order, as torch fills the weight it then flattens.
    let drawn: Vec<f64> = (0..rows * cols).map(|_| rng.normal()).collect();
    // q: `wide` columns of length `tall`, column-major.
    let mut q = vec![0f64; tall * wide];
    for r in 0..rows {
        for c in 0..cols {
            let (i, j) = if rows >= cols { (r, c) } else { (c, r) };
            q[j * tall + i] = drawn[r * cols + c];
        }
    }
    // Modified Gram-Schmidt, each column orthogonalised twice (accurate to rounding in f64): the Q it
    // gives has R's diagonal (the norms) positive, the Q that torch's sign correction arrives at.
    for j in 0..wide {
        let (done, rest) = q.split_at_mut(j * tall);
        let col = &mut rest[..tall];
        for _ in 0..2 {
            for k in 0..j {
                let prev = &done[k * tall..(k + 1) * tall];
                let dot: f64 = prev.iter().zip(col.iter()).map(|(a, b)| a * b).sum();
                col.iter_mut().zip(prev).for_each(|(x, p)| *x -= dot * p);
            }
        }
        let norm = col.iter().map(|x| x * x).sum::<f64>().sqrt();
        col.iter_mut().for_each(|x| *x /= norm);
    }
    let mut out = vec![0f64; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let (i, j) = if rows >= cols { (r, c) } else { (c, r) };
            out[r * cols + c] = q[j * tall + i];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use prc_common::nets::{Hidden, Output};

    fn spec() -> MlpSpec {
        MlpSpec::new(17, &[64, 64], 6, Hidden::Relu, Output::Linear)
    }

    /// Every weight and bias within ±1/√fan_in, spread over it as a uniform variable is (variance
    /// bound²/3 within 10 %), the same seed giving the same bits and another seed other values.
    #[test]
    fn linear_default_draws_pytorchs_uniform_bounds() {
        let spec = spec();
        let net = linear_default(&spec, &mut InitRng::new(3), None);
        let mut offset = 0;
        for (fan_in, fan_out) in spec.layers() {
            let bound = 1.0 / (fan_in as f64).sqrt();
            let n = fan_in * fan_out + fan_out;
            let values = &net.params()[offset..offset + n];
            offset += n;
            assert!(
                values.iter().all(|&v| (v as f64).abs() <= bound),
                "{fan_in}"
            );
            let var = values.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / n as f64;
            let want = bound * bound / 3.0;
            assert!(
                (var / want - 1.0).abs() < 0.1,
                "layer {fan_in}→{fan_out}: {var} vs {want}"
            );
        }
        assert_eq!(offset, spec.num_params());
        let again = linear_default(&spec, &mut InitRng::new(3), None);
        assert_eq!(net.params(), again.params());
        let other = linear_default(&spec, &mut InitRng::new(4), None);
        assert_ne!(net.params(), other.params());
    }

    /// The stream of weights is not the stream other draws of the seed make.
    #[test]
    fn initial_weights_have_a_stream_of_their_own() {
        let mut plain = ChaCha12Rng::seed_from_u64(3);
        let mut init = InitRng::new(3);
        let a: Vec<u64> = (0..4).map(|_| plain.random()).collect();
        let b: Vec<u64> = (0..4).map(|_| init.0.random()).collect();
        assert_ne!(a, b);
    }

    #[test]
    fn a_shrunk_output_layer_is_scaled_and_has_zero_biases() {
        let spec = spec();
        let full = linear_default(&spec, &mut InitRng::new(1), None);
        let shrunk = linear_default(&spec, &mut InitRng::new(1), Some(0.01));
        let n = spec.num_params();
        let (fan_in, fan_out) = *spec.layers().last().unwrap();
        let (w0, b0) = (n - fan_out - fan_in * fan_out, n - fan_out);
        assert_eq!(full.params()[..w0], shrunk.params()[..w0]);
        for i in w0..b0 {
            assert_eq!(shrunk.params()[i], full.params()[i] * 0.01);
        }
        assert!(shrunk.params()[b0..].iter().all(|&b| b == 0.0));
    }

    /// W Wᵀ = gain² I for a wide layer and Wᵀ W = gain² I for a tall one (to 1e-6), biases zero.
    #[test]
    fn orthogonal_layers_have_orthonormal_rows_or_columns_times_the_gain() {
        let spec = MlpSpec::new(20, &[64], 3, Hidden::Relu, Output::Linear);
        let net = orthogonal(&spec, &mut InitRng::new(2), 2f64.sqrt(), 1.0);
        let p = net.params();
        let check = |w: &[f32], rows: usize, cols: usize, gain: f64| {
            let (n, by_rows) = if rows <= cols {
                (rows, true)
            } else {
                (cols, false)
            };
            for a in 0..n {
                for b in 0..n {
                    let dot: f64 = (0..if by_rows { cols } else { rows })
                        .map(|k| {
                            let (x, y) = if by_rows {
                                (w[a * cols + k], w[b * cols + k])
                            } else {
                                (w[k * cols + a], w[k * cols + b])
                            };
                            x as f64 * y as f64
                        })
                        .sum();
                    let want = if a == b { gain * gain } else { 0.0 };
                    assert!((dot - want).abs() < 1e-5, "{rows}×{cols} ({a},{b}): {dot}");
                }
            }
        };
        // Layer 0: 64 × 20 (tall), layer 1: 3 × 64 (wide).
        check(&p[..64 * 20], 64, 20, 2f64.sqrt());
        assert!(p[64 * 20..64 * 21].iter().all(|&b| b == 0.0));
        let w1 = 64 * 21;
        check(&p[w1..w1 + 3 * 64], 3, 64, 1.0);
        assert!(p[w1 + 3 * 64..].iter().all(|&b| b == 0.0));
    }

    /// torch's definition: for the Gaussian matrix A drawn (tall, 12 × 5), Q is A's Q with R = QᵀA
    /// upper triangular and its diagonal positive (to 1e-12); a wide draw (5 × 12) is the transpose of
    /// the Q of its transpose.
    #[test]
    fn orthogonal_is_the_q_of_the_drawn_matrix_with_positive_r() {
        let (rows, cols) = (12, 5);
        let mut again = InitRng::new(9);
        let a: Vec<f64> = (0..rows * cols).map(|_| again.normal()).collect();
        let q = orthogonal_matrix(rows, cols, &mut InitRng::new(9));
        for i in 0..cols {
            for j in 0..cols {
                let r: f64 = (0..rows).map(|k| q[k * cols + i] * a[k * cols + j]).sum();
                if i > j {
                    assert!(r.abs() < 1e-12, "R[{i}][{j}] = {r}");
                } else if i == j {
                    assert!(r > 0.0, "R[{i}][{i}] = {r}");
                }
            }
        }
        let mut again = InitRng::new(9);
        let a: Vec<f64> = (0..rows * cols).map(|_| again.normal()).collect();
        let wide = orthogonal_matrix(cols, rows, &mut InitRng::new(9));
        // The wide draw is read as its transpose: A' (cols × rows) with A'ᵀ[k][i] = a[i * rows + k].
        for i in 0..cols {
            for j in 0..cols {
                let r: f64 = (0..rows)
                    .map(|k| wide[i * rows + k] * a[j * rows + k])
                    .sum();
                if i > j {
                    assert!(r.abs() < 1e-12, "wide R[{i}][{j}] = {r}");
                } else if i == j {
                    assert!(r > 0.0, "wide R[{i}][{i}] = {r}");
                }
            }
        }
    }
}
