//! The collision-avoidance layer between the servo and the thrust allocator: the paper's
//! LiDAR "for collision avoidance" made into a rule. Whatever the camera says, a hull within
//! the stop distance ahead makes the USV brake, and back off if it comes closer still, while
//! the servo keeps the camera on its target (a crossing vessel is let pass: give way, do not
//! turn away and lose the target); control of the speed goes back to the servo once nothing
//! is within the clear distance ahead.

use serde::{Deserialize, Serialize};

use super::wrap_angle;
use crate::error::{Error, Result};

/// One LiDAR revolution, as `sensor_msgs/LaserScan` carries it: ranges at evenly spaced
/// bearings from the bow, counter-clockwise (left) positive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarScan {
    /// Bearing of the first range, radians.
    pub angle_min_rad: f32,
    /// Bearing step between ranges, radians.
    pub angle_increment_rad: f32,
    /// Distance to the first return along each bearing, metres; infinite (or NaN) where
    /// nothing returned.
    pub ranges_m: Vec<f32>,
}

impl LidarScan {
    /// The nearest return within `half_width_rad` of the bow, as `(bearing, range)`.
    pub fn nearest_ahead(&self, half_width_rad: f32) -> Option<(f32, f32)> {
        self.ranges_m
            .iter()
            .enumerate()
            .map(|(i, &r)| (self.angle_min_rad + i as f32 * self.angle_increment_rad, r))
            .filter(|&(b, r)| r.is_finite() && r >= 0.0 && wrap_angle(b).abs() <= half_width_rad)
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }
}

/// When the safety layer takes over and gives control back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyConfig {
    /// A return this close ahead takes control from the servo, metres from the sensor.
    pub stop_distance_m: f32,
    /// Control goes back once nothing ahead is this close, metres (more than the stop
    /// distance, so that it does not chatter).
    pub clear_distance_m: f32,
    /// Half-width of the watched sector either side of the bow, radians.
    pub sector_half_rad: f32,
    /// Closer than this fraction of the stop distance, the USV backs off.
    pub back_off_fraction: f32,
    /// Speed when backing off, m/s (negative: astern).
    pub back_off_speed_mps: f32,
    /// A scan older than this no longer counts, seconds.
    pub max_scan_age_s: f32,
}

impl Default for SafetyConfig {
    /// Sized for the MBZIRC USV: it stops from cruise in about a hull length.
    fn default() -> Self {
        SafetyConfig {
            stop_distance_m: 20.0,
            clear_distance_m: 26.0,
            sector_half_rad: 50f32.to_radians(),
            back_off_fraction: 0.6,
            back_off_speed_mps: -0.6,
            max_scan_age_s: 0.5,
        }
    }
}

impl SafetyConfig {
    /// Checks the distances (positive, clear beyond stop), the sector and the rates.
    pub fn validate(&self) -> Result<()> {
        let pos = |v: f32| v.is_finite() && v > 0.0;
        if pos(self.stop_distance_m)
            && pos(self.clear_distance_m)
            && self.clear_distance_m > self.stop_distance_m
            && pos(self.sector_half_rad)
            && self.sector_half_rad <= std::f32::consts::PI
            && (0.0..=1.0).contains(&self.back_off_fraction)
            && self.back_off_speed_mps.is_finite()
            && self.back_off_speed_mps <= 0.0
            && pos(self.max_scan_age_s)
        {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "safety config: distances, sector and scan age must be positive and finite, the clear distance beyond the stop distance, the sector at most pi, the back-off fraction in [0, 1] and its speed <= 0 ({self:?})"
            )))
        }
    }
}

/// What the safety layer wants this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Avoidance {
    /// The servo steers.
    Clear,
    /// Hold this speed (0: brake; negative: back off), whatever the servo wants.
    Avoid {
        /// m/s.
        speed_mps: f32,
    },
}

/// The layer's memory: the last scan and whether it holds control.
#[derive(Debug, Clone, Default)]
pub(crate) struct SafetyLayer {
    nearest: Option<(f32, f32)>,
    scan_age_s: f32,
    avoiding: bool,
}

impl SafetyLayer {
    /// Takes a new scan.
    pub(crate) fn scan(&mut self, scan: &LidarScan, config: &SafetyConfig) {
        self.nearest = scan.nearest_ahead(config.sector_half_rad);
        self.scan_age_s = 0.0;
    }

