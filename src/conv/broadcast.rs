//! The direct convolution turned around, for AVX-512 at strides 1 and 2: output channels along
//! the vector, each input pixel broadcast from the image where it lies. A tile is 12 output
//! pixels of one row x 32 output channels (24 accumulators); per reduction step it loads two
//! weight vectors and broadcasts 12 input values, so nothing is packed per call: the packed
//! path copies each input value `kh * kw / stride^2` times into its panels, which on yolov5s's
//! stem and first stride-2 layers costs as much as their products (BENCHMARKS.md). The tile is
//! transposed in registers on the way out, into the NCHW output.
//!
//! Tiles whose window leaves the image (the borders) read a copy of their window with the
//! padding written as zeros; a row's last tile, where 12 does not divide the width, is 4 or 8
//! pixels wide, overlapping the one before it by what is left (the same pixels computed
//! twice, by the same task). Each accumulator sums its products in the packed path's order
//! (`c`, `ky`, `kx`), from the bias, with the same fused multiply-adds and epilogue, so the
//! output is the packed path's, bit for bit.

use std::cell::RefCell;

use rayon::prelude::*;

use super::*;

/// Output pixels of a tile (consecutive, in one row).
const PX: usize = 12;
/// Output channels of a tile: two vectors.
pub(super) const CH: usize = 32;

