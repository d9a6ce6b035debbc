//! The generator's decoder blocks; no BatchNorm anywhere in the decoder.

use burn::module::{Module, Param};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::activation::relu;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor};

use crate::ops::upsample2;

fn conv3x3(c_in: usize, c_out: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .with_bias(false)
        .init(device)
}

/// `BottleneckBlock(in, out)`: outputs `cat(x, conv2(relu(conv1(relu(x)))))`, in + out channels.
#[derive(Module, Debug)]
pub struct BottleneckBlock {
    /// 1x1, in -> 4 out.
    pub conv1: Conv2d,
    /// 3x3, 4 out -> out.
    pub conv2: Conv2d,
}

impl BottleneckBlock {
    /// A block adding `c_out` channels to `c_in`.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        BottleneckBlock {
            conv1: Conv2dConfig::new([c_in, 4 * c_out], [1, 1])
                .with_bias(false)
                .init(device),
            conv2: conv3x3(4 * c_out, c_out, device),
        }
    }

    /// See the type.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self
            .conv2
            .forward(relu(self.conv1.forward(relu(x.clone()))));
        Tensor::cat(vec![x, y], 1)
    }
}

/// A 1x1, stride-1 `ConvTranspose2d` without bias, stored in PyTorch's transposed layout
/// `[in, out, 1, 1]` and run as the 1x1 convolution it is (fast on every backend).
#[derive(Module, Debug)]
pub struct Projection {
    /// `[in, out, 1, 1]`, as `nn.ConvTranspose2d` stores it.
    pub weight: Param<Tensor<4>>,
}

impl Projection {
    fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        let bound = 1.0 / (c_out as f64).sqrt();
        Projection {
            weight: Param::from_tensor(Tensor::random(
                [c_in, c_out, 1, 1],
                burn::tensor::Distribution::Uniform(-bound, bound),
                device,
            )),
        }
    }

    /// `conv_transpose2d(x, weight)`, i.e. a 1x1 conv with the weight's first two axes swapped.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let w = self.weight.val().swap_dims(0, 1);
        conv2d(x, w, None, ConvOptions::new([1, 1], [0, 0], [1, 1], 1))
    }
}

/// `TransitionBlock(in, out)`: `nearest_upsample_x2(conv1(relu(x)))`.
#[derive(Module, Debug)]
pub struct TransitionBlock {
    /// The 1x1 transposed-conv projection.
    pub conv1: Projection,
}

impl TransitionBlock {
    /// A block from `c_in` to `c_out` channels, doubling the resolution.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        TransitionBlock {
            conv1: Projection::new(c_in, c_out, device),
        }
    }

    /// See the type.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        upsample2(self.conv1.forward(relu(x)))
    }
}

/// `BasicResBlock(c)`: `relu(x + conv2(relu(conv1(x))))`.
#[derive(Module, Debug)]
pub struct BasicResBlock {
    /// First 3x3 conv.
    pub conv1: Conv2d,
    /// Second 3x3 conv.
    pub conv2: Conv2d,
}

impl BasicResBlock {
    /// A residual block on `c` channels.
    pub fn new(c: usize, device: &Device) -> Self {
        BasicResBlock {
            conv1: conv3x3(c, c, device),
            conv2: conv3x3(c, c, device),
        }
    }

    /// See the type.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(x.clone() + self.conv2.forward(relu(self.conv1.forward(x))))
    }
}
