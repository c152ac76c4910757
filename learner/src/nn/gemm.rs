//! C = A·B (or C += A·B) for the small matrices of the learner's networks, in f32: a register-blocked
//! broadcast kernel, near the core's FMA peak at the sizes here (batch 256 to 432, layers of 64 or
//! 256). A is read element by element through its two strides (so a transposed view costs nothing) and
//! broadcast; B's and C's rows are contiguous. k runs in chunks of 128 and a chunk's block of B is
//! copied contiguous (into a buffer grown once per thread) when B's rows are longer than the block, so
//! that the block stays in L1. Products of at most 4 columns (a network's last layer) are vectorised
//! over rows instead.
//!
//! Every kernel computes each output the same way: from its start (0, c's value or the bias), one
//! fused multiply-add per term, k ascending, no sums across lanes. So the AVX-512, AVX2 and portable
//! kernels give the same bits (tested), and a result does not depend on the machine's instruction set.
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

/// The environment variable that makes the native kernels (GEMM, Adam, tanh) use a narrower instruction set
/// than the CPU has: `avx2` or `portable` (`avx512` is the default where the CPU has it). For measuring
/// the AVX2 kernels, which an AVX2-only CPU such as AMD Zen 2 runs, on an AVX-512 machine.
pub const ISA_VARIABLE: &str = "PRC_NATIVE_ISA";

