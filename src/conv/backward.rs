//! The convolution's backward pass on host slices, for training: given the gradient `gy` of
//! `y = conv(x, w) + b`, the gradients of `x`, `w` and `b`, and the forward pass of the maps
//! too small for the packed kernels. The input gradient of a stride-1 layer is itself a
//! stride-1 convolution (of `gy`, with the kernel flipped and its channel axes swapped), so it
//! runs on the forward core, Winograd included. The rest are GEMMs (the `gemm` crate, which
//! reads any strides): a strided or small layer's input gradient and forward pass against the
//! input's patches, a stride-1 layer's weight gradient tap by tap against the padded input
//! itself. No burn type appears here.

use rayon::prelude::*;

use super::correlate;
use super::patches::{Patches, View, col2im, matmul};
use super::*;

/// Maps of fewer output pixels than this run a wide layer's training passes as GEMMs against
/// patches: there the packed kernels would pack more weights than they have pixels to reuse
/// them on.
const SMALL_MAP: usize = 256;
/// Output channels from which a layer counts as wide.
const WIDE: usize = 64;

/// Whether training runs a layer's forward pass and input gradient as GEMMs
/// ([`patch_forward`]) instead of on the packed kernels: wide layers on maps of fewer than
/// [`SMALL_MAP`] output pixels, and 1x1 layers, whose input is already the GEMM's operand
/// (each measured faster so, BENCHMARKS.md; the dense layers' 3x3 convolutions into 32
/// channels are faster packed on such maps too).
pub(super) fn on_gemm(g: &Geometry, c_out: usize) -> bool {
    (g.oh() * g.ow() < SMALL_MAP && c_out >= WIDE) || g.is_pointwise()
}

/// An error unless the kernel of `g` fits its padded input.
fn check_fits(g: &Geometry) -> Result<()> {
    if g.fits() {
        return Ok(());
    }
    Err(Error::InvalidInput(format!(
        "a {}x{} convolution (padding {}) over a {}x{} input",
        g.kh, g.kw, g.pad, g.h, g.w
    )))
}

/// Checks that the kernel fits, `x` holds `n` images and `gy` their `c_out`-channel output
/// gradients.
fn check(x_len: usize, gy: &[f32], g: &Geometry, n: usize, c_out: usize) -> Result<()> {
    check_fits(g)?;
    let (plane, out) = (g.c_in * g.h * g.w, c_out * g.oh() * g.ow());
    if x_len != n * plane || gy.len() != n * out {
        return Err(Error::InvalidInput(format!(
            "a convolution's backward pass over {n} images of {}x{}x{} into {c_out} channels: \
             {x_len} input values (expected {}) and {} output gradients (expected {})",
            g.c_in,
            g.h,
            g.w,
            n * plane,
            gy.len(),
            n * out
        )));
    }
    Ok(())
}

/// The bias gradient: `gy` (`[n][c_out][pixels]`) summed over images and pixels.
pub fn bias_grad(gy: &[f32], n: usize, c_out: usize) -> Vec<f32> {
    let pixels = gy.len() / (n * c_out).max(1);
    (0..c_out)
        .into_par_iter()
        .map(|co| {
            (0..n)
                .map(|i| {
                    gy[(i * c_out + co) * pixels..][..pixels]
                        .iter()
                        .sum::<f32>()
                })
                .sum()
        })
        .collect()
}

