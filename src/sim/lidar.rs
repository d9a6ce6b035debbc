//! A scanning LiDAR on the USV: the level ring of a 16-beam unit such as the Velodyne VLP-16
//! (100 m, 360 degrees, 0.2 degrees at 10 Hz, about 3 cm of range noise), returning from every
//! hull in the scene as an oriented rectangle at the waterline.

use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::servo::LidarScan;

use super::render::Pose;

/// The sensor's specification.
#[derive(Debug, Clone, PartialEq)]
pub struct Lidar {
    /// Farthest return, metres.
    pub range_m: f32,
    /// Field of view, radians, centred on the bow.
    pub fov_rad: f32,
    /// Bearing step, radians.
    pub resolution_rad: f32,
    /// Revolutions per second.
    pub rate_hz: f32,
    /// Standard deviation of a range, metres.
    pub noise_m: f32,
}

impl Default for Lidar {
    fn default() -> Self {
        Lidar {
            range_m: 100.0,
            fov_rad: std::f32::consts::TAU,
            resolution_rad: 0.2f32.to_radians(),
            rate_hz: 10.0,
            noise_m: 0.03,
        }
    }
}

/// Distance along a ray from `(ox, oy)` in direction `(dx, dy)` to a rectangle (centre pose,
/// full length and width), if it hits in front.
fn ray_to_rectangle(o: [f32; 2], d: [f32; 2], pose: &Pose, size: [f32; 2]) -> Option<f32> {
    let (s, c) = pose.yaw.sin_cos();
    let (rx, ry) = (o[0] - pose.x, o[1] - pose.y);
    // Into the rectangle's frame.
    let (px, py) = (rx * c + ry * s, -rx * s + ry * c);
    let (vx, vy) = (d[0] * c + d[1] * s, -d[0] * s + d[1] * c);
    let (mut lo, mut hi) = (0.0f32, f32::INFINITY);
    for (p, v, half) in [(px, vx, size[0] / 2.0), (py, vy, size[1] / 2.0)] {
        if v.abs() < 1e-9 {
            if p.abs() > half {
                return None;
            }
            continue;
        }
        let (a, b) = ((-half - p) / v, (half - p) / v);
        lo = lo.max(a.min(b));
        hi = hi.min(a.max(b));
    }
    (lo <= hi).then_some(lo)
}

impl Lidar {
    /// Checks the specification: all positive and finite, the field of view at most a turn.
    pub fn validate(&self) -> Result<()> {
        let pos = |v: f32| v.is_finite() && v > 0.0;
        if pos(self.range_m)
            && pos(self.fov_rad)
            && self.fov_rad <= std::f32::consts::TAU
            && pos(self.resolution_rad)
            && self.fov_rad / self.resolution_rad <= 100_000.0
            && pos(self.rate_hz)
            && self.noise_m.is_finite()
            && self.noise_m >= 0.0
        {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "LiDAR: range, field of view, resolution and rate must be positive and finite, the field at most a turn and 100000 steps, the noise >= 0 ({self:?})"
            )))
        }
    }

    /// One revolution from the USV at `pose`, against `hulls` (centre pose, full length and
    /// width), with range noise from `rng`.
    pub fn scan(&self, pose: &Pose, hulls: &[(Pose, [f32; 2])], rng: &mut Rng) -> LidarScan {
        let n = (self.fov_rad / self.resolution_rad).round().max(1.0) as usize;
        let angle_min_rad = -self.fov_rad / 2.0;
        let ranges_m = (0..n)
            .map(|i| {
                let a = pose.yaw + angle_min_rad + i as f32 * self.resolution_rad;
                let d = [a.cos(), a.sin()];
                let hit = hulls
                    .iter()
                    .filter_map(|(p, size)| ray_to_rectangle([pose.x, pose.y], d, p, *size))
                    .fold(f32::INFINITY, f32::min);
                if hit <= self.range_m {
                    (hit + rng.normal() as f32 * self.noise_m).max(0.0)
                } else {
                    f32::INFINITY
                }
            })
            .collect();
        LidarScan {
            angle_min_rad,
            angle_increment_rad: self.resolution_rad,
            ranges_m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hull_ahead_returns_at_its_near_edge_and_nothing_else_does() {
        let lidar = Lidar {
            noise_m: 0.0,
            ..Lidar::default()
        };
        let usv = Pose::default();
        // A 10 x 4 m hull broadside, 30 m ahead: its near side is 28 m away.
        let hull = (
            Pose {
                x: 30.0,
                y: 0.0,
                yaw: std::f32::consts::FRAC_PI_2,
            },
            [10.0, 4.0],
        );
        let scan = lidar.scan(&usv, &[hull], &mut Rng::new(1));
        let (bearing, range) = scan.nearest_ahead(0.5).unwrap();
        assert!(
            (range - 28.0).abs() < 1e-3 && bearing.abs() < 0.01,
            "{bearing} {range}"
        );
        // It spans about 2 atan(5 / 28) of the ring, and beyond 100 m nothing returns.
        let hits = scan.ranges_m.iter().filter(|r| r.is_finite()).count();
        let expected = 2.0 * (5.0f32 / 28.0).atan() / lidar.resolution_rad;
        assert!((hits as f32 - expected).abs() < 3.0, "{hits} vs {expected}");
        let far = (Pose { x: 150.0, ..hull.0 }, hull.1);
        let none = lidar.scan(&usv, &[far], &mut Rng::new(1));
        assert!(none.ranges_m.iter().all(|r| r.is_infinite()));
        // Turned left by 90 degrees, the hull is on the right.
        let turned = Pose {
            yaw: std::f32::consts::FRAC_PI_2,
            ..usv
        };
        let side = lidar.scan(&turned, &[hull], &mut Rng::new(1));
        let i = side
            .ranges_m
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .unwrap()
            .0;
        let b = side.angle_min_rad + i as f32 * side.angle_increment_rad;
        assert!((b + std::f32::consts::FRAC_PI_2).abs() < 0.01, "{b}");
    }
}
