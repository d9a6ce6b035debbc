//! A closed-loop stand-in for the MBZIRC maritime simulator: 3-DOF USV dynamics, a target
//! vessel cruising at about a knot, a pinhole camera with the VGA camera's optics, a renderer
//! for sky, sea and a dhow, and weather from [`crate::haze`]. Deterministic for a seed.

pub mod camera;
pub mod dynamics;
pub mod faults;
pub mod lidar;
pub mod render;
pub mod scenario;
pub mod vessel;

pub use camera::PinholeCamera;
pub use dynamics::{UsvParams, UsvState};
pub use faults::{Distractor, Faults, Latency};
pub use lidar::Lidar;
pub use render::{CameraPose, Pose, RenderedFrame, Renderer};
pub use scenario::{FrameRecord, ScenarioConfig, SimOutcome, TargetCue, TraceSample, run};
pub use vessel::{Dhow, DhowConfig};
