//! bf16 pairs on AVX512_BF16: each f32 lane of a `VDPBF16PS` multiplies two neighbours along
//! the reduction and adds both products to its f32 sum, twice the multiply-adds of an f32 FMA
//! per instruction. Here are the `MR x NR` tile kernel (the AVX-512 f32 kernel's tile, with its
//! bias start and fused activation), the packing of f32 rows into pairs (rounded to nearest
//! even: exact for bf16 values), which the packed convolution uses for its weights and pixel
//! panels, and a GEMM for the training passes that run as GEMMs ([`super::patches::matmul`])
//! on bf16 operands ([`super::Operands::Bf16`]): the left operand packed into panels of `MR`
//! rows, the right one, block by block of the reduction, into panels of `NR` columns (an odd
//! last row of the reduction paired with zero). The products of bf16 values are exact in f32,
//! so the result is the f32 GEMM's up to the order of its sums.

use rayon::prelude::*;

use super::bf16::bits;
use super::kernel::Start;
use super::patches::View;
use super::{Activation, OutPtr, kernel};

/// Rows of a tile (a broadcast each).
pub(super) const MR: usize = 8;
/// Columns of a tile: three vectors of 16 f32 lanes.
pub(super) const NR: usize = 48;
/// Channels ahead of the one being paired whose run a 1x1 layer's pairing asks for into L1:
/// the far request (L2, a block ahead) does not always arrive in time on large inputs.
const CHANNELS_AHEAD: usize = 4;
/// Pairs of the reduction per block: a right-hand panel (`KC x NR` pairs, 24 KiB) stays in
/// the L1 cache while every left-hand panel streams past it.
const KC: usize = 128;
/// Column panels a task packs and computes at a time.
const PANELS_PER_TASK: usize = 4;

/// Whether this CPU runs [`matmul`] (AVX-512F with AVX512_BF16).
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One pair: `lo` in the low half, `hi` in the high one.
#[inline(always)]
pub(super) fn pair(lo: f32, hi: f32) -> u32 {
    bits(lo) | bits(hi) << 16
}

/// `lhs` (`m x depth`) as panels of `MR` rows: `[panel][pairs][MR]`, rows past `m` zero.
/// Row-major weights pair neighbours of a row, transposed ones (the input gradient's) two rows
/// of `MR` contiguous values: both in passes the compiler vectorises.
fn pack_lhs(lhs: &View, m: usize, depth: usize) -> Vec<u32> {
    let pairs = depth.div_ceil(2);
    let (rs, cs) = (lhs.row_stride, lhs.col_stride);
    let mut packed = vec![0u32; m.div_ceil(MR) * pairs * MR];
    packed
        .par_chunks_mut(pairs * MR)
        .enumerate()
        .for_each(|(p, panel)| {
            let (i0, rows) = (p * MR, MR.min(m - p * MR));
            if cs == 1 {
                for r in 0..rows {
                    let row = &lhs.data[(i0 + r) * rs..][..depth];
                    let (whole, last) = row.split_at(depth / 2 * 2);
                    for (t, two) in whole.chunks_exact(2).enumerate() {
                        panel[t * MR + r] = pair(two[0], two[1]);
                    }
                    if let [v] = last {
                        panel[(pairs - 1) * MR + r] = bits(*v);
                    }
                }
                return;
            }
            for (t, dst) in panel.chunks_exact_mut(MR).enumerate() {
                let d = 2 * t;
                let lo = |r: usize| lhs.data[(i0 + r) * rs + d * cs];
                let hi = |r: usize| {
                    if d + 1 < depth {
                        lhs.data[(i0 + r) * rs + (d + 1) * cs]
                    } else {
                        0.0
                    }
                };
                for (r, o) in dst.iter_mut().take(rows).enumerate() {
                    *o = pair(lo(r), hi(r));
                }
            }
        });
    packed
}

/// Panels `[panel][k][mr]` of f32 values (packed weights, or a block of packed pixels) as
/// `[panel][pairs][mr]` bf16 pairs of neighbours along `k`, an odd last one paired with zero.
pub(super) fn pack_panels(panels: &[f32], k: usize, mr: usize) -> Vec<u32> {
    let pairs = k.div_ceil(2);
    let mut packed = vec![0u32; panels.len() / (k * mr).max(1) * pairs * mr];
    packed
        .par_chunks_mut(pairs * mr)
        .zip(panels.par_chunks(k * mr))
        .for_each(|(dst, src)| pair_rows(src, k, mr, dst));
    packed
}

