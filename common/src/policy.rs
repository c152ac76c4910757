//! The agent's stochastic policies as actors run them (native forward pass): the tanh-squashed Gaussian
//! of SAC and the state-independent-std Gaussian of PPO, over the agent's action box [-scale, scale]^N.
//! The learner's tch versions compute the same densities (see learner/src/sac.rs, ppo.rs).

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::density::{gaussian_log_density, tanh_log_jacobian};
use crate::error::NetError;
use crate::nets::MlpSpec;
use crate::nets::inference::MlpForward;

/// SAC's log-std bounds.
pub const LOG_STD_MIN: f32 = -5.0;
pub const LOG_STD_MAX: f32 = 2.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// MLP → (mean, log_std) per dimension; a = scale · tanh(mean + std · ε).
    TanhGaussian,
    /// MLP → mean; log_std is a free parameter vector; a = mean + std · ε, executed clipped to
    /// [-scale, scale]. The network sees normalised observations, clip((s − mean) · scale, ±clip)
    /// (PPO's running normalisation, frozen with the weights). Flat vector: network, log_std (act_dim),
    /// obs mean (obs_dim), obs scale (obs_dim), clip (1).
    Gaussian,
}

pub struct Policy {
    kind: PolicyKind,
    net: MlpForward,
    log_std: Vec<f32>,
    act_dim: usize,
    scale: f32,
    obs_mean: Vec<f32>,
    obs_scale: Vec<f32>,
    obs_clip: f32,
    normalized: Vec<f32>,
}

impl Policy {
    pub fn new(
        kind: PolicyKind,
        spec: &MlpSpec,
        act_dim: usize,
        scale: f32,
        max_batch: usize,
    ) -> Self {
        let expected_out = match kind {
            PolicyKind::TanhGaussian => 2 * act_dim,
            PolicyKind::Gaussian => act_dim,
        };
        assert_eq!(spec.output, expected_out, "policy network output size");
        Policy {
            kind,
            net: MlpForward::new(spec, max_batch),
            log_std: vec![0.0; act_dim],
            act_dim,
            scale,
            obs_mean: vec![0.0; spec.input],
            obs_scale: vec![1.0; spec.input],
            obs_clip: f32::INFINITY,
            normalized: vec![0.0; max_batch * spec.input],
        }
    }

    pub fn kind(&self) -> PolicyKind {
        self.kind
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn scale(&self) -> f32 {
        self.scale
    }

    /// Length of the flat parameter vector (network, then PPO's log_std).
    pub fn num_params(&self) -> usize {
        self.net.num_params()
            + if self.kind == PolicyKind::Gaussian {
                self.act_dim + 2 * self.obs_mean.len() + 1
            } else {
                0
            }
    }

    pub fn load_flat(&mut self, flat: &[f32]) -> Result<(), NetError> {
        if flat.len() != self.num_params() {
            return Err(NetError::ParamCount {
                expected: self.num_params(),
                got: flat.len(),
            });
        }
        let n = self.net.num_params();
        self.net.load_flat(&flat[..n])?;
        if self.kind == PolicyKind::Gaussian {
            let (a, o) = (self.act_dim, self.obs_mean.len());
            self.log_std.copy_from_slice(&flat[n..n + a]);
            self.obs_mean.copy_from_slice(&flat[n + a..n + a + o]);
            self.obs_scale
                .copy_from_slice(&flat[n + a + o..n + a + 2 * o]);
            self.obs_clip = flat[n + a + 2 * o];
        }
        Ok(())
    }

    /// Acts on `batch` observations (row-major): fills `actions` (batch × act_dim, the agent's actions
    /// a') and `log_probs` (batch). Deterministic: the mean action, log-prob 0.
    pub fn act<R: Rng>(
        &mut self,
        obs: &[f32],
        batch: usize,
        deterministic: bool,
        rng: &mut R,
        actions: &mut [f32],
        log_probs: &mut [f32],
    ) {
        let a_dim = self.act_dim;
        let out = if self.kind == PolicyKind::Gaussian {
            let o = self.obs_mean.len();
            let x = &mut self.normalized[..batch * o];
            for (row, src) in x.chunks_exact_mut(o).zip(obs.chunks_exact(o)) {
                for (((d, &s), &m), &k) in row
                    .iter_mut()
                    .zip(src)
                    .zip(&self.obs_mean)
                    .zip(&self.obs_scale)
                {
                    *d = ((s - m) * k).clamp(-self.obs_clip, self.obs_clip);
                }
            }
            self.net.forward(&self.normalized[..batch * o], batch)
        } else {
            self.net.forward(obs, batch)
        };
        match self.kind {
            PolicyKind::TanhGaussian => {
                for b in 0..batch {
                    let row = &out[b * 2 * a_dim..(b + 1) * 2 * a_dim];
                    let mut lp = 0.0f32;
                    for k in 0..a_dim {
                        let mean = row[k];
                        let log_std = row[a_dim + k].clamp(LOG_STD_MIN, LOG_STD_MAX);
                        let (u, eps) = if deterministic {
                            (mean, 0.0)
                        } else {
                            let eps: f32 = rng.sample(StandardNormal);
                            (mean + crate::math::exp(log_std) * eps, eps)
                        };
                        let t = crate::math::tanh(u);
                        actions[b * a_dim + k] = self.scale * t;
                        lp += gaussian_log_density(eps, log_std) - tanh_log_jacobian(t, self.scale);
                    }
                    log_probs[b] = if deterministic { 0.0 } else { lp };
                }
            }
            PolicyKind::Gaussian => {
                for b in 0..batch {
                    let mut lp = 0.0f32;
                    for k in 0..a_dim {
                        let mean = out[b * a_dim + k];
                        let log_std = self.log_std[k];
                        let eps: f32 = if deterministic {
                            0.0
                        } else {
                            rng.sample(StandardNormal)
                        };
                        actions[b * a_dim + k] = mean + crate::math::exp(log_std) * eps;
                        lp += gaussian_log_density(eps, log_std);
                    }
                    log_probs[b] = if deterministic { 0.0 } else { lp };
                }
            }
        }
    }

    /// The action the environment executes for agent action `a` (before any constrained map): SAC's is
    /// already in the box; PPO's Gaussian sample is clipped to it.
    pub fn to_box(&self, a: f32) -> f32 {
        a.clamp(-self.scale, self.scale)
    }
}
