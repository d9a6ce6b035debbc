//! Winograd's F(4x4, 3x3) for 3x3, stride-1, padding-1 convolutions: each 4x4 block of the
//! output comes from a 6x6 block of the input through 36 element-wise products in a transformed
//! domain instead of 144 multiply-adds per channel pair, so the arithmetic of these layers (80 %
//! of the generator's, a third of yolov5s's) drops by 4x. The products are 36 independent GEMMs
//! (output channels x input channels x tiles), run by the same micro-kernels as the direct
//! convolution: the transformed weights are packed like its weights and the transformed input
//! like its pixel panels, one panel of tiles at a time.
//!
//! The transforms use the points 0, +-1, +-2 (Lavin and Gray's matrices): `U = G g G^T` once
//! per weight at load time (in f64), `V = B^T d B` per input tile, `Y = A^T (U . V) A` per
//! output tile, where bias and activation are applied.

use super::pack::Prologue;
use super::tiles::Rows;
use super::{Activation, Isa};

/// Output pixels per tile side.
pub const TILE: usize = 4;
/// Input pixels per tile side (`TILE + 3 - 1`).
const ALPHA: usize = 6;
/// Points of the transformed domain: one GEMM each.
pub const POINTS: usize = ALPHA * ALPHA;

pub(super) mod call;
mod weights;
#[cfg(test)]
pub use weights::transform_weight_panel;
pub use weights::{transform_weights, untransform_weights};

/// Tiles over an `h x w` output: `(rows, columns)`.
pub fn tiles(h: usize, w: usize) -> (usize, usize) {
    (h.div_ceil(TILE), w.div_ceil(TILE))
}

/// Up to 16 tiles of one tile row that sit side by side in a panel: one vector's lanes.
#[derive(Clone, Copy, Debug, Default)]
pub struct Run {
    /// First lane in the panel.
    pub lane: usize,
    /// Tile row and first tile column.
    pub ty: usize,
    /// First tile column.
    pub tx: usize,
    /// Number of tiles (1 to 16).
    pub len: usize,
}

/// The runs of the panel of tiles `t0 .. t0 + nt` (row-major over a `tw`-wide tile grid).
pub fn runs(tw: usize, t0: usize, nt: usize) -> impl Iterator<Item = Run> {
    let mut lane = 0;
    std::iter::from_fn(move || {
        (lane < nt).then(|| {
            let t = t0 + lane;
            let (ty, tx) = (t / tw, t % tw);
            let len = (tw - tx).min(nt - lane).min(16);
            let run = Run { lane, ty, tx, len };
            lane += len;
            run
        })
    })
}

/// The input rows inside an `h`-row image that the tiles of output rows `rows` read: from
/// the row above the first to the row below the last.
pub fn rows_read(rows: std::ops::Range<usize>, h: usize) -> std::ops::Range<usize> {
    rows.start.saturating_sub(1)..(rows.end + 1).min(h)
}

/// Whether `held` holds every row inside an `h`-row image that `run`'s tiles read.
pub fn reads_held(run: &Run, h: usize, held: Rows) -> bool {
    let read = rows_read(run.ty * TILE..run.ty * TILE + TILE, h);
    read.is_empty() || (held.first <= read.start && read.end <= held.first + held.count)
}

/// `B^T` applied to six values (a column, then a row, of an input tile).
#[inline(always)]
fn bt<T: Lanes>(d: [T; ALPHA]) -> [T; ALPHA] {
    let t1 = d[4].sub(d[2].scale(4.0));
    let t2 = d[3].sub(d[1].scale(4.0));
    let t3 = d[4].sub(d[2]);
    let t4 = d[3].sub(d[1]).scale(2.0);
    [
        d[0].scale(4.0).sub(d[2].scale(5.0)).add(d[4]),
        t1.add(t2),
        t1.sub(t2),
        t3.add(t4),
        t3.sub(t4),
        d[1].scale(4.0).sub(d[3].scale(5.0)).add(d[5]),
    ]
}

