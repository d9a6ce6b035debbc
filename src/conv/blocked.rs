//! The direct convolution on channel-blocked images, `[c / 16][h + 2 pad][w + 2 pad][16]`
//! (NCHW16c, the layout ONNX Runtime's and oneDNN's CPU kernels keep between layers): a
//! pixel's 16 channels of a block fill one cache line, so a tile's window is a few contiguous
//! runs rather than `c_in * kh` rows a plane apart, and its outputs are whole vectors, stored
//! as they are. The tile and its arithmetic are the broadcast path's (`tiles::products`:
//! 12 pixels x 32 channels, the same products summed in the same order from the bias), so the
//! two differ in the memory layout alone: its output is the broadcast path's, bit for bit. The
//! input carries its zero padding, so no window needs a copy.
//!
//! The models keep NCHW planes between layers; [`PackedConv::forward_layouts`] runs a layer
//! from and into either layout, for layers that hand each other blocked images, and to time a
//! layer in this layout (`examples/conv_layer --layout blocked`). Stride-2 layers with many
//! output channels read their input blocked, converted once per call (`broadcast`).

use rayon::prelude::*;

use super::broadcast::MIN_BROADCAST_WIDTH;
use super::tiles::{CH, Rows};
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
        super::tiles::transpose16(&mut v);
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

/// How an image lies in memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// NCHW planes, `[c][h][w]`: what the models keep between layers.
    Planes,
    /// Channel-blocked, `[c / 16][h + 2 pad][w + 2 pad][16]`, with a zero border of `pad`
    /// pixels (a convolution reading it: its own padding).
    Blocked {
        /// The border's width in pixels.
        pad: usize,
    },
}

impl Layout {
    /// Values of a `c x h x w` image in this layout.
    pub fn len(self, c: usize, (h, w): (usize, usize)) -> usize {
        match self {
            Layout::Planes => c * h * w,
            Layout::Blocked { pad } => c.div_ceil(BLOCK) * (h + 2 * pad) * (w + 2 * pad) * BLOCK,
        }
    }
}

impl PackedConv {
    /// Whether [`Self::forward_layouts`] runs this layer on an `h x w` image from layout `from`
    /// to layout `into`: planes to planes always (any path); otherwise on the broadcast path's
    /// tile (AVX-512, whole blocks of 32 output channels, stride 1 or 2, output rows of 16
    /// pixels and more, a bordered output's own rows too) with a blocked input's channels in
    /// whole blocks of 16 and its border the layer's padding.
    pub fn takes_layouts(&self, h: usize, w: usize, from: Layout, into: Layout) -> bool {
        let Ok(g) = self.geometry(h, w) else {
            return false;
        };
        // A bordered output's rows are apart: a pointwise layer's tiles cannot run across them.
        if matches!(into, Layout::Blocked { pad } if pad > 0) && g.ow() < MIN_BROADCAST_WIDTH {
            return false;
        }
        match (from, into) {
            (Layout::Planes, Layout::Planes) => true,
            (Layout::Planes, Layout::Blocked { .. }) => self.tile_applies(&g),
            (Layout::Blocked { pad }, _) => {
                self.tile_applies(&g) && pad == g.pad && self.c_in.is_multiple_of(BLOCK)
            }
        }
    }

    /// Convolves one image `x` in layout `from` into `out` in layout `into` (a blocked
    /// output's border written as zeros), with the bias and activation: for chains of layers
    /// that hand each other blocked images, and to time a layer in that layout. The same
    /// outputs, bit for bit, as [`Self::forward_image`] on the same image.
    pub fn forward_layouts(
        &self,
        (x, from): (&[f32], Layout),
        h: usize,
        w: usize,
        (out, into): (&mut [f32], Layout),
    ) -> Result<()> {
        if !self.takes_layouts(h, w, from, into) {
            return Err(Error::InvalidInput(format!(
                "{}->{} k{}x{} s{} from {from:?} into {into:?} on {h}x{w}: a blocked image \
                 needs AVX-512, output channels in blocks of {CH}, input channels in blocks \
                 of {BLOCK}, stride 1 or 2, output rows of 16 pixels or more, and a blocked \
                 input's border as wide as the layer's padding",
                self.c_in, self.c_out, self.kernel[0], self.kernel[1], self.stride
            )));
        }
        let g = self.geometry(h, w)?;
        check_len("the input", x.len(), from.len(self.c_in, (h, w)))?;
        check_len(
            "the output",
            out.len(),
            into.len(self.c_out, (g.oh(), g.ow())),
        )?;
        if (from, into) == (Layout::Planes, Layout::Planes) {
            return self.forward_image(x, h, w, out);
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the lengths are checked above; `takes_layouts` checked the tile's conditions
        // (AVX-512F among them) and a blocked input's border.
        unsafe {
            self.compute_blocked((x, from), &g, (out.as_mut_ptr(), into))
        };
        Ok(())
    }

    /// [`Self::forward_layouts`] on checked buffers, timed as a call of the blocked path.
    ///
    /// # Safety
    /// As for [`Self::compute_layouts`].
    #[cfg(target_arch = "x86_64")]
    unsafe fn compute_blocked(&self, x: (&[f32], Layout), g: &Geometry, out: (*mut f32, Layout)) {
        let layer = || self.layer_time(g, profile::Path::Blocked);
        // SAFETY: the caller's contract, forwarded.
        profile::timed(layer, || unsafe { self.compute_layouts(x, g, out) });
    }
}

/// Writes zeros over the border of `pad` pixels of a blocked `c x oh x ow` image at `out`,
/// which holds the rows `rows` of the image with its border.
///
/// # Safety
/// `out` must be valid for writes of those rows, their border included.
pub(super) unsafe fn zero_border(
    out: *mut f32,
    c: usize,
    (oh, ow): (usize, usize),
    pad: usize,
    rows: Rows,
) {
    if pad == 0 {
        return;
    }
    let wp = ow + 2 * pad;
    let row = wp * BLOCK;
    for b in 0..c.div_ceil(BLOCK) {
        for (i, y) in (rows.first..rows.first + rows.count).enumerate() {
            // SAFETY: row y of block b lies in the buffer (the caller's contract).
            let at = (b * rows.count + i) * row;
            let r = unsafe { std::slice::from_raw_parts_mut(out.add(at), row) };
            if y < pad || y >= oh + pad {
                r.fill(0.0);
            } else {
                r[..pad * BLOCK].fill(0.0);
                r[(ow + pad) * BLOCK..].fill(0.0);
            }
        }
    }
}

/// Step `(c, ky, kx)`'s offset, for each step of `g`'s reduction in the packed path's order,
/// from a window's first value in `g`'s padded blocked input, of which the buffer holds
/// `rows` rows (its border's included).
pub(super) fn offsets(g: &Geometry, rows: usize) -> Vec<usize> {
    let wp = g.w + 2 * g.pad;
    let plane = rows * wp * BLOCK;
    (0..g.k())
        .map(|kk| {
            let (c, r) = (kk / (g.kh * g.kw), kk % (g.kh * g.kw));
            c / BLOCK * plane + (r / g.kw * wp + r % g.kw) * BLOCK + c % BLOCK
        })
        .collect()
}

/// Where the window of the tile at output `(oy, ox0)` starts in `g`'s padded blocked input,
/// held from its row `first` (its border's rows counted).
pub(super) fn window_start(g: &Geometry, (oy, ox0): (usize, usize), first: usize) -> usize {
    ((oy * g.stride - first) * (g.w + 2 * g.pad) + ox0 * g.stride) * BLOCK
}
