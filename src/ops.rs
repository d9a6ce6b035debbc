//! Small tensor operations several models share.

use burn::tensor::{Tensor, TensorData};

use crate::error::{Error, Result};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

/// Nearest-neighbour upsampling by 2, as PyTorch's `'nearest'` (`nn.Upsample(None, 2)`).
/// On the CPU backend each row is doubled and written twice on the host buffer (burn-flex's
/// generic interpolation copies one element at a time).
pub fn upsample2(x: Tensor<4>) -> Tensor<4> {
    use rayon::prelude::*;
    let [n, c, h, w] = x.dims();
    if crate::conv::on_core(&x) && h > 0 && w > 0 {
        let doubled = crate::conv::with_host_values(&x, |v| {
            let mut out = vec![0f32; n * c * 4 * h * w];
            out.par_chunks_mut(4 * h * w)
                .zip(v.par_chunks(h * w))
                .for_each(|(plane, src)| {
                    for (rows, row) in plane.chunks_exact_mut(4 * w).zip(src.chunks_exact(w)) {
                        let (top, bottom) = rows.split_at_mut(2 * w);
                        for (pair, &v) in top.chunks_exact_mut(2).zip(row) {
                            pair.fill(v);
                        }
                        bottom.copy_from_slice(top);
                    }
                });
            out
        });
        if let Some(out) = doubled {
            let device = x.device();
            return Tensor::from_data(TensorData::new(out, [n, c, 2 * h, 2 * w]), &device);
        }
    }
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([2 * h, 2 * w]),
    )
}

/// `cat([x, p(x), p(p(x)), ...], 1)` with `p` a `kernel x kernel`, stride-1 max pool padded to
/// keep the size (YOLOv5's SPPF), `times` pools; on the CPU backend only (`None` elsewhere):
/// separable row and column maxima written straight into the concatenation, where burn-flex's
/// pool compares one element at a time. NaN propagates, as in PyTorch.
pub fn pooled_concat(x: &Tensor<4>, kernel: usize, times: usize) -> Option<Tensor<4>> {
    use rayon::prelude::*;
    let [n, c, h, w] = x.dims();
    let hw = h * w;
    if !crate::conv::on_core(x) || hw == 0 || kernel.is_multiple_of(2) {
        return None;
    }
    let r = kernel / 2;
    let slots = times + 1;
    let mut out = vec![0f32; n * slots * c * hw];
    crate::conv::with_host_values(x, |v| {
        for (dst, src) in out
            .chunks_exact_mut(slots * c * hw)
            .zip(v.chunks_exact(c * hw))
        {
            dst[..c * hw].copy_from_slice(src);
        }
    })?;
    let nan_max = |a: f32, b: f32| if a.is_nan() || a > b { a } else { b };
    for image in out.chunks_exact_mut(slots * c * hw) {
        for t in 1..slots {
            let (done, rest) = image.split_at_mut(t * c * hw);
            let src = &done[(t - 1) * c * hw..];
            rest[..c * hw]
                .par_chunks_mut(hw)
                .zip(src.par_chunks(hw))
                .for_each(|(dst, src)| {
                    let mut rows = vec![f32::NEG_INFINITY; hw];
                    for (row_out, row) in rows.chunks_exact_mut(w).zip(src.chunks_exact(w)) {
                        for (x, o) in row_out.iter_mut().enumerate() {
                            let window = &row[x.saturating_sub(r)..(x + r + 1).min(w)];
                            *o = window.iter().fold(f32::NEG_INFINITY, |m, &v| nan_max(v, m));
                        }
                    }
                    for y in 0..h {
                        let (lo, hi) = (y.saturating_sub(r), (y + r + 1).min(h));
                        let out_row = &mut dst[y * w..][..w];
                        out_row.copy_from_slice(&rows[lo * w..][..w]);
                        for yy in lo + 1..hi {
                            for (o, &v) in out_row.iter_mut().zip(&rows[yy * w..][..w]) {
                                *o = nan_max(v, *o);
                            }
                        }
                    }
                });
        }
    }
    let device = x.device();
    Some(Tensor::from_data(
        TensorData::new(out, [n, slots * c, h, w]),
        &device,
    ))
}

/// Checks a model input is `[B, 3, H, W]` with H and W positive multiples of 32, the
/// constraint of every model here that downsamples by 32.
pub fn check_image_batch(x: &Tensor<4>, model: &str) -> Result<()> {
    let [_, c, h, w] = x.dims();
    if c != 3 || h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 {
        return Err(Error::InvalidInput(format!(
            "{model} takes [B, 3, H, W] with H and W positive multiples of 32, got {:?}",
            x.dims()
        )));
    }
    Ok(())
}

/// `exp(x)` for f32 in straight-line arithmetic the compiler vectorises: `2^n * p(r)` with
/// `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and a degree-6 polynomial (relative error about 2e-7,
/// flushed to 0 / saturated outside [-87, 88]).
#[inline(always)]
fn exp_poly(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by adding and subtracting 1.5 * 2^23: plain float arithmetic, where
    // `f32::round` is a libm call on baseline x86-64 and stops the loop from vectorising. The
    // sum's low mantissa bits are then `n` itself, so `2^n` is built with integer arithmetic
    // on the bits, not with a (saturating, scalar) float-to-int cast.
    const SHIFT: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    // ln 2 split in two for an exact reduction.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_41 + r * (0.008_333_5 + r * 0.001_392_9)))));
    let n_bits = t.to_bits().wrapping_sub(SHIFT.to_bits());
    p * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

/// SiLU, `x * sigmoid(x)`, for inference. On the CPU backend (burn-flex) it runs in place on
/// the host buffer with a vectorised exponential, split over threads: flex's generic unary
/// path computes `exp` one scalar at a time and makes three passes, which a profile of
/// yolov5s@640 showed as 40 % of the forward. Elsewhere (GPU, autodiff) it is burn's `silu`.
pub fn silu_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, silu_in_place, burn::tensor::activation::silu)
}

