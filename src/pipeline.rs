//! The perception-to-thrust chain: camera frame -> dehazer (none, DCP or GAN) -> detector ->
//! target -> thrust command, on any backend, timing each stage.
//!
//! # Wiring it to ROS 2 (the MBZIRC simulator or a real USV)
//!
//! | ROS 2 | here |
//! |---|---|
//! | `/usv/slot0/image_raw` (`sensor_msgs/Image`, `rgb8`, 640x480) | `image::RgbImage::from_raw(w, h, msg.data)` -> [`Pipeline::perceive`], once per frame, from the camera callback |
//! | `/usv/imu/data` `angular_velocity.z` (rad/s) | [`Odometry::yaw_rate_rps`] |
//! | forward speed from odometry or GPS velocity (m/s, body x) | [`Odometry::surge_mps`] |
//! | a wall-clock timer at a fixed rate (20 Hz here) | [`Pipeline::control`] with the timer's `dt` |
//! | `/usv/left/thrust/cmd_thrust` (`std_msgs/Float64`, newtons) | [`Command::thrust`]`.left_n` |
//! | `/usv/right/thrust/cmd_thrust` (`std_msgs/Float64`, newtons) | [`Command::thrust`]`.right_n` |
//! | a diagnostics or log topic | [`Perception::events`] and [`Perception::times`] |
//!
//! Perception is slow (hundreds of milliseconds on a CPU) and control is fast: run
//! `perceive` on the camera thread and `control` on a timer, sharing the pipeline behind a
//! mutex or splitting it (the [`Servo`] is `Clone` and cheap to lock). The servo carries the
//! pixel error forward between frames with the gyro, so the control rate need not wait for
//! the detector. To act on a slow frame correctly, note [`Servo::time_s`] when the image
//! arrives, run [`Pipeline::sight`] (dehazing and detection: the servo is not touched), and hand
//! the result to [`Pipeline::observe`] with that capture time: the servo adds the yaw turned
//! since. Drop frames that arrive while one is being perceived rather than queue them.

use std::time::Instant;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::dehaze::Dehazer;
use crate::detection::Detection;
use crate::error::Result;
use crate::servo::{Command, Observation, Odometry, Servo, ServoEvent};
use crate::yolo::Detector;

/// Anything that finds boxes in a frame: the YOLOv5 [`Detector`], or a stand-in in tests.
pub trait Detect {
    /// Detections in original-frame pixels, best first.
    fn detect(&self, frame: &RgbImage) -> Result<Vec<Detection>>;
}

impl Detect for Detector {
    fn detect(&self, frame: &RgbImage) -> Result<Vec<Detection>> {
        Detector::detect(self, frame)
    }
}

/// Wall-clock time of each stage of one frame, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StageTimes {
    /// Dehazing, milliseconds.
    pub dehaze_ms: f64,
    /// Detection (letterbox, network, NMS).
    pub detect_ms: f64,
    /// Target selection and servo update.
    pub servo_ms: f64,
}

/// What one frame produced.
#[derive(Debug, Clone)]
pub struct Perception {
    /// The dehazed frame (`None` when no dehazer runs).
    pub dehazed: Option<RgbImage>,
    /// Every detection in the frame the detector saw.
    pub detections: Vec<Detection>,
    /// The target the servo chose and its pixel error.
    pub observation: Observation,
    /// Servo events raised since the last frame (lost, reacquired, arrived, ...).
    pub events: Vec<ServoEvent>,
    /// Stage timings.
    pub times: StageTimes,
    /// The frame was bit for bit the one before: a frozen camera (a live sensor's noise never
    /// repeats), so nothing ran on it and the servo kept its last measurement.
    pub stale: bool,
}

/// What dehazing and detection made of one frame, before the servo sees it.
#[derive(Debug, Clone)]
pub struct Sighting {
    /// The dehazed frame (`None` when no dehazer runs).
    pub dehazed: Option<RgbImage>,
    /// Every detection in the frame the detector saw.
    pub detections: Vec<Detection>,
    /// The frame's `(width, height)`.
    pub size: (u32, u32),
    /// Stage timings (the servo's still 0).
    pub times: StageTimes,
    /// The frame was bit for bit the one before ([`Perception::stale`]).
    pub stale: bool,
}

