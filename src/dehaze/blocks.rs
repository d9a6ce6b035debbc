//! The generator's decoder blocks; no BatchNorm anywhere in the decoder.

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::{Device, Tensor};

use crate::conv::{Activation, Winograd};
use crate::nn::{FusedConv, Projection, Prologue, bands};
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
        if let Some(y) = self.in_bands(&x) {
            return y;
        }
        let y = self
            .conv2
            .forward(self.conv1.forward_with(Prologue::Relu, None, x.clone()));
        Tensor::cat(vec![x, y], 1)
    }

    /// The block in one buffer, in bands of rows, on the CPU core ([`bands::bottleneck`]),
    /// where it is packed.
    fn in_bands(&self, x: &Tensor<4>) -> Option<Tensor<4>> {
        bands::bottleneck(self.conv1.packed()?, self.conv2.packed()?, x)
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// The block in bands (8 rows: 6 output rows and a row of halo each side, the last band
    /// short), in one band, and in burn's operations: the same values to float rounding.
    #[test]
    fn the_bottleneck_in_bands_is_the_block() {
        let device = Device::flex();
        device.seed(11);
        let block = BottleneckBlock::new(6, 4, &device);
        let x = Tensor::<4>::random([2, 6, 21, 13], Distribution::Normal(0.0, 1.0), &device);
        let want = block.forward(x.clone());
        let packed = block.for_inference(Winograd::Lazy);
        let (c1, c2) = (
            packed.conv1.packed().unwrap(),
            packed.conv2.packed().unwrap(),
        );
        let few_rows = 8 * 4 * c1.c_out() * 13;
        for band_bytes in [few_rows, usize::MAX / 2] {
            let got = bands::bottleneck_in_bands(c1, c2, &x, band_bytes).unwrap();
            assert_eq!(got.dims(), [2, 10, 21, 13]);
            let diff: f32 = (got - want.clone()).abs().max().into_scalar();
            assert!(diff < 1e-4, "{band_bytes} bytes a band: off by {diff}");
        }
        assert!(
            packed.in_bands(&x).is_some(),
            "the packed block runs in bands"
        );
        let image: Vec<f32> = (0..6 * 21 * 13)
            .map(|i| (i % 17) as f32 * 0.25 - 2.0)
            .collect();
        // The first stage reads a band where it lies: the values of the layer on the band's
        // copy, bit for bit; a 3x3 layer or rows past the map are refused.
        let rows = 3..11;
        let band: Vec<f32> = image
            .chunks_exact(21 * 13)
            .flat_map(|plane| plane[rows.start * 13..rows.end * 13].to_vec())
            .collect();
        let (want_band, _, _) = c1.forward_host(&band, 1, rows.len(), 13).unwrap();
        assert_eq!(
            bands::pointwise_band(c1, &image, (rows.clone(), 13)),
            Some(want_band)
        );
        let mid = vec![0.5f32; 16 * 21 * 13];
        assert_eq!(bands::pointwise_band(c2, &mid, (rows, 13)), None);
        assert_eq!(bands::pointwise_band(c1, &image, (20..22, 13)), None);
        // Shapes that do not chain are refused, not run: an output of the wrong size, an input
        // of other channels, an empty map, no stages.
        let stages: [bands::Stage; 2] = [(c1, None), (c2, None)];
        let mut y = vec![0f32; 4 * 21 * 13];
        assert!(bands::chain_in_bands(&[&image], (21, 13), &stages, &mut y, 1 << 20).is_some());
        assert!(
            bands::chain_in_bands(&[&image], (21, 13), &stages, &mut y[1..], 1 << 20).is_none()
        );
        assert!(
            bands::chain_in_bands(&[&image[..5 * 21 * 13]], (21, 13), &stages, &mut y, 1 << 20)
                .is_none()
        );
        assert!(bands::chain_in_bands(&[&image], (0, 13), &stages, &mut y, 1 << 20).is_none());
        let mut same = vec![0f32; 6 * 21 * 13];
        assert!(bands::chain_in_bands(&[&image], (21, 13), &[], &mut same, 1 << 20).is_none());
        let empty = Tensor::<4>::zeros([1, 6, 0, 13], &device);
        assert!(bands::bottleneck(c1, c2, &empty).is_none());
    }
}
