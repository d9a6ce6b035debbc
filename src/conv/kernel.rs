//! GEMM micro-kernels: one `MR x NR` tile of the output, `C[MR][NR] (+)= A[k][MR]^T B[k][NR]`,
//! A being a packed panel of weights (one output channel per lane of a broadcast) and B a
//! packed panel of input pixels (one pixel per vector lane). Each instruction set has its own
//! tile so that the accumulators fill the register file without spilling.

use super::{Activation, Isa};

/// Rows (output channels) and columns (pixels) of the tile an instruction set computes.
pub const fn tile(isa: Isa) -> (usize, usize) {
    match isa {
        // 8 x 3 zmm = 24 accumulators, 3 loads and 8 embedded broadcasts per k.
        Isa::Avx512 => (8, 48),
        // 4 x 3 ymm = 12 accumulators + 3 loads + 1 broadcast: the 16 ymm registers.
        Isa::Avx2 => (4, 24),
        Isa::Portable => (4, 16),
    }
}

/// Where a tile's accumulators start: from the bias (first block of the reduction) or from
/// what an earlier block left in C.
#[derive(Clone, Copy)]
pub enum Start<'a> {
    /// `C = bias + A^T B`; `bias` holds the tile's MR values.
    Bias(&'a [f32]),
    /// `C += A^T B`.
    Accumulate,
}

/// Computes one tile, or its first `cols` columns (rounded up to whole vectors: a last,
/// partial panel of pixels or Winograd tiles costs only the vectors it fills). `a` holds
/// `kc * MR` packed weights and `next` the next call's (prefetched as this one runs, never
/// read; null for none: on small maps the weights are the larger stream and come from
/// memory, BENCHMARKS.md), `b` `kc` rows of `NR` pixels, `ldb` apart (`NR` when packed; a 1x1
/// convolution's input plane size when read in place), `c` the tile's top-left output with rows
/// `ldc` apart; the MR x (those columns) outputs are written, after `act` (in registers on
/// AVX-512; over the stored tile elsewhere), and the columns past them left as they were.
///
/// # Safety
/// `c` must be valid for reads and writes of `MR` rows of `NR` floats, `ldc` apart, `a` and
/// `b` as long as stated, and `isa` must be supported by the running CPU.
#[allow(clippy::too_many_arguments)]
pub unsafe fn run(
    isa: Isa,
    kc: usize,
    (a, next): (&[f32], *const f32),
    (b, ldb): (&[f32], usize),
    (c, ldc): (*mut f32, usize),
    cols: usize,
    start: Start,
    act: Activation,
) {
    let (mr, nr) = tile(isa);
    assert!(a.len() >= kc * mr && ldb >= nr && (kc == 0 || b.len() >= (kc - 1) * ldb + nr));
    assert!(cols > 0 && cols <= nr);
    if let Start::Bias(bias) = start {
        debug_assert!(bias.len() >= mr);
    }
    #[cfg(target_arch = "x86_64")]
    let (ap, bp) = (a.as_ptr(), b.as_ptr());
    // SAFETY: the caller's contract, forwarded.
    unsafe {
        let done = match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                // The activation is applied in registers.
                let _ = match cols.div_ceil(16) {
                    1 => avx512::<1>(kc, (ap, next), bp, ldb, c, ldc, start, act),
                    2 => avx512::<2>(kc, (ap, next), bp, ldb, c, ldc, start, act),
                    _ => avx512::<3>(kc, (ap, next), bp, ldb, c, ldc, start, act),
                };
                return;
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => match cols.div_ceil(8) {
                1 => avx2::<1>(kc, (ap, next), bp, ldb, c, ldc, start, act) * 8,
                2 => avx2::<2>(kc, (ap, next), bp, ldb, c, ldc, start, act) * 8,
                _ => avx2::<3>(kc, (ap, next), bp, ldb, c, ldc, start, act) * 8,
            },
            _ => {
                portable(kc, a, (b, ldb), c, ldc, start);
                nr
            }
        };
        if act != Activation::Identity {
            for r in 0..mr {
                act.apply(std::slice::from_raw_parts_mut(c.add(r * ldc), done));
            }
        }
    }
}

/// The start of the next call's weights at `at` in `weights` (null for none), for a kernel
/// to prefetch as it runs.
pub(super) fn ahead<T>(weights: &[T], at: Option<usize>) -> *const T {
    at.map_or(std::ptr::null(), |at| weights[at..].as_ptr())
}

/// [`prefetch`] into L1 (all levels).
#[cfg(target_arch = "x86_64")]
pub(super) const INTO_L1: i32 = std::arch::x86_64::_MM_HINT_T0;
/// [`prefetch`] into L2 (and beyond), not L1.
#[cfg(target_arch = "x86_64")]
pub(super) const INTO_L2: i32 = std::arch::x86_64::_MM_HINT_T1;
#[cfg(not(target_arch = "x86_64"))]
pub(super) const INTO_L1: i32 = 0;
#[cfg(not(target_arch = "x86_64"))]
pub(super) const INTO_L2: i32 = 0;

