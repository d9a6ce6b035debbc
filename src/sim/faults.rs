//! Faults a USV meets at sea, as options of a run ([`crate::sim::ScenarioConfig::faults`]):
//! lost and frozen camera frames, perception that takes time, weak thrusters, a steady current
//! and a drifting gyro. Each is off by default, and a run without faults is the same, bit for bit, as one from before they
//! existed: their random draws come from a stream of their own.

use serde::{Deserialize, Serialize};

use super::render::Pose;
use crate::detection::Detection;
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::servo::{Thrust, ThrustAllocator};

/// How long a camera frame takes to become a measurement: its detections act on the servo
/// this long after the frame was captured, and frames that arrive while one is still being
/// perceived are skipped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Latency {
    /// A fixed delay, seconds (0: instant, the simulator's ideal).
    Seconds(f32),
    /// The wall time this machine took to dehaze and detect each frame. The one setting that
    /// makes a seeded run vary from run to run.
    Measured,
}

impl Default for Latency {
    fn default() -> Self {
        Latency::Seconds(0.0)
    }
}

impl std::str::FromStr for Latency {
    type Err = Error;

    /// `measured`, or a delay in seconds.
    fn from_str(s: &str) -> Result<Self> {
        if s == "measured" {
            return Ok(Latency::Measured);
        }
        let seconds = s.parse().map_err(|_| {
            Error::InvalidInput(format!(
                "latency `{s}`: expected `measured` or a delay in seconds"
            ))
        })?;
        let latency = Latency::Seconds(seconds);
        latency.validate()?;
        Ok(latency)
    }
}

impl Latency {
    /// Longest fixed delay accepted, seconds: beyond it no servo could act on a box.
    pub const MAX_S: f32 = 60.0;

    /// Checks a fixed delay: finite, in [0, [`Latency::MAX_S`]].
    pub fn validate(&self) -> Result<()> {
        match *self {
            Latency::Seconds(s) if !(0.0..=Self::MAX_S).contains(&s) => {
                Err(Error::InvalidConfig(format!(
                    "fault latency = {s} s: a delay must lie in [0, {}] seconds",
                    Self::MAX_S
                )))
            }
            _ => Ok(()),
        }
    }

    /// The delay of a frame whose dehazing and detection took `perception_ms` of wall time.
    pub fn seconds(&self, perception_ms: f64) -> f32 {
        match *self {
            Latency::Seconds(s) => s,
            Latency::Measured => (perception_ms / 1e3) as f32,
        }
    }
}

/// A second vessel in the scene, which the servo must never follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Distractor {
    /// The target alone.
    #[default]
    None,
    /// A smaller dhow crossing the line of sight 30-150 m ahead at 1-2 m/s, timed to pass
    /// about when the USV gets there.
    Crossing,
    /// A smaller dhow at anchor 60-120 m away, 20-40 degrees off the initial line of sight.
    Anchored,
}

named_values!(Distractor, "distractor", {
    None => "none",
    Crossing => "crossing",
    Anchored => "anchored",
});

/// Where a run's distractor starts and how it moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct DistractorTrack {
    /// Its pose at the start (world frame: the USV at the origin, the target on +x).
    pub(crate) start: Pose,
    /// Its speed along its heading, m/s (0 at anchor).
    pub(crate) speed_mps: f32,
}

/// The faults of one run, each with its severity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Faults {
    /// Fraction of camera frames lost before perception, drawn per frame (0: none).
    pub drop_frames: f32,
    /// Fraction of camera frames that deliver the previous image again, drawn per frame (0:
    /// none); the pipeline must see them as stale ([`crate::pipeline::Perception::stale`]).
    pub frozen_frames: f32,
    /// Delay from a frame's capture to its detections acting on the servo (absent from runs
    /// made before it existed: none).
    #[serde(default)]
    pub latency: Latency,
    /// A second vessel in the scene (absent from runs made before it existed: none).
    #[serde(default)]
    pub distractor: Distractor,
    /// Spurious boxes of the target's class added to each frame's detections, on average
    /// (0.2: one in five frames), at random places and sizes.
    #[serde(default)]
    pub false_boxes: f32,
    /// Fraction of its (saturated) command the left thruster delivers (1: healthy).
    pub thrust_left: f32,
    /// Fraction of its (saturated) command the right thruster delivers (1: healthy).
    pub thrust_right: f32,
    /// A steady current across the initial line of sight, m/s: positive sets the USV towards
    /// its left at the start (the world's +y), negative towards its right.
    pub current_mps: f32,
    /// Constant error of the gyro's yaw rate, degrees per second.
    pub gyro_bias_dps: f32,
    /// Standard deviation of the gyro's extra white noise, degrees per second, on top of the
    /// sensor noise every run has.
    pub gyro_noise_dps: f32,
}

