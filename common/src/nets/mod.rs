//! Network definitions shared by learner and actor: MLPs (the paper's 3 × 64 by default), their parameter
//! layout, a flat-vector form for weight broadcasts, safetensors files with metadata, and a native f32
//! forward pass for actors (batched, no allocation per call, no libtorch dispatch overhead).
//!
//! Parameter layout of an MLP, the same in every form (tch VarStore, flat vector, safetensors):
//! `l{i}.weight` (out × in, row-major) then `l{i}.bias` (out) for each layer i, then any extra tensors
//! (e.g. PPO's state-independent `log_std`).

pub mod file;
pub mod inference;
pub mod policy_file;
#[cfg(feature = "torch")]
pub mod torch;

use serde::{Deserialize, Serialize};

/// Activation between hidden layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Hidden {
    Relu,
    Tanh,
}

/// Activation of the output layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Output {
    Linear,
    Tanh,
}

/// The shape of an MLP.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MlpSpec {
    pub input: usize,
    pub hidden: Vec<usize>,
    pub output: usize,
    pub hidden_activation: Hidden,
    pub output_activation: Output,
}

impl MlpSpec {
    pub fn new(
        input: usize,
        hidden: &[usize],
        output: usize,
        hidden_activation: Hidden,
        output_activation: Output,
    ) -> Self {
        MlpSpec {
            input,
            hidden: hidden.to_vec(),
            output,
            hidden_activation,
            output_activation,
        }
    }

    /// (in, out) of each linear layer.
    pub fn layers(&self) -> Vec<(usize, usize)> {
        let mut sizes = vec![self.input];
        sizes.extend(&self.hidden);
        sizes.push(self.output);
        sizes.windows(2).map(|w| (w[0], w[1])).collect()
    }

    /// Number of parameters (weights and biases).
    pub fn num_params(&self) -> usize {
        self.layers().iter().map(|(i, o)| i * o + o).sum()
    }

    /// Names and shapes of the parameters in layout order.
    pub fn param_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut out = vec![];
        for (l, (i, o)) in self.layers().into_iter().enumerate() {
            out.push((format!("l{l}.weight"), vec![o, i]));
            out.push((format!("l{l}.bias"), vec![o]));
        }
        out
    }
}

/// Hidden-layer sizes as given on a command line, e.g. `64,64,64`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LayerSizes(pub Vec<usize>);

impl std::str::FromStr for LayerSizes {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let sizes: Result<Vec<usize>, _> =
            s.split(',').map(|x| x.trim().parse::<usize>()).collect();
        match sizes {
            Ok(v) if !v.is_empty() && v.iter().all(|&x| x > 0) => {
                // Weights between hidden layers, as f32, about eight times over (the networks, their
                // targets, gradients and Adam's two moments, actors' copies): refused before any is made.
                let weights: f64 = v.windows(2).map(|w| w[0] as f64 * w[1] as f64).sum::<f64>()
                    + v.iter().map(|&x| x as f64 * 64.0).sum::<f64>();
                crate::machine::check_fits(&format!("layer sizes {s}"), weights * 4.0 * 8.0)?;
                Ok(LayerSizes(v))
            }
            _ => Err(format!(
                "'{s}': expected comma-separated positive layer sizes such as 64,64,64"
            )),
        }
    }
}
