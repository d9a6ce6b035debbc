//! # usv-vision
//!
//! Vision-based navigation for unmanned surface vessels in fog and sandstorms, after Ahmed
//! et al., "Vision-Based Autonomous Navigation for Unmanned Surface Vessel in Extreme Marine
//! Conditions": the paper's dehazing GAN ([`dehaze`], exact to a PyTorch reference) with a
//! Dark Channel Prior baseline, haze synthesis ([`haze`]) and the field's image metrics
//! ([`metrics`]), YOLOv5 detection of the target vessel ([`yolo`], exact to ultralytics), the
//! visual servo that steers to it ([`servo`], wired by [`pipeline`]) and a closed-loop
//! simulator of the MBZIRC scene to prove the whole chain ([`sim`]).
//!
//! Models are burn modules that load PyTorch weights saved as safetensors under their
//! PyTorch names; the backend is picked at run time with [`device::select_device`]. On the CPU
//! their inference forms ([`yolo::Yolov5::fuse`], [`dehaze::generator::Generator::for_inference`])
//! run on the crate's own convolution core ([`conv`]: packed weights, AVX-512/AVX2 kernels).
//!
//! ```no_run
//! use usv_vision::{device::select_device, imageio::load_rgb, yolo::Detector};
//! let device = select_device("cpu")?;
//! let detector = Detector::load("weights/yolov5s.safetensors", &device)?;
//! for d in detector.detect(&load_rgb("frame.png")?)? {
//!     println!("{} {:.2} {:?}", d.class_name, d.confidence, d.bbox);
//! }
//! # Ok::<(), usv_vision::Error>(())
//! ```

#![warn(missing_docs)]

#[macro_use]
mod names;
/// Scratch directories for the unit tests: the integration tests' own helper, shared.
#[cfg(test)]
#[path = "../tests/common/scratch.rs"]
mod scratch;

pub mod annotate;
pub mod conv;
pub mod cpu;
pub mod dehaze;
pub mod detection;
pub mod device;
pub mod error;
pub mod fsutil;
#[cfg(feature = "fuzzing")]
pub mod fuzz;
pub mod haze;
pub mod imageio;
pub mod limits;
pub mod metrics;
pub mod nn;
pub mod ops;
pub mod pipeline;
pub mod plot;
pub mod precision;
pub mod resize;
pub mod rng;
pub mod servo;
pub mod sim;
pub mod train;
pub mod weights;
pub mod yolo;

pub use error::{Error, Result};
