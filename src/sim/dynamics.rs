//! 3-DOF (surge, sway, yaw) dynamics of the MBZIRC USV catamaran, in Fossen's form without
//! added mass (the simulator's hydrodynamics plugin carries none for these axes):
//!
//! `m (du/dt - v r) = T_l + T_r - (X_u + X_uu |u|) u`,
//! `m (dv/dt + u r) = -Y_v v`,
//! `I_z dr/dt = d (T_r - T_l) - N_r r`.

use super::render::Pose;
use crate::error::{Error, Result};
use crate::servo::{Thrust, ThrustAllocator};

pub use crate::servo::wrap_angle;

/// Mass, inertia, drag and thrusters.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UsvParams {
    /// Mass, kg (727.2).
    pub mass_kg: f32,
    /// Yaw inertia, kg m^2 (2072.5).
    pub izz: f32,
    /// Linear surge drag, N s/m (51.3).
    pub x_u: f32,
    /// Quadratic surge drag, N s^2/m^2 (72.4).
    pub x_uu: f32,
    /// Linear sway drag (40).
    pub y_v: f32,
    /// Linear yaw drag (400).
    pub n_r: f32,
    /// Thruster positions and limits: thrust commands are saturated to them, as the plant does.
    pub thrusters: ThrustAllocator,
    /// Hull length and width for collisions, metres (7 x 3.3).
    pub hull_m: [f32; 2],
}

impl Default for UsvParams {
    /// The MBZIRC USV.
    fn default() -> Self {
        UsvParams {
            mass_kg: 727.2,
            izz: 2072.5,
            x_u: 51.3,
            x_uu: 72.4,
            y_v: 40.0,
            n_r: 400.0,
            thrusters: ThrustAllocator::default(),
            hull_m: [7.0, 3.3],
        }
    }
}

/// Position, heading and body velocities.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct UsvState {
    /// Where it is and where it points.
    pub pose: Pose,
    /// Surge (forward) speed, m/s.
    pub u: f32,
    /// Sway (to port) speed, m/s.
    pub v: f32,
    /// Yaw rate, rad/s.
    pub r: f32,
}

impl UsvParams {
    /// Checks that the vessel can move.
    pub fn validate(&self) -> Result<()> {
        let pos = |v: f32| v.is_finite() && v > 0.0;
        let nonneg = |v: f32| v.is_finite() && v >= 0.0;
        if pos(self.mass_kg)
            && pos(self.izz)
            && nonneg(self.x_u)
            && nonneg(self.x_uu)
            && nonneg(self.y_v)
            && nonneg(self.n_r)
            && pos(self.hull_m[0])
            && pos(self.hull_m[1])
        {
            self.thrusters.validate()
        } else {
            Err(Error::InvalidConfig(format!("USV parameters {self:?}")))
        }
    }

    /// Advances the state by `dt` seconds under the (saturated) thrusts, semi-implicit Euler.
    pub fn step(&self, s: &UsvState, thrust: Thrust, dt: f32) -> UsvState {
        let t = &self.thrusters;
        let (surge, moment) = t.wrench(t.saturate(thrust));
        let du = (surge - (self.x_u + self.x_uu * s.u.abs()) * s.u) / self.mass_kg + s.v * s.r;
        let dv = -self.y_v * s.v / self.mass_kg - s.u * s.r;
        let dr = (moment - self.n_r * s.r) / self.izz;
        let (u, v, r) = (s.u + du * dt, s.v + dv * dt, s.r + dr * dt);
        let yaw = s.pose.yaw + r * dt;
        let (sn, cs) = yaw.sin_cos();
        UsvState {
            pose: Pose {
                x: s.pose.x + (u * cs - v * sn) * dt,
                y: s.pose.y + (u * sn + v * cs) * dt,
                yaw: wrap_angle(yaw),
            },
            u,
            v,
            r,
        }
    }
}

fn axes(p: &Pose) -> [[f32; 2]; 2] {
    let (s, c) = p.yaw.sin_cos();
    [[c, s], [-s, c]]
}

/// A rectangle's corners, in order around it.
fn corners(p: &Pose, size: [f32; 2]) -> [[f32; 2]; 4] {
    let [ax, ay] = axes(p);
    let (hl, hw) = (size[0] / 2.0, size[1] / 2.0);
    [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)].map(|(i, j)| {
        [
            p.x + ax[0] * hl * i + ay[0] * hw * j,
            p.y + ax[1] * hl * i + ay[1] * hw * j,
        ]
    })
}

