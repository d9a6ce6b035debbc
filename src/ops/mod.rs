//! Tensor operations the models share, split by concern: pooling, upsampling, activations.
//! Each runs on the CPU backend's host buffer where it can (`crate::cpu`) and is burn's
//! operation elsewhere.

mod activation;
mod pool;
mod upsample;

pub use activation::{
    add_relu_inference, leaky_relu_inference, sigmoid_inference, silu_inference, tanh_inference,
};
pub use pool::{MaxPoolRows, avg_pool, avg_pool_with_prologue, max_pool, pooled_concat};
pub use upsample::{upsample2, upsample2_cat};

#[cfg(test)]
pub(crate) mod tests {
    use burn::tensor::Tensor;

    /// Asserts two tensors hold the same shape and exactly the same values.
    pub(crate) fn assert_same(ours: Tensor<4>, burns: Tensor<4>) {
        let (ours, burns) = (ours.into_data(), burns.into_data());
        assert_eq!(ours.shape(), burns.shape());
        assert_eq!(
            ours.as_slice::<f32>().unwrap(),
            burns.as_slice::<f32>().unwrap()
        );
    }
}