/// The weight gradient `[c_out][c_in][kh][kw]` of `x` (`[n][c_in][h][w]`) under `gy`, summed
/// over the images: on AVX-512 (`isa`), with strides of 1 and 2 and 16 output channels or
/// more, as an outer-product GEMM over the output pixels that reads the input's rows in place
/// (`conv::correlate`); elsewhere per
/// image as `gy [c_out x pixels]` times the transposed patches of `x`, a stride-1 layer's tap
/// by tap without the patches. With [`Operands::Bf16`] the GEMMs multiply bf16 pairs where the
/// CPU has AVX512_BF16.
pub fn weight_grad(
    x: &[f32],
    gy: &[f32],
    g: &Geometry,
    n: usize,
    c_out: usize,
    isa: Isa,
    operands: Operands,
) -> Result<Vec<f32>> {
    check(x.len(), gy, g, n, c_out)?;
    let wide = c_out >= correlate::MIN_OUTPUT_CHANNELS;
    if isa == Isa::Avx512 && g.stride <= 2 && wide && correlate::available() {
        return Ok(match operands {
            Operands::F32 => correlate::weight_grad(x, gy, g, n, c_out),
            Operands::Bf16 => correlate::weight_grad_bf16(x, gy, g, n, c_out),
        });
    }
    let (k, pixels, plane) = (g.k(), g.oh() * g.ow(), g.c_in * g.h * g.w);
    if g.stride == 1 && !g.is_pointwise() {
        return Ok(weight_grad_by_tap(x, gy, g, n, c_out, operands));
    }
    let mut patches_of = Patches::new(g);
    let mut dw = vec![0f32; c_out * k];
    for i in 0..n {
        let patches = patches_of.of(&x[i * plane..][..plane], g);
        let out_grad = View {
            data: &gy[i * c_out * pixels..][..c_out * pixels],
            row_stride: pixels,
            col_stride: 1,
        };
        // The patches read transposed: row p (a pixel), column kk.
        let patches_t = View {
            data: patches,
            row_stride: 1,
            col_stride: pixels,
        };
        let threads = rayon::current_num_threads();
        matmul(
            operands,
            &mut dw,
            (c_out, k, pixels),
            out_grad,
            patches_t,
            i > 0,
            threads,
        );
    }
    Ok(dw)
}

/// [`weight_grad`] of a stride-1 layer, one GEMM per kernel tap and no patch matrix. With the
/// input zero-padded into planes of row length `wp` and the output gradient laid out with the
/// same row length (zeros past its width), the input that tap `(ky, kx)` meets at every output
/// pixel is one strided matrix: the padded planes read from offset `ky * wp + kx`. The taps
/// run in parallel, each over every image.
fn weight_grad_by_tap(
    x: &[f32],
    gy: &[f32],
    g: &Geometry,
    n: usize,
    c_out: usize,
    operands: Operands,
) -> Vec<f32> {
    let (oh, ow, khw) = (g.oh(), g.ow(), g.kh * g.kw);
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    let rows = oh * wp;
    // The last tap reads `kw - 1` values past the padded plane's end.
    let plane = hp * wp + g.kw - 1;
    let mut padded = vec![0f32; n * g.c_in * plane];
    padded
        .par_chunks_mut(plane)
        .zip(x.par_chunks(g.h * g.w))
        .for_each(|(dst, src)| {
            for (y, row) in src.chunks_exact(g.w).enumerate() {
                dst[(y + g.pad) * wp + g.pad..][..g.w].copy_from_slice(row);
            }
        });
    let mut out_grad = vec![0f32; n * c_out * rows];
    out_grad
        .par_chunks_mut(rows)
        .zip(gy.par_chunks(oh * ow))
        .for_each(|(dst, src)| {
            for (dst, src) in dst.chunks_exact_mut(wp).zip(src.chunks_exact(ow)) {
                dst[..ow].copy_from_slice(src);
            }
        });
    let taps: Vec<Vec<f32>> = (0..khw)
        .into_par_iter()
        .map(|t| {
            let offset = t / g.kw * wp + t % g.kw;
            let mut dw = vec![0f32; c_out * g.c_in];
            for i in 0..n {
                let lhs = View {
                    data: &out_grad[i * c_out * rows..][..c_out * rows],
                    row_stride: rows,
                    col_stride: 1,
                };
                // Row p (an output pixel of the padded layout), column ci.
                let rhs = View {
                    data: &padded[i * g.c_in * plane + offset..][..g.c_in * plane - offset],
                    row_stride: 1,
                    col_stride: plane,
                };
                matmul(operands, &mut dw, (c_out, g.c_in, rows), lhs, rhs, i > 0, 1);
            }
            dw
        })
        .collect();
    let mut dw = vec![0f32; c_out * g.c_in * khw];
    dw.par_chunks_mut(khw).enumerate().for_each(|(j, dst)| {
        for (t, v) in dst.iter_mut().enumerate() {
            *v = taps[t][j];
        }
    });
    dw
}

