//! tch (libtorch) form of an [`MlpSpec`], for training. Parameter names follow the shared layout
//! (`l{i}.weight`, `l{i}.bias`) so flat vectors and files are interchangeable with the native forward pass.

use tch::{Tensor, nn};

use super::{Hidden, MlpSpec, Output};
use crate::error::NetError;

#[derive(Debug)]
pub struct TchMlp {
    spec: MlpSpec,
    layers: Vec<nn::Linear>,
}

impl TchMlp {
    pub fn new(path: &nn::Path, spec: &MlpSpec) -> Self {
        let layers = spec
            .layers()
            .into_iter()
            .enumerate()
            .map(|(l, (i, o))| {
                nn::linear(
                    path / format!("l{l}"),
                    i as i64,
                    o as i64,
                    Default::default(),
                )
            })
            .collect();
        TchMlp {
            spec: spec.clone(),
            layers,
        }
    }

    /// As [`TchMlp::new`] with orthogonal weights (hidden layers `hidden_gain`, the output layer
    /// `output_gain`) and zero biases: the initialisation of the IQL / IPL reference code (flax
    /// `orthogonal(√2)`, the policy mean `orthogonal(1)`).
    pub fn orthogonal(path: &nn::Path, spec: &MlpSpec, hidden_gain: f64, output_gain: f64) -> Self {
        let layers = spec.layers();
        let last = layers.len() - 1;
        let layers = layers
            .into_iter()
            .enumerate()
            .map(|(l, (i, o))| {
                let gain = if l == last { output_gain } else { hidden_gain };
                nn::linear(
                    path / format!("l{l}"),
                    i as i64,
                    o as i64,
                    nn::LinearConfig {
                        ws_init: nn::Init::Orthogonal { gain },
                        bs_init: Some(nn::Init::Const(0.0)),
                        bias: true,
                    },
                )
            })
            .collect();
        TchMlp {
            spec: spec.clone(),
            layers,
        }
    }

    pub fn spec(&self) -> &MlpSpec {
        &self.spec
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = x.apply(&self.layers[0]);
        for (l, layer) in self.layers.iter().enumerate() {
            if l > 0 {
                h = h.apply(layer);
            }
            if l < last {
                h = match self.spec.hidden_activation {
                    Hidden::Relu => h.relu(),
                    Hidden::Tanh => h.tanh(),
                };
            }
        }
        match self.spec.output_activation {
            Output::Linear => h,
            Output::Tanh => h.tanh(),
        }
    }

    /// Parameters in layout order (weight, bias per layer); shallow handles sharing storage.
    pub fn params(&self) -> Vec<Tensor> {
        let mut out = vec![];
        for layer in &self.layers {
            out.push(layer.ws.shallow_clone());
            out.push(
                layer
                    .bs
                    .as_ref()
                    .expect("linear layers have a bias")
                    .shallow_clone(),
            );
        }
        out
    }

    /// Scales the last layer's weights and zeroes its bias: a policy head that starts near 0.
    pub fn shrink_output(&mut self, factor: f64) {
        let last = self.layers.last_mut().expect("at least one layer");
        tch::no_grad(|| {
            let _ = last.ws.g_mul_scalar_(factor);
            if let Some(b) = last.bs.as_mut() {
                let _ = b.zero_();
            }
        });
    }
}

/// Writes tensors (in order) into one flat f32 slice whose length is their total element count.
pub fn write_flat(params: &[Tensor], out: &mut [f32]) -> Result<(), NetError> {
    let total: usize = params.iter().map(|p| p.numel()).sum();
    if total != out.len() {
        return Err(NetError::ParamCount {
            expected: total,
            got: out.len(),
        });
    }
    let mut offset = 0;
    for p in params {
        let n = p.numel();
        p.f_copy_data(&mut out[offset..offset + n], n)
            .map_err(|e| NetError::Torch(e.to_string()))?;
        offset += n;
    }
    Ok(())
}

/// Loads a flat f32 slice into tensors (in order), without recording gradients.
pub fn read_flat(params: &mut [Tensor], flat: &[f32]) -> Result<(), NetError> {
    let total: usize = params.iter().map(|p| p.numel()).sum();
    if total != flat.len() {
        return Err(NetError::ParamCount {
            expected: total,
            got: flat.len(),
        });
    }
    let mut offset = 0;
    tch::no_grad(|| {
        for p in params.iter_mut() {
            let n = p.numel();
            let src = Tensor::from_slice(&flat[offset..offset + n]).view(p.size().as_slice());
            p.copy_(&src);
            offset += n;
        }
    });
    Ok(())
}