/// Rows `[k][width]` of f32 values as `[ceil(k / 2)][width]` bf16 pairs of neighbouring rows.
pub(super) fn pair_rows(src: &[f32], k: usize, width: usize, dst: &mut [u32]) {
    for (t, out) in uninit(dst)[..k.div_ceil(2) * width]
        .chunks_exact_mut(width)
        .enumerate()
    {
        let lo = Half::Values(&src[2 * t * width..][..width], None);
        let hi = match src.get((2 * t + 1) * width..(2 * t + 2) * width) {
            Some(hi) if 2 * t + 1 < k => Half::Values(hi, None),
            _ => Half::Zero,
        };
        pair_run(lo, hi, out);
    }
}

/// Input channels `k0 .. k0 + kc` (the reduction rows of a 1x1, stride-1 convolution) of the
/// pixels `p0 .. p0 + len`, straight from the image `x` (`[c_in][pixels]`, `prologue` applied),
/// as one `[ceil(kc / 2)][nr]` panel of pairs per `nr` pixels, panels `panel` values apart in
/// `dst`, lanes past `len` zero: the pairs panels with no f32 panel first. A channel pair's run
/// is paired across all the panels before the next pair: each channel's pixels are read as one
/// stream (a panel at a time, the pairs of a panel each a row from a different page, left the
/// hardware's prefetchers nothing to follow). The values `ahead` of each channel's run are
/// asked for into L2 as it is read (the caller's next run to pair), and the run of the channel
/// [`CHANNELS_AHEAD`] further into L1.
#[allow(clippy::too_many_arguments)]
pub(super) fn pair_channels(
    x: &[f32],
    pixels: usize,
    (p0, len): (usize, usize),
    (k0, kc): (usize, usize),
    prologue: Option<super::pack::Prologue>,
    (nr, panel, ahead): (usize, usize, isize),
    dst: &mut [u32],
) {
    let half = |c: usize| {
        if c >= k0 + kc {
            return Half::Zero;
        }
        let row = &x[c * pixels + p0..][..len];
        kernel::prefetch::<{ kernel::INTO_L2 }>(row.as_ptr().wrapping_offset(ahead), 4 * len);
        if c + CHANNELS_AHEAD < k0 + kc {
            let near = row.as_ptr().wrapping_add(CHANNELS_AHEAD * pixels);
            kernel::prefetch::<{ kernel::INTO_L1 }>(near, 4 * len);
        }
        Half::channel(row, prologue, c)
    };
    let dst = uninit(dst);
    for t in 0..kc.div_ceil(2) {
        let c = k0 + 2 * t;
        let (lo, hi) = (half(c), half(c + 1));
        for (j, q0) in (0..len).step_by(nr).enumerate() {
            let cols = nr.min(len - q0);
            let row = &mut dst[j * panel + t * nr..][..nr];
            pair_run(lo.from(q0), hi.from(q0), &mut row[..cols]);
            row[cols..].fill(std::mem::MaybeUninit::new(0));
        }
    }
}

/// One half of a run of pairs: values, with a prologue's `max(0, scale * v + shift)` applied
/// first where one is given, or zeros.
#[derive(Clone, Copy)]
pub(super) enum Half<'a> {
    /// Values (as many as the run), and the prologue's scale and shift, if any.
    Values(&'a [f32], Option<(f32, f32)>),
    /// Zeros: the partner of an odd last channel or row.
    Zero,
}

/// `dst` as slots to write: only initialised values are ever written through it.
fn uninit(dst: &mut [u32]) -> &mut [std::mem::MaybeUninit<u32>] {
    // SAFETY: `[u32]` and `[MaybeUninit<u32>]` have one layout, and a `MaybeUninit` slot is
    // only written with an initialised value here.
    unsafe { &mut *(dst as *mut [u32] as *mut [std::mem::MaybeUninit<u32>]) }
}

impl<'a> Half<'a> {
    /// Input channel `c`'s values, with `prologue`'s scale and shift for that channel.
    pub(super) fn channel(
        values: &'a [f32],
        prologue: Option<super::pack::Prologue>,
        c: usize,
    ) -> Self {
        Half::Values(values, prologue.map(|p| (p.scale[c], p.shift[c])))
    }