/// The logistic sigmoid for inference, as [`silu_inference`] does SiLU: in place with the
/// vectorised exponential on the CPU backend, burn's `sigmoid` elsewhere.
pub fn sigmoid_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, sigmoid_in_place, burn::tensor::activation::sigmoid)
}

/// `f` over the host buffer of an f32 burn-flex tensor, split over threads; `fallback`
/// (burn's op) elsewhere.
fn map_in_place<const D: usize>(
    x: Tensor<D>,
    f: fn(&mut [f32]),
    fallback: fn(Tensor<D>) -> Tensor<D>,
) -> Tensor<D> {
    use rayon::prelude::*;
    let device = x.device();
    if device != burn::tensor::Device::flex() || x.dtype() != burn::tensor::DType::F32 {
        return fallback(x);
    }
    let shape = x.shape();
    let mut v = x
        .into_data()
        .try_into_vec::<f32>()
        .expect("an f32 tensor reads back as f32");
    v.par_chunks_mut(16 * 1024).for_each(f);
    Tensor::from_data(burn::tensor::TensorData::new(v, shape), &device)
}

/// SiLU over a slice, in place, with the vectorised exponential (see [`silu_inference`]).
pub fn silu_in_place(values: &mut [f32]) {
    #[inline(always)]
    fn silu(values: &mut [f32]) {
        for x in values {
            *x /= 1.0 + exp_poly(-*x);
        }
    }
    multiversion(values, silu)
}

/// The logistic sigmoid over a slice, in place (see [`sigmoid_inference`]).
pub fn sigmoid_in_place(values: &mut [f32]) {
    #[inline(always)]
    fn sigmoid(values: &mut [f32]) {
        for x in values {
            *x = 1.0 / (1.0 + exp_poly(-*x));
        }
    }
    multiversion(values, sigmoid)
}

/// Runs an element-wise loop compiled for AVX-512 or AVX2 where the CPU has them: the crate
/// itself targets baseline x86-64, whose SSE2 code runs it at a quarter of the width.
/// `body` is a generic (a function item, inlined), not a pointer, so each copy compiles it
/// for its own instruction set.
#[inline(always)]
fn multiversion<F: Fn(&mut [f32]) + Copy>(values: &mut [f32], body: F) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512<F: Fn(&mut [f32])>(values: &mut [f32], body: F) {
            body(values)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2<F: Fn(&mut [f32])>(values: &mut [f32], body: F) {
            body(values)
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the feature, just checked.
            return unsafe { avx512(values, body) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { avx2(values, body) };
        }
    }
    body(values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooled_concatenation_equals_burns_pools_and_cat() {
        use burn::nn::PaddingConfig2d;
        use burn::nn::pool::MaxPool2dConfig;
        let device = burn::tensor::Device::flex();
        let x = Tensor::<4>::random([2, 3, 9, 7], burn::tensor::Distribution::Default, &device);
        let pool = MaxPool2dConfig::new([5, 5])
            .with_strides([1, 1])
            .with_padding(PaddingConfig2d::Explicit(2, 2, 2, 2))
            .init();
        let y1 = pool.forward(x.clone());
        let y2 = pool.forward(y1.clone());
        let y3 = pool.forward(y2.clone());
        let burns = Tensor::cat(vec![x.clone(), y1, y2, y3], 1).into_data();
        let ours = pooled_concat(&x, 5, 3).unwrap().into_data();
        assert_eq!(ours.shape(), burns.shape());
        assert_eq!(
            ours.as_slice::<f32>().unwrap(),
            burns.as_slice::<f32>().unwrap()
        );
    }

    #[test]
    fn upsampling_on_the_host_equals_burns_nearest() {
        let device = burn::tensor::Device::flex();
        let x = Tensor::<4>::random([2, 3, 5, 7], burn::tensor::Distribution::Default, &device);
        let ours = upsample2(x.clone()).into_data();
        let burns = interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([10, 14]),
        )
        .into_data();
        assert_eq!(ours.shape(), burns.shape());
        assert_eq!(
            ours.as_slice::<f32>().unwrap(),
            burns.as_slice::<f32>().unwrap()
        );
    }

    #[test]
    fn polynomial_exp_and_silu_match_the_library_ones() {
        let mut worst = 0f32;
        for i in -20000..=20000 {
            let x = i as f32 / 500.0;
            let (a, b) = (exp_poly(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
        }
        assert!(worst < 5e-7, "exp relative error {worst}");
        // Saturated, never NaN or infinite, outside the range.
        let (lo, hi) = (exp_poly(-200.0), exp_poly(200.0));
        assert!(
            (0.0..1e-37).contains(&lo) && hi.is_finite() && hi > 1e38,
            "{lo} {hi}"
        );
        let device = burn::tensor::Device::flex();
        let xs: Vec<f32> = (-400..400).map(|i| i as f32 / 20.0).collect();
        let t = Tensor::<1>::from_floats(xs.as_slice(), &device);
        let fast = silu_inference(t.clone())
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        let reference = burn::tensor::activation::silu(t.clone())
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        for ((x, a), b) in xs.iter().zip(&fast).zip(&reference) {
            assert!(
                (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                "silu({x}): {a} vs {b}"
            );
        }
        let fast = sigmoid_inference(t.clone())
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        let reference = burn::tensor::activation::sigmoid(t)
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        for ((x, a), b) in xs.iter().zip(&fast).zip(&reference) {
            assert!((a - b).abs() <= 1e-6, "sigmoid({x}): {a} vs {b}");
        }
    }
}
