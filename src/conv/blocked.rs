//! The direct convolution on channel-blocked images, `[c / 16][h + 2 pad][w + 2 pad][16]`
//! (NCHW16c, the layout ONNX Runtime's and oneDNN's CPU kernels keep between layers): a
//! pixel's 16 channels of a block fill one cache line, so a tile's window is a few contiguous
//! runs rather than `c_in * kh` rows a plane apart, and its outputs are whole vectors, stored
//! as they are. The tile and its arithmetic are the broadcast path's (`broadcast::products`:
//! 12 pixels x 32 channels, the same products summed in the same order from the bias), so the
//! two differ in the memory layout alone: its output is the broadcast path's, bit for bit. The
//! input carries its zero padding, so no window needs a copy.
//!
//! The models keep NCHW between layers; this path is reached through
//! [`PackedConv::forward_blocked`] and [`to_blocked`] / [`from_blocked`], to measure one
//! layer in this layout (`examples/conv_layer --layout blocked`).

use rayon::prelude::*;

use super::broadcast::{CH, Split, row_tiles};
use super::*;

/// Channels of a block: one AVX-512 vector.
pub const BLOCK: usize = 16;

/// `x` (`[c][h][w]`) channel-blocked with a zero border of `pad` pixels:
/// `[c / 16][h + 2 pad][w + 2 pad][16]`, the channels past `c` in the last block zero.
pub fn to_blocked(x: &[f32], c: usize, (h, w): (usize, usize), pad: usize) -> Result<Vec<f32>> {
    check_len("an image to block", x.len(), c * h * w)?;
    let mut out = Vec::new();
    block_into(x, c, (h, w), pad, Isa::detect(), &mut out);
    Ok(out)
}

/// [`to_blocked`] into `out` (resized, every value written): rows of a block in parallel,
/// with `isa` AVX-512 16 pixels of 16 channels at a time transposed in registers.
pub(super) fn block_into(
    x: &[f32],
    c: usize,
    (h, w): (usize, usize),
    pad: usize,
    isa: Isa,
    out: &mut Vec<f32>,
) {
    assert!(x.len() >= c * h * w);
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    out.resize(c.div_ceil(BLOCK) * hp * wp * BLOCK, 0.0);
    let row_len = wp * BLOCK;
    out.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(r, row)| {
            let (cb, y) = (r / hp, r % hp);
            if y < pad || y >= h + pad {
                row.fill(0.0);
                return;
            }
            row[..pad * BLOCK].fill(0.0);
            row[(w + pad) * BLOCK..].fill(0.0);
            let channels = BLOCK.min(c - cb * BLOCK);
            let src = &x[(cb * BLOCK * h + y - pad) * w..];
            let dst = &mut row[pad * BLOCK..][..w * BLOCK];
            #[cfg(target_arch = "x86_64")]
            if isa == Isa::Avx512 && isa.supported() {
                // SAFETY: AVX-512F is present; the reads stay in `channels` rows of `w` values
                // a plane apart, the writes in `dst`.
                unsafe { block_row_avx512(src, h * w, channels, dst) };
                return;
            }
            for (p, px) in dst.chunks_exact_mut(BLOCK).enumerate() {
                for (ci, v) in px.iter_mut().enumerate() {
                    *v = if ci < channels {
                        src[ci * h * w + p]
                    } else {
                        0.0
                    };
                }
            }
        });
}

/// One row of a block: `channels` input rows (`plane` apart, from `src`) into `dst`'s
/// pixels of 16 channels, the lanes past `channels` zero.
///
/// # Safety
/// AVX-512F; `src` must hold `channels` rows of `dst.len() / 16` values, `plane` apart.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn block_row_avx512(src: &[f32], plane: usize, channels: usize, dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let w = dst.len() / BLOCK;
    let mut x0 = 0;
    while x0 < w {
        let n = BLOCK.min(w - x0);
        let m = super::pack::lanes(0, n as isize);
        // SAFETY: the masked loads read `n` values of each of the `channels` rows.
        let mut v: [__m512; 16] = std::array::from_fn(|ci| unsafe {
            if ci < channels {
                _mm512_maskz_loadu_ps(m, src.as_ptr().add(ci * plane + x0))
            } else {
                _mm512_setzero_ps()
            }
        });
        super::broadcast::transpose16(&mut v);
        for (p, px) in v.iter().take(n).enumerate() {
            // SAFETY: pixel x0 + p lies in `dst`.
            unsafe { _mm512_storeu_ps(dst.as_mut_ptr().add((x0 + p) * BLOCK), *px) };
        }
        x0 += n;
    }
}

