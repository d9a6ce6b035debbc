//! A convolution's weight gradient on AVX-512 without patches or packing: the gradient of
//! weight `(co, ci, ky, kx)` is the correlation of output channel `co`'s gradient with input
//! channel `ci` read at the tap's offset. With the input zero-padded (and split into
//! `stride x stride` phase planes where the stride is 2) every tap reads one contiguous row of
//! it, so the kernel broadcasts the input's values from their rows in place, against vectors
//! of 16 output channels of the gradient (transposed once per call, pixel-major): an
//! outer-product GEMM whose only packed operand is shared by every tap. Blocks of 4, 3, 2 or 1
//! vectors of output channels by 6, 8, 10 or 10 `(ci, tap)` columns keep their accumulators in
//! registers over a band of output rows.
//!
//! Operands already rounded to bf16 ([`weight_grad_bf16`]) run, on CPUs with AVX512_BF16, as
//! bf16 pairs of neighbouring output pixels (`VDPBF16PS`: two products per f32 lane and
//! instruction): the input's phase planes in bf16, the gradient's pixels paired within each
//! output row (a row of odd width padded with a zero gradient), the sums in f32.

use rayon::prelude::*;

use super::Geometry;

/// f32 lanes of an AVX-512 vector.
const LANES: usize = 16;
/// The fewest output channels the kernel takes: below one vector of them most lanes would
/// compute nothing (the generator's last layer, into 3 channels, measured twice as fast on the
/// GEMM path).
pub(super) const MIN_OUTPUT_CHANNELS: usize = LANES;
/// Vectors of output channels a block holds at most.
const PANEL: usize = 4;
/// The columns of a block of `nv` vectors of output channels: 24 accumulators where the
/// column pointers leave the general registers enough (measured: 12 pointers spill), 20 and
/// 10 below.
const fn columns(nv: usize) -> usize {
    match nv {
        4 => 6,
        3 => 8,
        _ => 10,
    }
}
/// Columns a block holds at most.
const MAX_COLUMNS: usize = 10;
/// Output pixels a band holds at most: its gradient vectors (`PANEL` per pixel) stay in the
/// L2 cache while every column of the task streams past them.
const BAND_PIXELS: usize = 1024;
/// Blocks of columns a task takes at most: enough that handing tasks to threads costs little.
const BLOCKS_PER_TASK: usize = 8;
/// Tasks per thread at least, where the layer has the blocks: so that no thread waits long
/// for the last.
const TASKS_PER_THREAD: usize = 4;

/// A buffer of f32 whose start is aligned to 64 bytes (a cache line, an AVX-512 vector).
struct Aligned {
    data: Vec<f32>,
    start: usize,
}

impl Aligned {
    fn zeros(len: usize) -> Aligned {
        let data = crate::cpu::zeros(len + LANES);
        let start = data.as_ptr().align_offset(64).min(LANES);
        Aligned { data, start }
    }

    fn as_slice(&self) -> &[f32] {
        &self.data[self.start..]
    }

    fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.data[self.start..]
    }
}

/// The form the kernel multiplies in.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Form {
    /// f32 values, one pixel at a time.
    F32,
    /// bf16 values (operands already rounded to bf16), two pixels at a time.
    Bf16,
}

/// Each image's input channels as phase planes (see [`Layout`]), in f32 or in bf16.
enum Phases {
    F32(Vec<f32>),
    Bf16(Vec<u16>),
}

/// The operands laid out for the kernel: each image's input channels as `stride * stride`
/// phase planes of `hq x wq` (zero-padded), so that tap `(ky, kx)` meets output pixel
/// `(oy, ox)` at `oy * wq + ox + offset` in phase `(ky % s, kx % s)`; and the output gradient
/// transposed, `[n][oh * ow][cv]` with `cv` the output channels rounded up to whole vectors
/// (in bf16: `[n][oh][pairs][cv]` of bf16 pairs, each pair's bits in one f32 slot, `pairs =
/// ceil(ow / 2)` per row).
struct Layout {
    phases: Phases,
    out_grad: Aligned,
    /// Floats per phase plane (`hq * wq`, and the tail the last taps read into).
    phase_len: usize,
    wq: usize,
    cv: usize,
    /// Gradient rows per output row: `ow` pixels, or `ceil(ow / 2)` pairs of them.
    row_len: usize,
    /// Per tap: its phase and its offset in that phase plane.
    taps: Vec<(usize, usize)>,
}

