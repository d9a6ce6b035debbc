//! Packing: weights once, at load time (at each call in training), into the panels the
//! micro-kernel broadcasts from; input pixels per block of the reduction, straight from the
//! image into the panels it loads (im2col and packing in one pass, never materialising the
//! whole im2col matrix).

use rayon::prelude::*;

/// The shape of one convolution over one image. The reduction index is
/// `k = (ci * kh + ky) * kw + kx`, PyTorch's weight layout `[c_out][c_in][kh][kw]` flattened.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geometry {
    /// Input channels.
    pub c_in: usize,
    /// Input height and width.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding on every side.
    pub pad: usize,
}

impl Geometry {
    /// Output height.
    pub fn oh(&self) -> usize {
        (self.h + 2 * self.pad - self.kh) / self.stride + 1
    }

    /// Output width.
    pub fn ow(&self) -> usize {
        (self.w + 2 * self.pad - self.kw) / self.stride + 1
    }

    /// Length of the reduction.
    pub fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// Whether the kernel fits the padded input (the output is at least one pixel).
    pub fn fits(&self) -> bool {
        self.h + 2 * self.pad >= self.kh && self.w + 2 * self.pad >= self.kw
    }

    /// A 1x1, stride-1, unpadded convolution: each output pixel reads its own input pixel, so
    /// the image is its own patch matrix.
    pub fn is_pointwise(&self) -> bool {
        (self.kh, self.kw, self.stride, self.pad) == (1, 1, 1, 0)
    }

    /// A pointwise convolution reads each pixel once in order: the image is one long row,
    /// which packs with one copy per panel row.
    pub fn flattened(self) -> Self {
        if self.is_pointwise() {
            Geometry {
                h: 1,
                w: self.h * self.w,
                ..self
            }
        } else {
            self
        }
    }
}

/// Weights `[c_out][k]` into panels of `mr` output channels: `[panel][k][mr]`, the channels
/// past `c_out` zero.
pub fn pack_weights(weight: &[f32], c_out: usize, k: usize, mr: usize) -> Vec<f32> {
    let panels = c_out.div_ceil(mr);
    let mut packed = crate::cpu::zeros(panels * k * mr);
    // Over threads by panel: training packs each step's weights at every call.
    packed
        .par_chunks_exact_mut(k * mr)
        .enumerate()
        .for_each(|(p, panel)| {
            for r in 0..mr.min(c_out - p * mr) {
                let row = &weight[(p * mr + r) * k..][..k];
                for (kk, &v) in row.iter().enumerate() {
                    panel[kk * mr + r] = v;
                }
            }
        });
    packed
}

/// Per-channel `max(0, scale * x + shift)` applied to the input as it is packed: a BatchNorm
/// and ReLU in front of the convolution (DenseNet's order) at no extra pass. Padding stays
/// zero, as it does in PyTorch, where the padding is added after the activation.
#[derive(Clone, Copy)]
pub struct Prologue<'a> {
    /// Per input channel scale.
    pub scale: &'a [f32],
    /// Per input channel shift.
    pub shift: &'a [f32],
}

/// A stretch of a panel's pixels that lie in one output row.
#[derive(Clone, Copy, Default)]
struct Run {
    /// First lane in the panel.
    lane: usize,
    /// Output row and first output column.
    oy: usize,
    ox: usize,
    /// Number of pixels.
    len: usize,
}

/// The runs of one panel: `(runs, count)`.
fn panel_runs(g: &Geometry, p0: usize, np: usize) -> ([Run; 64], usize) {
    let ow = g.ow();
    let mut runs = [Run::default(); 64];
    let mut n_runs = 0;
    let mut lane = 0;
    while lane < np {
        let p = p0 + lane;
        let (oy, ox) = (p / ow, p % ow);
        let len = (ow - ox).min(np - lane);
        runs[n_runs] = Run { lane, oy, ox, len };
        n_runs += 1;
        lane += len;
    }
    (runs, n_runs)
}

