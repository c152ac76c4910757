//! Adam (Kingma & Ba 2015) over one flat parameter buffer: one pass over the parameters per step instead
//! of a handful of tensor operations per parameter tensor. The arithmetic follows the learner's tch Adam
//! (`crate::algo::reference::adam`) operation for operation, in f32.

#[derive(Clone, Debug)]
pub struct FlatAdam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: i64,
    /// First and second moments, in the parameters' layout.
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl FlatAdam {
    pub fn new(len: usize, lr: f64) -> FlatAdam {
        FlatAdam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: vec![0.0; len],
            v: vec![0.0; len],
        }
    }

    /// One step on `params` with gradients `grads`.
    pub fn apply(&mut self, params: &mut [f32], grads: &[f32]) {
        self.apply_scaled(params, grads, 1.0);
    }

    /// One step with the gradients multiplied by `scale` first (gradient-norm clipping).
    pub fn apply_scaled(&mut self, params: &mut [f32], grads: &[f32], scale: f32) {
        assert_eq!(params.len(), self.m.len(), "parameter count");
        assert_eq!(grads.len(), self.m.len(), "gradient count");
        self.step += 1;
        let bias1 = 1.0 - self.beta1.powi(self.step as i32);
        let k = Coefficients {
            scale,
            one_minus_b1: (1.0 - self.beta1) as f32,
            b2: self.beta2 as f32,
            one_minus_b2: (1.0 - self.beta2) as f32,
            bias2: (1.0 - self.beta2.powi(self.step as i32)) as f32,
            neg_step_size: (-self.lr / bias1) as f32,
            eps: self.eps as f32,
        };
        let (m, v) = (&mut self.m, &mut self.v);
        match super::gemm::Isa::detect() {
            // SAFETY: the CPU has what the ISA names (`Isa::detect` checked it).
            #[cfg(target_arch = "x86_64")]
            super::gemm::Isa::Avx512 => unsafe { adam_avx512(params, grads, m, v, &k) },
            #[cfg(target_arch = "x86_64")]
            super::gemm::Isa::Avx2Fma => unsafe { adam_avx2(params, grads, m, v, &k) },
            _ => adam_loop(params, grads, m, v, &k),
        }
    }
}

struct Coefficients {
    scale: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    bias2: f32,
    neg_step_size: f32,
    eps: f32,
}

/// The element-wise step, inlined into a plain, an AVX2 and an AVX-512 build of the loop (the same
/// operations in each: no FMA contraction).
#[inline(always)]
fn adam_loop(params: &mut [f32], grads: &[f32], m: &mut [f32], v: &mut [f32], k: &Coefficients) {
    for (((p, &g), m), v) in params
        .iter_mut()
        .zip(grads)
        .zip(m.iter_mut())
        .zip(v.iter_mut())
    {
        let g = g * k.scale;
        *m += k.one_minus_b1 * (g - *m);
        *v = *v * k.b2 + g * (g * k.one_minus_b2);
        let denom = (*v / k.bias2).sqrt() + k.eps;
        *p += (*m * k.neg_step_size) / denom;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn adam_avx512(
    params: &mut [f32],
    grads: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    k: &Coefficients,
) {
    adam_loop(params, grads, m, v, k);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn adam_avx2(
    params: &mut [f32],
    grads: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    k: &Coefficients,
) {
    adam_loop(params, grads, m, v, k);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The hand computation of `crate::algo::reference::adam`'s test: f(x) = x², x0 = 1, lr 0.1, two steps.
    #[test]
    fn matches_hand_computed_first_steps() {
        let mut x = [1.0f32];
        let mut opt = FlatAdam::new(1, 0.1);
        for _ in 0..2 {
            let g = [2.0 * x[0]];
            opt.apply(&mut x, &g);
        }
        let m_hat = 0.36 / 0.19;
        let v_hat: f64 = 0.007236 / 0.001999;
        let expected = 0.9 - 0.1 * m_hat / (v_hat.sqrt() + 1e-8);
        assert!(
            (x[0] as f64 - expected).abs() < 1e-6,
            "{} vs {expected}",
            x[0]
        );
    }

    /// 30 steps on random gradients, against the tch Adam the learner used before.
    #[cfg(feature = "reference")]
    #[test]
    fn matches_the_tch_adam() {
        let _rng = crate::torch_rng_lock();
        use tch::{Kind, Tensor};
        tch::manual_seed(2);
        let p = Tensor::randn([50], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let mut ours: Vec<f32> = Vec::try_from(p.detach()).unwrap();
        let mut reference = crate::algo::reference::adam::Adam::new(vec![p.shallow_clone()], 1e-2);
        let mut flat = FlatAdam::new(50, 1e-2);
        for i in 0..30 {
            let w = Tensor::randn([50], (Kind::Float, tch::Device::Cpu)) * (i as f64 + 1.0);
            reference.zero_grad();
            (&p * &p * &w).sum(Kind::Float).backward();
            let g: Vec<f32> = Vec::try_from(p.grad()).unwrap();
            reference.step();
            flat.apply(&mut ours, &g);
        }
        let theirs: Vec<f32> = Vec::try_from(p.detach()).unwrap();
        crate::nn::mlp::tests::close(&ours, &theirs, "parameters");
    }
}
