//! The generator's decoder blocks; no BatchNorm anywhere in the decoder.

use burn::module::{Module, Param};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::activation::relu;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor};

use crate::conv::{
    Activation, CoreConv, Cores, PackedConv, Winograd, chain, pack_all, share_weight,
};
use crate::cpu::on_core;
use crate::ops::{add_relu_inference, upsample2};

fn conv3x3(c_in: usize, c_out: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .with_bias(false)
        .init(device)
}

/// `conv2(relu(conv1(x)))`, with a ReLU on `x` first when `relu_input`, packed for the CPU
/// core (the decoder's two-convolution blocks), its 3x3 convolutions in the `winograd` forms;
/// the burn weights then come from the packed copies when read (see [`share_weight`]).
fn relu_pair(
    conv1: &mut Conv2d,
    conv2: &mut Conv2d,
    relu_input: bool,
    winograd: Winograd,
) -> Cores<2> {
    let pack = |conv: &Conv2d, act| {
        PackedConv::from_conv2d(conv, act).map(|c| CoreConv::new(c.with_winograd(winograd)))
    };
    let first = pack(conv1, Activation::Relu)?;
    let first = if relu_input {
        first.with_relu_prologue()?
    } else {
        first
    };
    let cores = pack_all([Some(first), pack(conv2, Activation::Identity)]);
    share_weight(conv1, cores.as_ref(), 0);
    share_weight(conv2, cores.as_ref(), 1);
    cores
}

/// `BottleneckBlock(in, out)`: outputs `cat(x, conv2(relu(conv1(relu(x)))))`, in + out channels.
#[derive(Module, Debug)]
pub struct BottleneckBlock {
    /// 1x1, in -> 4 out.
    pub conv1: Conv2d,
    /// 3x3, 4 out -> out.
    pub conv2: Conv2d,
    /// Inference form for the CPU core: ReLU, conv1 + ReLU, conv2.
    #[module(skip)]
    pub core: Cores<2>,
}

impl BottleneckBlock {
    /// A block adding `c_out` channels to `c_in`.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        BottleneckBlock {
            conv1: Conv2dConfig::new([c_in, 4 * c_out], [1, 1])
                .with_bias(false)
                .init(device),
            conv2: conv3x3(4 * c_out, c_out, device),
            core: None,
        }
    }

    /// Packs the block for the CPU core, its 3x3 convolution in the `winograd` forms (a no-op
    /// off burn-flex).
    pub fn for_inference(mut self, winograd: Winograd) -> Self {
        self.core = relu_pair(&mut self.conv1, &mut self.conv2, true, winograd);
        self
    }

    /// `cat(x, conv2(relu(conv1(relu(x)))))`, on the CPU core where it was packed.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if let Some(core) = self.core.as_deref().filter(|_| on_core(&x)) {
            return Tensor::cat(vec![x.clone(), chain(core, x)], 1);
        }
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
    /// Inference form for the CPU core: ReLU in front of the projection.
    #[module(skip)]
    pub core: Cores<1>,
}

impl TransitionBlock {
    /// A block from `c_in` to `c_out` channels, doubling the resolution.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        TransitionBlock {
            conv1: Projection::new(c_in, c_out, device),
            core: None,
        }
    }

    /// Packs the block for the CPU core (a no-op off burn-flex).
    pub fn for_inference(mut self) -> Self {
        self.core = (|| {
            let w = self.conv1.weight.val().swap_dims(0, 1);
            if !on_core(&w) {
                return None;
            }
            let shape = w.dims();
            let w = w.into_data().try_into_vec::<f32>().ok()?;
            let conv = PackedConv::new_folded(&w, shape, None, None, 1, 0, Activation::Identity)?;
            pack_all([CoreConv::new(conv).with_relu_prologue()])
        })();
        self
    }

    /// `nearest_upsample_x2(conv1(relu(x)))`, on the CPU core where it was packed.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if let Some(core) = self.core.as_deref().filter(|_| on_core(&x)) {
            return upsample2(chain(core, x));
        }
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
    /// Inference form for the CPU core: conv1 + ReLU, conv2.
    #[module(skip)]
    pub core: Cores<2>,
}

impl BasicResBlock {
    /// A residual block on `c` channels.
    pub fn new(c: usize, device: &Device) -> Self {
        BasicResBlock {
            conv1: conv3x3(c, c, device),
            conv2: conv3x3(c, c, device),
            core: None,
        }
    }

    /// Packs the block for the CPU core, both convolutions in the `winograd` forms (a no-op
    /// off burn-flex).
    pub fn for_inference(mut self, winograd: Winograd) -> Self {
        self.core = relu_pair(&mut self.conv1, &mut self.conv2, false, winograd);
        self
    }

    /// `relu(x + conv2(relu(conv1(x))))`, on the CPU core where it was packed.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if let Some(core) = self.core.as_deref().filter(|_| on_core(&x)) {
            return add_relu_inference(&x, chain(core, x.clone()));
        }
        relu(x.clone() + self.conv2.forward(relu(self.conv1.forward(x))))
    }
}
