//! C = A·B (or C += A·B) for the small matrices of the learner's networks, in f32, with no allocation
//! and no packing: at the sizes here (batch 256, layers of 64 or 256) every operand sits in L1 or L2, and
//! a register-blocked broadcast kernel runs near the core's FMA peak. A is read element by element through
//! its two strides (so a transposed view costs nothing) and broadcast; B's and C's rows are contiguous.
//!
//! Kernels: AVX-512F (6 rows × 64 columns, 24 zmm accumulators), AVX2+FMA (6 × 16, 12 ymm accumulators)
//! and a portable one, chosen once at run time from the CPU's flags.

use std::sync::OnceLock;

/// The instruction set the kernels use on this machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2Fma,
    Portable,
}

impl Isa {
    pub fn detect() -> Isa {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx512f") {
                    return Isa::Avx512;
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    return Isa::Avx2Fma;
                }
            }
            Isa::Portable
        })
    }

    /// f32 lanes of one FMA instruction.
    pub fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2Fma => 8,
            Isa::Portable => 1,
        }
    }
}

/// A matrix operand read element-wise: element (i, j) is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub struct Strided<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> Strided<'a> {
    /// A row-major matrix with `cols` columns.
    pub fn rows(data: &'a [f32], cols: usize) -> Self {
        Strided {
            data,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub fn transposed(data: &'a [f32], cols: usize) -> Self {
        Strided {
            data,
            rs: 1,
            cs: cols,
        }
    }
}

/// What a product starts from: `c = init + a·b`.
#[derive(Clone, Copy)]
pub enum Init<'a> {
    /// c = a·b.
    Zero,
    /// c += a·b.
    Accumulate,
    /// c = bias + a·b, the bias (n values) added to every row: a linear layer.
    Bias(&'a [f32]),
}

/// `c[m×n] = init + a[m×k] · b[k×n]`: `b` row-major with row stride `ldb`, `c` row-major with row
/// stride `ldc`.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    n: usize,
    k: usize,
    a: Strided,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    init: Init,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(n <= ldb && n <= ldc, "row strides shorter than the rows");
    assert!(c.len() >= (m - 1) * ldc + n, "c too short");
    if let Init::Bias(bias) = init {
        assert!(bias.len() >= n, "bias too short");
    }
    if k == 0 {
        for row in c.chunks_mut(ldc).take(m) {
            match init {
                Init::Zero => row[..n].fill(0.0),
                Init::Accumulate => {}
                Init::Bias(bias) => row[..n].copy_from_slice(&bias[..n]),
            }
        }
        return;
    }
    assert!(
        a.data.len() > (m - 1) * a.rs + (k - 1) * a.cs,
        "a too short"
    );
    assert!(b.len() >= (k - 1) * ldb + n, "b too short");
    // SAFETY: the asserts above bound every index the kernels touch; the ISA was detected on this CPU.
    unsafe {
        match Isa::detect() {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => x86::gemm_avx512(m, n, k, a, b, ldb, c, ldc, init),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => x86::gemm_avx2(m, n, k, a, b, ldb, c, ldc, init),
            _ => gemm_portable(m, n, k, a, b, ldb, c, ldc, init),
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn gemm_portable(
    m: usize,
    n: usize,
    k: usize,
    a: Strided,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    init: Init,
) {
    for i in 0..m {
        let row = &mut c[i * ldc..i * ldc + n];
        match init {
            Init::Zero => row.fill(0.0),
            Init::Accumulate => {}
            Init::Bias(bias) => row.copy_from_slice(&bias[..n]),
        }
        for p in 0..k {
            let x = a.data[i * a.rs + p * a.cs];
            for (y, &w) in row.iter_mut().zip(&b[p * ldb..p * ldb + n]) {
                *y = x.mul_add(w, *y);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Init, Strided};
    use std::arch::x86_64::*;

    /// The rows of the next kernel call: the largest block size (with a kernel) up to `max` that the
    /// `left` rows fill.
    fn block_rows(left: usize, max: usize) -> usize {
        [24, 12, 8, 6, 4, 3, 2]
            .into_iter()
            .find(|&r| r <= max && r <= left)
            .unwrap_or(1)
    }

    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn gemm_avx512(
        m: usize,
        n: usize,
        k: usize,
        a: Strided,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
    ) {
        let (ap, bp, cp) = (a.data.as_ptr(), b.as_ptr(), c.as_mut_ptr());
        let mut j = 0;
        while j < n {
            let cols = (n - j).min(64);
            let nv = cols.div_ceil(16);
            let rem = cols - 16 * (nv - 1);
            let last_mask: __mmask16 = if rem == 16 { 0xffff } else { (1u16 << rem) - 1 };
            let mut i = 0;
            while i < m {
                // 24 accumulators whatever the width: more rows when the block is narrower, so that
                // enough independent FMA chains hide the FMA latency.
                let rows = block_rows(m - i, 24 / nv);
                // SAFETY (for the kernel): the caller bounded every index of a, b and c.
                let args = Args {
                    k,
                    a: unsafe { ap.add(i * a.rs) },
                    rsa: a.rs,
                    csa: a.cs,
                    b: unsafe { bp.add(j) },
                    ldb,
                    c: unsafe { cp.add(i * ldc + j) },
                    ldc,
                    acc: matches!(init, Init::Accumulate),
                    bias: match init {
                        Init::Bias(bias) => unsafe { bias.as_ptr().add(j) },
                        _ => std::ptr::null(),
                    },
                };
                unsafe {
                    match (rows, nv) {
                        (6, 4) => k512::<6, 4>(&args, last_mask),
                        (4, 4) => k512::<4, 4>(&args, last_mask),
                        (3, 4) => k512::<3, 4>(&args, last_mask),
                        (2, 4) => k512::<2, 4>(&args, last_mask),
                        (1, 4) => k512::<1, 4>(&args, last_mask),
                        (8, 3) => k512::<8, 3>(&args, last_mask),
                        (6, 3) => k512::<6, 3>(&args, last_mask),
                        (4, 3) => k512::<4, 3>(&args, last_mask),
                        (3, 3) => k512::<3, 3>(&args, last_mask),
                        (2, 3) => k512::<2, 3>(&args, last_mask),
                        (1, 3) => k512::<1, 3>(&args, last_mask),
                        (12, 2) => k512::<12, 2>(&args, last_mask),
                        (8, 2) => k512::<8, 2>(&args, last_mask),
                        (6, 2) => k512::<6, 2>(&args, last_mask),
                        (4, 2) => k512::<4, 2>(&args, last_mask),
                        (3, 2) => k512::<3, 2>(&args, last_mask),
                        (2, 2) => k512::<2, 2>(&args, last_mask),
                        (1, 2) => k512::<1, 2>(&args, last_mask),
                        (24, 1) => k512::<24, 1>(&args, last_mask),
                        (12, 1) => k512::<12, 1>(&args, last_mask),
                        (8, 1) => k512::<8, 1>(&args, last_mask),
                        (6, 1) => k512::<6, 1>(&args, last_mask),
                        (4, 1) => k512::<4, 1>(&args, last_mask),
                        (3, 1) => k512::<3, 1>(&args, last_mask),
                        (2, 1) => k512::<2, 1>(&args, last_mask),
                        _ => k512::<1, 1>(&args, last_mask),
                    }
                }
                i += rows;
            }
            j += 64;
        }
    }

    struct Args {
        k: usize,
        a: *const f32,
        rsa: usize,
        csa: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        acc: bool,
        /// The bias of this column block, or null.
        bias: *const f32,
    }

    /// R rows × V vectors of 16 columns; the last vector is masked by `last`. (Index loops over the
    /// const bounds, so that they unroll and the accumulators stay in registers.)
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::needless_range_loop)]
    unsafe fn k512<const R: usize, const V: usize>(x: &Args, last: __mmask16) {
        let mut masks = [0xffffu16; V];
        masks[V - 1] = last;
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        if !x.bias.is_null() {
            for v in 0..V {
                // SAFETY: the bias holds the block's columns (masked).
                let bv = unsafe { _mm512_maskz_loadu_ps(masks[v], x.bias.add(16 * v)) };
                for row in acc.iter_mut() {
                    row[v] = bv;
                }
            }
        }
        for p in 0..x.k {
            // SAFETY: p < k and the caller bounded b's rows and a's elements.
            unsafe {
                let brow = x.b.add(p * x.ldb);
                let mut bv = [_mm512_setzero_ps(); V];
                for v in 0..V {
                    bv[v] = _mm512_maskz_loadu_ps(masks[v], brow.add(16 * v));
                }
                let arow = x.a.add(p * x.csa);
                for r in 0..R {
                    let av = _mm512_set1_ps(*arow.add(r * x.rsa));
                    for v in 0..V {
                        acc[r][v] = _mm512_fmadd_ps(av, bv[v], acc[r][v]);
                    }
                }
            }
        }
        for r in 0..R {
            for v in 0..V {
                // SAFETY: row r < rows and the masked columns lie inside c's block.
                unsafe {
                    let cp = x.c.add(r * x.ldc + 16 * v);
                    let out = if x.acc {
                        _mm512_add_ps(acc[r][v], _mm512_maskz_loadu_ps(masks[v], cp))
                    } else {
                        acc[r][v]
                    };
                    _mm512_mask_storeu_ps(cp, masks[v], out);
                }
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn gemm_avx2(
        m: usize,
        n: usize,
        k: usize,
        a: Strided,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
    ) {
        let (ap, bp, cp) = (a.data.as_ptr(), b.as_ptr(), c.as_mut_ptr());
        let mut j = 0;
        while j < n {
            let cols = (n - j).min(16);
            let nv = cols.div_ceil(8);
            let rem = (cols - 8 * (nv - 1)) as i32;
            let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let last_mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(rem), lanes);
            let mut i = 0;
            while i < m {
                // 12 accumulators (of 16 registers) whatever the width.
                let rows = block_rows(m - i, 12 / nv);
                let args = Args {
                    k,
                    a: unsafe { ap.add(i * a.rs) },
                    rsa: a.rs,
                    csa: a.cs,
                    b: unsafe { bp.add(j) },
                    ldb,
                    c: unsafe { cp.add(i * ldc + j) },
                    ldc,
                    acc: matches!(init, Init::Accumulate),
                    bias: match init {
                        Init::Bias(bias) => unsafe { bias.as_ptr().add(j) },
                        _ => std::ptr::null(),
                    },
                };
                unsafe {
                    match (rows, nv) {
                        (6, 2) => k256::<6, 2>(&args, last_mask),
                        (4, 2) => k256::<4, 2>(&args, last_mask),
                        (3, 2) => k256::<3, 2>(&args, last_mask),
                        (2, 2) => k256::<2, 2>(&args, last_mask),
                        (1, 2) => k256::<1, 2>(&args, last_mask),
                        (12, 1) => k256::<12, 1>(&args, last_mask),
                        (8, 1) => k256::<8, 1>(&args, last_mask),
                        (6, 1) => k256::<6, 1>(&args, last_mask),
                        (4, 1) => k256::<4, 1>(&args, last_mask),
                        (3, 1) => k256::<3, 1>(&args, last_mask),
                        (2, 1) => k256::<2, 1>(&args, last_mask),
                        _ => k256::<1, 1>(&args, last_mask),
                    }
                }
                i += rows;
            }
            j += 16;
        }
    }

    /// R rows × V vectors of 8 columns; the last vector is masked by `last` (lanes set to all ones).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(clippy::needless_range_loop)]
    unsafe fn k256<const R: usize, const V: usize>(x: &Args, last: __m256i) {
        let mut masks = [_mm256_set1_epi32(-1); V];
        masks[V - 1] = last;
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        if !x.bias.is_null() {
            for v in 0..V {
                // SAFETY: the bias holds the block's columns (masked).
                let bv = unsafe { _mm256_maskload_ps(x.bias.add(8 * v), masks[v]) };
                for row in acc.iter_mut() {
                    row[v] = bv;
                }
            }
        }
        for p in 0..x.k {
            // SAFETY: as in k512.
            unsafe {
                let brow = x.b.add(p * x.ldb);
                let mut bv = [_mm256_setzero_ps(); V];
                for v in 0..V {
                    bv[v] = _mm256_maskload_ps(brow.add(8 * v), masks[v]);
                }
                let arow = x.a.add(p * x.csa);
                for r in 0..R {
                    let av = _mm256_set1_ps(*arow.add(r * x.rsa));
                    for v in 0..V {
                        acc[r][v] = _mm256_fmadd_ps(av, bv[v], acc[r][v]);
                    }
                }
            }
        }
        for r in 0..R {
            for v in 0..V {
                // SAFETY: as in k512.
                unsafe {
                    let cp = x.c.add(r * x.ldc + 8 * v);
                    let out = if x.acc {
                        _mm256_add_ps(acc[r][v], _mm256_maskload_ps(cp, masks[v]))
                    } else {
                        acc[r][v]
                    };
                    _mm256_maskstore_ps(cp, masks[v], out);
                }
            }
        }
    }

    /// The AVX2 kernel on a machine that has AVX-512 too (tests run every kernel the CPU can).
    #[cfg(test)]
    #[allow(clippy::too_many_arguments)]
    pub fn avx2_if_available(
        m: usize,
        n: usize,
        k: usize,
        a: Strided,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
    ) -> bool {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return false;
        }
        // SAFETY: features checked; the caller (a test) passes operands sized for the shapes.
        unsafe { gemm_avx2(m, n, k, a, b, ldb, c, ldc, init) };
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: Strided, b: &[f32], ldb: usize) -> Vec<f64> {
        let mut c = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    c[i * n + j] += a.data[i * a.rs + p * a.cs] as f64 * b[p * ldb + j] as f64;
                }
            }
        }
        c
    }

    fn values(len: usize, seed: usize) -> Vec<f32> {
        (0..len)
            .map(|i| (((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0) - 1.0)
            .collect()
    }

    /// Every shape class the kernels distinguish (full and partial row and column blocks, k = 1), both
    /// layouts of A, overwrite and accumulate, padded row strides: against an f64 reference.
    #[test]
    fn every_kernel_matches_a_naive_product() {
        for &(m, n, k) in &[
            (1, 1, 1),
            (6, 64, 64),
            (256, 64, 14),
            (7, 65, 3),
            (13, 6, 64),
            (5, 17, 9),
            (64, 11, 256),
            (3, 130, 1),
            (256, 1, 64),
            (50, 40, 7),
            (29, 30, 5),
            (100, 14, 33),
        ] {
            let bias = values(n, 4);
            for transposed in [false, true] {
                for mode in 0..3 {
                    let init = [Init::Zero, Init::Accumulate, Init::Bias(&bias)][mode];
                    let a_data = values(m * k, 1);
                    let a = if transposed {
                        Strided::transposed(&a_data, m)
                    } else {
                        Strided::rows(&a_data, k)
                    };
                    let ldb = n + 3;
                    let b = values(k * ldb, 2);
                    let ldc = n + 1;
                    let c0 = values(m * ldc, 3);
                    let want = naive(m, n, k, a, &b, ldb);
                    let mut kernels: Vec<(&str, Vec<f32>)> = vec![];
                    let mut c = c0.clone();
                    gemm(m, n, k, a, &b, ldb, &mut c, ldc, init);
                    kernels.push(("dispatched", c));
                    let mut c = c0.clone();
                    gemm_portable(m, n, k, a, &b, ldb, &mut c, ldc, init);
                    kernels.push(("portable", c));
                    #[cfg(target_arch = "x86_64")]
                    {
                        let mut c = c0.clone();
                        if x86::avx2_if_available(m, n, k, a, &b, ldb, &mut c, ldc, init) {
                            kernels.push(("avx2", c));
                        }
                    }
                    for (name, c) in kernels {
                        for i in 0..m {
                            for j in 0..ldc {
                                let got = c[i * ldc + j] as f64;
                                let expected = if j >= n {
                                    c0[i * ldc + j] as f64 // the padding is never written
                                } else {
                                    want[i * n + j]
                                        + match mode {
                                            0 => 0.0,
                                            1 => c0[i * ldc + j] as f64,
                                            _ => bias[j] as f64,
                                        }
                                };
                                assert!(
                                    (got - expected).abs() <= 1e-4 * (1.0 + expected.abs()),
                                    "{name} {m}x{n}x{k} t={transposed} init {mode} ({i},{j}): {got} vs {expected}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
