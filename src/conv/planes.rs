//! Stride-1 convolutions in bf16 read from channel-pair planes (AVX512_BF16), with no patch
//! panels: each call converts its input once into planes of bf16 pairs of neighbouring
//! channels, zero-padded, rows `w + 2 pad` apart. Output positions are then laid out with that
//! row stride too, so for every kernel tap a run of positions reads its input pairs as one
//! contiguous vector, a tap's offset away. The pairs kernel's `8 x 48` tile runs over the whole
//! reduction in its registers; the positions past a row's end (`2 pad` of every `w + 2 pad`) are
//! computed and dropped as the tile is scattered into the output rows.
//!
//! The packed path copies every input value nine times into a 3x3 layer's panels before it pairs
//! them; the planes hold each once. They take the layers Winograd's f32 form does not: maps too
//! small for it (BENCHMARKS.md, "bf16 on channel-pair planes").

use rayon::prelude::*;

use super::pack::Prologue;
use super::pairs::{Half, MR, NR, pair_run};
use super::{Geometry, OutPtr, PackedConv, kernel};

/// Column tiles a task computes, for every output-channel panel of its group, at a time.
const TILES_PER_BLOCK: usize = 4;

/// The input of one call as planes of bf16 pairs: `[c_in / 2][h + 2 pad][w + 2 pad]` (channel
/// `2 i` in the low half of plane `i`, `2 i + 1` in the high half, zero past `c_in`), planes
/// `plane` values apart, a tile's reach of zeros after the last.
struct Planes {
    data: Vec<u32>,
    /// Values from one plane to the next.
    plane: usize,
    /// Values from one padded row to the next.
    row: usize,
}

/// `x` (`[c_in][h][w]`, `prologue` applied) as [`Planes`] for `g`'s kernel.
fn planes(x: &[f32], g: &Geometry, prologue: Option<Prologue>) -> Planes {
    let (h, w, pad) = (g.h, g.w, g.pad);
    let (row, rows) = (w + 2 * pad, h + 2 * pad);
    // Planes an odd number of cache lines apart (16 values a line), so a tile's rows of
    // neighbouring planes do not share L1 sets.
    let plane = (rows * row).next_multiple_of(16) | 16;
    let n_planes = g.c_in.div_ceil(2);
    // A tile at the last positions reads up to a row and a vector past its plane's end.
    let reach = NR + g.kw + (g.kh - 1) * row;
    let len = n_planes * plane + reach;
    let mut data = Vec::with_capacity(len);
    data.spare_capacity_mut()
        .par_chunks_mut(plane)
        .take(n_planes)
        .enumerate()
        .for_each(|(p, dst)| {
            let channel = |c: usize| {
                if c < g.c_in {
                    Half::channel(&x[c * h * w..][..h * w], prologue, c)
                } else {
                    Half::Zero
                }
            };
            let halves = (channel(2 * p), channel(2 * p + 1));
            fill_plane(dst, halves, (h, w, pad), row);
        });
    data.spare_capacity_mut()[n_planes * plane..len].fill(std::mem::MaybeUninit::new(0));
    // SAFETY: `fill_plane` wrote every value of each plane (its padding too), the line above
    // the tail.
    unsafe { data.set_len(len) };
    Planes { data, plane, row }
}

/// One plane of the pairs of channels `lo` and `hi` (`h x w` values each) as rows of `row`:
/// zero padding around them, zeros after them.
fn fill_plane<'a>(
    plane: &mut [std::mem::MaybeUninit<u32>],
    (lo, hi): (Half<'a>, Half<'a>),
    (h, w, pad): (usize, usize, usize),
    row: usize,
) {
    let zero = std::mem::MaybeUninit::new(0);
    plane[..pad * row].fill(zero);
    for y in 0..h {
        let dst = &mut plane[(pad + y) * row..][..row];
        dst[..pad].fill(zero);
        dst[pad + w..].fill(zero);
        pair_run(lo.from(y * w), hi.from(y * w), &mut dst[pad..pad + w]);
    }
    plane[(pad + h) * row..].fill(zero);
}

