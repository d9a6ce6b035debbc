//! The detection-aware term: the generator's output must keep what YOLOv5 looks at. It is the
//! mean squared difference between the frozen detector's P3, P4 and P5 maps (the neck's
//! outputs, which its Detect head reads) of the generator's output and of the aligned clear
//! frame, each level divided by the clear frame's mean square so that the three scales weigh
//! alike. The detector runs in its folded inference form, so no BatchNorm statistics move, and
//! its parameters are frozen: gradients reach the generator only.

use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::error::Result;
use crate::yolo::Yolov5;

/// The frozen detector and the loss through it.
#[derive(Debug)]
pub struct DetectionLoss {
    yolo: Yolov5,
}

impl DetectionLoss {
    /// Loads converted YOLOv5 weights (`weights/yolov5s.safetensors`) on `device`, the
    /// backend's plain (not autodiff) device, for training on its autodiff form.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        Ok(Self::new(Yolov5::load(path, device)?.model, device))
    }

    /// Wraps a network loaded on `device` (plain, not autodiff): folded there, since folding
    /// computes new weights that autodiff would track, then moved to the autodiff device and
    /// frozen.
    pub fn new(model: Yolov5, device: &Device) -> Self {
        DetectionLoss {
            yolo: model.fuse().fork(&device.clone().autodiff()).no_grad(),
        }
    }

    /// The detector, as the loss uses it.
    pub fn model(&self) -> &Yolov5 {
        &self.yolo
    }

    /// The term for the generator's `fake` against the `clear` frame, both `[B, 3, H, W]` in
    /// the generator's [-1, 1] (sides multiples of 32).
    pub fn loss(&self, fake: Tensor<4>, clear: Tensor<4>) -> Result<Tensor<1>> {
        let unit = |x: Tensor<4>| x.add_scalar(1.0).mul_scalar(0.5);
        let want = self.yolo.features(unit(clear.detach()))?;
        let got = self.yolo.features(unit(fake))?;
        let mut total: Option<Tensor<1>> = None;
        for (g, w) in got.into_iter().zip(want) {
            let scale = w.clone().powi_scalar(2).mean().add_scalar(1e-6);
            let level = (g - w).powi_scalar(2).mean() / scale;
            total = Some(match total {
                Some(t) => t + level,
                None => level,
            });
        }
        Ok(total.expect("three levels"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::yolo::Yolov5Config;
    use burn::tensor::Distribution;

    fn small_yolo(device: &Device) -> Yolov5 {
        Yolov5Config::preset("yolov5n")
            .unwrap()
            .init(device)
            .unwrap()
    }

    #[test]
    fn gradients_reach_the_generator_and_none_reach_the_detector() {
        let cpu = Device::flex();
        cpu.seed(3);
        let loss = DetectionLoss::new(small_yolo(&cpu), &cpu);
        let device = cpu.autodiff();
        let clear = Tensor::<4>::random([1, 3, 64, 96], Distribution::Uniform(-1.0, 1.0), &device);
        let same = loss.loss(clear.clone(), clear.clone()).unwrap();
        assert_eq!(same.into_scalar::<f32>(), 0.0);
        // A stand-in generator: one trainable convolution in front of the loss.
        let g = burn::nn::conv::Conv2dConfig::new([3, 3], [1, 1])
            .init(&device)
            .train();
        let hazy = Tensor::<4>::random([1, 3, 64, 96], Distribution::Uniform(-1.0, 1.0), &device);
        let l = loss.loss(g.forward(hazy), clear).unwrap();
        assert!(l.clone().into_scalar::<f32>() > 0.0);
        let grads = l.backward();
        let gw = g
            .weight
            .grad(&grads)
            .expect("the generator's weight gets a gradient");
        let norm: f32 = gw.abs().sum().into_scalar();
        assert!(norm > 0.0 && norm.is_finite(), "{norm}");
        let mut reached = 0;
        let mut frozen = 0;
        let mut count = Counter {
            grads: &grads,
            reached: &mut reached,
            frozen: &mut frozen,
        };
        loss.model().visit(&mut count);
        assert!(frozen > 50, "only {frozen} detector tensors seen");
        assert_eq!(reached, 0, "a gradient reached the detector's weights");
    }

    struct Counter<'a> {
        grads: &'a burn::tensor::Gradients,
        reached: &'a mut usize,
        frozen: &'a mut usize,
    }

    impl burn::module::ModuleVisitor for Counter<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            *self.frozen += 1;
            if param.val().grad(self.grads).is_some() {
                *self.reached += 1;
            }
        }
    }

    #[test]
    fn the_frozen_detector_sees_what_the_inference_detector_sees() {
        // Same weights on the training device and on the plain CPU device: same P3-P5 maps,
        // so the term measures what detection will see (no batch statistics in play).
        let cpu = Device::flex();
        cpu.seed(5);
        let model = small_yolo(&cpu);
        let x = Tensor::<4>::random([1, 3, 64, 64], Distribution::Uniform(0.0, 1.0), &cpu);
        let want = model.clone().fuse().features(x.clone()).unwrap();
        let loss = DetectionLoss::new(model, &cpu);
        let got = loss
            .model()
            .features(x.to_device(&cpu.clone().autodiff()))
            .unwrap();
        for (g, w) in got.into_iter().zip(want) {
            let g = g.inner().try_into_vec_as::<f32>().unwrap();
            let w = w.try_into_vec_as::<f32>().unwrap();
            let d = g
                .iter()
                .zip(&w)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(d < 1e-4, "max abs diff {d}");
        }
    }
}
