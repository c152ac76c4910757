//! Element-wise functions the updates apply to whole layers, written so that the compiler vectorises
//! them (libm's `tanhf` is a scalar call of ~20 ns: a PPO minibatch of 2 × 64 tanh units spent most of
//! its time there).

/// tanh(x) as a rational function (odd degree-13 numerator over even degree-6 denominator, the
/// coefficients of Eigen's float `ptanh`), inputs clamped to ±7.9 (where tanh is 1 to f32 precision);
/// within 4e-7 of tanh everywhere (tested; 5 f32 ulps near ±1). Branch-free, so loops over it vectorise.
#[inline]
pub fn tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = x2.mul_add(A13, A11);
    let p = x2.mul_add(p, A9);
    let p = x2.mul_add(p, A7);
    let p = x2.mul_add(p, A5);
    let p = x2.mul_add(p, A3);
    let p = x2.mul_add(p, A1);
    let p = x * p;
    let q = x2.mul_add(B6, B4);
    let q = x2.mul_add(q, B2);
    let q = x2.mul_add(q, B0);
    p / q
}

/// `tanh` over a slice, in place. Built for the kernels' instruction set ([`super::gemm::Isa`]): without
/// the FMA target feature each `mul_add` is a call to a software `fmaf`, which took 38 % of a PPO update
/// phase and the tanh loop 45 % more (measured: 167 ms a round).
pub fn tanh_in_place(v: &mut [f32]) {
    match super::gemm::Isa::detect() {
        // SAFETY: the CPU has what the ISA names (`Isa::detect` checked it).
        #[cfg(target_arch = "x86_64")]
        super::gemm::Isa::Avx512 => unsafe { tanh_avx512(v) },
        #[cfg(target_arch = "x86_64")]
        super::gemm::Isa::Avx2Fma => unsafe { tanh_avx2(v) },
        _ => tanh_loop(v),
    }
}

#[inline(always)]
fn tanh_loop(v: &mut [f32]) {
    for x in v.iter_mut() {
        *x = tanh(*x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn tanh_avx512(v: &mut [f32]) {
    tanh_loop(v);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tanh_avx2(v: &mut [f32]) {
    tanh_loop(v);
}

#[cfg(test)]
mod tests {
    #[test]
    fn tanh_is_within_4e7_of_the_exact_one() {
        let mut worst = 0f64;
        for i in -2_000_000..=2_000_000 {
            let x = i as f32 * 1e-5 * (1.0 + (i as f32).abs() * 1e-6);
            let ours = super::tanh(x) as f64;
            let exact = (x as f64).tanh();
            worst = worst.max((ours - exact).abs());
            // Odd, bounded, and exact at 0.
            assert!(ours.abs() <= 1.0);
        }
        assert!(worst <= 4e-7, "max |error| {worst:e}");
        assert_eq!(super::tanh(0.0), 0.0);
        assert_eq!(super::tanh(50.0), -super::tanh(-50.0));
        assert!((super::tanh(50.0) - 1.0).abs() < 1e-6);
    }

    /// The slice version (built for the kernels' instruction set) computes the scalar one exactly:
    /// `mul_add` is fused either way.
    #[test]
    fn the_slice_tanh_equals_the_scalar_one() {
        let xs: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) * 0.02).collect();
        let mut ys = xs.clone();
        super::tanh_in_place(&mut ys);
        for (x, y) in xs.iter().zip(&ys) {
            assert_eq!(*y, super::tanh(*x), "tanh({x})");
        }
    }
}