/// Dehazer, detector and servo, wired in order.
#[derive(Debug)]
pub struct Pipeline<D: Detect = Detector> {
    /// Cleans each frame first.
    pub dehazer: Dehazer,
    /// Finds the target.
    pub detector: D,
    /// Steers on it.
    pub servo: Servo,
    /// The last frame perceived, to recognise a frozen camera.
    last_frame: Option<RgbImage>,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl<D: Detect> Pipeline<D> {
    /// Wires the three stages.
    pub fn new(dehazer: Dehazer, detector: D, servo: Servo) -> Self {
        Pipeline {
            dehazer,
            detector,
            servo,
            last_frame: None,
        }
    }

    /// Runs one camera frame through dehazing, detection and target selection, as a frame
    /// captured now: [`Pipeline::sight`] then [`Pipeline::observe`].
    pub fn perceive(&mut self, frame: &RgbImage) -> Result<Perception> {
        let captured_at_s = self.servo.time_s();
        let sighting = self.sight(frame)?;
        self.observe(sighting, captured_at_s)
    }

    /// Dehazes and detects one camera frame, the slow half of perception, without touching
    /// the servo. A frame equal to the one before is stale ([`Sighting::stale`]): nothing runs
    /// on it.
    pub fn sight(&mut self, frame: &RgbImage) -> Result<Sighting> {
        let size = (frame.width(), frame.height());
        if self.last_frame.as_ref() == Some(frame) {
            return Ok(Sighting {
                dehazed: None,
                detections: Vec::new(),
                size,
                times: StageTimes::default(),
                stale: true,
            });
        }
        self.last_frame = Some(frame.clone());
        let t0 = Instant::now();
        let dehazed = self.dehazer.apply(frame)?;
        let dehaze_ms = ms_since(t0);
        let t1 = Instant::now();
        let detections = self.detector.detect(dehazed.as_ref().unwrap_or(frame))?;
        let detect_ms = ms_since(t1);
        Ok(Sighting {
            dehazed,
            detections,
            size,
            times: StageTimes {
                dehaze_ms,
                detect_ms,
                servo_ms: 0.0,
            },
            stale: false,
        })
    }

    /// Hands a sighting of a frame captured at servo time `captured_at_s` to the servo
    /// ([`Servo::observe_captured`]), however late: a stale one leaves the servo going on
    /// from its last measurement, as it does between frames.
    pub fn observe(&mut self, sighting: Sighting, captured_at_s: f64) -> Result<Perception> {
        let Sighting {
            dehazed,
            detections,
            size,
            mut times,
            stale,
        } = sighting;
        let t2 = Instant::now();
        let observation = if stale {
            Observation::default()
        } else {
            let observation = self
                .servo
                .observe_captured(&detections, size, captured_at_s)?;
            times.servo_ms = ms_since(t2);
            observation
        };
        Ok(Perception {
            dehazed,
            detections,
            observation,
            events: self.servo.take_events(),
            times,
            stale,
        })
    }

    /// One control step: the thrust command for the vessel's measured motion.
    pub fn control(&mut self, odometry: Odometry, dt: f32) -> Result<Command> {
        self.servo.step(odometry, dt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::servo::ServoConfig;
    use std::cell::Cell;

    /// Finds one box in every frame, and counts the frames it was given.
    struct Counting(Cell<usize>);

    impl Detect for Counting {
        fn detect(&self, _: &RgbImage) -> Result<Vec<Detection>> {
            self.0.set(self.0.get() + 1);
            Ok(vec![Detection {
                class_id: 8,
                class_name: "boat".into(),
                confidence: 0.9,
                bbox: [300.0, 200.0, 340.0, 240.0],
            }])
        }
    }

    #[test]
    fn a_repeated_frame_is_stale_and_not_perceived_again() {
        let servo = Servo::new(ServoConfig::default()).unwrap();
        let mut pipeline = Pipeline::new(Dehazer::None, Counting(Cell::new(0)), servo);
        let frame = RgbImage::from_pixel(640, 480, image::Rgb([90, 120, 150]));
        let mut other = frame.clone();
        other.put_pixel(7, 7, image::Rgb([91, 120, 150]));
        let fresh = pipeline.perceive(&frame).unwrap();
        assert!(!fresh.stale && fresh.observation.target.is_some());
        let again = pipeline.perceive(&frame).unwrap();
        assert!(again.stale && again.observation.target.is_none());
        assert!(again.detections.is_empty());
        // One pixel's noise makes a frame new.
        assert!(!pipeline.perceive(&other).unwrap().stale);
        assert_eq!(pipeline.detector.0.get(), 2);
    }
}
