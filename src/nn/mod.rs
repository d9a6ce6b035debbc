//! What the models are built of above the operations: the fused convolution that chooses
//! between the CPU core and burn's operations ([`FusedConv`]), the training BatchNorm with its
//! activation ([`batch_norm_act`]) and LeakyReLU ([`leaky_relu_act`]), the inference forms that
//! keep a block's activations in one buffer ([`in_place`]) or run a chain of convolutions
//! ([`bands`]) or a convolution and its pool ([`conv_pool`]) a band of rows at a time, and the
//! precondition of the models' inputs.

pub mod bands;
pub mod conv_pool;
mod fused_conv;
pub mod in_place;
mod projection;
mod trained;

pub use fused_conv::{FusedConv, Prologue, stack};
pub use projection::Projection;
pub use trained::{CoreTrainOps, batch_norm_act, leaky_relu_act};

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
