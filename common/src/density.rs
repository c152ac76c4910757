//! The log-densities every Gaussian policy here shares (SAC's tanh-Gaussian, PPO's Gaussian, the
//! behaviour clones, IQL's AWR actor, the actors' sampling): one definition, so that a log-probability
//! means the same in the actor, the learner and the tests. Each is the textbook formula, written in the
//! order of operations the algorithms always used (their results are bit for bit what they were).

/// ½ ln 2π.
pub const HALF_LN_2PI: f32 = 0.918_938_5;
/// ½ ln 2π in f64 (the clones' losses).
pub const HALF_LN_2PI_F64: f64 = 0.918_938_533_204_672_7;

/// log N(x; μ, σ) of one dimension, from the standardised z = (x − μ)/σ and ln σ.
#[inline]
pub fn gaussian_log_density(z: f32, log_std: f32) -> f32 {
    -0.5 * z * z - log_std - HALF_LN_2PI
}

/// −log N(x; μ, σ) of one dimension in f64, from z and ln σ.
#[inline]
pub fn gaussian_nll_f64(z: f64, log_std: f64) -> f64 {
    0.5 * z * z + log_std + HALF_LN_2PI_F64
}

/// ln |da/du| of a = scale · tanh(u), given t = tanh(u); the 1e-6 keeps it finite at saturation (the
/// usual SAC practice).
#[inline]
pub fn tanh_log_jacobian(t: f32, scale: f32) -> f32 {
    crate::math::ln(scale * (1.0 - t * t) + 1e-6)
}

/// The entropy of one Gaussian dimension: ln σ + ½ + ½ ln 2π.
#[inline]
pub fn gaussian_entropy(log_std: f32) -> f32 {
    log_std + 0.5 + HALF_LN_2PI
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn densities_match_hand_computation() {
        // N(1; 0, 1): −½ − ½ ln 2π = −1.4189385.
        assert!((gaussian_log_density(1.0, 0.0) + 1.418_938_5).abs() < 1e-6);
        // σ = 2 (ln σ = ln 2), x − μ = −1: z = −0.5 → −0.125 − ln 2 − ½ ln 2π = −1.7370856.
        assert!((gaussian_log_density(-0.5, 2f32.ln()) + 1.737_085_6).abs() < 1e-6);
        assert!((gaussian_nll_f64(1.0, 0.0) - 1.418_938_533_204_672_7).abs() < 1e-15);
        assert!((HALF_LN_2PI_F64 - 0.5 * (2.0 * std::f64::consts::PI).ln()).abs() < 1e-15);
        // tanh(0) = 0: ln(1 + 1e-6); scale r multiplies the derivative.
        assert!((tanh_log_jacobian(0.0, 1.0) - 1e-6).abs() < 1e-7);
        assert!((tanh_log_jacobian(0.0, 0.5) - (0.5f32 + 1e-6).ln()).abs() < 1e-7);
        // Entropy of N(0, 1): ½ (1 + ln 2π) = 1.4189385.
        assert!((gaussian_entropy(0.0) - 1.418_938_5).abs() < 1e-6);
    }
}