/// The input as zero-padded phase planes (see [`Layout`]), each value as `convert` makes it.
fn phase_planes<T: Copy + Default + Send + Sync>(
    x: &[f32],
    g: &Geometry,
    n: usize,
    (phase_len, wq): (usize, usize),
    convert: impl Fn(f32) -> T + Sync,
) -> Vec<T> {
    let s = g.stride;
    let image = s * s * phase_len;
    let mut phases = vec![T::default(); n * g.c_in * image];
    phases
        .par_chunks_mut(image)
        .zip(x.par_chunks(g.h * g.w))
        .for_each(|(dst, src)| {
            for (y, row) in src.chunks_exact(g.w).enumerate() {
                let yp = y + g.pad;
                if s == 1 {
                    for (d, &v) in dst[yp * wq + g.pad..][..g.w].iter_mut().zip(row) {
                        *d = convert(v);
                    }
                    continue;
                }
                // Phase column and position in it, stepped (no division per value).
                let row_start = (yp % s) * s * phase_len + yp / s * wq;
                let (mut phase, mut at) = (g.pad % s, g.pad / s);
                for &v in row {
                    dst[row_start + phase * phase_len + at] = convert(v);
                    phase += 1;
                    if phase == s {
                        phase = 0;
                        at += 1;
                    }
                }
            }
        });
    phases
}

impl Layout {
    fn new(x: &[f32], gy: &[f32], g: &Geometry, n: usize, c_out: usize, form: Form) -> Layout {
        let s = g.stride;
        let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
        let (hq, wq) = (hp.div_ceil(s), wp.div_ceil(s));
        let phase_len = hq * wq + g.kw;
        let phases = match form {
            Form::F32 => Phases::F32(phase_planes(x, g, n, (phase_len, wq), |v| v)),
            Form::Bf16 => Phases::Bf16(phase_planes(x, g, n, (phase_len, wq), |v| {
                super::bf16::bits(v) as u16
            })),
        };
        let (oh, ow) = (g.oh(), g.ow());
        let pixels = oh * ow;
        let cv = c_out.next_multiple_of(LANES);
        let row_len = match form {
            Form::F32 => ow,
            Form::Bf16 => ow.div_ceil(2),
        };
        let mut out_grad = Aligned::zeros(n * oh * row_len * cv);
        out_grad
            .as_mut_slice()
            .par_chunks_mut(oh * row_len * cv)
            .zip(gy.par_chunks(c_out * pixels))
            .for_each(|(dst, src)| match form {
                Form::F32 => transpose(src, c_out, pixels, dst, cv),
                Form::Bf16 => {
                    let mut t = crate::cpu::zeros(pixels * cv);
                    transpose(src, c_out, pixels, &mut t, cv);
                    // SAFETY: u32 and f32 have one size and alignment; the pairs' bits fill
                    // the f32 slots the kernel loads as bf16 lanes.
                    let dst = unsafe {
                        std::slice::from_raw_parts_mut(dst.as_mut_ptr() as *mut u32, dst.len())
                    };
                    // Pixels (2q, 2q + 1) of each output row as one pair, the first low.
                    for (pairs, row) in dst.chunks_exact_mut(row_len * cv).zip(t.chunks(ow * cv)) {
                        super::pairs::pair_rows(row, ow, cv, pairs);
                    }
                }
            });
        let taps = (0..g.kh * g.kw)
            .map(|t| {
                let (ky, kx) = (t / g.kw, t % g.kw);
                ((ky % s) * s + kx % s, (ky / s) * wq + kx / s)
            })
            .collect();
        Layout {
            phases,
            out_grad,
            phase_len,
            wq,
            cv,
            row_len,
            taps,
        }
    }
}

