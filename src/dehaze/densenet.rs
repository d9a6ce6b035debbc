//! The DenseNet-121 parts the generator's encoder uses, with torchvision's names
//! (`denselayerN.{norm1,conv1,norm2,conv2}`, transitions `{norm,conv}`), BatchNorm eps 1e-5.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::Conv2dConfig;
use burn::nn::pool::{AvgPool2d, AvgPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor};

use crate::conv::{Activation, Winograd};
use crate::nn::{FusedConv, Prologue, in_place};

/// DenseNet-121's growth rate: channels each dense layer adds.
pub const GROWTH: usize = 32;
/// Bottleneck width multiplier of a dense layer (`bn_size`).
pub const BN_SIZE: usize = 4;

/// One dense layer: BN-ReLU-Conv1x1 (to 128) then BN-ReLU-Conv3x3 (to 32). Packed for the CPU
/// core ([`DenseLayer::for_inference`]), norm1 + ReLU run in front of conv1 as its input is
/// packed and norm2 + ReLU are folded into conv1's output, so conv2 reads its input as it is.
#[derive(Module, Debug)]
pub struct DenseLayer {
    /// BatchNorm on the concatenated input.
    pub norm1: BatchNorm,
    /// 1x1 bottleneck conv.
    pub conv1: FusedConv,
    /// BatchNorm on the bottleneck.
    pub norm2: BatchNorm,
    /// 3x3 conv producing the new features.
    pub conv2: FusedConv,
}

impl DenseLayer {
    fn new(c_in: usize, device: &Device) -> Self {
        let mid = BN_SIZE * GROWTH;
        let conv1 = Conv2dConfig::new([c_in, mid], [1, 1])
            .with_bias(false)
            .init(device);
        let conv2 = Conv2dConfig::new([mid, GROWTH], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(device);
        DenseLayer {
            norm1: BatchNormConfig::new(c_in).init(device),
            // The ReLU after norm2 is conv1's activation.
            conv1: FusedConv::new(conv1, Activation::Relu),
            norm2: BatchNormConfig::new(mid).init(device),
            conv2: FusedConv::new(conv2, Activation::Identity),
        }
    }

    /// Packs the layer for the CPU core with both norms folded (inference only: the norms'
    /// running statistics are baked in), the 3x3 convolution in the `winograd` forms. A no-op
    /// off burn-flex.
    pub fn for_inference(self, winograd: Winograd) -> Self {
        let conv1 = self.conv1.pack(
            Prologue::NormRelu(&self.norm1),
            Some(&self.norm2),
            Winograd::Off,
        );
        DenseLayer {
            conv1,
            conv2: self.conv2.pack(Prologue::None, None, winograd),
            ..self
        }
    }

    /// The layer's new features (not concatenated).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self
            .conv1
            .forward_with(Prologue::NormRelu(&self.norm1), Some(&self.norm2), x);
        self.conv2.forward(y)
    }
}
/// Config of a [`DenseBlock`].
#[derive(Config, Debug)]
pub struct DenseBlockConfig {
    /// Input channels.
    pub c_in: usize,
    /// Number of dense layers (6, 12, 24 in DenseNet-121's first three blocks).
    pub layers: usize,
}

impl DenseBlockConfig {
    /// Builds the block with freshly initialised weights.
    pub fn init(&self, device: &Device) -> DenseBlock {
        DenseBlock {
            layers: (0..self.layers)
                .map(|i| DenseLayer::new(self.c_in + i * GROWTH, device))
                .collect(),
        }
    }

    /// Channels the block outputs.
    pub fn c_out(&self) -> usize {
        self.c_in + self.layers * GROWTH
    }
}

/// A dense block: each layer sees every earlier output (`layers.{i}` is torchvision's
/// `denselayer{i+1}`).
#[derive(Module, Debug)]
pub struct DenseBlock {
    /// The dense layers.
    pub layers: Vec<DenseLayer>,
}

impl DenseBlock {
    /// Every layer in its inference form (see [`DenseLayer::for_inference`]).
    pub fn for_inference(self, winograd: Winograd) -> Self {
        DenseBlock {
            layers: self
                .layers
                .into_iter()
                .map(|l| l.for_inference(winograd))
                .collect(),
        }
    }

    /// Input and every layer's features, concatenated.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let packed: Vec<_> = self
            .layers
            .iter()
            .map(|l| Some([l.conv1.packed()?, l.conv2.packed()?]))
            .collect();
        if let Some(y) = in_place::dense_block(&packed, &x) {
            return y;
        }
        self.layers.iter().fold(x, |features, layer| {
            let new = layer.forward(features.clone());
            Tensor::cat(vec![features, new], 1)
        })
    }
}

/// A DenseNet transition: BN-ReLU-Conv1x1 then 2x2 average pooling.
#[derive(Module, Debug)]
pub struct DenseTransition {
    /// The BatchNorm before the ReLU and the 1x1 convolution (`norm`).
    pub norm: BatchNorm,
    /// 1x1 conv halving the channels.
    pub conv: FusedConv,
    /// 2x2, stride-2 average pool.
    pub pool: AvgPool2d,
}

impl DenseTransition {
    /// A transition from `c_in` to `c_out` channels.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        let conv = Conv2dConfig::new([c_in, c_out], [1, 1])
            .with_bias(false)
            .init(device);
        DenseTransition {
            norm: BatchNormConfig::new(c_in).init(device),
            conv: FusedConv::new(conv, Activation::Identity),
            pool: AvgPool2dConfig::new([2, 2]).init(),
        }
    }

    /// Packs the transition for the CPU core with the norm folded (inference only).
    pub fn for_inference(self) -> Self {
        let conv = self
            .conv
            .pack(Prologue::NormRelu(&self.norm), None, Winograd::Off);
        DenseTransition { conv, ..self }
    }

    /// `pool(conv(relu(norm(x))))`; on the CPU core `conv(pool(relu(norm(x))))`, the same to
    /// rounding at a quarter of the convolution's arithmetic.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.conv
            .forward_pooled(Prologue::NormRelu(&self.norm), &self.pool, x)
    }
}
