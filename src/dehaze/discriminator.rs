//! The paper's discriminator: the code's PatchGAN (default) or the text's fully connected head.

use std::path::Path;

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Distribution, Tensor};
use serde::{Deserialize, Serialize};

use crate::conv::conv2d_trained;
use crate::error::{Error, Result};
use crate::nn::{batch_norm_act, leaky_relu_act};
use crate::weights::{Family, TorchNames, WeightsFile};

const SLOPE: f64 = 0.2;
const WIDTHS: [usize; 5] = [36, 72, 144, 288, 288];

/// Which head turns the last feature map into real/fake probabilities.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DiscriminatorHead {
    /// The code's form: a 4x4 conv to one channel, a map of patch probabilities
    /// (30x30 for a 1024x1024 input). PyTorch name `main.8.weight`.
    Patch,
    /// The text's form: the last 288-channel map flattened into one fully connected unit,
    /// for a fixed input size. PyTorch names `fc.weight` (`[1, features]`), `fc.bias`.
    FullyConnected {
        /// Input height (a multiple of 32, at least 64).
        height: usize,
        /// Input width (a multiple of 32, at least 64).
        width: usize,
    },
}

/// Config of the [`Discriminator`].
#[derive(Config, Debug)]
pub struct DiscriminatorConfig {
    /// The head.
    #[config(default = "DiscriminatorHead::Patch")]
    pub head: DiscriminatorHead,
}

/// One `DBlock`: 3x3 stride-2 conv, BatchNorm, LeakyReLU(0.2).
#[derive(Module, Debug)]
pub struct DBlock {
    /// `main.0`.
    pub conv: Conv2d,
    /// `main.1`.
    pub bn: BatchNorm,
}

/// The text's fully connected head, in PyTorch's `Linear` layout.
#[derive(Module, Debug)]
pub struct FcHead {
    /// `[1, features]`.
    pub weight: Param<Tensor<2>>,
    /// `[1]`.
    pub bias: Param<Tensor<1>>,
}

/// The discriminator. Input `[B, 3, H, W]` in [-1, 1].
#[derive(Module, Debug)]
pub struct Discriminator {
    /// `main.0`: 4x4 stride-2 conv, 3 -> 36.
    pub stem: Conv2d,
    /// `main.2` .. `main.5`.
    pub blocks: Vec<DBlock>,
    /// `main.6`: 4x4 stride-1 conv, 288 -> 288.
    pub conv6: Conv2d,
    /// `main.8`: the PatchGAN head.
    pub patch: Option<Conv2d>,
    /// `fc`: the fully connected head.
    pub fc: Option<FcHead>,
}

fn conv(c_in: usize, c_out: usize, k: usize, s: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [k, k])
        .with_stride([s, s])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .with_bias(false)
        .init(device)
}

impl DiscriminatorConfig {
    /// Builds the discriminator with freshly initialised weights.
    pub fn init(&self, device: &Device) -> Result<Discriminator> {
        let (patch, fc) = match self.head {
            DiscriminatorHead::Patch => (Some(conv(288, 1, 4, 1, device)), None),
            DiscriminatorHead::FullyConnected { height, width } => {
                if height < 64 || width < 64 || height % 32 != 0 || width % 32 != 0 {
                    return Err(Error::InvalidConfig(format!(
                        "the fully connected head needs an input of multiples of 32, at least 64, got {height}x{width}"
                    )));
                }
                let features = 288 * (height / 32 - 1) * (width / 32 - 1);
                let bound = 1.0 / (features as f64).sqrt();
                let dist = Distribution::Uniform(-bound, bound);
                let fc = FcHead {
                    weight: Param::from_tensor(Tensor::random([1, features], dist, device)),
                    bias: Param::from_tensor(Tensor::random([1], dist, device)),
                };
                (None, Some(fc))
            }
        };
        Ok(Discriminator {
            stem: conv(3, WIDTHS[0], 4, 2, device),
            blocks: WIDTHS
                .windows(2)
                .map(|w| DBlock {
                    conv: conv(w[0], w[1], 3, 2, device),
                    bn: BatchNormConfig::new(w[1]).init(device),
                })
                .collect(),
            conv6: conv(288, 288, 4, 1, device),
            patch,
            fc,
        })
    }
}

/// Name mapping onto the reference's `nn.Sequential` indices.
pub struct DiscriminatorNames;

impl TorchNames for DiscriminatorNames {
    fn torch_name(&self, burn_path: &str) -> String {
        let parts: Vec<&str> = burn_path.split('.').collect();
        match parts.as_slice() {
            ["stem", rest @ ..] => format!("main.0.{}", rest.join(".")),
            ["conv6", rest @ ..] => format!("main.6.{}", rest.join(".")),
            ["patch", rest @ ..] => format!("main.8.{}", rest.join(".")),
            ["blocks", i, layer, rest @ ..] => {
                let i: usize = i.parse().unwrap_or(0);
                let inner = if *layer == "conv" { 0 } else { 1 };
                format!("main.{}.main.{inner}.{}", i + 2, rest.join("."))
            }
            _ => burn_path.to_string(),
        }
    }
}

impl Discriminator {
    /// Real/fake probabilities: `[B, 1, H/32 - 2, W/32 - 2]` for the patch head, `[B, 1, 1, 1]`
    /// for the fully connected one.
    pub fn forward(&self, x: Tensor<4>) -> Result<Tensor<4>> {
        let [b, c, h, w] = x.dims();
        // The patch head needs a 3x3 map after the five stride-2 convs.
        let min = if self.patch.is_some() { 96 } else { 64 };
        if c != 3 || h < min || w < min {
            return Err(Error::InvalidInput(format!(
                "the discriminator takes [B, 3, H, W] with H, W >= {min}, got {:?}",
                x.dims()
            )));
        }
        let mut y = leaky_relu_act(conv2d_trained(&self.stem, x), SLOPE);
        for blk in &self.blocks {
            y = batch_norm_act(&blk.bn, conv2d_trained(&blk.conv, y), SLOPE);
        }
        let y = leaky_relu_act(conv2d_trained(&self.conv6, y), SLOPE);
        if let Some(fc) = &self.fc {
            let [_, ch, fh, fw] = y.dims();
            let [_, features] = fc.weight.val().dims();
            if ch * fh * fw != features {
                return Err(Error::InvalidInput(format!(
                    "the fully connected head was built for {features} features, the input gives {}",
                    ch * fh * fw
                )));
            }
            let flat = y.reshape([b, features]);
            let logits = flat.matmul(fc.weight.val().transpose()) + fc.bias.val().unsqueeze::<2>();
            return Ok(sigmoid(logits).reshape([b, 1, 1, 1]));
        }
        let patch = self.patch.as_ref().expect("a discriminator has one head");
        Ok(sigmoid(conv2d_trained(patch, y)))
    }

    /// Loads a discriminator state_dict saved as safetensors under its PyTorch names.
    pub fn load(
        path: impl AsRef<Path>,
        config: &DiscriminatorConfig,
        device: &Device,
    ) -> Result<Self> {
        Self::load_file(&WeightsFile::open(path)?, config, device)
    }

    /// Fills a new discriminator from an opened file.
    pub fn load_file(
        file: &WeightsFile,
        config: &DiscriminatorConfig,
        device: &Device,
    ) -> Result<Self> {
        file.require(Family::Discriminator)?;
        file.load_into(config.init(device)?, &DiscriminatorNames, device)
    }
}
