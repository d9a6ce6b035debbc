//! A 1x1 transposed convolution as the fused 1x1 convolution it is.

use std::sync::Arc;

use burn::module::{Module, Param};
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor};

use super::Prologue;
use crate::conv::{Activation, CoreConv, PACKED_FITS, PackedConv, conv2d_weights_trained};
use crate::cpu::{host_values, on_core, trains_on_core};

/// A 1x1, stride-1 `ConvTranspose2d` without bias, stored in PyTorch's transposed layout
/// `[in, out, 1, 1]` and run as the 1x1 convolution it is (fast on every backend). Like a
/// [`super::FusedConv`], it runs its packed copy ([`Projection::pack`]) on the CPU core and
/// burn's operations elsewhere.
#[derive(Module, Debug)]
pub struct Projection {
    /// `[in, out, 1, 1]`, as `nn.ConvTranspose2d` stores it.
    pub weight: Param<Tensor<4>>,
    #[module(skip)]
    packed: Option<Arc<CoreConv>>,
}

impl Projection {
    /// A projection from `c_in` to `c_out` channels, initialised as PyTorch does.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        let bound = 1.0 / (c_out as f64).sqrt();
        Projection {
            weight: Param::from_tensor(Tensor::random(
                [c_in, c_out, 1, 1],
                burn::tensor::Distribution::Uniform(-bound, bound),
                device,
            )),
            packed: None,
        }
    }

    /// Packs it for the CPU core with `prologue` applied as the input is packed (a no-op off
    /// burn-flex). A BatchNorm prologue is not needed by any model and not packed.
    pub fn pack(self, prologue: Prologue) -> Self {
        let packed = (|| {
            let w = self.weight.val().swap_dims(0, 1);
            if !on_core(&w) {
                return None;
            }
            let shape = w.dims();
            let w = host_values(w)?;
            let conv = CoreConv::new(PackedConv::new_folded(
                &w,
                shape,
                None,
                None,
                1,
                0,
                Activation::Identity,
            )?);
            match prologue {
                Prologue::None => Some(conv),
                Prologue::Relu => conv.with_relu_prologue(),
                Prologue::NormRelu(_) => None,
            }
        })();
        Projection {
            packed: packed.map(Arc::new),
            ..self
        }
    }

    /// `conv_transpose2d(prologue(x), weight)`: on the CPU core, the packed copy, which holds
    /// the prologue it was packed with; in training on the core, the core's autodiff operation.
    pub fn forward_with(&self, prologue: Prologue, x: Tensor<4>) -> Tensor<4> {
        if let Some(core) = self.packed.as_deref().filter(|_| on_core(&x)) {
            return core.forward(x).expect(PACKED_FITS);
        }
        let w = self.weight.val().swap_dims(0, 1);
        if trains_on_core(&x) {
            return conv2d_weights_trained(prologue.apply(x), w, None, 1, 0);
        }
        conv2d(
            prologue.apply(x),
            w,
            None,
            ConvOptions::new([1, 1], [0, 0], [1, 1], 1),
        )
    }

    /// `conv_transpose2d(x, weight)`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_with(Prologue::None, x)
    }
}