impl Default for Faults {
    fn default() -> Self {
        Faults::NONE
    }
}

impl Faults {
    /// No fault.
    pub const NONE: Faults = Faults {
        drop_frames: 0.0,
        frozen_frames: 0.0,
        latency: Latency::Seconds(0.0),
        distractor: Distractor::None,
        false_boxes: 0.0,
        thrust_left: 1.0,
        thrust_right: 1.0,
        current_mps: 0.0,
        gyro_bias_dps: 0.0,
        gyro_noise_dps: 0.0,
    };

    /// Most false boxes a frame may get on average.
    pub const MAX_FALSE_BOXES: f32 = 20.0;

    /// Checks each severity: fractions in [0, 1], speeds and rates finite, noise not negative.
    pub fn validate(&self) -> Result<()> {
        let fraction = |name: &str, v: f32| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(Error::InvalidConfig(format!(
                    "fault {name} = {v}: a fraction must lie in [0, 1]"
                )))
            }
        };
        fraction("drop_frames", self.drop_frames)?;
        fraction("frozen_frames", self.frozen_frames)?;
        self.latency.validate()?;
        if !(0.0..=Self::MAX_FALSE_BOXES).contains(&self.false_boxes) {
            return Err(Error::InvalidConfig(format!(
                "fault false_boxes = {}: boxes per frame must lie in [0, {}]",
                self.false_boxes,
                Self::MAX_FALSE_BOXES
            )));
        }
        fraction("thrust_left", self.thrust_left)?;
        fraction("thrust_right", self.thrust_right)?;
        for (name, v) in [
            ("current_mps", self.current_mps),
            ("gyro_bias_dps", self.gyro_bias_dps),
        ] {
            if !v.is_finite() {
                return Err(Error::InvalidConfig(format!(
                    "fault {name} = {v} must be finite"
                )));
            }
        }
        if !(self.gyro_noise_dps.is_finite() && self.gyro_noise_dps >= 0.0) {
            return Err(Error::InvalidConfig(format!(
                "fault gyro_noise_dps = {} must be finite and not negative",
                self.gyro_noise_dps
            )));
        }
        Ok(())
    }

    /// The thrust the vessel gets for `command`: saturated as the thrusters deliver it
    /// ([`ThrustAllocator::saturate`]), then weakened by each thruster's fault.
    pub fn delivered(&self, command: Thrust, limits: &ThrustAllocator) -> Thrust {
        let full = limits.saturate(command);
        Thrust {
            left_n: full.left_n * self.thrust_left,
            right_n: full.right_n * self.thrust_right,
        }
    }

    /// The current's velocity over the ground, m/s, in the world's (x, y).
    pub fn current_velocity(&self) -> (f32, f32) {
        (0.0, self.current_mps)
    }
}

/// The random side of a run's faults: its own stream, drawn only by the faults that are on.
pub(crate) struct FaultDraws {
    faults: Faults,
    rng: Rng,
}

impl FaultDraws {
    /// The draws of `faults` in the run of `seed`.
    pub(crate) fn new(faults: Faults, seed: u64) -> Self {
        FaultDraws {
            faults,
            rng: Rng::new(seed ^ 0xFA17_5EED),
        }
    }

    /// The distractor's track, drawn once at the start of the run (`None` without one).
    pub(crate) fn distractor(&mut self) -> Option<DistractorTrack> {
        let side = |rng: &mut Rng| if rng.unit() < 0.5 { 1.0 } else { -1.0 };
        match self.faults.distractor {
            Distractor::None => None,
            Distractor::Crossing => {
                let ahead = self.rng.uniform(30.0, 150.0);
                let course = side(&mut self.rng) * self.rng.uniform(70.0, 110.0).to_radians();
                let speed = self.rng.uniform(1.0, 2.0);
                // The USV cruises at about 2.3 m/s after acquiring.
                let meet_s = (ahead / 2.3 + self.rng.uniform(-4.0, 2.0)).max(3.0);
                let back = speed * meet_s;
                Some(DistractorTrack {
                    start: Pose {
                        x: (ahead - back * course.cos()) as f32,
                        y: (-back * course.sin()) as f32,
                        yaw: course as f32,
                    },
                    speed_mps: speed as f32,
                })
            }
            Distractor::Anchored => {
                let range = self.rng.uniform(60.0, 120.0);
                let angle = side(&mut self.rng) * self.rng.uniform(20.0, 40.0).to_radians();
                Some(DistractorTrack {
                    start: Pose {
                        x: (range * angle.cos()) as f32,
                        y: (range * angle.sin()) as f32,
                        yaw: self
                            .rng
                            .uniform(-std::f64::consts::PI, std::f64::consts::PI)
                            as f32,
                    },
                    speed_mps: 0.0,
                })
            }
        }
    }

