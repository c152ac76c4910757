//! The transcendental functions the learners and actors use, the program's own: libm's `expf`, `logf`,
//! `log1pf` and `tanhf` pick a variant by the CPU (glibc has `__logf_fma`, `__expf_fma`, …) and by
//! the C library's version, so two machines could round them differently. These use only IEEE
//! additions, multiplications and divisions in a fixed order (no fused multiply-add), which every
//! x86-64 CPU rounds the same, so a result depends on the input alone.
//!
//! Each is computed in f64 (range reduction, then a polynomial) and, for f32, rounded once at the end:
//! within 1 ulp of libm's f64 result rounded to f32, and within 3 ulps of libm's in f64 (tested over
//! 200 000 inputs each).

use std::f64::consts::LN_2;

// ln 2 split so that k · LN2_HI is exact for |k| < 2^11 (Cody and Waite's reduction).
// fdlibm's ln2_hi and ln2_lo, bit for bit.
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);

/// 2^k as an f64, for k within the normal exponents.
fn pow2(k: i64) -> f64 {
    f64::from_bits(((k + 1023) as u64) << 52)
}

/// 1/k! for k = 0..=17.
const INV_FACT: [f64; 18] = {
    let mut c = [1.0; 18];
    let mut k = 1;
    while k < 18 {
        c[k] = c[k - 1] / k as f64;
        k += 1;
    }
    c
};

/// Σ_{k ≤ D} x^k/k! by Horner's rule.
#[inline(always)]
fn taylor_exp<const D: usize>(x: f64) -> f64 {
    let mut p = INV_FACT[D];
    let mut k = D;
    while k > 0 {
        k -= 1;
        p = p * x + INV_FACT[k];
    }
    p
}

/// e^x with the Taylor polynomial of degree D on |r| ≤ ln2/2 after the reduction x = k ln2 + r
/// (D = 13: the remainder is below 2^-56 of e^r; D = 8, for f32 results: below 2^-32).
#[inline(always)]
fn exp_with<const D: usize>(x: f64) -> f64 {
    if x.is_nan() {
        return x;
    }
    if x > 709.782_712_893_384 {
        return f64::INFINITY;
    }
    if x < -745.133_219_101_941_1 {
        return 0.0;
    }
    let k = (x / LN_2).round();
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = taylor_exp::<D>(r);
    let k = k as i64;
    // Two factors, so that results near the ends of the range (subnormal ones included) are exact scalings.
    let half = k / 2;
    p * pow2(half) * pow2(k - half)
}

/// e^x − 1 with, for |x| ≤ 1/2, the Taylor polynomial of degree D (D = 17: the remainder is below
/// 2^-60 of the result; D = 10, for f32 results: below 2^-33), else e^x − 1 with E.
#[inline(always)]
fn exp_m1_with<const D: usize, const E: usize>(x: f64) -> f64 {
    if x.abs() > 0.5 || x.is_nan() {
        return exp_with::<E>(x) - 1.0;
    }
    // (e^x − 1)/x = Σ x^k/(k + 1)!, times x.
    let mut p = INV_FACT[D];
    let mut k = D - 1;
    while k > 0 {
        p = p * x + INV_FACT[k];
        k -= 1;
    }
    p * x
}