/// The `[c][h][w]` image of a channel-blocked one with a border of `pad` pixels (see
/// [`to_blocked`]).
pub fn from_blocked(xb: &[f32], c: usize, (h, w): (usize, usize), pad: usize) -> Result<Vec<f32>> {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    check_len(
        "a blocked image",
        xb.len(),
        c.div_ceil(BLOCK) * hp * wp * BLOCK,
    )?;
    let mut out = vec![0.0; c * h * w];
    for (ci, plane) in out.chunks_exact_mut(h * w.max(1)).enumerate().take(c) {
        let block = &xb[ci / BLOCK * hp * wp * BLOCK..][..hp * wp * BLOCK];
        for (y, row) in plane.chunks_exact_mut(w).enumerate() {
            for (xx, v) in row.iter_mut().enumerate() {
                *v = block[((y + pad) * wp + xx + pad) * BLOCK + ci % BLOCK];
            }
        }
    }
    Ok(out)
}

fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(Error::InvalidInput(format!(
            "{what}: expected {want} values, got {got}"
        )))
    }
}

impl PackedConv {
    /// Whether [`Self::forward_blocked`] runs this layer on an `h x w` image: AVX-512, input
    /// channels in whole blocks of 16 and output channels in whole tiles of 32, stride 1 or 2,
    /// the direct weights kept, and output rows of at least 16 pixels (a pointwise layer's:
    /// all its pixels).
    pub fn takes_blocked(&self, h: usize, w: usize) -> bool {
        let Ok(g) = self.geometry(h, w) else {
            return false;
        };
        cfg!(target_arch = "x86_64")
            && self.isa == Isa::Avx512
            && !self.weights.is_empty()
            && self.c_in.is_multiple_of(BLOCK)
            && self.c_out.is_multiple_of(CH)
            && (g.stride == 1 || g.stride == 2)
            && g.flattened().ow() >= 16
    }

    /// Convolves one channel-blocked image `xb` (`[c_in / 16][h + 2 pad][w + 2 pad][16]`, its
    /// border zero: [`to_blocked`] with this layer's padding) into `out`, channel-blocked
    /// without a border (`[c_out / 16][oh][ow][16]`), with the bias and activation.
    pub fn forward_blocked(&self, xb: &[f32], h: usize, w: usize, out: &mut [f32]) -> Result<()> {
        if !self.takes_blocked(h, w) {
            return Err(Error::InvalidInput(format!(
                "the blocked path does not run {self:?} on {h}x{w}: it needs AVX-512, input \
                 channels in blocks of {BLOCK}, output channels in blocks of {CH}, stride 1 or \
                 2 and output rows of 16 pixels or more"
            )));
        }
        let g = self.geometry(h, w)?;
        let (hp, wp) = (h + 2 * g.pad, w + 2 * g.pad);
        check_len("a blocked input", xb.len(), self.c_in * hp * wp)?;
        check_len("a blocked output", out.len(), self.c_out * g.oh() * g.ow())?;
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the lengths are checked above and the CPU has AVX-512F (`takes_blocked`).
        unsafe {
            self.compute_blocked(xb, &g, out.as_mut_ptr())
        };
        Ok(())
    }

