//! Thrust allocation for a twin-hull USV with two fixed stern thrusters: surge force and yaw
//! moment to left/right thrust, inside the thrusters' limits, giving up surge before yaw so
//! the vessel can still turn at full power.

use crate::error::{Error, Result};
use crate::servo::pid::check_finite;

/// The thrusters' geometry and limits.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ThrustAllocator {
    /// Lateral distance of each thruster from the centreline, metres (1.348 on the MBZIRC USV).
    pub half_separation_m: f32,
    /// Largest forward thrust per thruster, newtons (718.6).
    pub forward_limit_n: f32,
    /// Largest reverse thrust per thruster, newtons, negative (about -1000).
    pub reverse_limit_n: f32,
}

impl Default for ThrustAllocator {
    /// The MBZIRC USV.
    fn default() -> Self {
        ThrustAllocator {
            half_separation_m: 1.348,
            forward_limit_n: 718.6,
            reverse_limit_n: -1000.0,
        }
    }
}

/// Left and right thrust, newtons: what `/usv/left/thrust/cmd_thrust` and
/// `/usv/right/thrust/cmd_thrust` take.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Thrust {
    /// Port thruster.
    pub left_n: f32,
    /// Starboard thruster.
    pub right_n: f32,
}

impl ThrustAllocator {
    /// Checks the geometry and limits.
    pub fn validate(&self) -> Result<()> {
        let ok = self.half_separation_m.is_finite()
            && self.half_separation_m > 0.0
            && self.forward_limit_n.is_finite()
            && self.reverse_limit_n.is_finite()
            && self.forward_limit_n > 0.0
            && self.reverse_limit_n <= 0.0;
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "thrust allocator {self:?}: separation > 0, forward limit > 0 and reverse limit <= 0"
            )))
        }
    }

    /// Surge force (N, forward positive) and yaw moment (N m, counter-clockwise positive)
    /// to thrusts within the limits: the moment is kept as far as the limits allow, the surge
    /// force gives way.
    pub fn allocate(&self, surge_n: f32, yaw_moment_nm: f32) -> Result<Thrust> {
        check_finite("surge force", surge_n)?;
        check_finite("yaw moment", yaw_moment_nm)?;
        let (fwd, rev) = (self.forward_limit_n, self.reverse_limit_n);
        let half_range = (fwd - rev) / 2.0;
        let diff = (yaw_moment_nm / (2.0 * self.half_separation_m)).clamp(-half_range, half_range);
        let common = (surge_n / 2.0).clamp(rev + diff.abs(), fwd - diff.abs());
        // Rounding can step a hair outside: clamp the result itself.
        Ok(Thrust {
            left_n: (common - diff).clamp(rev, fwd),
            right_n: (common + diff).clamp(rev, fwd),
        })
    }

    /// `thrust` as the thrusters can deliver it: each side clamped to the limits, and a NaN
    /// (no command a thruster can take) as zero.
    pub fn saturate(&self, thrust: Thrust) -> Thrust {
        let side = |n: f32| {
            let n = n.clamp(self.reverse_limit_n, self.forward_limit_n);
            if n.is_finite() { n } else { 0.0 }
        };
        Thrust {
            left_n: side(thrust.left_n),
            right_n: side(thrust.right_n),
        }
    }

    /// The surge force and yaw moment a thrust pair produces.
    pub fn wrench(&self, thrust: Thrust) -> (f32, f32) {
        (
            thrust.left_n + thrust.right_n,
            self.half_separation_m * (thrust.right_n - thrust.left_n),
        )
    }
}