/// ln x with, for ln(1 + f), fdlibm's R = 2s²/3 + 2s⁴/5 + … to s^(2T) (T = 11: below 2^-60;
/// T = 5, for f32 results: below 2^-34).
#[inline(always)]
fn ln_with<const T: usize>(x: f64) -> f64 {
    if x.is_nan() || x < 0.0 {
        return f64::NAN;
    }
    if x == 0.0 {
        return f64::NEG_INFINITY;
    }
    if x.is_infinite() {
        return x;
    }
    // x = m · 2^e with m in [√½, √2).
    let (mut bits, mut e) = (x.to_bits(), 0i64);
    if bits >> 52 == 0 {
        // Subnormal: scale into the normal range first.
        bits = (x * pow2(54)).to_bits();
        e -= 54;
    }
    e += ((bits >> 52) & 0x7ff) as i64 - 1023;
    let mut m = f64::from_bits((bits & ((1 << 52) - 1)) | (1023 << 52));
    if m > std::f64::consts::SQRT_2 {
        m /= 2.0;
        e += 1;
    }
    // ln m = ln(1 + f) = 2 atanh(s), s = f/(2 + f), |s| ≤ 0.1716, written as fdlibm's `log` writes
    // it, f − (f²/2 − s(f²/2 + R)), so that f enters exactly.
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let s2 = s * s;
    let mut q = 2.0 / (2 * T + 1) as f64;
    let mut t = T;
    while t > 1 {
        t -= 1;
        q = q * s2 + 2.0 / (2 * t + 1) as f64;
    }
    let r = s2 * q;
    let hfsq = 0.5 * f * f;
    let e = e as f64;
    e * LN2_HI - ((hfsq - (s * (hfsq + r) + e * LN2_LO)) - f)
}

/// ln(1 + x), accurate near 0.
#[inline(always)]
fn ln_1p_with<const T: usize>(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        // x − x²/2 + x³/3 − x⁴/4 + x⁵/5: the remainder is below 2^-60 of the result.
        let mut p = 1.0 / 5.0;
        for d in [-4.0, 3.0, -2.0, 1.0] {
            p = p * x + 1.0 / d;
        }
        return p * x;
    }
    if x.is_nan() || x < -1.0 {
        return f64::NAN;
    }
    if x == -1.0 {
        return f64::NEG_INFINITY;
    }
    if x.is_infinite() {
        return x;
    }
    let u = 1.0 + x;
    // ln u, corrected for the rounding of 1 + x (Goldberg's trick).
    ln_with::<T>(u) - ((u - 1.0) - x) / u
}

/// tanh(x), fdlibm's way: from e^{±2|x|} − 1, the form that cancels least on each side of 1.
#[inline(always)]
fn tanh_with<const D: usize, const E: usize>(x: f64) -> f64 {
    if x.is_nan() {
        return x;
    }
    let a = x.abs();
    let t = if a > 22.0 {
        1.0
    } else if a >= 1.0 {
        1.0 - 2.0 / (exp_m1_with::<D, E>(2.0 * a) + 2.0)
    } else {
        let e = exp_m1_with::<D, E>(-2.0 * a);
        -e / (e + 2.0)
    };
    t.copysign(x)
}

/// e^x.
pub fn exp64(x: f64) -> f64 {
    exp_with::<13>(x)
}

/// e^x − 1, accurate near 0.
pub fn exp_m1_64(x: f64) -> f64 {
    exp_m1_with::<17, 13>(x)
}

/// The natural logarithm (NaN below 0, −∞ at 0).
pub fn ln64(x: f64) -> f64 {
    ln_with::<11>(x)
}

/// ln(1 + x), accurate near 0.
pub fn ln_1p64(x: f64) -> f64 {
    ln_1p_with::<11>(x)
}

/// tanh(x).
pub fn tanh64(x: f64) -> f64 {
    tanh_with::<17, 13>(x)
}

/// atanh(x) = ½ ln((1 + x)/(1 − x)), as ½ ln(1 + 2x/(1 − x)).
pub fn atanh64(x: f64) -> f64 {
    0.5 * ln_1p64(2.0 * x / (1.0 - x))
}

// The f32 functions: computed in f64 with polynomials of the degree f32 needs, rounded once.

/// e^x in f32.
pub fn exp(x: f32) -> f32 {
    exp_with::<8>(x as f64) as f32
}

/// ln x in f32.
pub fn ln(x: f32) -> f32 {
    ln_with::<5>(x as f64) as f32
}

/// ln(1 + x) in f32.
pub fn ln_1p(x: f32) -> f32 {
    ln_1p_with::<5>(x as f64) as f32
}

