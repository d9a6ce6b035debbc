//! The generator's decoder blocks; no BatchNorm anywhere in the decoder.

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::{Device, Tensor};

use crate::conv::{Activation, Winograd};
use crate::nn::{FusedConv, Projection, Prologue};
use crate::ops::{add_relu_inference, upsample2};

fn conv3x3(c_in: usize, c_out: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .with_bias(false)
        .init(device)
}

/// `BottleneckBlock(in, out)`: outputs `cat(x, conv2(relu(conv1(relu(x)))))`, in + out channels.
#[derive(Module, Debug)]
pub struct BottleneckBlock {
    /// 1x1, in -> 4 out, and its ReLU.
    pub conv1: FusedConv,
    /// 3x3, 4 out -> out.
    pub conv2: FusedConv,
}

impl BottleneckBlock {
    /// A block adding `c_out` channels to `c_in`.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        let conv1 = Conv2dConfig::new([c_in, 4 * c_out], [1, 1])
            .with_bias(false)
            .init(device);
        BottleneckBlock {
            conv1: FusedConv::new(conv1, Activation::Relu),
            conv2: FusedConv::new(conv3x3(4 * c_out, c_out, device), Activation::Identity),
        }
    }

    /// Packs the block for the CPU core, its 3x3 convolution in the `winograd` forms (a no-op
    /// off burn-flex).
    pub fn for_inference(self, winograd: Winograd) -> Self {
        BottleneckBlock {
            conv1: self.conv1.pack(Prologue::Relu, None, Winograd::Off),
            conv2: self.conv2.pack(Prologue::None, None, winograd),
        }
    }

    /// `cat(x, conv2(relu(conv1(relu(x)))))`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self
            .conv2
            .forward(self.conv1.forward_with(Prologue::Relu, None, x.clone()));
        Tensor::cat(vec![x, y], 1)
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

    /// Packs the block for the CPU core (a no-op off burn-flex).
    pub fn for_inference(self) -> Self {
        TransitionBlock {
            conv1: self.conv1.pack(Prologue::Relu),
        }
    }

    /// `nearest_upsample_x2(conv1(relu(x)))`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        upsample2(self.conv1.forward_with(Prologue::Relu, x))
    }
}

/// `BasicResBlock(c)`: `relu(x + conv2(relu(conv1(x))))`.
#[derive(Module, Debug)]
pub struct BasicResBlock {
    /// First 3x3 conv, and its ReLU.
    pub conv1: FusedConv,
    /// Second 3x3 conv.
    pub conv2: FusedConv,
}

impl BasicResBlock {
    /// A residual block on `c` channels.
    pub fn new(c: usize, device: &Device) -> Self {
        BasicResBlock {
            conv1: FusedConv::new(conv3x3(c, c, device), Activation::Relu),
            conv2: FusedConv::new(conv3x3(c, c, device), Activation::Identity),
        }
    }

    /// Packs the block for the CPU core, both convolutions in the `winograd` forms (a no-op
    /// off burn-flex).
    pub fn for_inference(self, winograd: Winograd) -> Self {
        BasicResBlock {
            conv1: self.conv1.pack(Prologue::None, None, winograd),
            conv2: self.conv2.pack(Prologue::None, None, winograd),
        }
    }

    /// `relu(x + conv2(relu(conv1(x))))`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.conv2.forward(self.conv1.forward(x.clone()));
        add_relu_inference(&x, y)
    }
}