/// `A^T` applied to six values (a column, then a row, of a transformed output tile).
#[inline(always)]
fn at<T: Lanes>(m: [T; ALPHA]) -> [T; TILE] {
    let (s12, d12) = (m[1].add(m[2]), m[1].sub(m[2]));
    let (s34, d34) = (m[3].add(m[4]), m[3].sub(m[4]));
    [
        m[0].add(s12).add(s34),
        d12.add(d34.scale(2.0)),
        s12.add(s34.scale(4.0)),
        d12.add(d34.scale(8.0)).add(m[5]),
    ]
}

/// What the transforms need of a value: one float, or a vector of tiles.
trait Lanes: Copy {
    fn add(self, o: Self) -> Self;
    fn sub(self, o: Self) -> Self;
    fn scale(self, s: f32) -> Self;
}

impl Lanes for f32 {
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        self + o
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        self - o
    }
    #[inline(always)]
    fn scale(self, s: f32) -> Self {
        self * s
    }
}

// Plain loops, not `array::from_fn`, whose closures stayed calls inside the weight transform
// (seen in its disassembly: a call and a copy per vector of a weight panel).
impl<const N: usize> Lanes for [f32; N] {
    #[inline(always)]
    fn add(mut self, o: Self) -> Self {
        for (a, b) in self.iter_mut().zip(o) {
            *a += b;
        }
        self
    }
    #[inline(always)]
    fn sub(mut self, o: Self) -> Self {
        for (a, b) in self.iter_mut().zip(o) {
            *a -= b;
        }
        self
    }
    #[inline(always)]
    fn scale(mut self, s: f32) -> Self {
        for a in self.iter_mut() {
            *a *= s;
        }
        self
    }
}

/// Transforms input channels `k0 .. k0 + kc` of the `h x w` image `x` (`[c_in][rows][w]`, the
/// rows `held` of the image: every row inside the image that the runs' tiles read) under the
/// panel's runs into `v` as `[kc][point][nr]` (a channel's 36 points together, so that its
/// transform stores one run; the point GEMMs read their rows `POINTS * nr` apart), the
/// prologue (if any) applied to the image's values; lanes of no run are left as they are.
#[allow(clippy::too_many_arguments)]
pub fn transform_input(
    (x, held): (&[f32], Rows),
    (h, w): (usize, usize),
    runs: &[Run],
    (k0, kc): (usize, usize),
    nr: usize,
    isa: Isa,
    prologue: Option<Prologue>,
    v: &mut [f32],
) {
    assert!(x.len() >= (k0 + kc) * held.count * w && v.len() >= POINTS * kc * nr);
    assert!(runs.iter().all(|r| r.len <= 16 && r.lane + r.len <= nr));
    assert!(runs.iter().all(|r| reads_held(r, h, held)));
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx512 {
        // SAFETY: AVX-512F is present (checked when the convolution was packed); the sizes
        // were asserted above and the loads are masked to the image.
        unsafe { avx512::transform_input((x, held), (h, w), runs, (k0, kc), nr, prologue, v) };
        return;
    }
    let _ = isa;
    for kk in 0..kc {
        let ci = k0 + kk;
        let plane = &x[ci * held.count * w..][..held.count * w];
        let act = prologue.map(|p| (p.scale[ci], p.shift[ci]));
        for run in runs {
            for t in 0..run.len {
                let (y0, x0) = (run.ty * TILE, (run.tx + t) * TILE);
                let mut d = [[0f32; ALPHA]; ALPHA];
                for (r, row) in d.iter_mut().enumerate() {
                    let Some(iy) = (y0 + r).checked_sub(1).filter(|&iy| iy < h) else {
                        continue;
                    };
                    for (c, val) in row.iter_mut().enumerate() {
                        if let Some(ix) = (x0 + c).checked_sub(1).filter(|&ix| ix < w) {
                            let value = plane[(iy - held.first) * w + ix];
                            *val = act.map_or(value, |(s, b)| (value * s + b).max(0.0));
                        }
                    }
                }
                // Columns, then rows.
                let mut cols = [[0f32; ALPHA]; ALPHA];
                for c in 0..ALPHA {
                    let col = bt(std::array::from_fn(|r| d[r][c]));
                    for i in 0..ALPHA {
                        cols[i][c] = col[i];
                    }
                }
                for (i, row) in cols.iter().enumerate() {
                    for (j, val) in bt(*row).into_iter().enumerate() {
                        v[(kk * POINTS + i * ALPHA + j) * nr + run.lane + t] = val;
                    }
                }
            }
        }
    }
}