/// The offset from an input value that a block of the reduction `k0 .. k0 + kc` of `g` reads,
/// for pixel blocks of `block` output pixels and channel planes `plane` values apart, to the
/// value the next block packed reads in its place: the same pixels' next block of the
/// reduction (its first channel about `kc / (kh kw)` planes on), or after the last, the next
/// pixel block's first. Packing asks for it while it reads this one, so that each block finds
/// its input in the cache: after a whole sweep of the reduction, the next pixel block's
/// input would have left it again (measured on stride-2 layers, BENCHMARKS.md).
pub(super) fn next_block_ahead(
    g: &Geometry,
    (k0, kc): (usize, usize),
    plane: usize,
    block: usize,
) -> isize {
    let taps = g.kh * g.kw;
    match k0 + kc < g.k() {
        true => ((kc / taps).max(1) * plane) as isize,
        false => (block * g.stride * g.stride) as isize - (k0 / taps * plane) as isize,
    }
}

/// Packs output pixels `p0 .. p0 + np` (row-major over the output) for reduction indices
/// `k0 .. k0 + kc` into `dst` as `[kc][nr]`, lanes past `np` zero. `x` is one image,
/// `[c_in][h][w]` with its channel planes `plane_len` values apart (`h * w` for a whole image);
/// the input `ahead` values on from what it reads is asked for ([`next_block_ahead`]).
/// Convolutions packed for AVX-512 (checked when they were made) pack with it at strides 1
/// and 2.
#[allow(clippy::too_many_arguments)]
pub fn pack_pixels(
    (x, plane_len): (&[f32], usize),
    g: &Geometry,
    p0: usize,
    np: usize,
    k0: usize,
    kc: usize,
    nr: usize,
    ahead: isize,
    isa: super::Isa,
    prologue: Option<Prologue>,
    dst: &mut [f32],
) {
    debug_assert!(np <= nr && np > 0 && dst.len() >= kc * nr);
    assert!(nr <= 64 && plane_len >= g.h * g.w && (k0 + kc) <= g.k());
    assert!(x.len() >= (g.c_in - 1) * plane_len + g.h * g.w);
    let (runs, n_runs) = panel_runs(g, p0, np);
    #[cfg(target_arch = "x86_64")]
    if isa == super::Isa::Avx512 && nr.is_multiple_of(16) && (g.stride == 1 || g.stride == 2) {
        // SAFETY: the CPU has AVX-512F (a `PackedConv` for it is only made when it does);
        // `x` holds the whole image and `dst` kc rows of nr (asserted above); the loads touch
        // only elements of `x` (masked to the image's, or whole where `x` holds them all).
        unsafe {
            pack_avx512(
                (x, plane_len),
                g,
                &runs[..n_runs],
                np,
                k0,
                kc,
                nr,
                ahead,
                prologue,
                dst,
            )
        };
        return;
    }
    let runs = &runs[..n_runs];
    let (s, pad, khw) = (g.stride as isize, g.pad as isize, g.kh * g.kw);
    let (h, w) = (g.h as isize, g.w as isize);
    for (kk, row) in dst[..kc * nr].chunks_exact_mut(nr).enumerate() {
        let k = k0 + kk;
        let ci = k / khw;
        let (ky, kx) = ((k % khw / g.kw) as isize, (k % g.kw) as isize);
        let plane = &x[ci * plane_len..][..g.h * g.w];
        let act = prologue.map(|p| (p.scale[ci], p.shift[ci]));
        row[np..].fill(0.0);
        for run in runs {
            let out = &mut row[run.lane..run.lane + run.len];
            let iy = run.oy as isize * s + ky - pad;
            if iy < 0 || iy >= h {
                out.fill(0.0);
                continue;
            }
            let src = &plane[iy as usize * g.w..][..g.w];
            // Input column of lane t: (ox + t) * s + kx - pad; keep those in [0, w).
            let first = run.ox as isize * s + kx - pad;
            let t_lo = if first < 0 {
                ((-first + s - 1) / s) as usize
            } else {
                0
            };
            let t_hi = if first > w - 1 {
                0
            } else {
                (((w - 1 - first) / s + 1) as usize).min(run.len)
            };
            let t_lo = t_lo.min(t_hi);
            out[..t_lo].fill(0.0);
            out[t_hi..].fill(0.0);
            if t_lo == t_hi {
                // Every lane in the padding (a kernel reaching two or more columns past the
                // edge): no input column to start from.
                continue;
            }
            let start = (first + t_lo as isize * s) as usize;
            let mid = &mut out[t_lo..t_hi];
            if g.stride == 1 {
                mid.copy_from_slice(&src[start..start + mid.len()]);
            } else {
                for (t, v) in mid.iter_mut().enumerate() {
                    *v = src[start + t * g.stride];
                }
            }
            if let Some((scale, shift)) = act {
                for v in mid.iter_mut() {
                    *v = (*v * scale + shift).max(0.0);
                }
            }
        }
    }
}