/// Asks for the cache lines of the `bytes` from `p` (`HINT`: [`INTO_L1`] or [`INTO_L2`]); a
/// hint only, on any address (nothing where the CPU has no prefetch instruction).
#[inline(always)]
pub(super) fn prefetch<const HINT: i32>(p: *const impl Sized, bytes: usize) {
    #[cfg(target_arch = "x86_64")]
    for line in (0..bytes).step_by(64) {
        let at = (p as *const i8).wrapping_add(line);
        // SAFETY: a prefetch reads nothing and faults on no address.
        unsafe { std::arch::x86_64::_mm_prefetch::<HINT>(at) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (p, bytes);
}

/// `exp(x)` on 16 lanes: the same reduction and polynomial as `cpu::exp_poly`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    const SHIFT: f32 = 12_582_912.0;
    let x = _mm512_min_ps(
        _mm512_max_ps(x, _mm512_set1_ps(-87.0)),
        _mm512_set1_ps(88.0),
    );
    let shift = _mm512_set1_ps(SHIFT);
    let t = _mm512_fmadd_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), shift);
    let n = _mm512_sub_ps(t, shift);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_145_75), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428_606_8e-6), r);
    let mut p = _mm512_set1_ps(0.001_392_9);
    for c in [0.008_333_5, 0.041_666_41, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    // `p * 2^n` in one instruction, where building 2^n's exponent bits and multiplying takes
    // four: after the clamp n lies in [-126, 127], so either way the product is exact.
    _mm512_scalef_ps(p, n)
}

/// The fused activation on 16 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(super) fn act512(act: Activation, x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    match act {
        Activation::Identity => x,
        Activation::Relu => _mm512_max_ps(x, _mm512_setzero_ps()),
        Activation::Silu => {
            let e = exp512(_mm512_sub_ps(_mm512_setzero_ps(), x));
            let d = _mm512_add_ps(_mm512_set1_ps(1.0), e);
            // 1 / d by the 14-bit estimate and one Newton step (relative error about 1e-8):
            // a division is several times the cost and would dominate the epilogue.
            let r = _mm512_rcp14_ps(d);
            let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)));
            _mm512_mul_ps(x, r)
        }
    }
}

/// One micro-kernel per instruction set from one body: `MR` rows of `NV` (1 to 3) vectors of `L`
/// lanes in registers, a broadcast of each weight against `NV` loads of pixels per reduction
/// step, the epilogue applied on the way out; returns `NV`.
macro_rules! vector_kernel {
    ($(#[$attr:meta])* $name:ident, $mr:literal, $lanes:literal, $zero:ident, $set1:ident,
     $load:ident, $store:ident, $fma:ident, $epilogue:ident) => {
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        unsafe fn $name<const NV: usize>(
            kc: usize,
            (a, next): (*const f32, *const f32),
            b: *const f32,
            ldb: usize,
            c: *mut f32,
            ldc: usize,
            start: Start,
            act: Activation,
        ) -> usize {
            use std::arch::x86_64::*;
            const MR: usize = $mr;
            const L: usize = $lanes;
            // SAFETY: bounds are the caller's contract (see `run`).
            unsafe {
                let mut acc = [[$zero(); NV]; MR];
                match start {
                    Start::Bias(bias) => {
                        for (r, row) in acc.iter_mut().enumerate() {
                            *row = [$set1(bias[r]); NV];
                        }
                    }
                    Start::Accumulate => {
                        for (r, row) in acc.iter_mut().enumerate() {
                            for (v, x) in row.iter_mut().enumerate() {
                                *x = $load(c.add(r * ldc + v * L));
                            }
                        }
                    }
                }
                let (mut a, mut b, mut next) = (a, b, next);
                for _ in 0..kc {
                    if !next.is_null() {
                        _mm_prefetch::<_MM_HINT_T0>(next as *const i8);
                        next = next.wrapping_add(MR);
                    }
                    let mut bv = [$zero(); NV];
                    for (v, x) in bv.iter_mut().enumerate() {
                        *x = $load(b.add(v * L));
                    }
                    for (r, row) in acc.iter_mut().enumerate() {
                        let av = $set1(*a.add(r));
                        for (x, bv) in row.iter_mut().zip(bv) {
                            *x = $fma(av, bv, *x);
                        }
                    }
                    a = a.add(MR);
                    b = b.add(ldb);
                }
                for (r, row) in acc.iter().enumerate() {
                    for (v, x) in row.iter().enumerate() {
                        $store(c.add(r * ldc + v * L), $epilogue(act, *x));
                    }
                }
            }
            NV
        }
    };
}

vector_kernel!(
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    avx512,
    8,
    16,
    _mm512_setzero_ps,
    _mm512_set1_ps,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_fmadd_ps,
    act512
);

vector_kernel!(
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    avx2,
    4,
    8,
    _mm256_setzero_ps,
    _mm256_set1_ps,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_fmadd_ps,
    no_act256
);

/// The AVX2 kernel leaves the activation to [`run`], over the stored tile.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn no_act256(_: Activation, x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    x
}

/// Plain Rust, for any CPU: fixed-size arrays the compiler vectorises with whatever the
/// baseline target offers.
unsafe fn portable(
    kc: usize,
    a: &[f32],
    (b, ldb): (&[f32], usize),
    c: *mut f32,
    ldc: usize,
    start: Start,
) {
    const MR: usize = 4;
    const NR: usize = 16;
    let mut acc = [[0f32; NR]; MR];
    for (r, row) in acc.iter_mut().enumerate() {
        match start {
            Start::Bias(bias) => *row = [bias[r]; NR],
            Start::Accumulate => {
                for (j, x) in row.iter_mut().enumerate() {
                    // SAFETY: the tile lies inside C (see `run`).
                    *x = unsafe { *c.add(r * ldc + j) };
                }
            }
        }
    }
    for (kk, ak) in a[..kc * MR].chunks_exact(MR).enumerate() {
        let bk = &b[kk * ldb..][..NR];
        for (row, &av) in acc.iter_mut().zip(ak) {
            for (x, &bv) in row.iter_mut().zip(bk) {
                *x += av * bv;
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        for (j, &x) in row.iter().enumerate() {
            // SAFETY: as above.
            unsafe { *c.add(r * ldc + j) = x };
        }
    }
}