    /// Decides this step; returns the decision and whether it changed (`Some(true)`: taken
    /// over, `Some(false)`: given back).
    pub(crate) fn step(&mut self, dt: f32, config: &SafetyConfig) -> (Avoidance, Option<bool>) {
        self.scan_age_s += dt;
        let fresh = self.scan_age_s <= config.max_scan_age_s;
        let nearest = self.nearest.filter(|_| fresh);
        let was = self.avoiding;
        self.avoiding = match nearest {
            Some((_, r)) if r <= config.stop_distance_m => true,
            Some((_, r)) if was && r <= config.clear_distance_m => true,
            // A stale scan keeps the last decision until a fresh one says otherwise.
            None if was && !fresh => true,
            _ => false,
        };
        let change = (self.avoiding != was).then_some(self.avoiding);
        if !self.avoiding {
            return (Avoidance::Clear, change);
        }
        let too_close =
            nearest.is_some_and(|(_, r)| r < config.back_off_fraction * config.stop_distance_m);
        let speed_mps = if too_close {
            config.back_off_speed_mps
        } else {
            0.0
        };
        (Avoidance::Avoid { speed_mps }, change)
    }

    /// The nearest return ahead in the last scan, `(bearing, range)`.
    pub(crate) fn nearest(&self) -> Option<(f32, f32)> {
        self.nearest
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(returns: &[(f32, f32)]) -> LidarScan {
        let n = 360;
        let step = std::f32::consts::TAU / n as f32;
        let mut ranges_m = vec![f32::INFINITY; n];
        for &(deg, r) in returns {
            let i = ((deg.to_radians() + std::f32::consts::PI) / step).round() as usize % n;
            ranges_m[i] = r;
        }
        LidarScan {
            angle_min_rad: -std::f32::consts::PI,
            angle_increment_rad: step,
            ranges_m,
        }
    }

    #[test]
    fn the_nearest_return_ahead_ignores_the_sides_and_astern() {
        let s = scan(&[(0.0, 40.0), (20.0, 30.0), (90.0, 5.0), (180.0, 2.0)]);
        let (b, r) = s.nearest_ahead(50f32.to_radians()).unwrap();
        assert_eq!(r, 30.0);
        assert!((b.to_degrees() - 20.0).abs() < 0.6, "{}", b.to_degrees());
        assert!(scan(&[(120.0, 3.0)]).nearest_ahead(1.0).is_none());
    }

    #[test]
    fn it_takes_over_inside_the_stop_distance_and_gives_back_beyond_the_clear_one() {
        let c = SafetyConfig::default();
        let mut layer = SafetyLayer::default();
        layer.scan(&scan(&[(10.0, 30.0)]), &c);
        assert_eq!(layer.step(0.05, &c), (Avoidance::Clear, None));
        // Inside the stop distance: brake; closer still: back off.
        layer.scan(&scan(&[(10.0, 18.0)]), &c);
        let stop = Avoidance::Avoid { speed_mps: 0.0 };
        assert_eq!(layer.step(0.05, &c), (stop, Some(true)));
        layer.scan(&scan(&[(10.0, 10.0)]), &c);
        let back = Avoidance::Avoid {
            speed_mps: c.back_off_speed_mps,
        };
        assert_eq!(layer.step(0.05, &c), (back, None));
        // Between the two distances it keeps control; beyond the clear one it lets go.
        layer.scan(&scan(&[(-15.0, 24.0)]), &c);
        assert_eq!(layer.step(0.05, &c), (stop, None));
        layer.scan(&scan(&[(-15.0, 27.0)]), &c);
        assert_eq!(layer.step(0.05, &c), (Avoidance::Clear, Some(false)));
        // A scan that stops coming keeps the last decision.
        layer.scan(&scan(&[(0.0, 15.0)]), &c);
        layer.step(0.05, &c);
        for _ in 0..40 {
            assert_eq!(layer.step(0.05, &c).0, stop);
        }
    }

    #[test]
    fn a_bad_config_is_refused() {
        let bad = SafetyConfig {
            clear_distance_m: 10.0,
            ..SafetyConfig::default()
        };
        assert!(bad.validate().is_err());
        assert!(SafetyConfig::default().validate().is_ok());
    }
}