/// `conv(x, weight) + bias` (`x` `[n][c_in][h][w]`, `weight` `[c_out][c_in][kh][kw]`) as one
/// GEMM per image of the weights against the input's patches: training's forward pass of 1x1
/// layers and of wide layers on small maps (`on_gemm`); of bf16 pairs with [`Operands::Bf16`]
/// where the CPU has AVX512_BF16.
pub fn patch_forward(
    x: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
    n: usize,
    c_out: usize,
    operands: Operands,
) -> Result<Vec<f32>> {
    check_fits(g)?;
    let (k, pixels, plane) = (g.k(), g.oh() * g.ow(), g.c_in * g.h * g.w);
    if x.len() != n * plane || weight.len() != c_out * k || bias.is_some_and(|b| b.len() != c_out) {
        return Err(Error::InvalidInput(format!(
            "a convolution of {n} images of {}x{}x{} into {c_out} channels: {} input values \
             (expected {}), {} weights (expected {}), {} biases",
            g.c_in,
            g.h,
            g.w,
            x.len(),
            n * plane,
            weight.len(),
            c_out * k,
            bias.map_or(0, <[f32]>::len)
        )));
    }
    let mut patches_of = Patches::new(g);
    let mut y = crate::cpu::zeros(n * c_out * pixels);
    let weights = View {
        data: weight,
        row_stride: k,
        col_stride: 1,
    };
    let threads = rayon::current_num_threads();
    for (i, out) in y.chunks_exact_mut(c_out * pixels).enumerate() {
        let patches = View {
            data: patches_of.of(&x[i * plane..][..plane], g),
            row_stride: pixels,
            col_stride: 1,
        };
        matmul(
            operands,
            out,
            (c_out, pixels, k),
            weights,
            patches,
            false,
            threads,
        );
        if let Some(bias) = bias {
            for (row, b) in out.chunks_exact_mut(pixels).zip(bias) {
                row.iter_mut().for_each(|v| *v += b);
            }
        }
    }
    Ok(y)
}