/// Whether two rectangles (centre pose, full length and width) overlap: separating axes.
pub fn rectangles_overlap(a: &Pose, a_size: [f32; 2], b: &Pose, b_size: [f32; 2]) -> bool {
    let (ca, cb) = (corners(a, a_size), corners(b, b_size));
    let separated = |axis: [f32; 2]| {
        let proj = |cs: &[[f32; 2]; 4]| {
            cs.iter()
                .map(|c| c[0] * axis[0] + c[1] * axis[1])
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
                    (lo.min(v), hi.max(v))
                })
        };
        let ((alo, ahi), (blo, bhi)) = (proj(&ca), proj(&cb));
        ahi < blo || bhi < alo
    };
    !axes(a).into_iter().chain(axes(b)).any(separated)
}

/// The clearance between two rectangles' edges, metres: 0 where they overlap.
pub fn rectangles_gap(a: &Pose, a_size: [f32; 2], b: &Pose, b_size: [f32; 2]) -> f32 {
    if rectangles_overlap(a, a_size, b, b_size) {
        return 0.0;
    }
    let to_segment = |p: [f32; 2], s: [f32; 2], e: [f32; 2]| {
        let (dx, dy) = (e[0] - s[0], e[1] - s[1]);
        let t = (((p[0] - s[0]) * dx + (p[1] - s[1]) * dy) / (dx * dx + dy * dy).max(1e-12))
            .clamp(0.0, 1.0);
        (p[0] - s[0] - t * dx).hypot(p[1] - s[1] - t * dy)
    };
    // Apart, the nearest points include a corner of one of them.
    let one_way = |from: &[[f32; 2]; 4], to: &[[f32; 2]; 4]| {
        from.iter()
            .flat_map(|&p| (0..4).map(move |i| (p, i)))
            .map(|(p, i)| to_segment(p, to[i], to[(i + 1) % 4]))
            .fold(f32::INFINITY, f32::min)
    };
    let (ca, cb) = (corners(a, a_size), corners(b, b_size));
    one_way(&ca, &cb).min(one_way(&cb, &ca))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_thrust_reaches_the_top_speed() {
        let p = UsvParams::default();
        let mut s = UsvState::default();
        let full = Thrust {
            left_n: 718.6,
            right_n: 718.6,
        };
        for _ in 0..20000 {
            s = p.step(&s, full, 0.01);
        }
        // 8 knots = 4.12 m/s in the simulator.
        assert!((s.u - 4.12).abs() < 0.03, "{}", s.u);
        assert!(s.pose.y.abs() < 1e-3 && s.r.abs() < 1e-6);
    }

    #[test]
    fn more_right_thrust_turns_left() {
        let p = UsvParams::default();
        let mut s = UsvState::default();
        for _ in 0..100 {
            s = p.step(
                &s,
                Thrust {
                    left_n: 0.0,
                    right_n: 500.0,
                },
                0.01,
            );
        }
        assert!(s.r > 0.0 && s.pose.yaw > 0.0);
    }

    #[test]
    fn the_gap_between_hulls_is_their_edge_distance() {
        let a = Pose::default();
        let b = |x: f32, y: f32, yaw: f32| Pose { x, y, yaw };
        let gap = rectangles_gap(&a, [7.0, 3.3], &b(10.0, 0.0, 0.0), [10.0, 2.0]);
        assert!((gap - 1.5).abs() < 1e-5, "{gap}");
        // Corner to corner, diagonally.
        let gap = rectangles_gap(&a, [2.0, 2.0], &b(5.0, 5.0, 0.0), [2.0, 2.0]);
        assert!((gap - 18f32.sqrt()).abs() < 1e-5, "{gap}");
        // A corner against a rotated edge.
        let quarter = std::f32::consts::FRAC_PI_4;
        let gap = rectangles_gap(&a, [2.0, 2.0], &b(4.0, 0.0, quarter), [2.0, 2.0]);
        assert!((gap - (4.0 - 1.0 - 2f32.sqrt())).abs() < 1e-5, "{gap}");
        assert_eq!(
            rectangles_gap(&a, [7.0, 3.3], &b(8.0, 0.0, 0.0), [10.0, 2.0]),
            0.0
        );
    }

    #[test]
    fn overlap_is_exact_for_rotated_boxes() {
        let a = Pose::default();
        let b = |x: f32, yaw: f32| Pose { x, y: 0.0, yaw };
        assert!(rectangles_overlap(
            &a,
            [7.0, 3.3],
            &b(8.0, 0.0),
            [10.0, 2.0]
        ));
        assert!(!rectangles_overlap(
            &a,
            [7.0, 3.3],
            &b(8.6, 0.0),
            [10.0, 2.0]
        ));
        // Turned broadside, the second one's half-width is what counts.
        assert!(!rectangles_overlap(
            &a,
            [7.0, 3.3],
            &b(4.6, std::f32::consts::FRAC_PI_2),
            [10.0, 2.0]
        ));
        assert!(rectangles_overlap(
            &a,
            [7.0, 3.3],
            &b(4.4, std::f32::consts::FRAC_PI_2),
            [10.0, 2.0]
        ));
    }
}