    /// The values from the `i`-th on (zeros stay zeros): a run that starts further in.
    pub(super) fn from(self, i: usize) -> Self {
        match self {
            Half::Values(v, act) => Half::Values(&v[i..], act),
            Half::Zero => Half::Zero,
        }
    }

    /// The `i`-th value, the prologue applied.
    #[inline(always)]
    fn at(self, i: usize) -> f32 {
        match self {
            Half::Values(v, None) => v[i],
            Half::Values(v, Some((scale, shift))) => (scale * v[i] + shift).max(0.0),
            Half::Zero => 0.0,
        }
    }
}

/// `dst[i] = pair(lo[i], hi[i])` over all of `dst` (each half holding at least as many values),
/// rounded as [`bits`] rounds; 16 lanes at a time on AVX-512.
pub(super) fn pair_run(lo: Half, hi: Half, dst: &mut [std::mem::MaybeUninit<u32>]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F, just checked.
        unsafe { pair_run_avx512(lo, hi, dst) };
        return;
    }
    for (i, d) in dst.iter_mut().enumerate() {
        *d = std::mem::MaybeUninit::new(pair(lo.at(i), hi.at(i)));
    }
}

/// [`pair_run`] on AVX-512F: the rounding of [`super::bf16::round`] on 16 lanes, a masked tail.
///
/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pair_run_avx512(lo: Half, hi: Half, dst: &mut [std::mem::MaybeUninit<u32>]) {
    use std::arch::x86_64::*;
    let n = dst.len();
    for half in [lo, hi] {
        let (len, need) = match half {
            Half::Values(v, _) => (v.len(), n),
            Half::Zero => (0, 0),
        };
        assert!(len >= need, "a half of {len} values for {n} pairs");
    }
    // The top 16 bits of `v` rounded to nearest, ties to even (NaNs made quiet), in the low
    // 16 bits of each lane.
    let rounded = |v: __m512| {
        let b = _mm512_castps_si512(v);
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
        let r = _mm512_add_epi32(_mm512_add_epi32(b, _mm512_set1_epi32(0x7fff)), lsb);
        let quiet = _mm512_or_si512(b, _mm512_set1_epi32(0x0040_0000));
        let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
        _mm512_srli_epi32::<16>(_mm512_mask_mov_epi32(r, nan, quiet))
    };
    // SAFETY: every load and store is masked to the `n` values the asserts above bound.
    unsafe {
        let prologue = |x: __m512, act: Option<(f32, f32)>| match act {
            None => x,
            Some((scale, shift)) => _mm512_max_ps(
                _mm512_fmadd_ps(x, _mm512_set1_ps(scale), _mm512_set1_ps(shift)),
                _mm512_setzero_ps(),
            ),
        };
        let load = |half: Half, i: usize, mask: __mmask16| match half {
            Half::Values(v, act) => prologue(_mm512_maskz_loadu_ps(mask, v.as_ptr().add(i)), act),
            Half::Zero => _mm512_setzero_ps(),
        };
        let out = dst.as_mut_ptr() as *mut u32;
        let mut i = 0;
        while i < n {
            let mask: __mmask16 = if n - i >= 16 {
                0xffff
            } else {
                (1u16 << (n - i)) - 1
            };
            let pairs = _mm512_or_si512(
                rounded(load(lo, i, mask)),
                _mm512_slli_epi32::<16>(rounded(load(hi, i, mask))),
            );
            _mm512_mask_storeu_epi32(out.add(i) as *mut _, mask, pairs);
            i += 16;
        }
    }
}

/// Columns `c0 .. c0 + cols` of `rhs` over the pairs `t0 .. t0 + kc` of the reduction into
/// `dst` as `[kc][NR]`, columns past `cols` zero.
fn pack_rhs(
    rhs: &View,
    depth: usize,
    (t0, kc): (usize, usize),
    (c0, cols): (usize, usize),
    dst: &mut [u32],
) {
    for (t, row) in dst[..kc * NR].chunks_exact_mut(NR).enumerate() {
        let d = 2 * (t0 + t);
        let lo = &rhs.data[d * rhs.row_stride + c0 * rhs.col_stride..];
        let hi =
            (d + 1 < depth).then(|| &rhs.data[(d + 1) * rhs.row_stride + c0 * rhs.col_stride..]);
        if rhs.col_stride == 1 {
            // Rows contiguous along the columns (patches, gradients): one pass the compiler
            // vectorises.
            let lo = &lo[..cols];
            match hi {
                Some(hi) => {
                    for ((o, &a), &b) in row.iter_mut().zip(lo).zip(&hi[..cols]) {
                        *o = pair(a, b);
                    }
                }
                None => {
                    for (o, &a) in row.iter_mut().zip(lo) {
                        *o = bits(a);
                    }
                }
            }
        } else {
            for (j, o) in row.iter_mut().take(cols).enumerate() {
                let b = hi.map_or(0.0, |hi| hi[j * rhs.col_stride]);
                *o = pair(lo[j * rhs.col_stride], b);
            }
        }
        row[cols..].fill(0);
    }
}