    /// Whether the next camera frame is lost.
    pub(crate) fn frame_lost(&mut self) -> bool {
        self.faults.drop_frames > 0.0 && self.rng.unit() < self.faults.drop_frames as f64
    }

    /// Whether the next camera frame repeats the one before.
    pub(crate) fn frame_frozen(&mut self) -> bool {
        self.faults.frozen_frames > 0.0 && self.rng.unit() < self.faults.frozen_frames as f64
    }

    /// The spurious boxes of class `class` (named `name`) in the next frame of `size`: the
    /// whole part of the rate always, one more with the fractional part's probability.
    pub(crate) fn false_boxes(&mut self, size: (u32, u32), class: (usize, &str)) -> Vec<Detection> {
        let rate = self.faults.false_boxes;
        if rate <= 0.0 {
            return Vec::new();
        }
        let extra = self.rng.unit() < rate.fract() as f64;
        let (w, h) = (size.0 as f64, size.1 as f64);
        (0..rate.trunc() as usize + extra as usize)
            .map(|_| {
                let bh = self.rng.uniform(8.0, (0.25 * h).max(9.0)).min(h);
                let bw = (bh * self.rng.uniform(0.8, 3.0)).min(w);
                let x = self.rng.uniform(0.0, w - bw);
                let y = self.rng.uniform(0.0, h - bh);
                Detection {
                    class_id: class.0,
                    class_name: class.1.to_string(),
                    confidence: self.rng.uniform(0.3, 0.9) as f32,
                    bbox: [x as f32, y as f32, (x + bw) as f32, (y + bh) as f32],
                }
            })
            .collect()
    }