    /// [`Self::forward_blocked`] on checked buffers, timed as a call of its own path.
    ///
    /// # Safety
    /// `xb` must hold the padded blocked input of `g` and `out` the blocked output; the CPU
    /// must have AVX-512F.
    #[cfg(target_arch = "x86_64")]
    unsafe fn compute_blocked(&self, xb: &[f32], g: &Geometry, out: *mut f32) {
        let layer = || profile::LayerTime {
            c_in: self.c_in,
            c_out: self.c_out,
            kernel: self.kernel,
            stride: self.stride,
            input: [g.h, g.w],
            path: profile::Path::Blocked,
            calls: 0,
            seconds: 0.0,
            flop: 2.0 * (self.c_out * g.k() * g.oh() * g.ow()) as f64,
        };
        let weights = self.channel_major_weights();
        // A pointwise layer's pixels are one long row, as in the broadcast path.
        let g = &g.flattened();
        let (oh, ow) = (g.oh(), g.ow());
        let offsets = offsets(g);
        let blocks = self.c_out / CH;
        let split = Split::new(oh, blocks);
        let out_ptr = OutPtr(out);
        profile::timed(layer, || {
            (0..split.tasks()).into_par_iter().for_each(|task| {
                let (rows, (b0, b1)) = split.task(task);
                for oy in rows {
                    for (ox0, npx) in row_tiles(ow) {
                        let src = xb[window_start(g, oy, ox0)..].as_ptr();
                        for b in b0..b1 {
                            let w = &weights[b * offsets.len() * CH..][..offsets.len() * CH];
                            let bias = &self.bias[b * CH..][..CH];
                            // SAFETY: the window lies in `xb` (its border holds the padding) and
                            // the tile's two output blocks in `out`, which this task owns.
                            unsafe {
                                let out = out_ptr.get().add(((2 * b * oh + oy) * ow + ox0) * BLOCK);
                                let tile = (out, oh * ow * BLOCK, self.activation);
                                match (g.stride, npx) {
                                    (1, 4) => {
                                        tile_blocked::<BLOCK, 4>(src, &offsets, w, bias, tile)
                                    }
                                    (1, 8) => {
                                        tile_blocked::<BLOCK, 8>(src, &offsets, w, bias, tile)
                                    }
                                    (1, _) => {
                                        tile_blocked::<BLOCK, 12>(src, &offsets, w, bias, tile)
                                    }
                                    (_, 4) => tile_blocked::<{ 2 * BLOCK }, 4>(
                                        src, &offsets, w, bias, tile,
                                    ),
                                    (_, 8) => tile_blocked::<{ 2 * BLOCK }, 8>(
                                        src, &offsets, w, bias, tile,
                                    ),
                                    _ => tile_blocked::<{ 2 * BLOCK }, 12>(
                                        src, &offsets, w, bias, tile,
                                    ),
                                }
                            }
                        }
                    }
                }
            })
        });
    }
}

/// Step `(c, ky, kx)`'s offset, for each step of `g`'s reduction in the packed path's order,
/// from a window's first value in `g`'s padded blocked input.
pub(super) fn offsets(g: &Geometry) -> Vec<usize> {
    let wp = g.w + 2 * g.pad;
    let plane = (g.h + 2 * g.pad) * wp * BLOCK;
    (0..g.k())
        .map(|kk| {
            let (c, r) = (kk / (g.kh * g.kw), kk % (g.kh * g.kw));
            c / BLOCK * plane + (r / g.kw * wp + r % g.kw) * BLOCK + c % BLOCK
        })
        .collect()
}

/// Where the window of the tile at output `(oy, ox0)` starts in `g`'s padded blocked input.
pub(super) fn window_start(g: &Geometry, oy: usize, ox0: usize) -> usize {
    (oy * g.stride * (g.w + 2 * g.pad) + ox0 * g.stride) * BLOCK
}

/// One tile of `NPX` pixels x two blocks of 16 channels: the broadcast path's sums, each
/// pixel's vector of a block stored where it lies (`out`, the second block `plane` after the
/// first), after `act`.
///
/// # Safety
/// The window (`S` floats a pixel) and both output blocks must be in bounds; AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_blocked<const S: usize, const NPX: usize>(
    x: *const f32,
    offsets: &[usize],
    weights: &[f32],
    bias: &[f32],
    (out, plane, act): (*mut f32, usize, Activation),
) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract bounds every pointer.
    unsafe {
        let acc = super::broadcast::products::<S, NPX>(x, offsets, weights, bias);
        for (half, vectors) in acc.iter().enumerate() {
            for (p, v) in vectors.iter().enumerate() {
                _mm512_storeu_ps(out.add(half * plane + p * BLOCK), kernel::act512(act, *v));
            }
        }
    }
}
