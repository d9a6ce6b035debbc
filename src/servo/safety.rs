//! The collision-avoidance layer between the servo and the thrust allocator: the paper's
//! LiDAR "for collision avoidance" made into two rules. Whatever the camera says, a hull
//! within the stop distance ahead makes the USV brake, and back off if it comes closer still;
//! and a hull at any bearing whose motion over the last scans brings it closer than the
//! keep-clear distance makes the USV take the speed (ahead, stopped or astern) that passes it
//! widest, since braking alone leaves it in the way of a vessel coming from abeam, or of its
//! own drift in a current. The servo keeps the camera on its target meanwhile (a crossing
//! vessel is let pass: give way, do not turn away and lose the target); control of the speed
//! goes back to the servo once nothing is within the clear distance ahead nor on a course to
//! pass close.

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
    /// A hull predicted to pass closer than this to the sensor (its closest point of
    /// approach, from its motion over the last scans) makes the layer choose the speed,
    /// metres.
    #[serde(default = "default_keep_clear")]
    pub keep_clear_m: f32,
    /// How far ahead in time the closest approach is predicted, seconds.
    #[serde(default = "default_cpa_horizon")]
    pub cpa_horizon_s: f32,
    /// Only hulls this close are predicted, metres.
    #[serde(default = "default_watch")]
    pub watch_distance_m: f32,
    /// Speed ahead when running clear of a hull is the widest pass, m/s.
    #[serde(default = "default_escape_speed")]
    pub escape_speed_mps: f32,
}

fn default_keep_clear() -> f32 {
    8.0
}

fn default_cpa_horizon() -> f32 {
    15.0
}

fn default_watch() -> f32 {
    40.0
}