    /// The gyro's error on the next reading, rad/s: its bias and its extra noise.
    pub(crate) fn gyro_error_rps(&mut self) -> f32 {
        let noise = if self.faults.gyro_noise_dps > 0.0 {
            self.rng.normal() as f32 * self.faults.gyro_noise_dps
        } else {
            0.0
        };
        (self.faults.gyro_bias_dps + noise).to_radians()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn severities_out_of_range_are_refused_by_name() {
        assert!(Faults::NONE.validate().is_ok());
        let bad = [
            Faults {
                drop_frames: 1.5,
                ..Faults::NONE
            },
            Faults {
                thrust_left: -0.1,
                ..Faults::NONE
            },
            Faults {
                frozen_frames: 2.0,
                ..Faults::NONE
            },
            Faults {
                thrust_right: f32::NAN,
                ..Faults::NONE
            },
            Faults {
                current_mps: f32::INFINITY,
                ..Faults::NONE
            },
            Faults {
                gyro_noise_dps: -1.0,
                ..Faults::NONE
            },
            Faults {
                latency: Latency::Seconds(f32::NAN),
                ..Faults::NONE
            },
            Faults {
                false_boxes: -0.5,
                ..Faults::NONE
            },
        ];
        let names = [
            "drop_frames",
            "thrust_left",
            "frozen_frames",
            "thrust_right",
            "current_mps",
            "gyro_noise_dps",
            "latency",
            "false_boxes",
        ];
        for (faults, name) in bad.iter().zip(names) {
            let err = faults.validate().unwrap_err().to_string();
            assert!(err.contains(name), "{err}");
        }
    }

    #[test]
    fn a_latency_is_measured_or_a_delay_within_bounds() {
        assert_eq!("measured".parse::<Latency>().unwrap(), Latency::Measured);
        assert_eq!("0.5".parse::<Latency>().unwrap(), Latency::Seconds(0.5));
        for bad in ["-0.1", "inf", "NaN", "61", "soon", ""] {
            assert!(bad.parse::<Latency>().is_err(), "{bad}");
        }
        assert_eq!(Latency::Measured.seconds(250.0), 0.25);
        assert_eq!(Latency::Seconds(0.5).seconds(250.0), 0.5);
    }

    #[test]
    fn a_weak_thruster_delivers_its_fraction_of_the_saturated_command() {
        let limits = ThrustAllocator::default();
        let faults = Faults {
            thrust_left: 0.6,
            ..Faults::NONE
        };
        let command = Thrust {
            left_n: 2.0 * limits.forward_limit_n,
            right_n: 100.0,
        };
        let got = faults.delivered(command, &limits);
        assert!((got.left_n - 0.6 * limits.forward_limit_n).abs() < 1e-3);
        assert_eq!(got.right_n, 100.0);
        let nan = Thrust {
            left_n: f32::NAN,
            right_n: f32::NEG_INFINITY,
        };
        let got = Faults::NONE.delivered(nan, &limits);
        assert_eq!((got.left_n, got.right_n), (0.0, limits.reverse_limit_n));
    }

    #[test]
    fn frames_are_lost_at_the_stated_rate_and_none_without_the_fault() {
        let mut none = FaultDraws::new(Faults::NONE, 3);
        assert!((0..1000).all(|_| !none.frame_lost()));
        let mut draws = FaultDraws::new(
            Faults {
                drop_frames: 0.3,
                ..Faults::NONE
            },
            3,
        );
        let lost = (0..4000).filter(|_| draws.frame_lost()).count();
        assert!((1080..=1320).contains(&lost), "{lost} of 4000");
    }

    #[test]
    fn a_crossing_distractor_crosses_the_line_of_sight_ahead_and_an_anchored_one_stays_aside() {
        assert!(FaultDraws::new(Faults::NONE, 0).distractor().is_none());
        for seed in 0..50 {
            let faults = |distractor| Faults {
                distractor,
                ..Faults::NONE
            };
            let c = FaultDraws::new(faults(Distractor::Crossing), seed)
                .distractor()
                .unwrap();
            // Where its course meets the line of sight (y = 0).
            let (s, k) = c.start.yaw.sin_cos();
            let t = -c.start.y / (c.speed_mps * s);
            let x = c.start.x + c.speed_mps * k * t;
            assert!(
                t >= 3.0 && (29.9..=150.1).contains(&x),
                "seed {seed}: {c:?}"
            );
            let a = FaultDraws::new(faults(Distractor::Anchored), seed)
                .distractor()
                .unwrap();
            let (r, angle) = (a.start.x.hypot(a.start.y), a.start.y.atan2(a.start.x));
            assert!(a.speed_mps == 0.0 && (60.0..=120.0).contains(&r), "{a:?}");
            assert!((20.0..=40.0).contains(&angle.to_degrees().abs()), "{a:?}");
        }
        assert_eq!(
            "crossing".parse::<Distractor>().unwrap(),
            Distractor::Crossing
        );
        assert!("tanker".parse::<Distractor>().is_err());
    }

    #[test]
    fn false_boxes_come_at_the_stated_rate_inside_the_frame() {
        let mut none = FaultDraws::new(Faults::NONE, 2);
        assert!(none.false_boxes((640, 480), (8, "boat")).is_empty());
        let mut draws = FaultDraws::new(
            Faults {
                false_boxes: 0.2,
                ..Faults::NONE
            },
            2,
        );
        let boxes: Vec<Detection> = (0..4000)
            .flat_map(|_| draws.false_boxes((640, 480), (8, "boat")))
            .collect();
        assert!(
            (700..=900).contains(&boxes.len()),
            "{} in 4000 frames",
            boxes.len()
        );
        for d in &boxes {
            let [x1, y1, x2, y2] = d.bbox;
            assert!(0.0 <= x1 && x1 < x2 && x2 <= 640.0 && 0.0 <= y1 && y1 < y2 && y2 <= 480.0);
            assert!(d.class_id == 8 && d.class_name == "boat" && d.confidence >= 0.3);
        }
        let mut many = FaultDraws::new(
            Faults {
                false_boxes: 2.5,
                ..Faults::NONE
            },
            2,
        );
        let n: usize = (0..1000)
            .map(|_| many.false_boxes((64, 48), (0, "x")).len())
            .sum();
        assert!((2350..=2650).contains(&n), "{n}");
    }

    #[test]
    fn the_gyro_error_is_its_bias_plus_zero_mean_noise() {
        let mut bias = FaultDraws::new(
            Faults {
                gyro_bias_dps: 0.5,
                ..Faults::NONE
            },
            1,
        );
        assert_eq!(bias.gyro_error_rps(), 0.5f32.to_radians());
        let mut noisy = FaultDraws::new(
            Faults {
                gyro_noise_dps: 2.0,
                ..Faults::NONE
            },
            1,
        );
        let e: Vec<f32> = (0..4000)
            .map(|_| noisy.gyro_error_rps().to_degrees())
            .collect();
        let mean = e.iter().sum::<f32>() / e.len() as f32;
        let sd = (e.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / e.len() as f32).sqrt();
        assert!(mean.abs() < 0.1 && (sd - 2.0).abs() < 0.1, "{mean} {sd}");
    }
}
