//! The broadcast path's tile: 12 output pixels of one row x 32 output channels (24
//! accumulators); per reduction step it loads two weight vectors and broadcasts 12 input
//! values from the window where it lies. [`Tiles`] runs one call's tiles a row at a time, from
//! and into NCHW planes (a whole map's, or a band of its rows: [`Rows`]) or channel-blocked
//! images; `broadcast` and `blocked` split whole calls into tasks of rows, `pair` runs two
//! layers a band at a time.
//!
//! Tiles whose window leaves the image (the borders) read a copy of their window with the
//! padding written as zeros; a row's last tile, where 12 does not divide the width, is 4 or 8
//! pixels wide, overlapping the one before it by what is left (the same pixels computed
//! twice, by the same task). Each accumulator sums its products in the packed path's order
//! (`c`, `ky`, `kx`), from the bias, with the same fused multiply-adds and epilogue, so the
//! output is the packed path's, bit for bit.

use std::cell::RefCell;

use super::*;

/// Output pixels of a tile (consecutive, in one row).
pub(super) const PX: usize = 12;
/// Output channels of a tile: two vectors.
pub(super) const CH: usize = 32;

thread_local! {
    /// Each thread's copy of a border tile's window.
    static WINDOW: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The rows of a map that a buffer of NCHW planes holds: rows `first .. first + count` of
/// the map, so its channel planes are `count` rows apart (a whole map's: from row 0, all of
/// them); of a blocked image, rows of the image with its border (row 0 the border's first),
/// its blocks' planes `count` rows apart. A band of rows lets a task run a layer on rows that
/// another layer made into a buffer of its own (`conv::pair`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Rows {
    /// The map's row the buffer's first row is.
    pub first: usize,
    /// Rows the buffer holds.
    pub count: usize,
}

impl Rows {
    /// All `h` rows of a map.
    pub(super) fn whole(h: usize) -> Rows {
        Rows { first: 0, count: h }
    }

    /// All rows of an `h`-row map in `layout` (a blocked image's border included).
    pub(super) fn whole_in(layout: Layout, h: usize) -> Rows {
        match layout {
            Layout::Planes => Rows::whole(h),
            Layout::Blocked { pad } => Rows::whole(h + 2 * pad),
        }
    }

    /// Where the buffer holds row `y` of channel `c`'s plane, rows `w` wide.
    pub(super) fn at(self, c: usize, y: usize, w: usize) -> usize {
        debug_assert!(y >= self.first && y < self.first + self.count);
        (c * self.count + y - self.first) * w
    }
}

/// One call's tiles: a layer's window offsets, its input and its output, each in its layout
/// (NCHW planes, whole or a band of rows; or blocked), for tasks to run a row at a time.
#[cfg(target_arch = "x86_64")]
pub(super) struct Tiles<'a> {
    conv: &'a PackedConv,
    g: Geometry,
    x: &'a [f32],
    from: Layout,
    input: Rows,
    out: OutPtr,
    into: Layout,
    output: Rows,
    weights: &'a [f32],
    /// Step k's offset from a window's first value in the input, and in a border tile's copy.
    in_image: Vec<usize>,
    in_copy: Vec<usize>,
}

