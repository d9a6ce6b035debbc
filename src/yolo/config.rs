//! The YOLOv5 model config: the scaling multiples, classes and anchors of a P5 detection model.

use burn::config::Config;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The COCO anchors of the official YOLOv5 P5 models, in pixels: per level (P3/8, P4/16, P5/32)
/// three `(w, h)` pairs.
pub const COCO_ANCHORS: [[f32; 6]; 3] = [
    [10.0, 13.0, 16.0, 30.0, 33.0, 23.0],
    [30.0, 61.0, 62.0, 45.0, 59.0, 119.0],
    [116.0, 90.0, 156.0, 198.0, 373.0, 326.0],
];

/// Output strides of the three detection levels.
pub const STRIDES: [usize; 3] = [8, 16, 32];

/// A YOLOv5 (v6.0+) P5 detection model: n/s/m/l/x are presets, any multiples and class
/// count work (a model trained on your own vessel classes is a config with `num_classes`).
#[derive(Config, Debug, PartialEq)]
pub struct Yolov5Config {
    /// Scales the number of bottlenecks in each C3 (`depth_multiple` in the model yaml).
    #[config(default = 0.33)]
    pub depth_multiple: f64,
    /// Scales every layer's channel count (`width_multiple` in the yaml).
    #[config(default = 0.50)]
    pub width_multiple: f64,
    /// Number of classes the detection head predicts.
    #[config(default = 80)]
    pub num_classes: usize,
    /// Anchors in pixels, per level three `(w, h)` pairs.
    #[config(default = "COCO_ANCHORS")]
    pub anchors: [[f32; 6]; 3],
}

/// The metadata a converted checkpoint carries: the config and the class names.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CheckpointConfig {
    /// `depth_multiple` of the model yaml.
    pub depth_multiple: f64,
    /// `width_multiple` of the model yaml.
    pub width_multiple: f64,
    /// Number of classes.
    pub nc: usize,
    /// Anchors in pixels, as the yaml writes them.
    pub anchors: Vec<Vec<f32>>,
}

impl Yolov5Config {
    /// A named preset of the official family: `n`, `s`, `m`, `l` or `x` (also `yolov5s` etc.).
    pub fn preset(name: &str) -> Result<Self> {
        let (d, w) = match name.trim_start_matches("yolov5") {
            "n" => (0.33, 0.25),
            "s" => (0.33, 0.50),
            "m" => (0.67, 0.75),
            "l" => (1.00, 1.00),
            "x" => (1.33, 1.25),
            _ => {
                return Err(Error::InvalidConfig(format!(
                    "unknown YOLOv5 size `{name}`; expected n, s, m, l or x"
                )));
            }
        };
        Ok(Self::new().with_depth_multiple(d).with_width_multiple(w))
    }

    /// Channels of a layer the yaml gives as `c`: `ceil(c * width / 8) * 8`.
    pub fn channels(&self, c: usize) -> usize {
        ((c as f64 * self.width_multiple) / 8.0).ceil() as usize * 8
    }

    /// Bottlenecks of a C3 the yaml gives `n` repeats: `max(round(n * depth), 1)` for `n > 1`.
    pub fn repeats(&self, n: usize) -> usize {
        if n > 1 {
            ((n as f64 * self.depth_multiple).round_ties_even() as usize).max(1)
        } else {
            n
        }
    }

    /// Values per anchor in the head's output: box (4), objectness (1), classes.
    pub fn outputs_per_anchor(&self) -> usize {
        self.num_classes + 5
    }

    /// Checks that the config can describe a model.
    pub fn validate(&self) -> Result<()> {
        let positive = |v: f64| v.is_finite() && v > 0.0 && v <= 16.0;
        if !positive(self.depth_multiple) || !positive(self.width_multiple) {
            return Err(Error::InvalidConfig(format!(
                "depth_multiple {} and width_multiple {} must be finite, positive and at most 16",
                self.depth_multiple, self.width_multiple
            )));
        }
        if self.num_classes == 0 || self.num_classes > 100_000 {
            return Err(Error::InvalidConfig(format!(
                "num_classes {} must be between 1 and 100000",
                self.num_classes
            )));
        }
        if self
            .anchors
            .iter()
            .flatten()
            .any(|a| !a.is_finite() || *a <= 0.0)
        {
            return Err(Error::InvalidConfig(
                "anchors must be finite and positive".into(),
            ));
        }
        Ok(())
    }

    /// About how many parameters the model has (within ~10 % for n/s/m/l/x: the body scales
    /// with `width^2` and weakly with depth, the head with the classes), known before anything
    /// is allocated.
    pub fn approx_params(&self) -> f64 {
        let w = self.width_multiple;
        let body = 46.5e6 * w * w * (0.4 + 0.6 * self.depth_multiple);
        let head = (256.0 + 512.0 + 1024.0) * w * 3.0 * (self.num_classes as f64 + 5.0);
        body + head
    }

    /// Builds the config a converted checkpoint's metadata describes.
    pub fn from_checkpoint(c: &CheckpointConfig) -> Result<Self> {
        if c.anchors.len() != 3 || c.anchors.iter().any(|a| a.len() != 6) {
            return Err(Error::InvalidConfig(format!(
                "a P5 model has 3 levels of 3 anchors (6 numbers each); the checkpoint has {:?}",
                c.anchors
            )));
        }
        let mut anchors = [[0.0; 6]; 3];
        for (dst, src) in anchors.iter_mut().zip(&c.anchors) {
            dst.copy_from_slice(src);
        }
        let config = Self::new()
            .with_depth_multiple(c.depth_multiple)
            .with_width_multiple(c.width_multiple)
            .with_num_classes(c.nc)
            .with_anchors(anchors);
        config.validate()?;
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaling_follows_the_yaml_rules() {
        let s = Yolov5Config::preset("s").unwrap();
        assert_eq!((s.channels(64), s.channels(1024)), (32, 512));
        assert_eq!(
            (s.repeats(3), s.repeats(6), s.repeats(9), s.repeats(1)),
            (1, 2, 3, 1)
        );
        let m = Yolov5Config::preset("yolov5m").unwrap();
        assert_eq!((m.channels(64), m.repeats(3), m.repeats(9)), (48, 2, 6));
        let x = Yolov5Config::preset("x").unwrap();
        assert_eq!((x.channels(64), x.repeats(3), x.repeats(9)), (80, 4, 12));
        assert!(Yolov5Config::preset("q").is_err());
    }

    #[test]
    fn bad_configs_are_errors() {
        assert!(Yolov5Config::new().with_num_classes(0).validate().is_err());
        assert!(
            Yolov5Config::new()
                .with_width_multiple(f64::NAN)
                .validate()
                .is_err()
        );
        assert!(Yolov5Config::new().validate().is_ok());
    }
}