impl Isa {
    /// The instruction set of the kernels on this machine: the widest the CPU has, or the one
    /// [`ISA_VARIABLE`] names. Panics on a value [`Isa::from_env`] refuses (binaries call that first).
    pub fn detect() -> Isa {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| Isa::from_env().unwrap_or_else(|e| panic!("{e}")))
    }

    /// The widest instruction set the CPU has.
    pub fn widest() -> Isa {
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
    }

    /// The widest instruction set, or the one [`ISA_VARIABLE`] names; an error names a value that is
    /// not an instruction set or that this CPU lacks.
    pub fn from_env() -> Result<Isa, String> {
        let value = match std::env::var(ISA_VARIABLE) {
            Ok(v) => Some(v),
            Err(std::env::VarError::NotPresent) => None,
            Err(std::env::VarError::NotUnicode(v)) => {
                return Err(format!(
                    "{ISA_VARIABLE}={}: not UTF-8; expected avx512, avx2 or portable",
                    v.to_string_lossy()
                ));
            }
        };
        Isa::choose(value.as_deref(), Isa::widest())
    }

    /// The instruction set `value` names (none: `widest`), if the CPU (whose widest is `widest`) has it.
    fn choose(value: Option<&str>, widest: Isa) -> Result<Isa, String> {
        let Some(value) = value else {
            return Ok(widest);
        };
        let asked = match value {
            "avx512" => Isa::Avx512,
            "avx2" => Isa::Avx2Fma,
            "portable" => Isa::Portable,
            _ => {
                return Err(format!(
                    "{ISA_VARIABLE}={value}: expected avx512, avx2 or portable"
                ));
            }
        };
        if asked.lanes() > widest.lanes() {
            return Err(format!(
                "{ISA_VARIABLE}={value}: this CPU's widest instruction set is {widest:?}"
            ));
        }
        Ok(asked)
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
    use std::cell::RefCell;

    /// The rows of the next kernel call: the largest block size (with a kernel) up to `max` that the
    /// `left` rows fill.
    fn block_rows(left: usize, max: usize) -> usize {
        [24, 12, 8, 6, 4, 3, 2]
            .into_iter()
            .find(|&r| r <= max && r <= left)
            .unwrap_or(1)
    }

    /// k is taken in chunks of this many rows of B, so that a chunk's column panel (128 × 64 f32, 32 KiB)
    /// stays in L1 while every row block of A passes over it.
    const KC: usize = 128;

    /// Products with fewer rows than this read B in place: the copy would cost as much as it saves.
    const PACK_MIN_ROWS: usize = 12;

    thread_local! {
        /// The copied panel of B (or, for narrow products, Bᵀ): grown once to the largest, then reused.
        static PANEL: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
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
        /// Start from c's values (`Init::Accumulate`, or a later chunk of k).
        from_c: bool,
        /// The bias of this column block, or null.
        bias: *const f32,
        /// Columns in the block's last vector (1 ..= lanes).
        rem: usize,
        /// B's rows are readable to the block's full width (a copied block, padded), so the kernel may
        /// load the last vector whole: only C's columns past `rem` (never stored) see the padding.
        b_padded: bool,
    }

    /// The blocking both wide kernels share. Column blocks of `width` columns (`lanes` per vector); k in
    /// chunks of [`KC`]; each chunk's block of B copied contiguous when B's rows are longer than the
    /// block and at least `copy_from` floats apart. In a strided B the block's rows fall in a fraction
    /// of L1's sets and evict each other: with 1 KiB rows, 64 columns (4 lines a row) over 16 sets.
    /// Copied, a 432×256×256 product went from 132 to 158 GFLOP/s on a Sapphire Rapids core. A
    /// 16-column block (1 line a row) of 128 rows still fits those sets, and copying SAC's 64-wide
    /// products cost the AVX2 update 2–3 % there; IPL's were the same either way. Rows in blocks of up
    /// to `accumulators / vectors`. `kernel(rows, vectors, args)` computes one block.
    ///
    /// SAFETY: the caller bounds every index of a, b and c for the shape (as [`super::gemm`] does).
    #[allow(clippy::too_many_arguments)]
    unsafe fn blocks(
        (m, n, k): (usize, usize, usize),
        a: Strided,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
        (width, lanes, accumulators, copy_from): (usize, usize, usize, usize),
        copy: unsafe fn(*const f32, *mut f32, usize),
        kernel: impl Fn(usize, usize, &Args),
    ) {
        let (ap, bp, cp) = (a.data.as_ptr(), b.as_ptr(), c.as_mut_ptr());
        PANEL.with_borrow_mut(|panel| {
            for j in (0..n).step_by(width) {
                let cols = (n - j).min(width);
                let nv = cols.div_ceil(lanes);
                let rem = cols - lanes * (nv - 1);
                let padded = lanes * nv;
                for k0 in (0..k).step_by(KC) {
                    let kc = (k - k0).min(KC);
                    // SAFETY: rows k0 .. k0 + kc and columns j .. j + cols lie inside b.
                    let block = unsafe { bp.add(k0 * ldb + j) };
                    let copied = m >= PACK_MIN_ROWS && ldb > padded && ldb >= copy_from;
                    let (bb, ldbb) = if copied {
                        if panel.len() < kc * padded {
                            panel.resize(kc * padded, 0.0);
                        }
                        for p in 0..kc {
                            // SAFETY: row p of the block and of the panel hold `cols` values.
                            unsafe {
                                copy(block.add(p * ldb), panel.as_mut_ptr().add(p * padded), cols)
                            };
                        }
                        (panel.as_ptr(), padded)
                    } else {
                        (block, ldb)
                    };
                    let first = k0 == 0;
                    let mut i = 0;
                    while i < m {
                        // The same number of accumulators whatever the width: more rows when the
                        // block is narrower, so that enough independent FMA chains hide the latency.
                        let rows = block_rows(m - i, accumulators / nv);
                        let args = Args {
                            k: kc,
                            // SAFETY: row i and column k0 of a, row i and column j of c are inside.
                            a: unsafe { ap.add(i * a.rs + k0 * a.cs) },
                            rsa: a.rs,
                            csa: a.cs,
                            b: bb,
                            ldb: ldbb,
                            c: unsafe { cp.add(i * ldc + j) },
                            ldc,
                            from_c: !first || matches!(init, Init::Accumulate),
                            bias: match init {
                                Init::Bias(bias) if first => unsafe { bias.as_ptr().add(j) },
                                _ => std::ptr::null(),
                            },
                            rem,
                            b_padded: copied,
                        };
                        kernel(rows, nv, &args);
                        i += rows;
                    }
                }
            }
        })
    }

    /// Products of at most 4 columns with A's rows contiguous (a network's last layer: V and Q have one
    /// output), where the wide kernels would fill 1 of `L` lanes. Here `L` rows of one column of C fill
    /// a vector: a block of A's rows is copied transposed (k × L) so that each term loads one vector.
    /// Every output still accumulates along k ascending from its start with one fused multiply-add a
    /// term, the order of every kernel, so that the product is the same bit for bit on every
    /// instruction set (no sum across lanes). Rows past the last full block go one at a time, in the
    /// same order. Inlined into each ISA's function, whose target features vectorise the lanes.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn narrow<const L: usize>(
        (m, n, k): (usize, usize, usize),
        a: Strided,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
    ) {
        PANEL.with_borrow_mut(|panel| {
            if panel.len() < k * L {
                panel.resize(k * L, 0.0);
            }
            let full = m - m % L;
            for i in (0..full).step_by(L) {
                for p in 0..k {
                    for r in 0..L {
                        panel[p * L + r] = a.data[(i + r) * a.rs + p * a.cs];
                    }
                }
                let (panel, c) = (&panel[..k * L], &mut c[i * ldc..]);
                match n {
                    1 => columns::<L, 1>(panel, b, ldb, c, ldc, init),
                    2 => columns::<L, 2>(panel, b, ldb, c, ldc, init),
                    3 => columns::<L, 3>(panel, b, ldb, c, ldc, init),
                    _ => columns::<L, 4>(panel, b, ldb, c, ldc, init),
                }
            }
            for i in full..m {
                for j in 0..n {
                    let mut sum = start(init, c[i * ldc + j], j);
                    for p in 0..k {
                        sum = a.data[i * a.rs + p * a.cs].mul_add(b[p * ldb + j], sum);
                    }
                    c[i * ldc + j] = sum;
                }
            }
        })
    }

    /// Where output (·, j) starts: 0, c's value, or the bias.
    #[inline(always)]
    fn start(init: Init, c: f32, j: usize) -> f32 {
        match init {
            Init::Zero => 0.0,
            Init::Accumulate => c,
            Init::Bias(bias) => bias[j],
        }
    }

    /// `L` rows × `N` columns of C from the transposed block of A (`panel`, k × L).
    #[inline(always)]
    fn columns<const L: usize, const N: usize>(
        panel: &[f32],
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        init: Init,
    ) {
        let mut acc = [[0f32; L]; N];
        for (j, lanes) in acc.iter_mut().enumerate() {
            for (r, x) in lanes.iter_mut().enumerate() {
                *x = start(init, c[r * ldc + j], j);
            }
        }
        for (p, column) in panel.chunks_exact(L).enumerate() {
            let column: &[f32; L] = column.try_into().expect("L values");
            for (j, lanes) in acc.iter_mut().enumerate() {
                let w = b[p * ldb + j];
                for (x, &y) in lanes.iter_mut().zip(column) {
                    *x = y.mul_add(w, *x);
                }
            }
        }
        for (j, lanes) in acc.iter().enumerate() {
            for (r, &x) in lanes.iter().enumerate() {
                c[r * ldc + j] = x;
            }
        }
    }

    /// Whether [`narrow`] computes this product.
    fn is_narrow(n: usize, k: usize, a: &Strided) -> bool {
        n <= 4 && a.cs == 1 && k >= 16
    }

    #[target_feature(enable = "avx512f,fma")]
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
        if is_narrow(n, k, &a) {
            return narrow::<16>((m, n, k), a, b, ldb, c, ldc, init);
        }
        // SAFETY: as for this function.
        unsafe {
            blocks(
                (m, n, k),
                a,
                b,
                ldb,
                c,
                ldc,
                init,
                (64, 16, 24, 0),
                copy512,
                |rows, nv, x| match (rows, nv) {
                    (6, 4) => k512::<6, 4>(x),
                    (4, 4) => k512::<4, 4>(x),
                    (3, 4) => k512::<3, 4>(x),
                    (2, 4) => k512::<2, 4>(x),
                    (1, 4) => k512::<1, 4>(x),
                    (8, 3) => k512::<8, 3>(x),
                    (6, 3) => k512::<6, 3>(x),
                    (4, 3) => k512::<4, 3>(x),
                    (3, 3) => k512::<3, 3>(x),
                    (2, 3) => k512::<2, 3>(x),
                    (1, 3) => k512::<1, 3>(x),
                    (12, 2) => k512::<12, 2>(x),
                    (8, 2) => k512::<8, 2>(x),
                    (6, 2) => k512::<6, 2>(x),
                    (4, 2) => k512::<4, 2>(x),
                    (3, 2) => k512::<3, 2>(x),
                    (2, 2) => k512::<2, 2>(x),
                    (1, 2) => k512::<1, 2>(x),
                    (24, 1) => k512::<24, 1>(x),
                    (12, 1) => k512::<12, 1>(x),
                    (8, 1) => k512::<8, 1>(x),
                    (6, 1) => k512::<6, 1>(x),
                    (4, 1) => k512::<4, 1>(x),
                    (3, 1) => k512::<3, 1>(x),
                    (2, 1) => k512::<2, 1>(x),
                    _ => k512::<1, 1>(x),
                },
            )
        }
    }

    /// Copies `len` (≤ 64) floats from `src` to `dst`.
    #[target_feature(enable = "avx512f")]
    unsafe fn copy512(src: *const f32, dst: *mut f32, len: usize) {
        for v in (0..len).step_by(16) {
            let mask = mask16(len - v);
            // SAFETY: the masked lanes v .. len lie inside both.
            unsafe {
                _mm512_mask_storeu_ps(dst.add(v), mask, _mm512_maskz_loadu_ps(mask, src.add(v)))
            };
        }
    }

    /// The mask of a vector's first `cols` lanes (1 ..= 16).
    fn mask16(cols: usize) -> __mmask16 {
        if cols >= 16 {
            0xffff
        } else {
            (1u16 << cols) - 1
        }
    }

    /// R rows × V vectors of 16 columns; the last vector is masked to `rem` columns. (Index loops over
    /// the const bounds, so that they unroll and the accumulators stay in registers.)
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::needless_range_loop)]
    unsafe fn k512<const R: usize, const V: usize>(x: &Args) {
        let mut masks = [0xffffu16; V];
        masks[V - 1] = mask16(x.rem);
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        if x.from_c {
            for r in 0..R {
                for v in 0..V {
                    // SAFETY: as for the stores below.
                    acc[r][v] =
                        unsafe { _mm512_maskz_loadu_ps(masks[v], x.c.add(r * x.ldc + 16 * v)) };
                }
            }
        } else if !x.bias.is_null() {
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
                unsafe { _mm512_mask_storeu_ps(x.c.add(r * x.ldc + 16 * v), masks[v], acc[r][v]) };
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
        if is_narrow(n, k, &a) {
            return narrow::<8>((m, n, k), a, b, ldb, c, ldc, init);
        }
        // SAFETY: as for this function; 12 accumulators (of 16 registers) whatever the width.
        unsafe {
            blocks(
                (m, n, k),
                a,
                b,
                ldb,
                c,
                ldc,
                init,
                (16, 8, 12, 256),
                copy256,
                |rows, nv, x| {
                    if x.rem == 8 || x.b_padded {
                        k256_rows::<false>(rows, nv, x)
                    } else {
                        k256_rows::<true>(rows, nv, x)
                    }
                },
            )
        }
    }

    /// Copies `len` (≤ 16) floats from `src` to `dst`.
    #[target_feature(enable = "avx2")]
    unsafe fn copy256(src: *const f32, dst: *mut f32, len: usize) {
        for v in (0..len).step_by(8) {
            let mask = mask8(len - v);
            // SAFETY: the masked lanes v .. len lie inside both.
            unsafe { _mm256_maskstore_ps(dst.add(v), mask, _mm256_maskload_ps(src.add(v), mask)) };
        }
    }

    /// The lane mask (all ones) of a vector's first `cols` lanes (1 ..= 8).
    #[target_feature(enable = "avx2")]
    #[inline]
    fn mask8(cols: usize) -> __m256i {
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(cols.min(8) as i32), lanes)
    }

    /// The AVX2 kernel for a block of `rows` rows and `nv` vectors.
    ///
    /// SAFETY: as for [`k256`].
    #[target_feature(enable = "avx2,fma")]
    unsafe fn k256_rows<const MASKED: bool>(rows: usize, nv: usize, x: &Args) {
        unsafe {
            match (rows, nv) {
                (6, 2) => k256::<6, 2, MASKED>(x),
                (4, 2) => k256::<4, 2, MASKED>(x),
                (3, 2) => k256::<3, 2, MASKED>(x),
                (2, 2) => k256::<2, 2, MASKED>(x),
                (1, 2) => k256::<1, 2, MASKED>(x),
                (12, 1) => k256::<12, 1, MASKED>(x),
                (8, 1) => k256::<8, 1, MASKED>(x),
                (6, 1) => k256::<6, 1, MASKED>(x),
                (4, 1) => k256::<4, 1, MASKED>(x),
                (3, 1) => k256::<3, 1, MASKED>(x),
                (2, 1) => k256::<2, 1, MASKED>(x),
                _ => k256::<1, 1, MASKED>(x),
            }
        }
    }

    /// R rows × V vectors of 8 columns; the last vector is masked to `rem` columns at the stores, and
    /// at B's loads when MASKED. (Unmasked, the k loop needs 15 of the 16 ymm registers: 12
    /// accumulators, 2 of B, 1 broadcast. The mask would be a 16th and the compiler spilled.)
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(clippy::needless_range_loop)]
    unsafe fn k256<const R: usize, const V: usize, const MASKED: bool>(x: &Args) {
        let mut masks = [_mm256_set1_epi32(-1); V];
        masks[V - 1] = mask8(x.rem);
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        if x.from_c {
            for r in 0..R {
                for v in 0..V {
                    // SAFETY: as for the stores below.
                    acc[r][v] = unsafe { _mm256_maskload_ps(x.c.add(r * x.ldc + 8 * v), masks[v]) };
                }
            }
        } else if !x.bias.is_null() {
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
                    bv[v] = if MASKED {
                        _mm256_maskload_ps(brow.add(8 * v), masks[v])
                    } else {
                        _mm256_loadu_ps(brow.add(8 * v))
                    };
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
                unsafe { _mm256_maskstore_ps(x.c.add(r * x.ldc + 8 * v), masks[v], acc[r][v]) };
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

    #[test]
    fn the_isa_override_names_a_set_the_cpu_has() {
        assert_eq!(Isa::choose(None, Isa::Avx2Fma), Ok(Isa::Avx2Fma));
        assert_eq!(
            Isa::choose(Some("portable"), Isa::Avx2Fma),
            Ok(Isa::Portable)
        );
        assert_eq!(Isa::choose(Some("avx2"), Isa::Avx512), Ok(Isa::Avx2Fma));
        let err = Isa::choose(Some("avx512"), Isa::Avx2Fma).unwrap_err();
        assert!(err.contains("widest instruction set is Avx2Fma"), "{err}");
        let err = Isa::choose(Some("AVX2"), Isa::Avx512).unwrap_err();
        assert!(err.contains("expected avx512, avx2 or portable"), "{err}");
    }

    /// Every shape class the kernels distinguish (full and partial row and column blocks, k = 1, B's
    /// blocks copied or read in place, k in chunks, narrow products), both layouts of A, overwrite and
    /// accumulate, padded row strides: against an f64 reference, and every kernel the CPU has (the
    /// dispatched one is AVX-512 where there is AVX-512) bit for bit against the portable one.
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
            // B's blocks copied (12 rows or more, rows longer than a block), k in chunks.
            (50, 130, 200),
            (12, 70, 129),
            // Rows ≥ 256 floats apart: copied by the AVX2 kernel too, its last vector partial (12 of 16).
            (20, 300, 40),
            // Narrow products (≤ 4 columns, k ≥ 16), full and single-row blocks, the tail of k masked.
            (40, 3, 37),
            (9, 2, 21),
            (13, 4, 16),
            (7, 1, 300),
            // Narrow: full blocks of 8 and 16 rows and a tail, two columns over a long k.
            (35, 1, 64),
            (256, 2, 256),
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
                    // Every kernel gives the portable one's bits (see the module's note).
                    let portable = kernels[1].1.clone();
                    for (name, c) in &kernels {
                        let same = c
                            .iter()
                            .zip(&portable)
                            .all(|(x, y)| x.to_bits() == y.to_bits());
                        assert!(
                            same,
                            "{name} {m}x{n}x{k} t={transposed} init {mode}: other bits than portable"
                        );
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
