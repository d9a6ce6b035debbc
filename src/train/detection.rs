//! The detection-aware terms: the generator's output must keep what YOLOv5 looks at. Both run
//! the frozen detector on the generator's output and on the aligned clear frame:
//!
//! - the feature term: the mean squared difference between the P3, P4 and P5 maps (the neck's
//!   outputs, which its Detect head reads), each level divided by the clear frame's mean
//!   square so that the three scales weigh alike;
//! - the head term: YOLOv5's own objectness and boat-class outputs, with the clear frame's as
//!   soft targets (binary cross-entropy, as YOLOv5's training loss scores them, less its value
//!   at the clear frame's own outputs), summed over every anchor and divided by the clear
//!   frame's summed objectness. It asks for the vessel where the detector finds it in the
//!   clear frame and for nothing elsewhere, where the feature term spreads its weight over the
//!   whole sea and sky.
//!
//! The detector runs in its folded inference form, so no BatchNorm statistics move, and its
//! parameters are frozen: gradients reach the generator only.

use std::path::Path;

use burn::module::Module;
use burn::tensor::activation::{log_sigmoid, sigmoid};
use burn::tensor::{Device, Tensor};

use crate::error::Result;
use crate::yolo::Yolov5;

/// COCO's class id of `boat`, the target the head term asks for.
pub const BOAT_CLASS: usize = 8;

/// The frozen detector and the losses through it.
#[derive(Debug)]
pub struct DetectionLoss {
    yolo: Yolov5,
}

/// The two terms of one step (scalars, still on the autodiff graph).
#[derive(Debug, Clone)]
pub struct DetectionTerms {
    /// P3-P5 feature matching.
    pub features: Tensor<1>,
    /// Objectness and boat class against the clear frame's.
    pub head: Tensor<1>,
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

    /// The feature term for the generator's `fake` against the `clear` frame, both
    /// `[B, 3, H, W]` in the generator's [-1, 1] (sides multiples of 32).
    pub fn loss(&self, fake: Tensor<4>, clear: Tensor<4>) -> Result<Tensor<1>> {
        Ok(self.terms(fake, clear, false)?.features)
    }

    /// Both terms, from one pass of the detector over each image; `head: false` skips the
    /// head (its term is then zero).
    pub fn terms(&self, fake: Tensor<4>, clear: Tensor<4>, head: bool) -> Result<DetectionTerms> {
        let unit = |x: Tensor<4>| x.add_scalar(1.0).mul_scalar(0.5);
        let want = self.yolo.features(unit(clear.detach()))?;
        let got = self.yolo.features(unit(fake))?;
        let features = got
            .iter()
            .zip(&want)
            .map(|(g, w)| {
                let scale = w.clone().powi_scalar(2).mean().add_scalar(1e-6);
                (g.clone() - w.clone()).powi_scalar(2).mean() / scale
            })
            .reduce(|a, b| a + b)
            .expect("three levels");
        let head = if head {
            let want = self.yolo.head.forward_raw(want);
            let got = self.yolo.head.forward_raw(got);
            self.head_term(got, want)
        } else {
            features.zeros_like()
        };
        Ok(DetectionTerms { features, head })
    }

    fn head_term(&self, got: [Tensor<4>; 3], want: [Tensor<4>; 3]) -> Tensor<1> {
        let nc = self.yolo.num_classes();
        // Soft-target BCE on logits, -(p log s(z) + (1 - p) log s(-z)), less its value at the
        // clear frame's own logits (the same gradient; zero when the output detects alike).
        let bce = |z: Tensor<5>, p: Tensor<5>| {
            (p.clone() * log_sigmoid(z.clone()) + p.neg().add_scalar(1.0) * log_sigmoid(z.neg()))
                .neg()
        };
        let excess = |z: Tensor<5>, zw: Tensor<5>, p: Tensor<5>| bce(z, p.clone()) - bce(zw, p);
        let (total, mass) = got
            .into_iter()
            .zip(want)
            .map(|(g, w)| {
                let [b, c, h, wd] = g.dims();
                let split = |x: Tensor<4>| x.reshape([b, c / (nc + 5), nc + 5, h, wd]);
                let (g, w) = (split(g), split(w.detach()));
                let pick = |x: &Tensor<5>, i: usize| x.clone().narrow(2, i, 1);
                let (want_obj, want_boat) = (pick(&w, 4), pick(&w, 5 + BOAT_CLASS));
                let obj = sigmoid(want_obj.clone());
                let boat = sigmoid(want_boat.clone());
                let term = excess(pick(&g, 4), want_obj, obj.clone()).sum()
                    + (excess(pick(&g, 5 + BOAT_CLASS), want_boat, boat) * obj.clone()).sum();
                (term, obj.sum())
            })
            .reduce(|(t, m), (t2, m2)| (t + t2, m + m2))
            .expect("three levels");
        total / mass.add_scalar(1.0)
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
    fn both_terms_send_gradients_to_the_generator_and_none_to_the_detector() {
        let cpu = Device::flex();
        cpu.seed(3);
        // A randomly initialised detector answers two random images almost alike (its head term
        // there is at f32's rounding, either sign); a head 1e4x as sensitive makes them detect
        // apart, the term then some 1e-4.
        let mut model = small_yolo(&cpu);
        for m in &mut model.head.m {
            m.conv.weight = m.conv.weight.clone().map(|w| w.mul_scalar(1e4));
        }
        let loss = DetectionLoss::new(model, &cpu);
        let device = cpu.autodiff();
        let clear = Tensor::<4>::random([1, 3, 64, 96], Distribution::Uniform(-1.0, 1.0), &device);
        let same = loss.terms(clear.clone(), clear.clone(), true).unwrap();
        assert_eq!(same.features.into_scalar::<f32>(), 0.0);
        assert_eq!(same.head.into_scalar::<f32>(), 0.0);
        // A stand-in generator: one trainable convolution in front of the loss.
        let g = burn::nn::conv::Conv2dConfig::new([3, 3], [1, 1])
            .init(&device)
            .train();
        let hazy = Tensor::<4>::random([1, 3, 64, 96], Distribution::Uniform(-1.0, 1.0), &device);
        for head in [false, true] {
            let terms = loss
                .terms(g.forward(hazy.clone()), clear.clone(), true)
                .unwrap();
            let term = if head { terms.head } else { terms.features };
            let value: f32 = term.clone().into_scalar();
            assert!(value > 0.0 && value.is_finite(), "head {head}: {value}");
            let grads = term.backward();
            let gw = g
                .weight
                .grad(&grads)
                .expect("the generator's weight gets a gradient");
            let norm: f32 = gw.abs().sum().into_scalar();
            assert!(norm > 0.0 && norm.is_finite(), "head {head}: {norm}");
            let mut reached = 0;
            let mut frozen = 0;
            let mut count = Counter {
                grads: &grads,
                reached: &mut reached,
                frozen: &mut frozen,
            };
            loss.model().visit(&mut count);
            assert!(frozen > 50, "only {frozen} detector tensors seen");
            assert_eq!(
                reached, 0,
                "head {head}: a gradient reached the detector's weights"
            );
        }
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
