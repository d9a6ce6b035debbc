//! The DenseNet-121 parts the generator's encoder uses, with torchvision's names
//! (`denselayerN.{norm1,conv1,norm2,conv2}`, transitions `{norm,conv}`), BatchNorm eps 1e-5.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{AvgPool2d, AvgPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// DenseNet-121's growth rate: channels each dense layer adds.
pub const GROWTH: usize = 32;
/// Bottleneck width multiplier of a dense layer (`bn_size`).
pub const BN_SIZE: usize = 4;

/// One dense layer: BN-ReLU-Conv1x1 (to 128) then BN-ReLU-Conv3x3 (to 32).
#[derive(Module, Debug)]
pub struct DenseLayer {
    /// BatchNorm on the concatenated input.
    pub norm1: BatchNorm,
    /// 1x1 bottleneck conv.
    pub conv1: Conv2d,
    /// BatchNorm on the bottleneck.
    pub norm2: BatchNorm,
    /// 3x3 conv producing the new features.
    pub conv2: Conv2d,
}

impl DenseLayer {
    fn new(c_in: usize, device: &Device) -> Self {
        let mid = BN_SIZE * GROWTH;
        DenseLayer {
            norm1: BatchNormConfig::new(c_in).init(device),
            conv1: Conv2dConfig::new([c_in, mid], [1, 1])
                .with_bias(false)
                .init(device),
            norm2: BatchNormConfig::new(mid).init(device),
            conv2: Conv2dConfig::new([mid, GROWTH], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(device),
        }
    }

    /// The layer's new features (not concatenated).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.conv1.forward(relu(self.norm1.forward(x)));
        self.conv2.forward(relu(self.norm2.forward(y)))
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
    /// Input and every layer's features, concatenated.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.layers.iter().fold(x, |features, layer| {
            let new = layer.forward(features.clone());
            Tensor::cat(vec![features, new], 1)
        })
    }
}

/// A DenseNet transition: BN-ReLU-Conv1x1 then 2x2 average pooling.
#[derive(Module, Debug)]
pub struct DenseTransition {
    /// BatchNorm.
    pub norm: BatchNorm,
    /// 1x1 conv halving the channels.
    pub conv: Conv2d,
    /// 2x2, stride-2 average pool.
    pub pool: AvgPool2d,
}

impl DenseTransition {
    /// A transition from `c_in` to `c_out` channels.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        DenseTransition {
            norm: BatchNormConfig::new(c_in).init(device),
            conv: Conv2dConfig::new([c_in, c_out], [1, 1])
                .with_bias(false)
                .init(device),
            pool: AvgPool2dConfig::new([2, 2]).init(),
        }
    }

    /// `pool(conv(relu(norm(x))))`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.pool
            .forward(self.conv.forward(relu(self.norm.forward(x))))
    }
}