/// The direct weights (`[panel][c_in * taps][mr]`, the packed layout) as pairs of neighbouring
/// input channels at one tap: `[panel][c_in / 2][taps][mr]`, a last odd channel paired with zero.
pub(super) fn pack_weights(weights: &[f32], c_in: usize, taps: usize) -> Vec<u32> {
    let k = c_in * taps;
    let n_pairs = c_in.div_ceil(2);
    let mut packed = vec![0u32; weights.len() / (k * MR).max(1) * n_pairs * taps * MR];
    packed
        .par_chunks_mut(n_pairs * taps * MR)
        .zip(weights.par_chunks(k * MR))
        .for_each(|(dst, src)| {
            for (step, out) in dst.chunks_exact_mut(MR).enumerate() {
                let (p, tap) = (step / taps, step % taps);
                let lo = &src[(2 * p * taps + tap) * MR..][..MR];
                let hi = (2 * p + 1 < c_in).then(|| &src[((2 * p + 1) * taps + tap) * MR..][..MR]);
                for (r, o) in out.iter_mut().enumerate() {
                    *o = super::pairs::pair(lo[r], hi.map_or(0.0, |hi| hi[r]));
                }
            }
        });
    packed
}

/// Prefetches into L2 the `NR` pairs at each offset from `base`.
#[inline(always)]
fn fetch_ahead(base: *const u32, offsets: &[usize]) {
    for &o in offsets {
        kernel::prefetch::<{ kernel::INTO_L2 }>(base.wrapping_add(o), 4 * NR);
    }
}

/// A stretch of a tile's positions that lie in one output row.
#[derive(Clone, Copy, Default)]
struct Segment {
    /// First lane in the tile.
    lane: usize,
    /// First output pixel (`y * ow + x`).
    pixel: usize,
    len: usize,
}

/// The segments of the tile of positions `q0 .. q0 + cols` (rows `row` apart, `ow` of each
/// valid) into `out`; returns how many.
fn segments(q0: usize, cols: usize, row: usize, ow: usize, out: &mut [Segment; NR]) -> usize {
    let (mut q, end, mut n) = (q0, q0 + cols, 0);
    while q < end {
        let (y, x) = (q / row, q % row);
        if x < ow {
            let len = (ow - x).min(end - q);
            out[n] = Segment {
                lane: q - q0,
                pixel: y * ow + x,
                len,
            };
            n += 1;
            q += len;
        } else {
            q += row - x;
        }
    }
    n
}

impl PackedConv {
    /// Whether a call on `g` runs on channel-pair planes: bf16 pairs apply, stride 1, a kernel
    /// larger than 1x1 (a 1x1 layer's pairs come straight from its input rows,
    /// `pairs::pair_channels`), more input channels than the layers that keep f32 products
    /// ([`super::broadcast::F32_IN_BF16_CHANNELS`]), and not where a call takes Winograd's form,
    /// which stays f32 (BENCHMARKS.md, "bf16 on channel-pair planes": bf16 products there, and
    /// stride-2 layers on planes, moved detections and the dehazer's output levels past the
    /// issue's bounds).
    pub(super) fn planes_apply(&self, g: &Geometry) -> bool {
        self.pairs_apply()
            && self.stride == 1
            && g.kh * g.kw > 1
            && g.c_in > super::broadcast::F32_IN_BF16_CHANNELS
            && !self.takes_winograd(g.h, g.w)
    }

    /// The weights as [`pack_weights`] makes them, once, at the first call on planes.
    fn plane_weights(&self) -> &[u32] {
        let taps = self.kernel[0] * self.kernel[1];
        self.plane_pairs
            .get_or_init(|| pack_weights(&self.weights, self.c_in, taps))
    }