/// tanh x in f32.
pub fn tanh(x: f32) -> f32 {
    tanh_with::<10, 8>(x as f64) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::ChaCha12Rng;
    use rand::{Rng, SeedableRng};

    /// Distance in f32 ulps (values of one sign).
    fn ulps32(a: f32, b: f32) -> u32 {
        if a == b {
            return 0;
        }
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    fn ulps64(a: f64, b: f64) -> u64 {
        if a == b {
            return 0;
        }
        (a.to_bits() as i128 - b.to_bits() as i128).unsigned_abs() as u64
    }

    /// Inputs over the ranges that matter: wide logarithmic spreads of both signs, and small ones.
    fn inputs(n: usize, scale: f64) -> Vec<f64> {
        let mut rng = ChaCha12Rng::seed_from_u64(9);
        (0..n)
            .map(|_| {
                let m: f64 = rng.random_range(-1.0..1.0);
                m * scale.powf(rng.random_range(-1.0..1.0))
            })
            .collect()
    }

    #[test]
    fn each_function_is_within_one_f32_ulp_and_three_f64_ulps_of_libm() {
        type Pair = (fn(f64) -> f64, fn(f64) -> f64, fn(f32) -> f32);
        let cases: [(&str, Pair, f64); 4] = [
            ("exp", (exp64, f64::exp, exp), 80.0),
            ("ln", (ln64, f64::ln, ln), 1e30),
            ("ln_1p", (ln_1p64, f64::ln_1p, ln_1p), 1e6),
            ("tanh", (tanh64, f64::tanh, tanh), 30.0),
        ];
        let mut worst = 0;
        for x in inputs(100_000, 1.0) {
            let x = x.clamp(-0.999_999, 0.999_999);
            worst = worst.max(ulps64(atanh64(x), x.atanh()));
        }
        assert!(worst <= 3, "atanh: {worst} ulps");
        for (name, (ours64, libm64, ours32), scale) in cases {
            let mut worst = (0u64, 0u32);
            for x in inputs(200_000, scale) {
                let x = match name {
                    "ln" => x.abs(),
                    "ln_1p" => x.max(-0.999_999),
                    _ => x,
                };
                let want = libm64(x);
                worst.0 = worst.0.max(ulps64(ours64(x), want));
                let x32 = x as f32;
                let want32 = libm64(x32 as f64) as f32;
                worst.1 = worst.1.max(ulps32(ours32(x32), want32));
            }
            assert!(
                worst.0 <= 3 && worst.1 <= 1,
                "{name}: {worst:?} ulps (f64, f32)"
            );
        }
    }

    #[test]
    fn the_edges_are_ieee_s() {
        assert_eq!(exp64(0.0), 1.0);
        assert_eq!(exp64(1000.0), f64::INFINITY);
        assert_eq!(exp64(-1000.0), 0.0);
        // Subnormal results: e^-740 is 4.2e-322.
        assert!(ulps64(exp64(-740.0), (-740f64).exp()) <= 2);
        assert!(exp64(f64::NAN).is_nan() && ln64(-1.0).is_nan() && tanh64(f64::NAN).is_nan());
        assert_eq!(ln64(0.0), f64::NEG_INFINITY);
        assert_eq!(ln64(1.0), 0.0);
        assert_eq!(ln64(f64::INFINITY), f64::INFINITY);
        assert!(ulps64(ln64(5e-324), (5e-324f64).ln()) <= 2);
        assert_eq!(ln_1p64(-1.0), f64::NEG_INFINITY);
        assert_eq!(ln_1p64(0.0), 0.0);
        assert_eq!(ln_1p(1e-30), 1e-30);
        assert_eq!(tanh(40.0), 1.0);
        assert_eq!(tanh(-40.0), -1.0);
        assert_eq!(tanh(-0.0).to_bits(), (-0.0f32).to_bits());
        assert_eq!(exp_m1_64(1e-300), 1e-300);
        // Exact where f32 has the answer: e^0 = 1, tanh near saturation ±(1 − 2^-24).
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(tanh(8.5), 0.999_999_94);
    }
}