thread_local! {
    /// Each thread's copy of a border tile's window.
    static WINDOW: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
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
        // A pointwise layer's pixels are one long row: its tiles run across the image's rows
        // (not into a bordered output's, whose rows are apart).
        let bordered = matches!(into, Layout::Blocked { pad } if pad > 0);
        let g = &if bordered { *g } else { g.flattened() };
        let k = g.k();
        let weights = self.channel_major_weights();
        let (oh, ow) = (g.oh(), g.ow());
        let blocks = self.c_out / CH;
        // Step k's offset from a window's first value, in the image and in a copy.
        let span = (PX - 1) * g.stride + g.kw;
        let offsets = |cs: usize, rs: usize| -> Vec<usize> {
            (0..k)
                .map(|kk| {
                    let (c, r) = (kk / (g.kh * g.kw), kk % (g.kh * g.kw));
                    c * cs + r / g.kw * rs + r % g.kw
                })
                .collect()
        };
        let blocked_input = matches!(from, Layout::Blocked { .. });
        let (in_image, in_copy) = match blocked_input {
            true => (blocked::offsets(g), Vec::new()),
            false => (offsets(g.h * g.w, g.w), offsets(g.kh * span, span)),
        };
        if let Layout::Blocked { pad } = into {
            // SAFETY: the border lies in `out` (the caller's contract).
            unsafe { blocked::zero_border(out, self.c_out, (oh, ow), pad) };
        }
        let split = Split::new(oh, blocks);
        let out_ptr = OutPtr(out);
        (0..split.tasks()).into_par_iter().for_each(|task| {
            let (rows, (b0, b1)) = split.task(task);
            WINDOW.with_borrow_mut(|window| {
                let tiles = rows.flat_map(|oy| row_tiles(ow).map(move |t| (oy, t)));
                // SAFETY: the tile's outputs lie in `out`, and this task owns them; the window
                // reads stay in `x` or in `window`.
                let mut run = |b: usize, (oy, (ox0, npx)): (usize, (usize, usize))| unsafe {
                    let tile = match into {
                        Layout::Planes => TileAt::Planes {
                            out: out_ptr.get().add(b * CH * oh * ow + oy * ow + ox0),
                            plane: oh * ow,
                            // A later tile of the row (this task's) writes the columns after
                            // this one's, so its rows may be stored whole: plain stores, cheaper
                            // than masked ones (on AMD's cores).
                            whole: ox0 + npx < ow && ox0 + 16 <= ow,
                        },
                        Layout::Blocked { pad } => {
                            let (hp, wp) = (oh + 2 * pad, ow + 2 * pad);
                            let px = (2 * b * hp + oy + pad) * wp + ox0 + pad;
                            TileAt::Blocked {
                                out: out_ptr.get().add(px * blocked::BLOCK),
                                plane: hp * wp * blocked::BLOCK,
                            }
                        }
                    };
                    let w = &weights[b * k * CH..][..k * CH];
                    let bias = &self.bias[b * CH..][..CH];
                    let act = self.activation;
                    const S1: usize = blocked::BLOCK;
                    const S2: usize = 2 * blocked::BLOCK;
                    let (src, offsets) = if blocked_input {
                        (x[blocked::window_start(g, oy, ox0)..].as_ptr(), &in_image)
                    } else {
                        let (src, copied) = self.tile_input(x, g, (oy, ox0, npx), window);
                        (src, if copied { &in_copy } else { &in_image })
                    };
                    match (blocked_input, g.stride, npx) {
                        (false, 1, 4) => tile_kernel::<1, 4>(src, offsets, w, bias, act, tile),
                        (false, 1, 8) => tile_kernel::<1, 8>(src, offsets, w, bias, act, tile),
                        (false, 1, _) => tile_kernel::<1, PX>(src, offsets, w, bias, act, tile),
                        (false, _, 4) => tile_kernel::<2, 4>(src, offsets, w, bias, act, tile),
                        (false, _, 8) => tile_kernel::<2, 8>(src, offsets, w, bias, act, tile),
                        (false, _, _) => tile_kernel::<2, PX>(src, offsets, w, bias, act, tile),
                        (true, 1, 4) => tile_kernel::<S1, 4>(src, offsets, w, bias, act, tile),
                        (true, 1, 8) => tile_kernel::<S1, 8>(src, offsets, w, bias, act, tile),
                        (true, 1, _) => tile_kernel::<S1, PX>(src, offsets, w, bias, act, tile),
                        (true, _, 4) => tile_kernel::<S2, 4>(src, offsets, w, bias, act, tile),
                        (true, _, 8) => tile_kernel::<S2, 8>(src, offsets, w, bias, act, tile),
                        (true, _, _) => tile_kernel::<S2, PX>(src, offsets, w, bias, act, tile),
                    }
                };
                // Each tile's window is read once, for every block of the group in turn.
                for tile in tiles {
                    if tile.1.0 == 0 && !blocked_input {
                        next_row_start(x, g, tile.0);
                    }
                    (b0..b1).for_each(|b| run(b, tile));
                }
            });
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

    /// Where tile `(oy, ox0)` reads its window: its first value, in the image itself when the
    /// window lies inside it, else in `window`, a copy (`[c_in][kh][span]`) with the padding as
    /// zeros; and whether it is that copy.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile_input(
        &self,
        x: &[f32],
        g: &Geometry,
        (oy, ox0, npx): (usize, usize, usize),
        window: &mut Vec<f32>,
    ) -> (*const f32, bool) {
        use std::arch::x86_64::*;
        let (s, pad) = (g.stride as isize, g.pad as isize);
        let (h, w) = (g.h as isize, g.w as isize);
        // A copy is as wide as a whole tile's window, the offsets' layout for every width.
        let span = (PX - 1) * g.stride + g.kw;
        let (iy0, ix0) = (oy as isize * s - pad, ox0 as isize * s - pad);
        let reach = ((npx - 1) * g.stride + g.kw) as isize;
        if iy0 >= 0 && iy0 + g.kh as isize <= h && ix0 >= 0 && ix0 + reach <= w {
            // SAFETY: the window's first value lies inside the image (checked above).
            let at = unsafe { x.as_ptr().add(iy0 as usize * g.w + ix0 as usize) };
            return (at, false);
        }
        let rows = g.c_in * g.kh;
        window.resize(rows * span, 0.0);
        for (r, dst) in window.chunks_exact_mut(span).take(rows).enumerate() {
            let (c, ky) = (r / g.kh, (r % g.kh) as isize);
            let iy = iy0 + ky;
            if iy < 0 || iy >= h {
                dst.fill(0.0);
                continue;
            }
            let src = x[(c * g.h + iy as usize) * g.w..][..g.w].as_ptr();
            for (half, d) in dst.chunks_mut(16).enumerate() {
                let col = ix0 + 16 * half as isize;
                // SAFETY: the masked load reads only the row's elements, the masked store only
                // `d`'s.
                unsafe {
                    let v =
                        _mm512_maskz_loadu_ps(pack::lanes(-col, w - col), src.wrapping_offset(col));
                    _mm512_mask_storeu_ps(d.as_mut_ptr(), pack::lanes(0, d.len() as isize), v);
                }
            }
        }
        (window.as_ptr(), true)
    }
}

/// Asks, as output row `oy` starts, for the input lines that the first tile of row `oy + 1`
/// adds to its window (`stride` rows a channel), into L2: a row's first tile reads `c_in *
/// kh` rows at once, which the hardware prefetcher cannot foresee, and the rest of each row
/// it follows.
fn next_row_start(x: &[f32], g: &Geometry, oy: usize) {
    if oy + 1 >= g.oh() {
        return;
    }
    let row0 = (oy * g.stride + g.kh) as isize - g.pad as isize;
    let bytes = ((PX - 1) * g.stride + g.kw) * size_of::<f32>();
    for row in row0.max(0)..(row0 + g.stride as isize).min(g.h as isize) {
        for c in 0..g.c_in {
            let at = x[(c * g.h + row as usize) * g.w..].as_ptr();
            kernel::prefetch::<{ kernel::INTO_L2 }>(at, bytes);
        }
    }
}

/// The most input channels of a layer that, in bf16, keeps this f32 path where it applies and
/// never runs on channel-pair planes (`conv::planes`): its products are few for its input, so
/// pairing the input costs about what the products save, and in f32 they hold the smallest
/// boxes' accuracy (BENCHMARKS.md, "bf16 inference").
pub(super) const F32_IN_BF16_CHANNELS: usize = 32;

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

/// The tiles of an output row `ow` wide (at least 12): `(first column, width)`, 12 wide but
/// the last, as narrow as 4 or 8 allow, overlapping the one before it where that leaves out
/// a few columns.
pub(super) fn row_tiles(ow: usize) -> impl Iterator<Item = (usize, usize)> + Clone {
    let full = ow / PX;
    let last = (ow % PX).next_multiple_of(4).min(PX);
    (0..full)
        .map(|t| (t * PX, PX))
        .chain((last > 0).then_some((ow - last, last)))
}

/// Where a tile's outputs go.
#[derive(Clone, Copy)]
enum TileAt {
    /// NCHW planes: channel `o`'s pixels at `out + o * plane`; `whole`: each of the 16 lanes
    /// may be written (those past the tile's pixels are written again after it).
    Planes {
        out: *mut f32,
        plane: usize,
        whole: bool,
    },
    /// A blocked image: pixel `p`'s 16 channels of the tile's first block at `out + 16 p`,
    /// of its second at `plane` after them.
    Blocked { out: *mut f32, plane: usize },
}

/// One tile: `NPX` (at most 12) output pixels (input columns `S` apart) x 32 channels, over
/// the reduction of a window at `x` (step k reads `x + offsets[k]`), from the bias, with `act`
/// on the way out.
///
/// # Safety
/// The window and the tile's outputs must be in bounds; the CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_kernel<const S: usize, const NPX: usize>(
    x: *const f32,
    offsets: &[usize],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    tile: TileAt,
) {
    // SAFETY: the caller's contract bounds every pointer.
    unsafe {
        let [lo, hi] = products::<S, NPX>(x, offsets, weights, bias);
        store_half(lo, act, tile, 0);
        store_half(hi, act, tile, 1);
    }
}

