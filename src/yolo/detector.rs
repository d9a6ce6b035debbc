//! The detector a user calls: image in, boxes in original-image pixels out, as detect.py.

use std::path::Path;

use burn::tensor::Device;
use image::RgbImage;

use super::letterbox::{Letterbox, LetterboxInfo, image_to_tensor, scale_boxes};
use super::model::Yolov5;
use super::nms::{NmsConfig, non_max_suppression};
use super::weights::LoadedYolov5;
use crate::detection::Detection;
use crate::error::{Error, Result};
use crate::limits::check_pixels;
use crate::precision::{self, Precision};

/// Pre- and post-processing settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorConfig {
    /// How frames are scaled and padded.
    pub letterbox: Letterbox,
    /// Confidence and IoU thresholds of the non-maximum suppression.
    pub nms: NmsConfig,
    /// Largest frame accepted, pixels ([`crate::limits::MAX_IMAGE_PIXELS`] by default).
    pub max_pixels: u64,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            letterbox: Letterbox::default(),
            nms: NmsConfig::default(),
            max_pixels: crate::limits::MAX_IMAGE_PIXELS,
        }
    }
}

/// YOLOv5 with detect.py's letterbox and NMS around it.
#[derive(Debug)]
pub struct Detector {
    model: Yolov5,
    names: Vec<String>,
    device: Device,
    precision: Precision,
    /// Settings used by [`Detector::detect`].
    pub config: DetectorConfig,
}

impl Detector {
    /// Loads a converted checkpoint with detect.py's default settings.
    pub fn load(weights: impl AsRef<Path>, device: &Device) -> Result<Self> {
        Ok(Self::from_loaded(Yolov5::load(weights, device)?, device))
    }

    /// Wraps an already loaded model, folding its norms for inference.
    pub fn from_loaded(loaded: LoadedYolov5, device: &Device) -> Self {
        Detector {
            model: loaded.model.fuse(),
            names: loaded.names,
            device: device.clone(),
            precision: Precision::F32,
            config: DetectorConfig::default(),
        }
    }

    /// The network in `precision` (f16 on wgpu only, bf16 on the CPU core only: an error
    /// elsewhere); frames are converted to it and the predictions read back as f32. In bf16 the
    /// tensors stay f32 and the convolutions multiply in bf16 ([`Precision::Bf16`]).
    pub fn with_precision(mut self, precision: Precision) -> Result<Self> {
        self.model = precision::cast(self.model, precision, &self.device)?;
        self.precision = precision;
        Ok(self)
    }

    /// The float type the network computes in.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The network, in its inference form (BatchNorm folded: [`Yolov5::fuse`]).
    pub fn model(&self) -> &Yolov5 {
        &self.model
    }

    /// Class names, index = class id.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The id of a class name (`"boat"` is 8 in COCO).
    pub fn class_id(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// Letterboxes an image and runs the network: the decoded rows before NMS.
    pub fn predict(&self, image: &RgbImage) -> Result<(Vec<f32>, LetterboxInfo)> {
        let limit = self.config.max_pixels;
        check_pixels("frame", image.width() as u64, image.height() as u64, limit)?;
        let (h, w) = self.config.letterbox.new_shape;
        check_pixels("letterbox target", w as u64, h as u64, limit)?;
        let (boxed, info) = self.config.letterbox.apply(image)?;
        // The network refuses sides that are not multiples of 32 (a fixed size that is not).
        let x = self.precision.apply(image_to_tensor(&boxed, &self.device));
        let rows = self
            .precision
            .run(|| self.model.forward(x))?
            .try_into_vec_as::<f32>()
            .map_err(|e| Error::Readback(format!("{e:?}")))?;
        Ok((rows, info))
    }

    /// Detects objects; sorted by confidence, best first.
    pub fn detect(&self, image: &RgbImage) -> Result<Vec<Detection>> {
        let (rows, info) = self.predict(image)?;
        let raw = non_max_suppression(&rows, self.model.num_classes() + 5, &self.config.nms);
        let mut boxes: Vec<[f32; 4]> = raw.iter().map(|d| d.bbox).collect();
        scale_boxes(&info, &mut boxes);
        Ok(raw
            .iter()
            .zip(boxes)
            .map(|(d, bbox)| Detection {
                class_id: d.class_id,
                class_name: self.names[d.class_id].clone(),
                confidence: d.confidence,
                bbox,
            })
            .collect())
    }
}
