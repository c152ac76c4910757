//! Adam (Kingma & Ba) over a list of parameter tensors, with its state (step, first and second moments)
//! held as plain tensors so that checkpoints can save and restore it exactly.

use tch::{Tensor, no_grad};

/// Appends `ts` to `out` named `PREFIX.000`, `PREFIX.001`, …: how checkpoints name a list of tensors.
pub fn push_named(out: &mut Vec<(String, Tensor)>, prefix: &str, ts: Vec<Tensor>) {
    for (i, t) in ts.into_iter().enumerate() {
        out.push((format!("{prefix}.{i:03}"), t));
    }
}

pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: i64,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    pub fn new(params: Vec<Tensor>, lr: f64) -> Self {
        let m = params.iter().map(|p| p.zeros_like()).collect();
        let v = params.iter().map(|p| p.zeros_like()).collect();
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            params,
            m,
            v,
        }
    }

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// Clips the global gradient norm to `max_norm` (PPO); returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        no_grad(|| {
            let grads: Vec<Tensor> = self
                .params
                .iter()
                .map(|p| p.grad())
                .filter(|g| g.defined())
                .collect();
            let total = grads
                .iter()
                .map(|g| g.square().sum(tch::Kind::Float))
                .fold(Tensor::from(0f32), |a, b| a + b)
                .sqrt();
            let norm = total.double_value(&[]);
            if norm > max_norm {
                let scale = max_norm / (norm + 1e-6);
                for mut g in grads {
                    let _ = g.g_mul_scalar_(scale);
                }
            }
            norm
        })
    }

    /// One Adam step on the gradients accumulated by `backward`.
    pub fn step(&mut self) {
        self.step += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let bias1 = 1.0 - b1.powi(self.step as i32);
        let bias2 = 1.0 - b2.powi(self.step as i32);
        let step_size = self.lr / bias1;
        no_grad(|| {
            for ((p, m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(&g, 1.0 - b1);
                let _ = v.g_mul_scalar_(b2);
                let _ = v.addcmul_(&g, &g.g_mul_scalar(1.0 - b2));
                let denom = (v.g_div_scalar(bias2)).sqrt().g_add_scalar(self.eps);
                let _ = p.addcdiv_(&m.g_mul_scalar(-step_size), &denom);
            }
        });
    }

    /// State tensors (m then v per parameter), for checkpoints: handles sharing the optimiser's storage,
    /// so that a restore can copy into them.
    pub fn state(&self) -> Vec<Tensor> {
        self.m
            .iter()
            .chain(&self.v)
            .map(Tensor::shallow_clone)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_hand_computed_first_steps() {
        let _rng = crate::torch_rng_lock();
        // f(x) = x², x0 = 1, lr 0.1. Step 1: g = 2, m̂ = 2, v̂ = 4 → x = 1 - 0.1·2/(2 + 1e-8) = 0.9.
        // Step 2: g = 1.8; m = 0.1·2·0.9 + 0.1·1.8 = 0.36, m̂ = 0.36/0.19; v = 0.999·0.004 + 0.001·3.24
        // = 0.007236, v̂ = 0.007236/0.001999; x = 0.9 - 0.1·m̂/(√v̂ + 1e-8).
        let x = Tensor::from_slice(&[1.0f32]).set_requires_grad(true);
        let mut opt = Adam::new(vec![x.shallow_clone()], 0.1);
        for _ in 0..2 {
            opt.zero_grad();
            x.square().sum(tch::Kind::Float).backward();
            opt.step();
        }
        let m_hat = 0.36 / 0.19;
        let v_hat: f64 = 0.007236 / 0.001999;
        let expected = 0.9 - 0.1 * m_hat / (v_hat.sqrt() + 1e-8);
        assert!(
            (x.double_value(&[0]) - expected).abs() < 1e-6,
            "{} vs {expected}",
            x.double_value(&[0])
        );
    }
}
