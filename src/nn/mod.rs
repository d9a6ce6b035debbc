//! What the models share above the operations: the precondition of their inputs.

use burn::tensor::Tensor;

use crate::error::{Error, Result};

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
