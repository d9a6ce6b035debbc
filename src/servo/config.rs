//! What the servo is told: its gains, limits, arrival rule and lost-target policy, checked
//! before it runs.

use serde::{Deserialize, Serialize};

use super::allocator::ThrustAllocator;
use super::pid::PidConfig;
use super::safety::SafetyConfig;
use super::target::TargetSelector;
use crate::error::{Error, Result};

/// Units of the pixel error fed to the heading PID.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ErrorUnits {
    /// Pixels, as in the paper (gains per pixel).
    Pixels,
    /// Pixels divided by half the image width: gains carry over between resolutions.
    Normalized,
}

/// When the USV has arrived.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Arrival {
    /// The box's height reaches this fraction of the frame's height.
    BoxFraction(f32),
    /// The range estimated from the box height and the target's known height
    /// (`range = fy * height / box_height`) falls to this many metres.
    Range {
        /// Height of the target vessel above the waterline, metres.
        vessel_height_m: f32,
        /// Arrival range, metres.
        range_m: f32,
    },
}

/// What to do when the target is not seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LostPolicy {
    /// Seconds allowed to find the target at the start, sweeping the bow left, right and
    /// back (a quarter, a half and a quarter of the time) at the search yaw rate and speed.
    pub acquire_s: f32,
    /// Seconds to hold the heading at search speed after losing the target.
    pub hold_s: f32,
    /// Seconds to turn towards the side the target was last seen on, after holding.
    pub search_s: f32,
    /// Yaw rate while searching, rad/s.
    pub search_yaw_rate: f32,
    /// Forward speed while holding or searching, m/s.
    pub search_speed_mps: f32,
    /// How fast the window around a cued bearing ([`Servo::cue`](super::Servo::cue)) widens while the target
    /// is unseen, rad/s: the target's own bearing rate plus the gyro's drift.
    #[serde(default = "default_bearing_drift")]
    pub bearing_drift_rps: f32,
}

fn default_bearing_drift() -> f32 {
    0.5f32.to_radians()
}

impl Default for LostPolicy {
    fn default() -> Self {
        LostPolicy {
            acquire_s: 12.0,
            hold_s: 4.0,
            search_s: 12.0,
            search_yaw_rate: 0.15,
            search_speed_mps: 0.8,
            bearing_drift_rps: default_bearing_drift(),
        }
    }
}

/// Everything the servo needs to know.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServoConfig {
    /// Units of the pixel error.
    pub units: ErrorUnits,
    /// Outer loop: pixel error to yaw-rate command (rad/s).
    pub heading: PidConfig,
    /// Inner loop: yaw-rate error (rad/s) to yaw moment (N m), added to a drag feed-forward.
    pub yaw_rate: PidConfig,
    /// Speed loop: speed error (m/s) to surge force (N), added to a drag feed-forward.
    pub surge: PidConfig,
    /// Linear and quadratic surge drag of the hull, for the feed-forward (51.3, 72.4).
    pub surge_drag: [f32; 2],
    /// Linear yaw drag, for the feed-forward (400).
    pub yaw_drag: f32,
    /// Forward speed while the target is far, m/s.
    pub cruise_speed_mps: f32,
    /// Forward speed just before arrival, m/s.
    pub approach_speed_mps: f32,
    /// Range (or box fraction, scaled the same way) at which slowing down starts: this many
    /// times the arrival range.
    pub slow_down_factor: f32,
    /// Arrival rule.
    pub arrival: Arrival,
    /// The camera's focal length, pixels (554.3 for the MBZIRC VGA camera).
    pub focal_px: f32,
    /// Target selection.
    pub selector: TargetSelector,
    /// Lost-target behaviour.
    pub lost: LostPolicy,
    /// How a surge and yaw command becomes the two thrusters' commands.
    pub allocator: ThrustAllocator,
    /// Collision avoidance on the LiDAR ([`Servo::observe_scan`](super::Servo::observe_scan)); idle until a scan comes.
    #[serde(default)]
    pub safety: SafetyConfig,
}

impl Default for ServoConfig {
    /// Tuned for the MBZIRC USV, its VGA camera and a dhow 15 m high.
    fn default() -> Self {
        ServoConfig {
            units: ErrorUnits::Normalized,
            heading: PidConfig {
                rate_limit: Some(0.6),
                integral_limit: Some(0.05),
                ..PidConfig::new(0.55, 0.03, 0.04, 0.4)
            },
            yaw_rate: PidConfig::new(3000.0, 400.0, 0.0, 2400.0),
            surge: PidConfig::new(600.0, 60.0, 0.0, 1700.0),
            surge_drag: [51.3, 72.4],
            yaw_drag: 400.0,
            cruise_speed_mps: 2.5,
            approach_speed_mps: 0.8,
            slow_down_factor: 2.0,
            arrival: Arrival::Range {
                vessel_height_m: 15.0,
                range_m: 40.0,
            },
            focal_px: 554.3,
            selector: TargetSelector::default(),
            lost: LostPolicy::default(),
            allocator: ThrustAllocator::default(),
            safety: SafetyConfig::default(),
        }
    }
}

impl ServoConfig {
    /// Checks every part.
    pub fn validate(&self) -> Result<()> {
        self.heading.validate()?;
        self.yaw_rate.validate()?;
        self.surge.validate()?;
        self.allocator.validate()?;
        self.safety.validate()?;
        let l = &self.lost;
        let nonneg = |v: f32| v.is_finite() && v >= 0.0;
        let arrival_ok = match self.arrival {
            Arrival::BoxFraction(f) => f > 0.0 && f <= 1.0,
            Arrival::Range {
                vessel_height_m,
                range_m,
            } => {
                vessel_height_m > 0.0
                    && vessel_height_m.is_finite()
                    && range_m > 0.0
                    && range_m.is_finite()
            }
        };
        let ok = self.surge_drag.iter().all(|v| nonneg(*v))
            && nonneg(self.yaw_drag)
            && nonneg(self.cruise_speed_mps)
            && nonneg(self.approach_speed_mps)
            && self.slow_down_factor.is_finite()
            && self.slow_down_factor > 1.0
            && self.selector.max_height_ratio.is_finite()
            && self.selector.max_height_ratio >= 1.0
            && self.selector.max_width_ratio.is_finite()
            && self.selector.max_width_ratio >= 1.0
            && self
                .selector
                .any_class_iou
                .is_none_or(|t| t > 0.0 && t <= 1.0)
            && self.focal_px.is_finite()
            && self.focal_px > 0.0
            && arrival_ok
            && nonneg(l.acquire_s)
            && nonneg(l.hold_s)
            && nonneg(l.search_s)
            && nonneg(l.search_yaw_rate)
            && nonneg(l.search_speed_mps)
            && nonneg(l.bearing_drift_rps);
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "servo config: speeds, drags, times and rates must be finite and >= 0, the focal length and arrival > 0, the slow-down factor > 1, the selector's height and width ratios >= 1 and its any-class IoU in (0, 1] ({self:?})"
            )))
        }
    }
}
