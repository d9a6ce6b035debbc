//! Faults a USV meets at sea, as options of a run ([`crate::sim::ScenarioConfig::faults`]):
//! lost and frozen camera frames, weak thrusters, a steady current and a drifting gyro. Each is off by
//! default, and a run without faults is the same, bit for bit, as one from before they
//! existed: their random draws come from a stream of their own.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::servo::{Thrust, ThrustAllocator};

/// The faults of one run, each with its severity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Faults {
    /// Fraction of camera frames lost before perception, drawn per frame (0: none).
    pub drop_frames: f32,
    /// Fraction of camera frames that deliver the previous image again, drawn per frame (0:
    /// none); the pipeline must see them as stale ([`crate::pipeline::Perception::stale`]).
    pub frozen_frames: f32,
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
        thrust_left: 1.0,
        thrust_right: 1.0,
        current_mps: 0.0,
        gyro_bias_dps: 0.0,
        gyro_noise_dps: 0.0,
    };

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

    /// Whether the next camera frame is lost.
    pub(crate) fn frame_lost(&mut self) -> bool {
        self.faults.drop_frames > 0.0 && self.rng.unit() < self.faults.drop_frames as f64
    }

    /// Whether the next camera frame repeats the one before.
    pub(crate) fn frame_frozen(&mut self) -> bool {
        self.faults.frozen_frames > 0.0 && self.rng.unit() < self.faults.frozen_frames as f64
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
        ];
        let names = [
            "drop_frames",
            "thrust_left",
            "frozen_frames",
            "thrust_right",
            "current_mps",
            "gyro_noise_dps",
        ];
        for (faults, name) in bad.iter().zip(names) {
            let err = faults.validate().unwrap_err().to_string();
            assert!(err.contains(name), "{err}");
        }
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