/// Half `half` of a tile's sums (its `NPX` pixels x 16 channels) out to where `tile` says,
/// after `act`: each half by its own call, so that its vectors stay in registers through the
/// activation, the transpose and the stores.
///
/// # Safety
/// As for [`tile_kernel`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store_half<const NPX: usize>(
    mut sums: [std::arch::x86_64::__m512; NPX],
    act: Activation,
    tile: TileAt,
    half: usize,
) {
    use std::arch::x86_64::*;
    for v in &mut sums {
        *v = kernel::act512(act, *v);
    }
    // SAFETY: the caller's contract bounds every pointer.
    unsafe {
        match tile {
            TileAt::Planes { out, plane, whole } => {
                let mut m = [_mm512_setzero_ps(); 16];
                m[..NPX].copy_from_slice(&sums);
                transpose16(&mut m);
                let at = |o: usize| out.add((half * 16 + o) * plane);
                if whole {
                    for (o, v) in m.iter().enumerate() {
                        _mm512_storeu_ps(at(o), *v);
                    }
                } else {
                    let store = pack::lanes(0, NPX as isize);
                    for (o, v) in m.iter().enumerate() {
                        _mm512_mask_storeu_ps(at(o), store, *v);
                    }
                }
            }
            TileAt::Blocked { out, plane } => {
                for (p, v) in sums.iter().enumerate() {
                    _mm512_storeu_ps(out.add(half * plane + p * 16), *v);
                }
            }
        }
    }
}

