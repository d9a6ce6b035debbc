//! The whole YOLOv5 detection network: backbone, neck and head.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::backbone::Backbone;
use super::config::Yolov5Config;
use super::head::DetectHead;
use super::neck::Neck;
use crate::error::Result;
use crate::nn::check_image_batch;

/// A YOLOv5 v6.0+ P5 detection model.
#[derive(Module, Debug)]
pub struct Yolov5 {
    /// Layers 0-9.
    pub backbone: Backbone,
    /// Layers 10-23.
    pub neck: Neck,
    /// Layer 24.
    pub head: DetectHead,
}

impl Yolov5Config {
    /// Builds the model with freshly initialised weights (load real ones with
    /// [`Yolov5::load`](crate::yolo::Yolov5::load)).
    pub fn init(&self, device: &Device) -> Result<Yolov5> {
        self.validate()?;
        let channels = [self.channels(256), self.channels(512), self.channels(1024)];
        Ok(Yolov5 {
            backbone: Backbone::init(self, device),
            neck: Neck::init(self, device),
            head: DetectHead::init(self, channels, device),
        })
    }
}

impl Yolov5 {
    /// The neck's P3, P4 and P5 maps (strides 8, 16, 32), which the Detect head reads, for a
    /// `[B, 3, H, W]` batch in [0, 1]: what a loss through the detector compares.
    pub fn features(&self, x: Tensor<4>) -> Result<[Tensor<4>; 3]> {
        check_image_batch(&x, "YOLOv5")?;
        Ok(self.neck.forward(self.backbone.forward(x)))
    }

    /// The raw per-level head maps (before the sigmoid) for a `[B, 3, H, W]` batch in [0, 1],
    /// computed on the CPU pool's first thread where the process has one malloc arena
    /// ([`crate::cpu::malloc_for_the_pool`]), on the caller's otherwise.
    pub fn forward_raw(&self, x: Tensor<4>) -> Result<[Tensor<4>; 3]> {
        check_image_batch(&x, "YOLOv5")?;
        crate::cpu::forward_on_pool(|| {
            let features = self.features(x)?;
            // The head's 1x1 convolutions regress the boxes: in f32 whatever the caller's
            // products.
            let f32 = crate::precision::Precision::F32;
            Ok(crate::conv::with_products_in(f32, || {
                self.head.forward_raw(features)
            }))
        })
    }

    /// The decoded predictions `[B, rows, nc + 5]` (boxes as centre, size in input pixels;
    /// objectness and class probabilities), the input of NMS.
    pub fn forward(&self, x: Tensor<4>) -> Result<Tensor<3>> {
        Ok(self.head.decode(self.forward_raw(x)?))
    }

    /// The inference form: every BatchNorm folded into its convolution, so each `Conv` is one
    /// convolution with bias and a SiLU. Same outputs (to float rounding); for inference only,
    /// since the folded weights no longer match the checkpoint's tensors.
    pub fn fuse(self) -> Self {
        Yolov5 {
            backbone: self.backbone.fuse(),
            neck: self.neck.fuse(),
            head: self.head.fuse(),
        }
    }

    /// Number of classes the head predicts.
    pub fn num_classes(&self) -> usize {
        self.head.num_classes
    }
}

impl Yolov5 {
    /// Parameters with BatchNorm folded into the convolutions, the count ultralytics publishes
    /// (yolov5s: 7,225,885): conv weights, one bias per folded norm channel, the head's biases.
    pub fn fused_param_count(&self) -> usize {
        crate::weights::count_params(self, |name| matches!(name, "weight" | "bias" | "gamma"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A forward pass runs on the CPU pool's first thread where the process has one malloc
    /// arena, on the caller's otherwise: the head's three maps at strides 8, 16 and 32 either way.
    #[test]
    fn a_forward_pass_goes_through_the_pool_with_one_malloc_arena() {
        let device = crate::device::select_device("cpu").unwrap();
        let config = Yolov5Config::preset("n").unwrap();
        let model = config.init(&device).unwrap().fuse();
        use crate::cpu::{FORWARD_ON_POOL, ON_POOL_CALLS};
        let x = Tensor::<4>::zeros([1, 3, 64, 64], &device);
        for one_arena in [true, false] {
            FORWARD_ON_POOL.set(Some(one_arena));
            let before = ON_POOL_CALLS.get();
            let maps = model.forward_raw(x.clone()).unwrap();
            FORWARD_ON_POOL.set(None);
            assert_eq!(ON_POOL_CALLS.get(), before + one_arena as usize);
            let sides = maps.map(|m| m.dims()[2]);
            assert_eq!(sides, [8, 4, 2]);
        }
    }
}
