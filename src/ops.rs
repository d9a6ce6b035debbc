//! Small tensor operations several models share.

use burn::tensor::Tensor;

use crate::error::{Error, Result};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

/// Nearest-neighbour upsampling by 2, as PyTorch's `'nearest'` (`nn.Upsample(None, 2)`).
pub fn upsample2(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([2 * h, 2 * w]),
    )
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
    // `f32::round` is a libm call on baseline x86-64 and stops the loop from vectorising.
    const SHIFT: f32 = 12_582_912.0;
    let n = (x * std::f32::consts::LOG2_E + SHIFT) - SHIFT;
    // ln 2 split in two for an exact reduction.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_41 + r * (0.008_333_5 + r * 0.001_392_9)))));
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// SiLU, `x * sigmoid(x)`, for inference. On the CPU backend (burn-flex) it runs in place on
/// the host buffer with a vectorised exponential, split over threads: flex's generic unary
/// path computes `exp` one scalar at a time and makes three passes, which a profile of
/// yolov5s@640 showed as 40 % of the forward. Elsewhere (GPU, autodiff) it is burn's `silu`.
pub fn silu_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    use rayon::prelude::*;
    let device = x.device();
    if device != burn::tensor::Device::flex() || x.dtype() != burn::tensor::DType::F32 {
        return burn::tensor::activation::silu(x);
    }
    let shape = x.shape();
    let mut v = x
        .into_data()
        .try_into_vec::<f32>()
        .expect("an f32 tensor reads back as f32");
    v.par_chunks_mut(16 * 1024).for_each(|chunk| {
        for x in chunk {
            *x /= 1.0 + exp_poly(-*x);
        }
    });
    Tensor::from_data(burn::tensor::TensorData::new(v, shape), &device)
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let reference = burn::tensor::activation::silu(t)
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        for ((x, a), b) in xs.iter().zip(&fast).zip(&reference) {
            assert!(
                (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                "silu({x}): {a} vs {b}"
            );
        }
    }
}
