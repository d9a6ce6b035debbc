//! The CSP-Darknet backbone of YOLOv5 v6.0+ (yaml layers 0-9).

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::blocks::{C3, C3Config, Conv, ConvConfig, Sppf, SppfConfig};
use super::config::Yolov5Config;
use crate::nn::in_place;

/// Layers 0-9: a 6x6 stem, four stride-2 stages with C3 blocks, and SPPF.
#[derive(Module, Debug)]
pub struct Backbone {
    /// `model.0`: 6x6 stride-2 stem (replaces v5.0's Focus).
    pub stem: Conv,
    /// `model.1`.
    pub down1: Conv,
    /// `model.2`.
    pub stage1: C3,
    /// `model.3`.
    pub down2: Conv,
    /// `model.4` (its output feeds the P3 path).
    pub stage2: C3,
    /// `model.5`.
    pub down3: Conv,
    /// `model.6` (its output feeds the P4 path).
    pub stage3: C3,
    /// `model.7`.
    pub down4: Conv,
    /// `model.8`.
    pub stage4: C3,
    /// `model.9`.
    pub sppf: Sppf,
}

/// The three feature maps the neck consumes: strides 8, 16 and 32.
pub struct BackboneFeatures {
    /// Output of layer 4 (stride 8).
    pub c3: Tensor<4>,
    /// Output of layer 6 (stride 16).
    pub c4: Tensor<4>,
    /// Output of layer 9 (stride 32).
    pub c5: Tensor<4>,
}

impl Backbone {
    /// Folds every norm (see [`Conv::fuse`]).
    pub fn fuse(self) -> Self {
        Backbone {
            stem: self.stem.fuse(),
            down1: self.down1.fuse(),
            stage1: self.stage1.fuse(),
            down2: self.down2.fuse(),
            stage2: self.stage2.fuse(),
            down3: self.down3.fuse(),
            stage3: self.stage3.fuse(),
            down4: self.down4.fuse(),
            stage4: self.stage4.fuse(),
            sppf: self.sppf.fuse(),
        }
    }

    /// Builds the backbone a config describes, with freshly initialised weights.
    pub fn init(cfg: &Yolov5Config, device: &Device) -> Self {
        let ch = |c| cfg.channels(c);
        let stage = |c: usize, n: usize| {
            C3Config::new(ch(c), ch(c))
                .with_repeats(cfg.repeats(n))
                .init(device)
        };
        let down = |c_in: usize, c_out: usize| {
            ConvConfig::new(ch(c_in), ch(c_out))
                .with_kernel(3)
                .with_stride(2)
                .init(device)
        };
        Backbone {
            stem: ConvConfig::new(3, ch(64))
                .with_kernel(6)
                .with_stride(2)
                .with_padding(Some(2))
                .init(device),
            down1: down(64, 128),
            stage1: stage(128, 3),
            down2: down(128, 256),
            stage2: stage(256, 6),
            down3: down(256, 512),
            stage3: stage(512, 9),
            down4: down(512, 1024),
            stage4: stage(1024, 3),
            sppf: SppfConfig::new(ch(1024), ch(1024)).init(device),
        }
    }

    /// Runs the backbone on a `[B, 3, H, W]` batch (H and W multiples of 32).
    pub fn forward(&self, x: Tensor<4>) -> BackboneFeatures {
        // The stem reads the frame itself, whose levels bf16 would round by up to a quarter
        // of one: in f32 whatever the caller's products (a hazy frame's vessel is a few levels
        // above the fog; measured: twice the confidence error on the dataset's hazy frames).
        let x = match self.start_in_bands(&x) {
            Some(y) => y,
            None => {
                let f32 = crate::precision::Precision::F32;
                let x = crate::conv::with_products_in(f32, || self.stem.forward(x));
                self.down1.forward(x)
            }
        };
        let x = self.down2.forward(self.stage1.forward(x));
        let c3 = self.stage2.forward(x);
        let c4 = self.stage3.forward(self.down3.forward(c3.clone()));
        let c5 = self
            .sppf
            .forward(self.stage4.forward(self.down4.forward(c4.clone())));
        BackboneFeatures { c3, c4, c5 }
    }
}

impl Backbone {
    /// The stem and `down1` a band of rows at a time on the CPU core ([`in_place::pair`]),
    /// where both run on its broadcast tiles, whose products are f32 in either precision (the
    /// stem's, as above): the stem's output, the widest map, is never made whole.
    fn start_in_bands(&self, x: &Tensor<4>) -> Option<Tensor<4>> {
        in_place::pair(self.stem.conv.packed()?, self.down1.conv.packed()?, x)
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;

    /// The stem and `down1` in bands give the two layers' output bit for bit, in a batch, and
    /// the unfused backbone (on burn's operations) takes its own form.
    #[test]
    fn the_first_two_layers_in_bands_give_the_two_layers_output_bit_for_bit() {
        let device = Device::flex();
        // yolov5s: the stem's 32 output channels, one block of the tiles (yolov5n's 16 are not).
        let cfg = Yolov5Config::preset("s").unwrap();
        let backbone = Backbone::init(&cfg, &device);
        assert!(
            backbone
                .start_in_bands(&Tensor::zeros([1, 3, 64, 64], &device))
                .is_none()
        );
        let backbone = backbone.fuse();
        let x = Tensor::<4>::random([2, 3, 96, 128], Distribution::Uniform(0.0, 1.0), &device);
        let f32 = crate::precision::Precision::F32;
        let stem = crate::conv::with_products_in(f32, || backbone.stem.forward(x.clone()));
        let want = backbone.down1.forward(stem);
        let Some(got) = backbone.start_in_bands(&x) else {
            assert!(
                !crate::conv::Isa::Avx512.supported(),
                "the pair runs on the broadcast tiles wherever there is AVX-512"
            );
            println!("skipped: no AVX-512, the first two layers run one after the other");
            return;
        };
        assert_eq!(got.dims(), [2, 64, 24, 32]);
        let values = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(values(got), values(want));
    }
}
