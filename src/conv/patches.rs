//! The GEMMs of training's convolution passes: a layer's patch matrices (im2col) and their
//! adjoint, strided views of host slices, and the product of two views (the `gemm` crate,
//! which reads any strides).

use rayon::prelude::*;

use super::*;

/// The patches of one image `[c_in][h][w]` as `[k][oh * ow]` (the reduction index as
/// [`Geometry`] orders it), zero where the kernel reads the padding.
fn im2col(x: &[f32], g: &Geometry, cols: &mut [f32]) {
    let (oh, ow, khw) = (g.oh(), g.ow(), g.kh * g.kw);
    cols.par_chunks_mut(oh * ow)
        .enumerate()
        .for_each(|(k, row)| {
            let (ci, ky, kx) = (k / khw, k % khw / g.kw, k % g.kw);
            let plane = &x[ci * g.h * g.w..][..g.h * g.w];
            for (oy, out) in row.chunks_exact_mut(ow).enumerate() {
                let Some(iy) = (oy * g.stride + ky).checked_sub(g.pad).filter(|&y| y < g.h) else {
                    out.fill(0.0);
                    continue;
                };
                let src = &plane[iy * g.w..][..g.w];
                for (ox, v) in out.iter_mut().enumerate() {
                    *v = (ox * g.stride + kx)
                        .checked_sub(g.pad)
                        .and_then(|ix| src.get(ix))
                        .copied()
                        .unwrap_or(0.0);
                }
            }
        });
}

/// The patch matrices of one image after another, in one buffer; a 1x1 layer's image is its
/// own.
pub(super) struct Patches {
    cols: Vec<f32>,
    in_place: bool,
}

impl Patches {
    pub(super) fn new(g: &Geometry) -> Self {
        let in_place = g.is_pointwise();
        let cols = if in_place {
            Vec::new()
        } else {
            crate::cpu::zeros(g.k() * g.oh() * g.ow())
        };
        Patches { cols, in_place }
    }

    /// The patches of `image` (`[c_in][h][w]`) as `[k][oh * ow]`.
    pub(super) fn of<'a>(&'a mut self, image: &'a [f32], g: &Geometry) -> &'a [f32] {
        if self.in_place {
            image
        } else {
            im2col(image, g, &mut self.cols);
            &self.cols
        }
    }
}

/// Adds patches `[k][oh * ow]` back onto the image `[c_in][h][w]` they would be taken from:
/// [`im2col`]'s adjoint. Each input channel is one task; its `kh * kw` rows are its own.
pub(super) fn col2im(cols: &[f32], g: &Geometry, dx: &mut [f32]) {
    let (oh, ow, khw) = (g.oh(), g.ow(), g.kh * g.kw);
    dx.par_chunks_mut(g.h * g.w)
        .enumerate()
        .for_each(|(ci, plane)| {
            for t in 0..khw {
                let (ky, kx) = (t / g.kw, t % g.kw);
                let rows = &cols[(ci * khw + t) * oh * ow..][..oh * ow];
                for (oy, src) in rows.chunks_exact(ow).enumerate() {
                    let Some(iy) = (oy * g.stride + ky).checked_sub(g.pad).filter(|&y| y < g.h)
                    else {
                        continue;
                    };
                    let dst = &mut plane[iy * g.w..][..g.w];
                    for (ox, &v) in src.iter().enumerate() {
                        if let Some(d) = (ox * g.stride + kx)
                            .checked_sub(g.pad)
                            .and_then(|ix| dst.get_mut(ix))
                        {
                            *d += v;
                        }
                    }
                }
            }
        });
}

/// A matrix read from a slice with its own row and column strides.
#[derive(Clone, Copy)]
pub(super) struct View<'a> {
    pub(super) data: &'a [f32],
    pub(super) row_stride: usize,
    pub(super) col_stride: usize,
}

impl View<'_> {
    /// Whether every element of a `rows x cols` matrix lies inside the slice.
    fn holds(&self, rows: usize, cols: usize) -> bool {
        rows == 0
            || cols == 0
            || (rows - 1) * self.row_stride + (cols - 1) * self.col_stride < self.data.len()
    }
}

/// `dst = lhs * rhs` (`dst += lhs * rhs` with `accumulate`): `lhs` is `m x depth`, `rhs`
/// `depth x n`, `dst` row-major `m x n`, over `threads` threads (the caller's own with 1).
/// [`Operands::Bf16`](super::Operands::Bf16) values multiply as bf16 pairs where the CPU has
/// AVX512_BF16 ([`super::pairs`]); f32 values (and bf16 ones elsewhere) on the `gemm` crate.
#[allow(clippy::too_many_arguments)]
pub(super) fn matmul(
    operands: super::Operands,
    dst: &mut [f32],
    (m, n, depth): (usize, usize, usize),
    lhs: View,
    rhs: View,
    accumulate: bool,
    threads: usize,
) {
    assert!(
        dst.len() == m * n && lhs.holds(m, depth) && rhs.holds(depth, n),
        "a {m}x{depth} by {depth}x{n} product out of its slices' bounds"
    );
    if m == 0 || n == 0 {
        return;
    }
    if depth == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return;
    }
    if operands == super::Operands::Bf16 && super::pairs::available() {
        super::pairs::matmul(dst, m, n, depth, lhs, rhs, accumulate);
        return;
    }
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: every element the strides reach lies inside its slice (asserted above), `dst` is
    // exclusively borrowed and no input aliases it.
    unsafe {
        gemm::gemm(
            m,
            n,
            depth,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}