/// Where the output transform writes: an `[c_out][h][w]` image, or the rows `held` of it
/// (`[c_out][rows][w]`), shared by tasks that write disjoint tiles.
#[derive(Clone, Copy)]
pub struct OutImage {
    /// The buffer's first value.
    pub ptr: *mut f32,
    /// Output height.
    pub h: usize,
    /// Output width.
    pub w: usize,
    /// The rows of the output the buffer holds.
    pub held: Rows,
    /// Whether each output is added to the value there (after the activation) rather than
    /// written over it.
    pub adding: bool,
}

/// Transforms `rows` output channels, `co0 ..`, from `m` (`[point][m_rows][nr]`, channel `co0`
/// at row 0) back to the image under the panel's runs, adding `bias` (one value per channel)
/// and applying `act`.
///
/// # Safety
/// `out` must address the rows `out.held` of a `[c_out][h][w]` image, the rows of the runs'
/// tiles inside the image among them, with `co0 + rows <= c_out`, `m` hold
/// `POINTS * m_rows * nr + 16` values, and no other thread write these tiles.
#[allow(clippy::too_many_arguments)]
pub unsafe fn transform_output(
    m: &[f32],
    m_rows: usize,
    nr: usize,
    runs: &[Run],
    (co0, rows): (usize, usize),
    bias: &[f32],
    act: Activation,
    isa: Isa,
    out: OutImage,
) {
    assert!(m.len() >= POINTS * m_rows * nr + 16 && rows <= m_rows && bias.len() >= rows);
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx512 {
        // SAFETY: the caller's contract; AVX-512F as for the input.
        unsafe { avx512::transform_output(m, m_rows, nr, runs, (co0, rows), bias, act, out) };
        return;
    }
    let _ = isa;
    let (h, w) = (out.h, out.w);
    for (r, &bias) in bias[..rows].iter().enumerate() {
        for run in runs {
            for t in 0..run.len {
                let lane = run.lane + t;
                let cols: [[f32; TILE]; ALPHA] = std::array::from_fn(|j| {
                    at(std::array::from_fn(|i| {
                        m[((i * ALPHA + j) * m_rows + r) * nr + lane]
                    }))
                });
                let (y0, x0) = (run.ty * TILE, (run.tx + t) * TILE);
                let rows = TILE.min(h - y0);
                let tile: [[f32; ALPHA]; TILE] =
                    std::array::from_fn(|yy| std::array::from_fn(|j| cols[j][yy]));
                for (yy, &row) in tile[..rows].iter().enumerate() {
                    let mut y = at(row).map(|v| v + bias);
                    let n = (w - x0).min(TILE);
                    act.apply(&mut y[..n]);
                    // SAFETY: pixel (co0 + r, y0 + yy, x0 .. x0 + n) lies in the rows held.
                    unsafe {
                        let dst = out.ptr.add(out.held.at(co0 + r, y0 + yy, w) + x0);
                        if out.adding {
                            for (i, v) in y[..n].iter().enumerate() {
                                *dst.add(i) += v;
                            }
                        } else {
                            std::ptr::copy_nonoverlapping(y.as_ptr(), dst, n);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    //! The transforms on 16 tiles at a time: lanes are tiles side by side in a tile row. Each
    //! pass of `B^T` or `A^T` is then plain vector arithmetic; the stride-4 moves between
    //! pixel columns and tile lanes are two rounds of two-source permutes.

    use super::super::kernel::{self, act512};
    use super::super::pack::lanes;
    use super::{ALPHA, Activation, Lanes, OutImage, POINTS, Prologue, Rows, Run, TILE, at, bt};
    use std::arch::x86_64::*;

    #[derive(Clone, Copy)]
    struct V(__m512);

    impl Lanes for V {
        #[inline(always)]
        fn add(self, o: Self) -> Self {
            // SAFETY: only reached from functions compiled with AVX-512F.
            V(unsafe { _mm512_add_ps(self.0, o.0) })
        }
        #[inline(always)]
        fn sub(self, o: Self) -> Self {
            // SAFETY: as above.
            V(unsafe { _mm512_sub_ps(self.0, o.0) })
        }
        #[inline(always)]
        fn scale(self, s: f32) -> Self {
            // SAFETY: as above.
            V(unsafe { _mm512_mul_ps(self.0, _mm512_set1_ps(s)) })
        }
    }

    /// Permute indices: pixel column `4t + m` of 64 columns <-> lane `t` of vector `m`.
    const fn stage1(first: i32) -> [i32; 16] {
        let mut idx = [0; 16];
        let mut l = 0;
        while l < 16 {
            idx[l] = (l as i32 % 8) * 4 + first + (l as i32 / 8);
            l += 1;
        }
        idx
    }
    const DEINT_01: [i32; 16] = stage1(0);
    const DEINT_23: [i32; 16] = stage1(2);
    const LO_HALVES: [i32; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23];
    const HI_HALVES: [i32; 16] = [8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31];
    const fn inverse(first_tile: i32) -> [i32; 16] {
        let mut idx = [0; 16];
        let mut l = 0;
        while l < 16 {
            idx[l] = [0, 8, 16, 24][l % 4] + first_tile + l as i32 / 4;
            l += 1;
        }
        idx
    }
    const INT_A: [i32; 16] = inverse(0);
    const INT_B: [i32; 16] = inverse(4);

    #[inline(always)]
    unsafe fn idx(i: &[i32; 16]) -> __m512i {
        // SAFETY: 16 i32 values.
        unsafe { _mm512_loadu_si512(i.as_ptr().cast()) }
    }

    /// 64 consecutive columns (4 vectors) -> 4 vectors of tile lanes, `m`-th column of each
    /// tile in vector `m`.
    #[target_feature(enable = "avx512f")]
    fn deinterleave(c: [__m512; 4]) -> [__m512; 4] {
        // SAFETY: AVX-512F is enabled for this function.
        unsafe {
            let (d01, d23) = (idx(&DEINT_01), idx(&DEINT_23));
            let (lo, hi) = (idx(&LO_HALVES), idx(&HI_HALVES));
            let ab01 = _mm512_permutex2var_ps(c[0], d01, c[1]);
            let ab23 = _mm512_permutex2var_ps(c[0], d23, c[1]);
            let cd01 = _mm512_permutex2var_ps(c[2], d01, c[3]);
            let cd23 = _mm512_permutex2var_ps(c[2], d23, c[3]);
            [
                _mm512_permutex2var_ps(ab01, lo, cd01),
                _mm512_permutex2var_ps(ab01, hi, cd01),
                _mm512_permutex2var_ps(ab23, lo, cd23),
                _mm512_permutex2var_ps(ab23, hi, cd23),
            ]
        }
    }

    /// The inverse of [`deinterleave`].
    #[target_feature(enable = "avx512f")]
    fn interleave(p: [__m512; 4]) -> [__m512; 4] {
        // SAFETY: AVX-512F is enabled for this function.
        unsafe {
            let (lo, hi) = (idx(&LO_HALVES), idx(&HI_HALVES));
            let ab01 = _mm512_permutex2var_ps(p[0], lo, p[1]);
            let cd01 = _mm512_permutex2var_ps(p[0], hi, p[1]);
            let ab23 = _mm512_permutex2var_ps(p[2], lo, p[3]);
            let cd23 = _mm512_permutex2var_ps(p[2], hi, p[3]);
            let (a, b) = (idx(&INT_A), idx(&INT_B));
            [
                _mm512_permutex2var_ps(ab01, a, ab23),
                _mm512_permutex2var_ps(ab01, b, ab23),
                _mm512_permutex2var_ps(cd01, a, cd23),
                _mm512_permutex2var_ps(cd01, b, cd23),
            ]
        }
    }

    /// Channels ahead of the one being transformed whose rows are asked for: each channel's
    /// rows start new streams, which the hardware prefetcher cannot foresee, and the
    /// transform otherwise waits on their first loads.
    const CHANNELS_AHEAD: usize = 2;

    /// Asks for the rows of `plane` (rows `first ..` of an `h x w` image) that the runs'
    /// tiles read, into L1.
    fn ask_for_rows(plane: *const f32, (h, w): (isize, isize), first: isize, runs: &[Run]) {
        for run in runs {
            let y0 = (run.ty * TILE) as isize - 1;
            let col = ((run.tx * TILE) as isize - 1).max(0);
            let end = ((run.tx + run.len) * TILE) as isize + 1;
            let bytes = (end.min(w) - col) as usize * size_of::<f32>();
            for iy in y0.max(0)..(y0 + ALPHA as isize).min(h) {
                let at = plane.wrapping_offset((iy - first) * w + col);
                kernel::prefetch::<{ kernel::INTO_L1 }>(at, bytes);
            }
        }
    }

    /// See [`super::transform_input`].
    ///
    /// # Safety
    /// AVX-512F, and the sizes `super::transform_input` asserts.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transform_input(
        (x, held): (&[f32], Rows),
        (h, w): (usize, usize),
        runs: &[Run],
        (k0, kc): (usize, usize),
        nr: usize,
        prologue: Option<Prologue>,
        v: &mut [f32],
    ) {
        let (h, w) = (h as isize, w as isize);
        let (first, plane_len) = (held.first as isize, held.count * w as usize);
        let zero = _mm512_setzero_ps();
        // The B^T-transformed rows of a run: 96 columns from 16 before its first tile.
        let mut rows = [[0f32; 96]; ALPHA];
        // SAFETY: loads are masked to the image's columns and rows; stores stay in `v`
        // (asserted by the caller) and in `rows`.
        unsafe {
            for kk in 0..kc {
                let ci = k0 + kk;
                let plane = x.as_ptr().add(ci * plane_len);
                if kk + CHANNELS_AHEAD < kc {
                    ask_for_rows(
                        plane.wrapping_add(CHANNELS_AHEAD * plane_len),
                        (h, w),
                        first,
                        runs,
                    );
                }
                let act =
                    prologue.map(|p| (_mm512_set1_ps(p.scale[ci]), _mm512_set1_ps(p.shift[ci])));
                for run in runs {
                    let y0 = (run.ty * TILE) as isize - 1;
                    let c0 = (run.tx * TILE) as isize - 16;
                    // Columns c0 + 16q: q = 0 supplies the left neighbour (its last lane); the
                    // run's 4 * len columns and its right neighbour (column 16 + 4 * len of
                    // `rows`) end in vector 1 + len / 4. Lanes past the run's tiles may read
                    // what an earlier run left in `rows`: finite, and never stored.
                    let last_q = 1 + run.len / 4;
                    for q in 0..=last_q {
                        let col = c0 + 16 * q as isize;
                        let valid = lanes(-col, w - col);
                        let mut d = [V(zero); ALPHA];
                        for (r, d) in d.iter_mut().enumerate() {
                            let iy = y0 + r as isize;
                            if valid == 0 || iy < 0 || iy >= h {
                                continue;
                            }
                            let src = plane.wrapping_offset((iy - first) * w + col);
                            let mut val = _mm512_maskz_loadu_ps(valid, src);
                            if let Some((s, b)) = act {
                                val = _mm512_maskz_max_ps(valid, _mm512_fmadd_ps(val, s, b), zero);
                            }
                            *d = V(val);
                        }
                        for (i, t) in bt(d).into_iter().enumerate() {
                            _mm512_storeu_ps(rows[i].as_mut_ptr().add(16 * q), t.0);
                        }
                    }
                    let store = lanes(0, run.len as isize);
                    for (i, row) in rows.iter().enumerate() {
                        let p = row.as_ptr();
                        let [p0, p1, p2, p3] = deinterleave([
                            _mm512_loadu_ps(p.add(16)),
                            _mm512_loadu_ps(p.add(32)),
                            _mm512_loadu_ps(p.add(48)),
                            _mm512_loadu_ps(p.add(64)),
                        ]);
                        // Column 4t - 1 is column 3 of tile t - 1; 4t + 4 column 0 of t + 1.
                        let left = _mm512_castsi512_ps(_mm512_alignr_epi32::<15>(
                            _mm512_castps_si512(p3),
                            _mm512_castps_si512(_mm512_set1_ps(row[15])),
                        ));
                        let right = _mm512_castsi512_ps(_mm512_alignr_epi32::<1>(
                            _mm512_castps_si512(_mm512_set1_ps(row[80])),
                            _mm512_castps_si512(p0),
                        ));
                        let vt = bt([left, p0, p1, p2, p3, right].map(V));
                        for (j, t) in vt.into_iter().enumerate() {
                            let dst = v.as_mut_ptr().add((kk * POINTS + i * ALPHA + j) * nr);
                            _mm512_mask_storeu_ps(dst.add(run.lane), store, t.0);
                        }
                    }
                }
            }
        }
    }

    /// See [`super::transform_output`].
    ///
    /// # Safety
    /// AVX-512F, and `super::transform_output`'s contract.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn transform_output(
        m: &[f32],
        m_rows: usize,
        nr: usize,
        runs: &[Run],
        (co0, rows): (usize, usize),
        bias: &[f32],
        act: Activation,
        out: OutImage,
    ) {
        let (h, w) = (out.h, out.w);
        // SAFETY: the loads stay in `m` (16 values of slack); the stores are masked to the
        // run's own columns inside the image, which the caller gives this thread alone.
        unsafe {
            for (r, &bias) in bias[..rows].iter().enumerate() {
                let b = _mm512_set1_ps(bias);
                for run in runs {
                    // Columns, then rows.
                    let cols: [[V; TILE]; ALPHA] = std::array::from_fn(|j| {
                        at(std::array::from_fn(|i| {
                            let at = ((i * ALPHA + j) * m_rows + r) * nr + run.lane;
                            V(_mm512_loadu_ps(m.as_ptr().add(at)))
                        }))
                    });
                    let q: [[V; ALPHA]; TILE] =
                        std::array::from_fn(|yy| std::array::from_fn(|j| cols[j][yy]));
                    let (y0, x0) = (run.ty * TILE, run.tx * TILE);
                    let end = (w - x0).min(TILE * run.len) as isize;
                    for (yy, row) in q.iter().enumerate() {
                        if y0 + yy >= h {
                            break;
                        }
                        let y = at(*row).map(|v| {
                            let v = _mm512_add_ps(v.0, b);
                            // The cheap activations inline: a call per vector costs more.
                            match act {
                                Activation::Identity => v,
                                Activation::Relu => _mm512_max_ps(v, _mm512_setzero_ps()),
                                Activation::Silu => act512(act, v),
                            }
                        });
                        let dst = out.ptr.add(out.held.at(co0 + r, y0 + yy, w) + x0);
                        for (c, v) in interleave(y).into_iter().enumerate() {
                            let c = 16 * c as isize;
                            if c >= end {
                                break;
                            }
                            let m = lanes(0, end - c);
                            let v = if out.adding {
                                _mm512_add_ps(_mm512_maskz_loadu_ps(m, dst.offset(c)), v)
                            } else {
                                v
                            };
                            _mm512_mask_storeu_ps(dst.offset(c), m, v);
                        }
                    }
                }
            }
        }
    }

    const _: () = assert!(POINTS == 36);
}