fn default_escape_speed() -> f32 {
    1.5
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
            keep_clear_m: default_keep_clear(),
            cpa_horizon_s: default_cpa_horizon(),
            watch_distance_m: default_watch(),
            escape_speed_mps: default_escape_speed(),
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
            && pos(self.keep_clear_m)
            && pos(self.cpa_horizon_s)
            && pos(self.watch_distance_m)
            && self.escape_speed_mps.is_finite()
            && self.escape_speed_mps >= 0.0
        {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "safety config: distances, sector and scan age must be positive and finite, the clear distance beyond the stop distance, the sector at most pi, the back-off fraction in [0, 1] and its speed <= 0, the keep-clear distance, horizon and watch positive, the escape speed >= 0 ({self:?})"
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

/// The layer's memory: the last scan, the motion of the nearest hull, and whether it holds
/// control.
#[derive(Debug, Clone, Default)]
pub(crate) struct SafetyLayer {
    nearest: Option<(f32, f32)>,
    /// The nearest return at any bearing, in the body frame (x ahead, y left), metres.
    closest: Option<[f32; 2]>,
    /// Its velocity relative to the USV, body frame, m/s, smoothed over the scans.
    velocity: Option<[f32; 2]>,
    scan_age_s: f32,
    /// Yaw turned since the last scan, radians, left positive.
    yaw_since_scan: f32,
    avoiding: bool,
    escaping: bool,
}

/// Distance of closest approach within `horizon` seconds of a point at `p` moving at `v`.
fn closest_approach(p: [f32; 2], v: [f32; 2], horizon: f32) -> f32 {
    let vv = v[0] * v[0] + v[1] * v[1];
    let t = if vv > 1e-9 {
        (-(p[0] * v[0] + p[1] * v[1]) / vv).clamp(0.0, horizon)
    } else {
        0.0
    };
    (p[0] + v[0] * t).hypot(p[1] + v[1] * t)
}

/// Fastest a return may move between scans and still be the same hull, m/s.
const MAX_RELATIVE_SPEED_MPS: f32 = 15.0;

/// Weight of a new scan's velocity in the smoothed one.
const VELOCITY_GAIN: f32 = 0.3;

impl SafetyLayer {
    /// Takes a new scan.
    pub(crate) fn scan(&mut self, scan: &LidarScan, config: &SafetyConfig) {
        self.nearest = scan.nearest_ahead(config.sector_half_rad);
        let closest = scan
            .nearest_ahead(std::f32::consts::PI)
            .map(|(b, r)| [r * b.cos(), r * b.sin()]);
        let age = self.scan_age_s;
        self.velocity = match (self.closest, closest) {
            (Some(prev), Some(p)) if age > 0.0 && age <= config.max_scan_age_s => {
                // Where the last return lies in today's body frame, turned by the yaw since.
                let (s, c) = (-self.yaw_since_scan).sin_cos();
                let moved = [c * prev[0] - s * prev[1], s * prev[0] + c * prev[1]];
                let raw = [(p[0] - moved[0]) / age, (p[1] - moved[1]) / age];
                if raw[0].hypot(raw[1]) > MAX_RELATIVE_SPEED_MPS {
                    None
                } else {
                    Some(match self.velocity {
                        Some(v) => [
                            v[0] + VELOCITY_GAIN * (raw[0] - v[0]),
                            v[1] + VELOCITY_GAIN * (raw[1] - v[1]),
                        ],
                        None => raw,
                    })
                }
            }
            _ => None,
        };
        self.closest = closest;
        self.scan_age_s = 0.0;
        self.yaw_since_scan = 0.0;
    }

    /// Decides this step, given the speed the servo wants, the measured surge speed and yaw
    /// rate; returns the decision and whether it changed (`Some(true)`: taken over,
    /// `Some(false)`: given back).
    pub(crate) fn step(
        &mut self,
        dt: f32,
        config: &SafetyConfig,
        wanted_mps: f32,
        surge_mps: f32,
        yaw_rate_rps: f32,
    ) -> (Avoidance, Option<bool>) {
        self.scan_age_s += dt;
        self.yaw_since_scan = (self.yaw_since_scan + yaw_rate_rps * dt).clamp(-10.0, 10.0);
        let fresh = self.scan_age_s <= config.max_scan_age_s;
        let nearest = self.nearest.filter(|_| fresh);
        let was = self.avoiding;
        let braking = match nearest {
            Some((_, r)) if r <= config.stop_distance_m => true,
            Some((_, r)) if was && r <= config.clear_distance_m => true,
            // A stale scan keeps the last decision until a fresh one says otherwise.
            None if was && !fresh => true,
            _ => false,
        };
        let too_close =
            nearest.is_some_and(|(_, r)| r < config.back_off_fraction * config.stop_distance_m);
        let planned = match (braking, too_close) {
            (false, _) => wanted_mps,
            (true, false) => 0.0,
            (true, true) => config.back_off_speed_mps,
        };
        let escape = self.escape(config, planned, surge_mps, fresh);
        self.escaping = escape.is_some();
        self.avoiding = braking || self.escaping;
        let change = (self.avoiding != was).then_some(self.avoiding);
        match escape.or(braking.then_some(planned)) {
            Some(speed_mps) => (Avoidance::Avoid { speed_mps }, change),
            None => (Avoidance::Clear, change),
        }
    }

    /// The speed that passes the nearest hull widest, when at the `planned` speed it would
    /// pass inside the keep-clear distance (or, once escaping, inside half as much again).
    fn escape(
        &self,
        config: &SafetyConfig,
        planned: f32,
        surge_mps: f32,
        fresh: bool,
    ) -> Option<f32> {
        let (p, v) = (self.closest?, self.velocity?);
        if !fresh || p[0].hypot(p[1]) > config.watch_distance_m {
            return None;
        }
        // At speed `s` the hull's relative velocity loses the change of the USV's own.
        let pass =
            |s: f32| closest_approach(p, [v[0] - (s - surge_mps), v[1]], config.cpa_horizon_s);
        let limit = if self.escaping { 1.5 } else { 1.0 } * config.keep_clear_m;
        if pass(planned) >= limit {
            return None;
        }
        let best = [
            planned,
            0.0,
            config.back_off_speed_mps,
            config.escape_speed_mps,
        ]
        .into_iter()
        .max_by(|a, b| pass(*a).total_cmp(&pass(*b)))
        .expect("four candidates");
        Some(best)
    }

    /// The nearest return ahead in the last scan, `(bearing, range)`, or at any bearing when
    /// none is ahead.
    pub(crate) fn nearest(&self) -> Option<(f32, f32)> {
        self.nearest
            .or_else(|| self.closest.map(|[x, y]| (y.atan2(x), x.hypot(y))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(returns: &[(f32, f32)]) -> LidarScan {
        let n = 3600;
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
        assert_eq!(
            layer.step(0.05, &c, 2.0, 2.0, 0.0),
            (Avoidance::Clear, None)
        );
        // Inside the stop distance: brake; closer still: back off.
        layer.scan(&scan(&[(10.0, 18.0)]), &c);
        let stop = Avoidance::Avoid { speed_mps: 0.0 };
        assert_eq!(layer.step(0.05, &c, 2.0, 2.0, 0.0), (stop, Some(true)));
        layer.scan(&scan(&[(10.0, 10.0)]), &c);
        let back = Avoidance::Avoid {
            speed_mps: c.back_off_speed_mps,
        };
        assert_eq!(layer.step(0.05, &c, 2.0, 2.0, 0.0), (back, None));
        // Between the two distances it keeps control; beyond the clear one it lets go.
        layer.scan(&scan(&[(-15.0, 24.0)]), &c);
        assert_eq!(layer.step(0.05, &c, 2.0, 2.0, 0.0), (stop, None));
        layer.scan(&scan(&[(-15.0, 27.0)]), &c);
        assert_eq!(
            layer.step(0.05, &c, 2.0, 2.0, 0.0),
            (Avoidance::Clear, Some(false))
        );
        // A scan that stops coming keeps the last decision.
        layer.scan(&scan(&[(0.0, 15.0)]), &c);
        layer.step(0.05, &c, 2.0, 2.0, 0.0);
        for _ in 0..40 {
            assert_eq!(layer.step(0.05, &c, 2.0, 2.0, 0.0).0, stop);
        }
    }

    /// Scans of one point moving from `from` at `v` (body frame, metres and m/s) while the
    /// USV keeps `surge`; returns the last decision.
    fn approach(from: [f32; 2], v: [f32; 2], wanted: f32, surge: f32) -> Avoidance {
        let c = SafetyConfig::default();
        let mut layer = SafetyLayer::default();
        let mut last = Avoidance::Clear;
        for k in 0..5 {
            let t = k as f32 * 0.1;
            let (x, y) = (from[0] + v[0] * t, from[1] + v[1] * t);
            layer.scan(&scan(&[(y.atan2(x).to_degrees(), x.hypot(y))]), &c);
            for _ in 0..2 {
                last = layer.step(0.05, &c, wanted, surge, 0.0).0;
            }
        }
        last
    }

    #[test]
    fn a_hull_coming_from_abeam_is_run_clear_of_ahead() {
        // 15 m on the left, closing at 1.5 m/s while the USV lies stopped: braking would
        // wait for it; running ahead passes it widest.
        match approach([0.0, 15.0], [0.0, -1.5], 0.0, 0.0) {
            Avoidance::Avoid { speed_mps } => assert!(speed_mps > 1.0, "{speed_mps}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_hull_crossing_ahead_is_let_pass_and_a_wide_one_ignored() {
        // 28 m ahead-right, crossing to the left at 2 m/s, the USV at 2.5 m/s: it would pass
        // 3 m off; stopping or backing off lets it by.
        match approach([28.0, -28.0], [-2.5, 2.0], 2.5, 2.5) {
            Avoidance::Avoid { speed_mps } => assert!(speed_mps <= 0.0, "{speed_mps}"),
            other => panic!("{other:?}"),
        }
        // Outside the stop distance and passing 20 m off: the servo keeps its speed.
        assert_eq!(
            approach([30.0, 20.0], [-2.5, 0.0], 2.5, 2.5),
            Avoidance::Clear
        );
    }

    #[test]
    fn closest_approach_is_along_the_relative_motion_within_the_horizon() {
        assert!((closest_approach([10.0, 5.0], [-1.0, 0.0], 60.0) - 5.0).abs() < 1e-5);
        // Moving away: the closest is now.
        assert!((closest_approach([10.0, 0.0], [1.0, 0.0], 60.0) - 10.0).abs() < 1e-5);
        // Beyond the horizon: where it will be then.
        assert!((closest_approach([100.0, 0.0], [-1.0, 0.0], 10.0) - 90.0).abs() < 1e-4);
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
