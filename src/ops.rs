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