/// The input gradient `[n][c_in][h][w]` of a convolution with weights `weight`
/// (`[c_out][c_in][kh][kw]`). A stride-1 layer with a square kernel of more than one tap that
/// `on_gemm` leaves to the packed kernels runs it as the core's forward convolution of `gy`
/// with the flipped kernel (padding `k - 1 - pad`), packed for `isa`; other layers as
/// `weight^T * gy` per image, scattered back onto the image (a GEMM of bf16 pairs with
/// [`Operands::Bf16`] where the CPU has AVX512_BF16).
pub fn input_grad(
    weight: &[f32],
    gy: &[f32],
    g: &Geometry,
    n: usize,
    c_out: usize,
    isa: Isa,
    operands: Operands,
) -> Result<Vec<f32>> {
    let plane = g.c_in * g.h * g.w;
    check(n * plane, gy, g, n, c_out)?;
    let (k, pixels) = (g.k(), g.oh() * g.ow());
    if weight.len() != c_out * k {
        return Err(Error::InvalidInput(format!(
            "convolution weights of {} values for {c_out}x{}x{}x{}",
            weight.len(),
            g.c_in,
            g.kh,
            g.kw
        )));
    }
    if g.stride == 1 && g.kh == g.kw && g.pad < g.kh && !on_gemm(g, c_out) {
        let khw = g.kh * g.kw;
        let mut flipped = crate::cpu::zeros(weight.len());
        flipped
            .par_chunks_exact_mut(c_out * khw)
            .enumerate()
            .for_each(|(ci, filters)| {
                for (co, dst) in filters.chunks_exact_mut(khw).enumerate() {
                    let taps = &weight[(co * g.c_in + ci) * khw..][..khw];
                    for (t, &v) in taps.iter().enumerate() {
                        dst[khw - 1 - t] = v;
                    }
                }
            });
        let shape = [g.c_in, c_out, g.kh, g.kw];
        let pad = g.kh - 1 - g.pad;
        let conv = PackedConv::new(&flipped, shape, None, 1, pad, Activation::Identity, isa)?
            .with_winograd(Winograd::Lazy)
            .with_operands(operands);
        let (dx, _, _) = conv.forward(gy, n, g.oh(), g.ow())?;
        return Ok(dx);
    }
    // A 1x1 layer's columns are its input gradient itself.
    let pointwise = g.is_pointwise();
    let mut cols = if pointwise {
        Vec::new()
    } else {
        crate::cpu::zeros(k * pixels)
    };
    let mut dx = crate::cpu::zeros(n * plane);
    // The weights read transposed: row kk, column co.
    let weight_t = View {
        data: weight,
        row_stride: 1,
        col_stride: k,
    };
    for i in 0..n {
        let out_grad = View {
            data: &gy[i * c_out * pixels..][..c_out * pixels],
            row_stride: pixels,
            col_stride: 1,
        };
        let threads = rayon::current_num_threads();
        if pointwise {
            let dx = &mut dx[i * plane..][..plane];
            matmul(
                operands,
                dx,
                (k, pixels, c_out),
                weight_t,
                out_grad,
                false,
                threads,
            );
            continue;
        }
        matmul(
            operands,
            &mut cols,
            (k, pixels, c_out),
            weight_t,
            out_grad,
            false,
            threads,
        );
        col2im(&cols, g, &mut dx[i * plane..][..plane]);
    }
    Ok(dx)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The direct sums, in f64.
    fn reference(
        x: &[f32],
        w: &[f32],
        gy: &[f32],
        g: &Geometry,
        n: usize,
        c_out: usize,
    ) -> (Vec<f64>, Vec<f64>) {
        let (oh, ow) = (g.oh(), g.ow());
        let mut dx = vec![0f64; x.len()];
        let mut dw = vec![0f64; w.len()];
        for i in 0..n {
            for co in 0..c_out {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let gv = gy[((i * c_out + co) * oh + oy) * ow + ox] as f64;
                        for ci in 0..g.c_in {
                            for ky in 0..g.kh {
                                for kx in 0..g.kw {
                                    let (iy, ix) = (oy * g.stride + ky, ox * g.stride + kx);
                                    if iy < g.pad || ix < g.pad {
                                        continue;
                                    }
                                    let (iy, ix) = (iy - g.pad, ix - g.pad);
                                    if iy >= g.h || ix >= g.w {
                                        continue;
                                    }
                                    let xi = ((i * g.c_in + ci) * g.h + iy) * g.w + ix;
                                    let wi = ((co * g.c_in + ci) * g.kh + ky) * g.kw + kx;
                                    dx[xi] += gv * w[wi] as f64;
                                    dw[wi] += gv * x[xi] as f64;
                                }
                            }
                        }
                    }
                }
            }
        }
        (dx, dw)
    }

    /// `conv(x, w) + b` by direct sums, in f64.
    fn forward_reference(
        x: &[f32],
        w: &[f32],
        b: &[f32],
        g: &Geometry,
        n: usize,
        c_out: usize,
    ) -> Vec<f64> {
        let (oh, ow) = (g.oh(), g.ow());
        let mut y = vec![0f64; n * c_out * oh * ow];
        for i in 0..n {
            for co in 0..c_out {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut sum = b[co] as f64;
                        for ci in 0..g.c_in {
                            for ky in 0..g.kh {
                                for kx in 0..g.kw {
                                    let (iy, ix) = (oy * g.stride + ky, ox * g.stride + kx);
                                    if iy < g.pad
                                        || ix < g.pad
                                        || iy - g.pad >= g.h
                                        || ix - g.pad >= g.w
                                    {
                                        continue;
                                    }
                                    let xi =
                                        ((i * g.c_in + ci) * g.h + iy - g.pad) * g.w + ix - g.pad;
                                    let wi = ((co * g.c_in + ci) * g.kh + ky) * g.kw + kx;
                                    sum += x[xi] as f64 * w[wi] as f64;
                                }
                            }
                        }
                        y[((i * c_out + co) * oh + oy) * ow + ox] = sum;
                    }
                }
            }
        }
        y
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn worst(got: &[f32], want: &[f64]) -> f64 {
        let scale = want.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
        got.iter()
            .zip(want)
            .map(|(&a, &b)| (a as f64 - b).abs() / scale)
            .fold(0.0, f64::max)
    }

    #[test]
    fn the_gradients_match_the_direct_sums_for_every_layer_shape() {
        eprintln!(
            "bf16 weight gradients: {}",
            if super::super::pairs::available() {
                "bf16 pairs (AVX512_BF16), and so are the GEMMs"
            } else {
                "f32 values (no AVX512_BF16 here)"
            }
        );
        // (c_in, c_out, h, w, k, stride, pad, n): the generator's and discriminator's kinds.
        let cases = [
            (5, 7, 9, 11, 3, 1, 1, 2),   // 3x3 stride 1 (dense layers, decoder)
            (6, 4, 8, 8, 1, 1, 0, 1),    // 1x1 (bottlenecks, transitions)
            (3, 5, 13, 10, 7, 2, 3, 1),  // conv0: 7x7 stride 2
            (3, 6, 12, 9, 4, 2, 1, 2),   // discriminator stem: 4x4 stride 2
            (4, 3, 11, 8, 3, 2, 1, 1),   // discriminator blocks: 3x3 stride 2
            (5, 5, 7, 6, 4, 1, 1, 1),    // discriminator conv6: 4x4 stride 1
            (9, 11, 20, 20, 3, 1, 1, 1), // enough tiles for Winograd
            // The AVX-512 weight gradient's blocks of 3, 2, 4 and 1 vectors of output
            // channels, several panels, bands and images, odd strided sizes.
            (3, 16, 10, 12, 3, 1, 1, 1),
            (5, 40, 9, 11, 3, 1, 1, 2),
            (4, 70, 8, 7, 3, 2, 1, 1),
            (3, 64, 40, 36, 3, 1, 1, 2),
            (2, 130, 5, 6, 4, 1, 1, 1),
            (1, 17, 33, 35, 7, 2, 3, 1),
        ];
        for (seed, &(c_in, c_out, h, w, k, stride, pad, n)) in cases.iter().enumerate() {
            let g = Geometry {
                c_in,
                h,
                w,
                kh: k,
                kw: k,
                stride,
                pad,
            };
            let x = values(n * c_in * h * w, 3 * seed as u32);
            let wt = values(c_out * c_in * k * k, 3 * seed as u32 + 1);
            let gy = values(n * c_out * g.oh() * g.ow(), 3 * seed as u32 + 2);
            let (dx_ref, dw_ref) = reference(&x, &wt, &gy, &g, n, c_out);
            for isa in [Isa::Portable, Isa::detect()] {
                let dx = input_grad(&wt, &gy, &g, n, c_out, isa, Operands::F32).unwrap();
                assert!(
                    worst(&dx, &dx_ref) < 1e-5,
                    "{:?} {isa:?}: input gradient",
                    cases[seed]
                );
            }
            let b = values(c_out, 3 * seed as u32 + 3);
            let y = patch_forward(&x, &wt, Some(&b), &g, n, c_out, Operands::F32).unwrap();
            let y_ref = forward_reference(&x, &wt, &b, &g, n, c_out);
            assert!(worst(&y, &y_ref) < 1e-5, "{:?}: forward", cases[seed]);
            for isa in [Isa::Portable, Isa::detect()] {
                let dw = weight_grad(&x, &gy, &g, n, c_out, isa, Operands::F32).unwrap();
                assert!(
                    worst(&dw, &dw_ref) < 1e-5,
                    "{:?} {isa:?}: weight gradient",
                    cases[seed]
                );
            }
            // On bf16 values (the pairs kernels where the CPU has AVX512_BF16): the products
            // are exact, so the sums match the direct ones over the rounded operands.
            let bf16 = super::super::bf16::rounded;
            let (xr, wr, gyr) = (bf16(&x), bf16(&wt), bf16(&gy));
            let (dx_ref, dw_ref) = reference(&xr, &wr, &gyr, &g, n, c_out);
            for isa in [Isa::Portable, Isa::detect()] {
                let dw = weight_grad(&xr, &gyr, &g, n, c_out, isa, Operands::Bf16).unwrap();
                assert!(
                    worst(&dw, &dw_ref) < 1e-5,
                    "{:?} {isa:?}: bf16 weight gradient",
                    cases[seed]
                );
                let dx = input_grad(&wr, &gyr, &g, n, c_out, isa, Operands::Bf16).unwrap();
                assert!(
                    worst(&dx, &dx_ref) < 1e-5,
                    "{:?} {isa:?}: bf16 input gradient",
                    cases[seed]
                );
            }
            let y = patch_forward(&xr, &wr, Some(&b), &g, n, c_out, Operands::Bf16).unwrap();
            let y_ref = forward_reference(&xr, &wr, &b, &g, n, c_out);
            assert!(worst(&y, &y_ref) < 1e-5, "{:?}: bf16 forward", cases[seed]);
            let db = bias_grad(&gy, n, c_out);
            let pixels = g.oh() * g.ow();
            for (co, &b) in db.iter().enumerate() {
                let want: f64 = (0..n)
                    .flat_map(|i| &gy[(i * c_out + co) * pixels..][..pixels])
                    .map(|&v| v as f64)
                    .sum();
                assert!((b as f64 - want).abs() < 1e-4, "bias gradient {co}");
            }
        }
    }

    #[test]
    fn mismatched_lengths_are_errors_not_panics() {
        use Operands::F32;
        let g = Geometry {
            c_in: 2,
            h: 4,
            w: 4,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
        };
        let gy = vec![0f32; 3 * 16];
        assert!(weight_grad(&[0.0; 31], &gy, &g, 1, 3, Isa::detect(), F32).is_err());
        assert!(input_grad(&[0.0; 10], &gy, &g, 1, 3, Isa::Portable, F32).is_err());
        assert!(input_grad(&[0.0; 54], &gy[1..], &g, 1, 3, Isa::Portable, F32).is_err());
        let x = vec![0f32; 32];
        assert!(patch_forward(&x[1..], &[0.0; 54], None, &g, 1, 3, F32).is_err());
        assert!(patch_forward(&x, &[0.0; 53], None, &g, 1, 3, F32).is_err());
        assert!(patch_forward(&x, &[0.0; 54], Some(&[0.0; 2]), &g, 1, 3, F32).is_err());
        // A kernel larger than the padded input: an error, not an underflow.
        let big = Geometry { kh: 7, kw: 7, ..g };
        assert!(weight_grad(&x, &gy, &big, 1, 3, Isa::detect(), F32).is_err());
        assert!(input_grad(&[0.0; 294], &gy, &big, 1, 3, Isa::Portable, F32).is_err());
        assert!(patch_forward(&x, &[0.0; 294], None, &big, 1, 3, F32).is_err());
    }
}