/// `dst = lhs * rhs` (`dst += lhs * rhs` with `accumulate`) of bf16 values: `lhs` is `m x
/// depth`, `rhs` `depth x n`, `dst` row-major `m x n`, each operand value rounded to bf16 as it
/// is packed (exact for bf16 values, as [`super::bf16::rounded`] makes them).
/// Requires [`available`]; the bounds are [`super::patches::matmul`]'s to check (it calls this).
#[allow(clippy::too_many_arguments)]
pub(super) fn matmul(
    dst: &mut [f32],
    m: usize,
    n: usize,
    depth: usize,
    lhs: View,
    rhs: View,
    accumulate: bool,
) {
    assert!(available(), "the bf16 pairs GEMM needs AVX512_BF16");
    assert!(dst.len() == m * n);
    let pairs = depth.div_ceil(2);
    let a = pack_lhs(&lhs, m, depth);
    let col_panels = n.div_ceil(NR);
    let row_panels = m.div_ceil(MR);
    // Tasks of a few column panels by a group of row panels: at least four a thread where the
    // product has them (small maps have few columns: their rows split too).
    let want = 4 * rayon::current_num_threads();
    let col_tasks = col_panels.div_ceil(PANELS_PER_TASK);
    let groups = want.div_ceil(col_tasks).clamp(1, row_panels);
    let per_group = row_panels.div_ceil(groups);
    let groups = row_panels.div_ceil(per_group);
    let out = OutPtr(dst.as_mut_ptr());
    (0..col_tasks * groups).into_par_iter().for_each(|task| {
        let (ct, grp) = (task % col_tasks, task / col_tasks);
        let panels = ct * PANELS_PER_TASK..((ct + 1) * PANELS_PER_TASK).min(col_panels);
        let rows = grp * per_group..((grp + 1) * per_group).min(row_panels);
        let mut b = vec![0u32; PANELS_PER_TASK * KC * NR];
        let mut t0 = 0;
        while t0 < pairs {
            let kc = KC.min(pairs - t0);
            for (j, panel) in panels.clone().enumerate() {
                let c0 = panel * NR;
                pack_rhs(
                    &rhs,
                    depth,
                    (t0, kc),
                    (c0, NR.min(n - c0)),
                    &mut b[j * KC * NR..],
                );
            }
            let start = if t0 == 0 && !accumulate {
                Start::Bias(&[0.0; MR])
            } else {
                Start::Accumulate
            };
            for (j, panel) in panels.clone().enumerate() {
                let (c0, cols) = (panel * NR, NR.min(n - panel * NR));
                let bp = &b[j * KC * NR..][..kc * NR];
                for i in rows.clone() {
                    let at = |i: usize| (i * pairs + t0) * MR;
                    let ap = &a[at(i)..][..kc * MR];
                    let next = super::kernel::ahead(&a, (i + 1 < rows.end).then(|| at(i + 1)));
                    let r = MR.min(m - i * MR);
                    // SAFETY: the tile (i, panel) lies inside `dst` (`r` rows, `cols` columns
                    // from row i * MR, column c0; rows `n` apart); tasks own disjoint columns
                    // or rows of it; AVX512_BF16 is there (asserted above).
                    unsafe {
                        let c = out.get().add(i * MR * n + c0);
                        tile(
                            kc,
                            (ap, next),
                            bp,
                            (c, n),
                            (r, cols),
                            start,
                            Activation::Identity,
                        );
                    }
                }
            }
            t0 += kc;
        }
    });
}