/// Lanes `lo .. hi` of a 16-lane mask (clamped to `0 ..= 16`).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) fn lanes(lo: isize, hi: isize) -> u16 {
    let (lo, hi) = (lo.clamp(0, 16) as u32, hi.clamp(0, 16) as u32);
    if hi <= lo {
        0
    } else {
        ((((1u32 << hi) - 1) >> lo) << lo) as u16
    }
}

/// [`pack_pixels`] for strides 1 and 2 with AVX-512 masked loads: out-of-image (padding)
/// lanes are masked off, so they load as zero and never touch memory outside `x`. A run
/// wholly inside the image loads its last vector whole too where `x` goes on past it (the
/// lanes past the run are never stored): that spares the tail its mask and the branch
/// between the two loads, which cost more than the values (measured, BENCHMARKS.md).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn pack_avx512(
    (x, plane_len): (&[f32], usize),
    g: &Geometry,
    runs: &[Run],
    np: usize,
    k0: usize,
    kc: usize,
    nr: usize,
    ahead: isize,
    prologue: Option<Prologue>,
    dst: &mut [f32],
) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract (see `pack_pixels`).
    unsafe {
        let (s, pad) = (g.stride as isize, g.pad as isize);
        let (h, w) = (g.h as isize, g.w as isize);
        let khw = g.kh * g.kw;
        // Whole loads may read up to here.
        let end = x.as_ptr().add(x.len());
        // Even lanes of two vectors: stride 2.
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let zero = _mm512_setzero_ps();
        for kk in 0..kc {
            let k = k0 + kk;
            let ci = k / khw;
            let (ky, kx) = ((k % khw / g.kw) as isize, (k % g.kw) as isize);
            let row = dst.as_mut_ptr().add(kk * nr);
            // Lanes past the panel's pixels are zero.
            let mut lane = np;
            while lane < nr {
                let n = (nr - lane).min(16);
                _mm512_mask_storeu_ps(row.add(lane), lanes(0, n as isize), zero);
                lane += n;
            }
            let plane = x.as_ptr().add(ci * plane_len);
            let act = prologue.map(|p| (_mm512_set1_ps(p.scale[ci]), _mm512_set1_ps(p.shift[ci])));
            for run in runs {
                let iy = run.oy as isize * s + ky - pad;
                let out = row.add(run.lane);
                let first = run.ox as isize * s + kx - pad;
                if s == 1 && iy >= 0 && iy < h && first >= 0 && first + run.len as isize <= w {
                    // Wholly inside the image at stride 1 (every 1x1 layer, and 3x3 away
                    // from the borders): a straight copy, the run's tail stored masked.
                    let src = plane.offset(iy * w + first);
                    if kx == 0 {
                        // Every line of the same run of the next block: a 1x1 layer's rows
                        // lie a plane apart, too many streams for the hardware's prefetcher.
                        let mut at = 0;
                        while at < run.len as isize {
                            _mm_prefetch::<_MM_HINT_T0>(
                                src.wrapping_offset(ahead + at) as *const i8
                            );
                            at += 16;
                        }
                    }
                    let act = |v| match act {
                        Some((scale, shift)) => {
                            _mm512_max_ps(_mm512_fmadd_ps(v, scale, shift), zero)
                        }
                        None => v,
                    };
                    let mut c = 0;
                    while c + 16 <= run.len {
                        _mm512_storeu_ps(out.add(c), act(_mm512_loadu_ps(src.add(c))));
                        c += 16;
                    }
                    if c < run.len {
                        let m = lanes(0, (run.len - c) as isize);
                        let v = if src.wrapping_add(c + 16) <= end {
                            _mm512_loadu_ps(src.add(c))
                        } else {
                            _mm512_maskz_loadu_ps(m, src.add(c))
                        };
                        _mm512_mask_storeu_ps(out.add(c), m, act(v));
                    }
                    continue;
                }
                let last = first + 2 * (run.len as isize - 1);
                if s == 2 && iy >= 0 && iy < h && first >= 0 && last < w {
                    // Wholly inside the image at stride 2: the even elements of 32, loaded
                    // whole where all 32 lie in the row or in `x` after it.
                    let src = plane.offset(iy * w + first);
                    if kx == 0 {
                        _mm_prefetch::<_MM_HINT_T0>(src.wrapping_offset(ahead) as *const i8);
                        _mm_prefetch::<_MM_HINT_T0>(src.wrapping_offset(ahead + 16) as *const i8);
                    }
                    let span = last - first + 1;
                    let mut c = 0;
                    while c < run.len {
                        let n = (run.len - c).min(16) as isize;
                        let at = 2 * c as isize;
                        let (lo, hi) = if at + 32 <= span || src.wrapping_offset(at + 32) <= end {
                            (
                                _mm512_loadu_ps(src.offset(at)),
                                _mm512_loadu_ps(src.offset(at + 16)),
                            )
                        } else {
                            (
                                _mm512_maskz_loadu_ps(lanes(0, span - at), src.offset(at)),
                                _mm512_maskz_loadu_ps(
                                    lanes(0, span - at - 16),
                                    src.wrapping_offset(at + 16),
                                ),
                            )
                        };
                        let mut v = _mm512_permutex2var_ps(lo, even, hi);
                        if let Some((scale, shift)) = act {
                            v = _mm512_max_ps(_mm512_fmadd_ps(v, scale, shift), zero);
                        }
                        _mm512_mask_storeu_ps(out.add(c), lanes(0, n), v);
                        c += 16;
                    }
                    continue;
                }
                let mut c = 0;
                while c < run.len {
                    let n = (run.len - c).min(16) as isize;
                    let store = lanes(0, n);
                    if iy < 0 || iy >= h {
                        _mm512_mask_storeu_ps(out.add(c), store, zero);
                        c += 16;
                        continue;
                    }
                    // Input column of lane j: col0 + j * s.
                    let col0 = (run.ox + c) as isize * s + kx - pad;
                    let src = plane.offset(iy * w);
                    if kx == 0 {
                        // The same input row of this thread's next block of pixels, about
                        // `block * s * s` values on: the first touch of the input is what
                        // stalls the packing.
                        let next = src.wrapping_offset(col0 + ahead);
                        _mm_prefetch::<_MM_HINT_T0>(next as *const i8);
                        if s == 2 {
                            _mm_prefetch::<_MM_HINT_T0>(next.wrapping_add(16) as *const i8);
                        }
                    }
                    let v = if s == 1 {
                        let m = lanes(-col0, w - col0) & store;
                        _mm512_maskz_loadu_ps(m, src.wrapping_offset(col0))
                    } else {
                        let m_lo = lanes(-col0, w - col0);
                        let m_hi = lanes(-col0 - 16, w - col0 - 16);
                        let lo = _mm512_maskz_loadu_ps(m_lo, src.wrapping_offset(col0));
                        let hi = _mm512_maskz_loadu_ps(m_hi, src.wrapping_offset(col0 + 16));
                        _mm512_permutex2var_ps(lo, even, hi)
                    };
                    let v = match act {
                        // Padding lanes stay zero: the activation applies to the image only.
                        Some((scale, shift)) => {
                            let valid = if s == 1 {
                                lanes(-col0, w - col0)
                            } else {
                                lanes((-col0 + 1).div_euclid(2), (w - col0 + 1).div_euclid(2))
                            };
                            _mm512_maskz_max_ps(valid, _mm512_fmadd_ps(v, scale, shift), zero)
                        }
                        None => v,
                    };
                    _mm512_mask_storeu_ps(out.add(c), store, v);
                    c += 16;
                }
            }
        }
    }
}
