//! Native f32 forward pass of an [`MlpSpec`] for actors: batched, buffers allocated once, weights in the
//! flat layout of [`super`] (so a weight broadcast is one `copy_from_slice`).

use super::{Hidden, MlpSpec, Output};
use crate::error::NetError;

pub struct MlpForward {
    spec: MlpSpec,
    layers: Vec<(usize, usize)>,
    params: Vec<f32>,
    max_batch: usize,
    ping: Vec<f32>,
    pong: Vec<f32>,
}

impl MlpForward {
    /// Zero weights; load real ones with [`MlpForward::load_flat`].
    pub fn new(spec: &MlpSpec, max_batch: usize) -> Self {
        let layers = spec.layers();
        let widest = layers.iter().map(|&(i, o)| i.max(o)).max().unwrap_or(0);
        MlpForward {
            spec: spec.clone(),
            params: vec![0.0; spec.num_params()],
            max_batch,
            ping: vec![0.0; max_batch * widest],
            pong: vec![0.0; max_batch * widest],
            layers,
        }
    }

    pub fn spec(&self) -> &MlpSpec {
        &self.spec
    }

    pub fn num_params(&self) -> usize {
        self.params.len()
    }

    /// Copies a flat parameter vector in; its length must equal `num_params`.
    pub fn load_flat(&mut self, flat: &[f32]) -> Result<(), NetError> {
        if flat.len() != self.params.len() {
            return Err(NetError::ParamCount {
                expected: self.params.len(),
                got: flat.len(),
            });
        }
        self.params.copy_from_slice(flat);
        Ok(())
    }

    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// `input` is batch × spec.input (row-major); returns batch × spec.output.
    pub fn forward(&mut self, input: &[f32], batch: usize) -> &[f32] {
        assert!(
            batch <= self.max_batch,
            "batch {batch} exceeds the preallocated {}",
            self.max_batch
        );
        assert_eq!(input.len(), batch * self.spec.input, "input length");
        let mut offset = 0;
        let last = self.layers.len() - 1;
        for (l, &(n_in, n_out)) in self.layers.iter().enumerate() {
            let w = &self.params[offset..offset + n_in * n_out];
            let b = &self.params[offset + n_in * n_out..offset + n_in * n_out + n_out];
            offset += n_in * n_out + n_out;
            let (src, dst): (&[f32], &mut [f32]) = if l == 0 {
                (input, &mut self.ping[..batch * n_out])
            } else if l % 2 == 1 {
                (&self.ping[..batch * n_in], &mut self.pong[..batch * n_out])
            } else {
                (&self.pong[..batch * n_in], &mut self.ping[..batch * n_out])
            };
            for (x, y) in src.chunks_exact(n_in).zip(dst.chunks_exact_mut(n_out)) {
                for ((yo, row), bo) in y.iter_mut().zip(w.chunks_exact(n_in)).zip(b) {
                    *yo = dot(row, x) + bo;
                }
                if l < last {
                    match self.spec.hidden_activation {
                        Hidden::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
                        Hidden::Tanh => y.iter_mut().for_each(|v| *v = crate::math::tanh(*v)),
                    }
                } else if self.spec.output_activation == Output::Tanh {
                    y.iter_mut().for_each(|v| *v = crate::math::tanh(*v));
                }
            }
        }
        let out = self.spec.output;
        if last.is_multiple_of(2) {
            &self.ping[..batch * out]
        } else {
            &self.pong[..batch * out]
        }
    }
}

/// Dot product with 8 independent accumulators so the compiler can vectorise it.
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}