/// One tile, `rows x cols` of at most `MR x NR` (the AVX-512 f32 kernel's tile), through a
/// local copy where it is partial: `C (+)= A^T B` over `kc` pairs, `act` applied to the
/// stored sums; the next call's weights `next` prefetched as it runs (null for none), as the
/// f32 kernel does.
///
/// # Safety
/// `c` valid for `rows` rows of `cols` floats, `ldc` apart; `a` and `b` hold `kc` rows of `MR`
/// and `NR` pairs; a bias holds `MR` values; AVX512_BF16 there ([`available`]).
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn tile(
    kc: usize,
    (a, next): (&[u32], *const u32),
    b: &[u32],
    (c, ldc): (*mut f32, usize),
    (rows, cols): (usize, usize),
    start: Start,
    act: Activation,
) {
    debug_assert!(a.len() >= kc * MR && b.len() >= kc * NR);
    // SAFETY: the caller's contract; partial tiles go through `local`.
    unsafe {
        if rows == MR && cols == NR {
            let b = b.as_ptr();
            kernel(
                kc,
                (a.as_ptr(), next),
                |t| b.add(t * NR),
                (c, ldc),
                start,
                act,
            );
            return;
        }
        let mut local = [0f32; MR * NR];
        if let Start::Accumulate = start {
            for r in 0..rows {
                std::ptr::copy_nonoverlapping(c.add(r * ldc), local.as_mut_ptr().add(r * NR), cols);
            }
        }
        let b = b.as_ptr();
        kernel(
            kc,
            (a.as_ptr(), next),
            |t| b.add(t * NR),
            (local.as_mut_ptr(), NR),
            start,
            act,
        );
        for r in 0..rows {
            std::ptr::copy_nonoverlapping(local.as_ptr().add(r * NR), c.add(r * ldc), cols);
        }
    }
}

/// The `MR x NR` tile `C (+)= A^T B` over `kc` pairs: `a` `[kc][MR]` pairs (one broadcast per
/// row), row `t` of `b` the `NR` pairs at `b_row(t)` (three loads: a packed panel's rows, or a
/// tap's run of channel-pair planes), 24 f32 accumulators started from the bias or from `C`,
/// `act` applied in registers on the way out.
///
/// # Safety
/// `a` holds `kc` rows and each `b_row(t)` (`t < kc`) `NR` pairs, `c` is valid for `MR` rows of
/// `NR` floats `ldc` apart, a bias holds `MR` values, and the CPU has AVX-512F and AVX512_BF16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn kernel(
    kc: usize,
    (a, next): (*const u32, *const u32),
    b_row: impl Fn(usize) -> *const u32,
    (c, ldc): (*mut f32, usize),
    start: Start,
    act: Activation,
) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract bounds every pointer; __m512i and __m512bh are the same
    // 64 bytes.
    unsafe {
        let as_bh = |v: __m512i| std::mem::transmute::<__m512i, __m512bh>(v);
        let mut acc = [[_mm512_setzero_ps(); 3]; MR];
        for (r, row) in acc.iter_mut().enumerate() {
            for (v, x) in row.iter_mut().enumerate() {
                *x = match start {
                    Start::Bias(bias) => _mm512_set1_ps(bias[r]),
                    Start::Accumulate => _mm512_loadu_ps(c.add(r * ldc + v * 16)),
                };
            }
        }
        let (mut a, mut next) = (a, next);
        for t in 0..kc {
            let b = b_row(t);
            if !next.is_null() {
                _mm_prefetch::<_MM_HINT_T0>(next as *const i8);
                next = next.wrapping_add(MR);
            }
            let bv: [__m512bh; 3] =
                std::array::from_fn(|v| as_bh(_mm512_loadu_si512(b.add(v * 16) as *const _)));
            for (r, row) in acc.iter_mut().enumerate() {
                let av = as_bh(_mm512_set1_epi32(*a.add(r) as i32));
                for (x, &bv) in row.iter_mut().zip(&bv) {
                    *x = _mm512_dpbf16_ps(*x, av, bv);
                }
            }
            a = a.add(MR);
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, x) in row.iter().enumerate() {
                _mm512_storeu_ps(c.add(r * ldc + v * 16), kernel::act512(act, *x));
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn kernel(
    _: usize,
    _: (*const u32, *const u32),
    _: impl Fn(usize) -> *const u32,
    _: (*mut f32, usize),
    _: Start,
    _: Activation,
) {
    unreachable!("the bf16 pairs kernel needs AVX512_BF16")
}

#[cfg(test)]
mod tests;