/// `src` (`[rows][cols]`) transposed into `dst` (`[cols][ld]`, its first `rows` columns):
/// blocks of 16 x 16 in AVX-512 registers, the edges one value at a time. Requires
/// [`available`].
fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut [f32], ld: usize) {
    assert!(src.len() >= rows * cols && dst.len() >= cols * ld && ld >= rows);
    let whole = |n: usize| {
        if cfg!(target_arch = "x86_64") {
            n / LANES * LANES
        } else {
            0
        }
    };
    let (full_rows, full_cols) = (whole(rows), whole(cols));
    for c0 in (0..full_cols).step_by(LANES) {
        for r0 in (0..full_rows).step_by(LANES) {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AVX-512F is there (the caller's contract); rows r0..r0 + 16 of `src` hold
            // columns c0..c0 + 16, rows c0..c0 + 16 of `dst` columns r0..r0 + 16 (asserted).
            unsafe {
                avx512::transpose16(
                    src.as_ptr().add(r0 * cols + c0),
                    cols,
                    dst.as_mut_ptr().add(c0 * ld + r0),
                    ld,
                )
            };
        }
    }
    let value = |r: usize, c: usize| src[r * cols + c];
    for c in 0..cols {
        let first = if c < full_cols { full_rows } else { 0 };
        for r in first..rows {
            dst[c * ld + r] = value(r, c);
        }
    }
}

/// Whether [`weight_grad`] runs on this CPU.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The weight gradient that tasks writing disjoint elements of it share.
#[derive(Clone, Copy)]
struct Shared(*mut f32);
// SAFETY: each task writes only its own elements (see `weight_grad`).
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

impl Shared {
    /// Writes element `i`.
    ///
    /// # Safety
    /// `i` must be in bounds and no other task write it.
    unsafe fn write(&self, i: usize, v: f32) {
        // SAFETY: the caller's contract.
        unsafe { *self.0.add(i) = v };
    }
}

/// The weight gradient `[c_out][c_in][kh][kw]` of `x` (`[n][c_in][h][w]`) under the output
/// gradient `gy` (`[n][c_out][oh][ow]`), summed over the images; the lengths are the
/// caller's to check. Strides of 1 and 2 (any kernel, any padding). Requires [`available`].
pub(super) fn weight_grad(x: &[f32], gy: &[f32], g: &Geometry, n: usize, c_out: usize) -> Vec<f32> {
    correlate(x, gy, g, n, c_out, Form::F32)
}

/// [`weight_grad`] of operands whose values are bf16 (rounded to it), multiplied as bf16 pairs
/// where the CPU has AVX512_BF16 ([`super::pairs::available`]), as f32 values elsewhere: the
/// same products, exact in f32, summed in f32 in another order.
pub(super) fn weight_grad_bf16(
    x: &[f32],
    gy: &[f32],
    g: &Geometry,
    n: usize,
    c_out: usize,
) -> Vec<f32> {
    let form = if super::pairs::available() {
        Form::Bf16
    } else {
        Form::F32
    };
    correlate(x, gy, g, n, c_out, form)
}

/// The weight gradient in `form` (see [`weight_grad`]).
fn correlate(x: &[f32], gy: &[f32], g: &Geometry, n: usize, c_out: usize, form: Form) -> Vec<f32> {
    assert!(available(), "the weight gradient's kernel needs AVX-512");
    let layout = Layout::new(x, gy, g, n, c_out, form);
    let (khw, s2, (oh, ow)) = (g.kh * g.kw, g.stride * g.stride, (g.oh(), g.ow()));
    let (k, cv) = (g.c_in * khw, layout.cv);
    let vectors = cv / LANES;
    // Panels as even as whole vectors allow (25 vectors: 4 of 4 and 3 of 3).
    let panels = vectors.div_ceil(PANEL);
    let width = |panel: usize| vectors / panels + usize::from(panel < vectors % panels);
    let first_vector = |panel: usize| (0..panel).map(width).sum::<usize>();
    // Columns past the layer's own read zeros (their sums are dropped).
    let zeros = vec![0f32; layout.phase_len];
    let row_len = layout.row_len;
    let band_rows = (BAND_PIXELS / ow).clamp(1, oh);
    let mut dw = crate::cpu::zeros(c_out * k);
    let shared = Shared(dw.as_mut_ptr());
    let all_blocks: usize = (0..panels).map(|p| k.div_ceil(columns(width(p)))).sum();
    let per_task =
        (all_blocks / (TASKS_PER_THREAD * rayon::current_num_threads())).clamp(1, BLOCKS_PER_TASK);
    let tasks: Vec<(usize, usize)> = (0..panels)
        .flat_map(|panel| {
            let blocks = k.div_ceil(columns(width(panel)));
            (0..blocks.div_ceil(per_task)).map(move |t| (panel, t * per_task))
        })
        .collect();
    tasks.into_par_iter().for_each(|(panel, first)| {
        let (nv, v0) = (width(panel), first_vector(panel));
        let cols = columns(nv);
        let blocks = first..(first + per_task).min(k.div_ceil(cols));
        // The task's sums, [column][the panel's output channels].
        const WIDE: usize = PANEL * LANES;
        let mut sums = vec![0f32; blocks.len() * cols * WIDE];
        let mut started = false;
        for i in 0..n {
            let image = &layout.out_grad.as_slice()[i * oh * row_len * cv..];
            for oy0 in (0..oh).step_by(band_rows) {
                let rows = band_rows.min(oh - oy0);
                let gyt = image[oy0 * row_len * cv + v0 * LANES..].as_ptr();
                for block in blocks.clone() {
                    let c0 = block * cols;
                    let mut x = [zeros.as_ptr() as *const u8; MAX_COLUMNS];
                    for (j, p) in x.iter_mut().take(cols).enumerate() {
                        let c = c0 + j;
                        if c < k {
                            let (ci, (phase, offset)) = (c / khw, layout.taps[c % khw]);
                            let plane = ((i * g.c_in + ci) * s2 + phase) * layout.phase_len;
                            let at = plane + offset + oy0 * layout.wq;
                            *p = match &layout.phases {
                                Phases::F32(v) => v[at..].as_ptr() as *const u8,
                                Phases::Bf16(v) => v[at..].as_ptr() as *const u8,
                            };
                        }
                    }
                    let band = Band {
                        gyt,
                        cv,
                        x,
                        rows,
                        row_len,
                        wq: layout.wq,
                    };
                    let acc = sums[(block - first) * cols * WIDE..].as_mut_ptr();
                    // SAFETY: AVX-512F is there (asserted above), and AVX512_BF16 for bf16
                    // (`pairs::available`). The gradient's band holds `rows * row_len` pixels
                    // (pairs) of `cv` floats from `gyt`, `nv` vectors of them inside the row;
                    // each column row holds `(rows - 1) * wq + 2 * row_len` values from its
                    // pointer at most (the phase plane's `hq >= oh + (kh - 1) / s` rows, `wq >=
                    // ow + (kw - 1) / s`, and a tail of `kw >= 1` past them; the zeros as long
                    // as a plane); the block's `cols` rows of `sums` from `acc` are inside it.
                    unsafe { accumulate(nv, form, &band, (acc, WIDE), started) };
                }
                started = true;
            }
        }
        // Each output channel's run of the task's columns at once: contiguous in `dw`.
        let c_first = first * cols;
        let run = (blocks.len() * cols).min(k - c_first);
        for co in (0..nv * LANES).take_while(|co| v0 * LANES + co < c_out) {
            let row = (v0 * LANES + co) * k + c_first;
            for (j, column) in sums.chunks_exact(WIDE).take(run).enumerate() {
                // SAFETY: in bounds (`co < c_out`, `c_first + j < k`), and columns
                // `c_first..c_first + run` of this panel's output channels are this task's
                // alone.
                unsafe { shared.write(row + j, column[co]) };
            }
        }
    });
    dw
}

/// One band of output rows for a block: the transposed gradient from the block's first output
/// channel (pixels, or pairs of them, `cv` apart), and the block's column rows from the band's
/// first row (f32 or bf16 values, as the layout's form).
struct Band {
    gyt: *const f32,
    cv: usize,
    x: [*const u8; MAX_COLUMNS],
    rows: usize,
    /// Gradient vectors per output row (pixels, or pairs of them).
    row_len: usize,
    wq: usize,
}

/// Adds (or, the first time, writes) the band's `nv` vectors of output channels by
/// [`columns`]`(nv)` columns of sums into `acc` (columns `ld` floats apart), in `form`.
///
/// # Safety
/// As `avx512::block` (and `avx512::block_bf16` in bf16).
unsafe fn accumulate(nv: usize, form: Form, band: &Band, acc: (*mut f32, usize), started: bool) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the caller's contract.
    unsafe {
        use avx512::{block, block_bf16};
        match (form, nv) {
            (Form::F32, 4) => block::<4, 6>(band, acc, started),
            (Form::F32, 3) => block::<3, 8>(band, acc, started),
            (Form::F32, 2) => block::<2, 10>(band, acc, started),
            (Form::F32, _) => block::<1, 10>(band, acc, started),
            (Form::Bf16, 4) => block_bf16::<4, 6>(band, acc, started),
            (Form::Bf16, 3) => block_bf16::<3, 8>(band, acc, started),
            (Form::Bf16, 2) => block_bf16::<2, 10>(band, acc, started),
            (Form::Bf16, _) => block_bf16::<1, 10>(band, acc, started),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!(
        "the weight gradient's kernel needs AVX-512 ({nv}, {:?}, {started}, {})",
        acc.0,
        form == Form::F32
    )
}

#[cfg(target_arch = "x86_64")]
mod avx512;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transpose_matches_the_definition_at_every_edge() {
        if !available() {
            eprintln!("skipped: no AVX-512 here");
            return;
        }
        for (rows, cols) in [
            (16usize, 16usize),
            (32, 48),
            (37, 53),
            (3, 70),
            (70, 3),
            (1, 1),
        ] {
            let ld = rows.next_multiple_of(LANES) + 16;
            let src: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            let mut dst = vec![-1.0; cols * ld];
            transpose(&src, rows, cols, &mut dst, ld);
            for c in 0..cols {
                for r in 0..ld {
                    let want = if r < rows { src[r * cols + c] } else { -1.0 };
                    assert_eq!(dst[c * ld + r], want, "{rows}x{cols}: ({r}, {c})");
                }
            }
        }
    }
}