#[cfg(target_arch = "x86_64")]
impl<'a> Tiles<'a> {
    /// The tiles of `conv` over `g` (flattened where a pointwise layer's are), from `x` in
    /// layout `from` (on planes holding the input's rows `input`) into `out` in layout `into`
    /// (on planes holding the output's rows `output`).
    pub(super) fn new(
        conv: &'a PackedConv,
        g: Geometry,
        (x, from, input): (&'a [f32], Layout, Rows),
        (out, into, output): (OutPtr, Layout, Rows),
    ) -> Self {
        let span = (PX - 1) * g.stride + g.kw;
        let offsets = |cs: usize, rs: usize| -> Vec<usize> {
            (0..g.k())
                .map(|kk| {
                    let (c, r) = (kk / (g.kh * g.kw), kk % (g.kh * g.kw));
                    c * cs + r / g.kw * rs + r % g.kw
                })
                .collect()
        };
        let (in_image, in_copy) = match from {
            Layout::Blocked { .. } => (blocked::offsets(&g, input.count), Vec::new()),
            Layout::Planes => (offsets(input.count * g.w, g.w), offsets(g.kh * span, span)),
        };
        Tiles {
            conv,
            g,
            x,
            from,
            input,
            out,
            into,
            output,
            weights: conv.channel_major_weights(),
            in_image,
            in_copy,
        }
    }

    /// Output rows `rows`' tiles of blocks `b0 .. b1`, a row at a time.
    ///
    /// # Safety
    /// As for [`Self::row`], for each row.
    pub(super) unsafe fn rows(&self, rows: std::ops::Range<usize>, blocks: (usize, usize)) {
        WINDOW.with_borrow_mut(|window| {
            for oy in rows {
                // SAFETY: the caller's contract.
                unsafe { self.row(oy, blocks, window) };
            }
        });
    }

    /// Output row `oy`'s tiles of blocks `b0 .. b1` (each tile's window read once, for every
    /// block in turn).
    ///
    /// # Safety
    /// The caller must own those outputs; `x` must hold the rows the row's windows read (the
    /// rest as for [`PackedConv::compute_layouts`]).
    pub(super) unsafe fn row(&self, oy: usize, (b0, b1): (usize, usize), window: &mut Vec<f32>) {
        let (g, conv) = (&self.g, self.conv);
        let ow = g.ow();
        let k = g.k();
        let blocked_input = matches!(self.from, Layout::Blocked { .. });
        if !blocked_input {
            self.next_row_start(oy);
        }
        for (ox0, npx) in row_tiles(ow) {
            let (src, offsets) = if blocked_input {
                let at = blocked::window_start(g, (oy, ox0), self.input.first);
                (self.x[at..].as_ptr(), &self.in_image)
            } else {
                // SAFETY: AVX-512F (the caller's contract).
                let (src, copied) = unsafe { self.tile_input((oy, ox0, npx), window) };
                (
                    src,
                    if copied {
                        &self.in_copy
                    } else {
                        &self.in_image
                    },
                )
            };
            for b in b0..b1 {
                let tile = match self.into {
                    Layout::Planes => TileAt::Planes {
                        out: self
                            .out
                            .get()
                            .wrapping_add(self.output.at(b * CH, oy, ow) + ox0),
                        plane: self.output.count * ow,
                        // A later tile of the row (this task's) writes the columns after this
                        // one's, so its rows may be stored whole: plain stores, cheaper than
                        // masked ones (on AMD's cores).
                        whole: ox0 + npx < ow && ox0 + 16 <= ow,
                    },
                    Layout::Blocked { pad } => {
                        let (hp, wp) = (self.output.count, ow + 2 * pad);
                        let px = (2 * b * hp + oy + pad - self.output.first) * wp + ox0 + pad;
                        TileAt::Blocked {
                            out: self.out.get().wrapping_add(px * blocked::BLOCK),
                            plane: hp * wp * blocked::BLOCK,
                        }
                    }
                };
                let w = &self.weights[b * k * CH..][..k * CH];
                let bias = &conv.bias[b * CH..][..CH];
                let act = conv.activation;
                const S1: usize = blocked::BLOCK;
                const S2: usize = 2 * blocked::BLOCK;
                // SAFETY: the tile's outputs lie in `out` and are the caller's; the window's
                // reads stay in `x` or in `window`.
                unsafe {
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
                }
            }
        }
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
        (oy, ox0, npx): (usize, usize, usize),
        window: &mut Vec<f32>,
    ) -> (*const f32, bool) {
        use std::arch::x86_64::*;
        let (x, g) = (self.x, &self.g);
        let (s, pad) = (g.stride as isize, g.pad as isize);
        let (h, w) = (g.h as isize, g.w as isize);
        // A copy is as wide as a whole tile's window, the offsets' layout for every width.
        let span = (PX - 1) * g.stride + g.kw;
        let (iy0, ix0) = (oy as isize * s - pad, ox0 as isize * s - pad);
        let reach = ((npx - 1) * g.stride + g.kw) as isize;
        if iy0 >= 0 && iy0 + g.kh as isize <= h && ix0 >= 0 && ix0 + reach <= w {
            // SAFETY: the window's first value lies inside the image (checked above).
            let at = unsafe {
                x.as_ptr()
                    .add(self.input.at(0, iy0 as usize, g.w) + ix0 as usize)
            };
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
            let src = x[self.input.at(c, iy as usize, g.w)..][..g.w].as_ptr();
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

    /// Asks, as output row `oy` starts, for the input lines that the first tile of row `oy +
    /// 1` adds to its window (`stride` rows a channel), into L2: a row's first tile reads
    /// `c_in * kh` rows at once, which the hardware prefetcher cannot foresee, and the rest of
    /// each row it follows.
    fn next_row_start(&self, oy: usize) {
        let (g, input) = (&self.g, self.input);
        if oy + 1 >= g.oh() {
            return;
        }
        let row0 = (oy * g.stride + g.kh) as isize - g.pad as isize;
        let end = (row0 + g.stride as isize).min((input.first + input.count) as isize);
        let bytes = ((PX - 1) * g.stride + g.kw) * size_of::<f32>();
        for row in row0.max(input.first as isize)..end {
            for c in 0..g.c_in {
                let at = self.x[input.at(c, row as usize, g.w)..].as_ptr();
                kernel::prefetch::<{ kernel::INTO_L2 }>(at, bytes);
            }
        }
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
