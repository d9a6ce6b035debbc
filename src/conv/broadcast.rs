//! The direct convolution turned around, for AVX-512 at strides 1 and 2: output channels along
//! the vector, each input pixel broadcast from the image where it lies (the tile: `tiles`), so
//! nothing is packed per call: the packed path copies each input value `kh * kw / stride^2`
//! times into its panels, which on yolov5s's stem and first stride-2 layers costs as much as
//! their products (BENCHMARKS.md). The tile is transposed in registers on the way out, into the
//! NCHW output; its sums are the packed path's, bit for bit. This module decides where the
//! path runs and splits a call into tasks of rows.

use std::cell::RefCell;

use rayon::prelude::*;

use super::tiles::CH;
#[cfg(target_arch = "x86_64")]
use super::tiles::{Rows, Tiles};
use super::*;

thread_local! {
    /// The calling thread's channel-blocked input of a stride-2 call.
    static BLOCKED_INPUT: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The direct weights reordered for this path: `[c_out / 32][k][32]`.
pub(super) fn pack_channel_major(weights: &[f32], c_out: usize, k: usize, mr: usize) -> Vec<f32> {
    let mut packed = vec![0.0; c_out * k];
    for (b, block) in packed.chunks_exact_mut(k * CH).enumerate() {
        for co in b * CH..b * CH + CH {
            let panel = &weights[co / mr * k * mr..][..k * mr];
            for kk in 0..k {
                block[kk * CH + co % CH] = panel[kk * mr + co % mr];
            }
        }
    }
    packed
}

impl PackedConv {
    /// Whether a call on `g` takes this path: AVX-512, f32 products (in bf16, `pairs`, only for
    /// layers of at most [`F32_IN_BF16_CHANNELS`] input channels), no prologue, whole blocks
    /// of 32 output channels, output rows of 16 pixels and more (a pointwise layer's: all its
    /// pixels), and either a kernel larger than 1x1 at stride 1 or 2 (whose packing copies
    /// each input value several times) with a window that fits L1, or a pointwise kernel with
    /// a long reduction (whose packing is a copy, so only the kernel's rate can pay).
    pub(super) fn takes_broadcast(&self, g: &Geometry, prologue: bool, pairs: bool) -> bool {
        #[cfg(test)]
        if tests::PACKED_ONLY.get() {
            return false;
        }
        self.tile_applies(g)
            && !prologue
            && (!pairs || g.c_in <= F32_IN_BF16_CHANNELS)
            && (g.kh * g.kw > 1
                && (g.c_in * g.kh * WINDOW_ROW_BYTES <= L1_WINDOW || self.reads_blocked(g))
                || g.is_pointwise() && g.c_in >= MIN_POINTWISE_CHANNELS)
    }

    /// Whether this path's tile can compute a call on `g` at all: AVX-512, the direct weights
    /// kept, whole blocks of 32 output channels, stride 1 or 2, output rows of 16 pixels and
    /// more (a pointwise layer's: all its pixels). [`Self::takes_broadcast`] adds where it
    /// pays.
    pub(super) fn tile_applies(&self, g: &Geometry) -> bool {
        cfg!(target_arch = "x86_64")
            && self.isa == Isa::Avx512
            && !self.weights.is_empty()
            && self.c_out.is_multiple_of(CH)
            && (g.stride == 1 || g.stride == 2)
            && g.flattened().ow() >= MIN_BROADCAST_WIDTH
    }

    /// Whether a call on `g` by this path reads its input channel-blocked (`conv::blocked`),
    /// converted once for the call: a stride-2 layer of input channels in whole blocks, at
    /// most [`BLOCKED_CHANNELS`], and at least [`BLOCKED_OUTPUTS`] output channels. A window
    /// is then a few runs of whole cache lines, where on NCHW planes it is `c_in * kh` rows a
    /// plane apart; the conversion, one pass over the input, pays where that many output
    /// channels read it (measured on yolov5s's stride-2 layers, BENCHMARKS.md).
    pub(super) fn reads_blocked(&self, g: &Geometry) -> bool {
        g.stride == 2
            && g.kh * g.kw > 1
            && g.c_in.is_multiple_of(blocked::BLOCK)
            && g.c_in <= BLOCKED_CHANNELS
            && self.c_out >= BLOCKED_OUTPUTS
    }

    /// [`Self::compute`] by this path.
    ///
    /// # Safety
    /// As for [`Self::compute`], with [`Self::takes_broadcast`] true for `g`.
    #[cfg(target_arch = "x86_64")]
    pub(super) unsafe fn compute_broadcast(&self, x: &[f32], g: &Geometry, out: *mut f32) {
        let into = Layout::Planes;
        if !self.reads_blocked(g) {
            // SAFETY: the caller's contract, forwarded.
            return unsafe { self.compute_layouts((x, Layout::Planes), g, (out, into)) };
        }
        with_held(&BLOCKED_INPUT, |xb| {
            blocked::block_into(x, g.c_in, (g.h, g.w), g.pad, self.isa, xb);
            let from = Layout::Blocked { pad: g.pad };
            // SAFETY: `xb` holds `x` blocked with the layer's padding; the rest forwarded.
            unsafe { self.compute_layouts((xb, from), g, (out, into)) }
        })
    }

    /// This path's tiles from an input in one layout to an output in another: the window read
    /// from NCHW planes (a border tile's from a copy) or from a blocked image with the layer's
    /// padding as its border; the tile stored transposed into NCHW planes, or as it is into a
    /// blocked image with a zero border of `pad` pixels (written too).
    ///
    /// # Safety
    /// `x` must hold the input of `g` in its layout, `out` be valid for writes of the whole
    /// output in its layout (its border included), a blocked input's border must be zero and
    /// as wide as `g.pad`; [`Self::tile_applies`] true for `g` (a blocked input's channels in
    /// whole blocks of 16, a bordered output's rows of 16 pixels and more); AVX-512F.
    #[cfg(target_arch = "x86_64")]
    pub(super) unsafe fn compute_layouts(
        &self,
        (x, from): (&[f32], Layout),
        g: &Geometry,
        (out, into): (*mut f32, Layout),
    ) {
        // A pointwise layer's pixels are rows of several of the image's rows, its tiles
        // running across them (not into a bordered output's, whose rows are apart).
        let bordered = matches!(into, Layout::Blocked { pad } if pad > 0);
        let g = if bordered { *g } else { pointwise_rows(g) };
        let (input, output) = (Rows::whole_in(from, g.h), Rows::whole_in(into, g.oh()));
        if let Layout::Blocked { pad } = into {
            // SAFETY: the border lies in `out` (the caller's contract).
            unsafe { blocked::zero_border(out, self.c_out, (g.oh(), g.ow()), pad, output) };
        }
        let tiles = Tiles::new(self, g, (x, from, input), (OutPtr(out), into, output));
        let split = Split::new(g.oh(), self.c_out / CH);
        (0..split.tasks()).into_par_iter().for_each(|task| {
            let (rows, blocks) = split.task(task);
            // SAFETY: this task owns its rows' outputs of its blocks; the rest is the caller's
            // contract, forwarded.
            unsafe { tiles.rows(rows, blocks) };
        });
    }

    /// The direct weights with output channels along the vector (`[c_out / 32][k][32]`), made
    /// at the first call that needs them.
    pub(super) fn channel_major_weights(&self) -> &[f32] {
        let (mr, _) = kernel::tile(self.isa);
        let k = self.c_in * self.kernel[0] * self.kernel[1];
        self.channel_major
            .get_or_init(|| pack_channel_major(&self.weights, self.c_out, k, mr))
    }
}

/// The most input channels of a layer that, in bf16, keeps this f32 path where it applies and
/// never runs on channel-pair planes (`conv::planes`): its products are few for its input, so
/// pairing the input costs about what the products save, and in f32 they hold the smallest
/// boxes' accuracy (BENCHMARKS.md, "bf16 inference").
pub(super) const F32_IN_BF16_CHANNELS: usize = 32;

/// A pointwise layer's pixels as the rows its tasks split: on maps of at least
/// [`REGROUPED_PIXELS`], rows of the fewest of the map's rows that divide it and make at least
/// [`POINTWISE_ROW`] pixels, so that a call splits into tasks of rows, each running its blocks
/// of output channels over its own pixels (the input read from memory about once, where the
/// tasks of one long row, groups of blocks, each read all of it); on smaller maps one long
/// row. Any other layer as it is.
pub(super) fn pointwise_rows(g: &Geometry) -> Geometry {
    if !g.is_pointwise() {
        return *g;
    }
    let pixels = g.h * g.w;
    let k = (1..=g.h).find(|&k| g.h.is_multiple_of(k) && k * g.w >= POINTWISE_ROW);
    match k {
        Some(k) if pixels >= REGROUPED_PIXELS => Geometry {
            h: g.h / k,
            w: g.w * k,
            ..*g
        },
        _ => g.flattened(),
    }
}

/// The fewest pixels of a map whose pointwise layers split by rows ([`pointwise_rows`]):
/// measured on yolov5s's layers (BENCHMARKS.md), its 20x20 maps gain nothing from it.
const REGROUPED_PIXELS: usize = 1024;
/// The shortest rows a pointwise layer's pixels are regrouped into: 8 tiles and a narrow one.
const POINTWISE_ROW: usize = 96;

/// The narrowest output rows this path takes (a tile and a narrow last one).
pub(super) const MIN_BROADCAST_WIDTH: usize = 16;
/// Bytes a tile reads of one input row: its 12 pixels at stride 2 span two cache lines.
const WINDOW_ROW_BYTES: usize = 128;
/// The most bytes of input rows a tile's window may span (`c_in * kh` rows), so that its
/// reduction reads them from L1 (48 KiB here). Measured on yolov5s's stride-2 layers
/// (BENCHMARKS.md): 128 input channels (48 KiB) about even with the packed path, 256 slower.
const L1_WINDOW: usize = 48 * 1024;
/// The most input channels of a layer that reads its input channel-blocked
/// ([`PackedConv::reads_blocked`]): measured up to yolov5s's 256.
const BLOCKED_CHANNELS: usize = 256;
/// The fewest output channels of a layer that reads its input channel-blocked: measured on
/// yolov5s's stride-2 layers, a gain from 256 on (0.75-0.9x the time), about even at 128 and
/// a loss at 64, where the conversion weighs against few products.
const BLOCKED_OUTPUTS: usize = 256;

/// The fewest input channels a pointwise layer takes this path with. Measured on yolov5s's
/// 1x1 layers: faster from 256 on, even at 128, slower at 32 and 64, where the epilogue's
/// transposes weigh against a short reduction.
const MIN_POINTWISE_CHANNELS: usize = 192;

/// A call's tasks: chunks of output rows, at least four tasks a thread, and on short maps
/// groups of 32-channel blocks.
#[derive(Clone, Copy)]
pub(super) struct Split {
    chunk: usize,
    chunks: usize,
    per_group: usize,
    oh: usize,
    blocks: usize,
}

impl Split {
    /// The split of `oh` output rows and `blocks` blocks of channels over the current pool.
    pub(super) fn new(oh: usize, blocks: usize) -> Split {
        let threads = rayon::current_num_threads();
        let chunk = (oh / (4 * threads)).max(1);
        let chunks = oh.div_ceil(chunk);
        let groups = (4 * threads).div_ceil(chunks).clamp(1, blocks);
        let per_group = blocks.div_ceil(groups);
        Split {
            chunk,
            chunks,
            per_group,
            oh,
            blocks,
        }
    }

    /// How many tasks.
    pub(super) fn tasks(&self) -> usize {
        self.chunks * self.blocks.div_ceil(self.per_group)
    }

    /// Task `task`'s output rows and its blocks `(first, end)`.
    pub(super) fn task(&self, task: usize) -> (std::ops::Range<usize>, (usize, usize)) {
        let (rc, grp) = (task % self.chunks, task / self.chunks);
        let b0 = grp * self.per_group;
        let rows = rc * self.chunk..((rc + 1) * self.chunk).min(self.oh);
        (rows, (b0, (b0 + self.per_group).min(self.blocks)))
    }
}

#[cfg(test)]
pub(super) mod tests {
    use std::cell::Cell;

    thread_local! {
        /// Makes this thread's calls take the packed path (the reference of
        /// `conv::tests::broadcast`).
        pub(in crate::conv) static PACKED_ONLY: Cell<bool> = const { Cell::new(false) };
    }
}
