//! YOLOv5 (v6.0+, P5) detection: the network, its weights, and detect.py's pre- and
//! post-processing.

pub mod backbone;
pub mod blocks;
pub mod config;
pub mod detector;
pub mod head;
pub mod letterbox;
pub mod model;
pub mod neck;
pub mod nms;
pub mod weights;

pub use crate::detection::Detection;
pub use config::{COCO_ANCHORS, STRIDES, Yolov5Config};
pub use detector::{Detector, DetectorConfig};
pub use letterbox::{Letterbox, LetterboxInfo};
pub use model::Yolov5;
pub use nms::{NmsConfig, non_max_suppression};
pub use weights::LoadedYolov5;