    /// [`Self::compute`] on channel-pair planes: tasks of a few column tiles x a group of
    /// output-channel panels.
    ///
    /// # Safety
    /// As for [`Self::compute`], with [`Self::planes_apply`] true for `g`.
    pub(super) unsafe fn compute_planes(
        &self,
        x: &[f32],
        g: &Geometry,
        prologue: Option<Prologue>,
        out: *mut f32,
    ) {
        let weights = self.plane_weights();
        let planes = planes(x, g, prologue);
        let (oh, ow) = (g.oh(), g.ow());
        let row = planes.row;
        let taps = g.kh * g.kw;
        let steps = g.c_in.div_ceil(2) * taps;
        // Each step's offset into the planes from a tile's first position.
        let offsets: Vec<usize> = (0..steps)
            .map(|s| {
                let (p, tap) = (s / taps, s % taps);
                p * planes.plane + (tap / g.kw) * row + tap % g.kw
            })
            .collect();
        let positions = (oh - 1) * row + ow;
        let tiles = positions.div_ceil(NR);
        let co_panels = self.c_out.div_ceil(MR);
        // Blocks of at most TILES_PER_BLOCK tiles, balanced; on small maps as many a thread
        // (or one thread waits on the last), then groups of output channels for at least four
        // tasks a thread, a whole number each.
        let threads = rayon::current_num_threads();
        let mut blocks = tiles.div_ceil(TILES_PER_BLOCK);
        if blocks < 8 * threads {
            blocks = blocks.next_multiple_of(threads).min(tiles);
        }
        let per_block = tiles.div_ceil(blocks);
        let blocks = tiles.div_ceil(per_block);
        let groups = (4 * threads).div_ceil(blocks).clamp(1, co_panels);
        let per_group = co_panels.div_ceil(groups);
        let groups = co_panels.div_ceil(per_group);
        let pixels = oh * ow;
        let out = OutPtr(out);
        (0..blocks * groups).into_par_iter().for_each(|task| {
            let (blk, grp) = (task % blocks, task / blocks);
            let (i0, i1) = (grp * per_group, ((grp + 1) * per_group).min(co_panels));
            let mut segs = [Segment::default(); NR];
            for t in blk * per_block..((blk + 1) * per_block).min(tiles) {
                let q0 = t * NR;
                let n_segs = segments(q0, NR.min(positions - q0), row, ow, &mut segs);
                let base = planes.data[q0..].as_ptr();
                // The next tile's rows of the planes, fetched into L2 a share per panel as
                // this tile's panels run (its first panel would otherwise wait on each row
                // from memory: too many streams for the hardware's prefetchers).
                let share = steps.div_ceil(i1 - i0);
                for i in i0..i1 {
                    let ahead = (i - i0) * share..((i - i0 + 1) * share).min(steps);
                    fetch_ahead(base.wrapping_add(NR), &offsets[ahead]);
                    let at = |i: usize| i * steps * MR;
                    let a = &weights[at(i)..][..steps * MR];
                    let next = kernel::ahead(weights, (i + 1 < i1).then(|| at(i + 1)));
                    let rows = MR.min(self.c_out - i * MR);
                    let start = kernel::Start::Bias(&self.bias[i * MR..][..MR]);
                    let b_row = |s: usize| {
                        // SAFETY: every offset from `base` reads NR values inside the planes
                        // (their tail covers a tile's reach).
                        unsafe { base.add(*offsets.get_unchecked(s)) }
                    };
                    if rows == MR && n_segs == 1 && segs[0].len == NR {
                        // A whole tile inside one output row: stored in place.
                        // SAFETY: `a` holds `steps` rows of MR pairs; the tile's MR channels
                        // x NR pixels lie in `out`, owned by this task; AVX512_BF16 is there
                        // (`planes_apply`).
                        unsafe {
                            let c = out.get().add(i * MR * pixels + segs[0].pixel);
                            let a = (a.as_ptr(), next);
                            super::pairs::kernel(
                                steps,
                                a,
                                b_row,
                                (c, pixels),
                                start,
                                self.activation,
                            );
                        }
                        continue;
                    }
                    let mut local = std::mem::MaybeUninit::<[f32; MR * NR]>::uninit();
                    // SAFETY: as above, into `local`, one tile.
                    unsafe {
                        let c = (local.as_mut_ptr() as *mut f32, NR);
                        super::pairs::kernel(
                            steps,
                            (a.as_ptr(), next),
                            b_row,
                            c,
                            start,
                            self.activation,
                        );
                    }
                    // SAFETY: the kernel wrote the whole tile.
                    let local = unsafe { local.assume_init() };
                    for (r, tile_row) in local.chunks_exact(NR).take(rows).enumerate() {
                        let channel = (i * MR + r) * pixels;
                        for s in &segs[..n_segs] {
                            // SAFETY: the segment's pixels lie in output channel `i * MR + r`,
                            // which this task owns for these positions.
                            unsafe {
                                std::ptr::copy_nonoverlapping(
                                    tile_row.as_ptr().add(s.lane),
                                    out.get().add(channel + s.pixel),
                                    s.len,
                                );
                            }
                        }
                    }
                }
            }
        });
    }
}
