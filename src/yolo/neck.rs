//! The PAN-FPN neck of YOLOv5 v6.0+ (yaml layers 10-23).

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::backbone::BackboneFeatures;
use super::blocks::{C3, C3Config, Conv, ConvConfig};
use super::config::Yolov5Config;
use crate::ops::upsample2_cat;

/// Top-down then bottom-up fusion of the backbone's three maps.
#[derive(Module, Debug)]
pub struct Neck {
    /// `model.10`: 1x1 on the stride-32 map.
    pub lateral5: Conv,
    /// `model.13`.
    pub top_down4: C3,
    /// `model.14`: 1x1 on the fused stride-16 map.
    pub lateral4: Conv,
    /// `model.17`: the P3 output.
    pub top_down3: C3,
    /// `model.18`: stride-2 conv from P3.
    pub down3: Conv,
    /// `model.20`: the P4 output.
    pub bottom_up4: C3,
    /// `model.21`: stride-2 conv from P4.
    pub down4: Conv,
    /// `model.23`: the P5 output.
    pub bottom_up5: C3,
}

impl Neck {
    /// Folds every norm (see [`super::blocks::Conv::fuse`]).
    pub fn fuse(self) -> Self {
        Neck {
            lateral5: self.lateral5.fuse(),
            top_down4: self.top_down4.fuse(),
            lateral4: self.lateral4.fuse(),
            top_down3: self.top_down3.fuse(),
            down3: self.down3.fuse(),
            bottom_up4: self.bottom_up4.fuse(),
            down4: self.down4.fuse(),
            bottom_up5: self.bottom_up5.fuse(),
        }
    }

    /// Builds the neck a config describes, with freshly initialised weights.
    pub fn init(cfg: &Yolov5Config, device: &Device) -> Self {
        let ch = |c| cfg.channels(c);
        let c3 = |c_in: usize, c_out: usize| {
            C3Config::new(c_in, ch(c_out))
                .with_repeats(cfg.repeats(3))
                .with_shortcut(false)
                .init(device)
        };
        Neck {
            lateral5: ConvConfig::new(ch(1024), ch(512)).init(device),
            top_down4: c3(ch(512) + ch(512), 512),
            lateral4: ConvConfig::new(ch(512), ch(256)).init(device),
            top_down3: c3(ch(256) + ch(256), 256),
            down3: ConvConfig::new(ch(256), ch(256))
                .with_kernel(3)
                .with_stride(2)
                .init(device),
            bottom_up4: c3(ch(256) + ch(256), 512),
            down4: ConvConfig::new(ch(512), ch(512))
                .with_kernel(3)
                .with_stride(2)
                .init(device),
            bottom_up5: c3(ch(512) + ch(512), 1024),
        }
    }

    /// Returns the P3, P4 and P5 maps (strides 8, 16, 32).
    pub fn forward(&self, f: BackboneFeatures) -> [Tensor<4>; 3] {
        let l5 = self.lateral5.forward(f.c5);
        let x = self.top_down4.forward(upsample2_cat(l5.clone(), f.c4));
        let l4 = self.lateral4.forward(x);
        let p3 = self.top_down3.forward(upsample2_cat(l4.clone(), f.c3));
        let p4 = self
            .bottom_up4
            .forward(Tensor::cat(vec![self.down3.forward(p3.clone()), l4], 1));
        let p5 = self
            .bottom_up5
            .forward(Tensor::cat(vec![self.down4.forward(p4.clone()), l5], 1));
        [p3, p4, p5]
    }
}