/// A tile's sums: `NPX` pixels (their input values `S` floats apart) x 32 channels (two
/// vectors), from the bias, over the reduction of a window at `x` (step k reads `x +
/// offsets[k]` against the k-th 32 weights), in the packed path's order.
///
/// # Safety
/// The window and `weights` (`offsets.len() * 32`) must be in bounds; the CPU must have
/// AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn products<const S: usize, const NPX: usize>(
    x: *const f32,
    offsets: &[usize],
    weights: &[f32],
    bias: &[f32],
) -> [[std::arch::x86_64::__m512; NPX]; 2] {
    use std::arch::x86_64::*;
    debug_assert!(weights.len() >= offsets.len() * CH && bias.len() >= CH);
    // SAFETY: the caller's contract bounds every pointer.
    unsafe {
        let mut acc = [
            [_mm512_loadu_ps(bias.as_ptr()); NPX],
            [_mm512_loadu_ps(bias.as_ptr().add(16)); NPX],
        ];
        let mut wp = weights.as_ptr();
        for &off in offsets {
            let (w0, w1) = (_mm512_loadu_ps(wp), _mm512_loadu_ps(wp.add(16)));
            wp = wp.add(CH);
            let px = x.add(off);
            let [lo, hi] = &mut acc;
            for (p, (lo, hi)) in lo.iter_mut().zip(hi.iter_mut()).enumerate() {
                let v = _mm512_set1_ps(*px.add(S * p));
                *lo = _mm512_fmadd_ps(w0, v, *lo);
                *hi = _mm512_fmadd_ps(w1, v, *hi);
            }
        }
        acc
    }
}

/// Transposes 16 vectors of 16 lanes in registers: lane j of vector i moves to lane i of
/// vector j.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) fn transpose16(m: &mut [std::arch::x86_64::__m512; 16]) {
    use std::arch::x86_64::*;
    // Pairs of rows interleaved by 32 bits, then groups of four by 64: u[4g + j] holds, in
    // its 128-bit lane l, column j + 4l of rows 4g .. 4g + 4.
    let mut u = [_mm512_setzero_ps(); 16];
    for g in 0..4 {
        let r = &m[4 * g..4 * g + 4];
        let t0 = _mm512_castps_pd(_mm512_unpacklo_ps(r[0], r[1]));
        let t1 = _mm512_castps_pd(_mm512_unpackhi_ps(r[0], r[1]));
        let t2 = _mm512_castps_pd(_mm512_unpacklo_ps(r[2], r[3]));
        let t3 = _mm512_castps_pd(_mm512_unpackhi_ps(r[2], r[3]));
        u[4 * g] = _mm512_castpd_ps(_mm512_unpacklo_pd(t0, t2));
        u[4 * g + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(t0, t2));
        u[4 * g + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(t1, t3));
        u[4 * g + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(t1, t3));
    }
    // Then the four groups' 128-bit lanes gathered per column.
    for j in 0..4 {
        let s0 = _mm512_shuffle_f32x4::<0x44>(u[j], u[4 + j]);
        let s1 = _mm512_shuffle_f32x4::<0xEE>(u[j], u[4 + j]);
        let s2 = _mm512_shuffle_f32x4::<0x44>(u[8 + j], u[12 + j]);
        let s3 = _mm512_shuffle_f32x4::<0xEE>(u[8 + j], u[12 + j]);
        m[j] = _mm512_shuffle_f32x4::<0x88>(s0, s2);
        m[j + 4] = _mm512_shuffle_f32x4::<0xDD>(s0, s2);
        m[j + 8] = _mm512_shuffle_f32x4::<0x88>(s1, s3);
        m[j + 12] = _mm512_shuffle_f32x4::<0xDD>(s1, s3);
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
