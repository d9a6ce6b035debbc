//! What the servo is doing, and the changes of it worth telling the operator about.

use serde::{Deserialize, Serialize};

/// What the servo is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TrackState {
    /// Not seen yet: sweeping the bow left and right for [`LostPolicy::acquire_s`](super::LostPolicy::acquire_s).
    Acquiring,
    /// Steering on the target.
    Tracking,
    /// Target lost: holding the heading.
    Holding,
    /// Target lost: turning towards the side it was last seen on.
    Searching,
    /// Gave up: zero thrust until the target shows again.
    Stopped,
    /// Arrived: braking to a stop and holding the heading.
    Arrived,
}

/// A change of [`TrackState`] worth telling the operator about.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ServoEvent {
    /// The target was seen for the first time.
    Acquired {
        /// Servo time, seconds.
        time_s: f64,
    },
    /// The target vanished.
    Lost {
        /// Servo time, seconds.
        time_s: f64,
    },
    /// Holding ran out: searching towards the side last seen.
    SearchStarted {
        /// Servo time, seconds.
        time_s: f64,
        /// Turning left (counter-clockwise).
        towards_left: bool,
    },
    /// Searching ran out (or the target was never found): stopped.
    GaveUp {
        /// Servo time, seconds.
        time_s: f64,
    },
    /// The target was found again.
    Reacquired {
        /// Servo time, seconds.
        time_s: f64,
        /// How long it was gone.
        after_s: f64,
    },
    /// Arrived near the target.
    Arrived {
        /// Servo time, seconds.
        time_s: f64,
        /// The range estimate at arrival (with [`Arrival::Range`](super::Arrival::Range)), metres.
        range_estimate_m: Option<f32>,
    },
    /// A hull within the stop distance ahead, or on a course to pass inside the keep-clear
    /// distance: the safety layer takes the speed (brakes, backs off, or runs clear), the
    /// heading staying on the target.
    ObstacleAhead {
        /// Servo time, seconds.
        time_s: f64,
        /// The LiDAR's nearest return ahead (at any bearing when none is ahead), metres.
        range_m: f32,
        /// Its bearing off the bow, radians, left positive.
        bearing_rad: f32,
    },
    /// Nothing within the clear distance ahead nor on a course to pass close: the servo has
    /// the speed again.
    Clear {
        /// Servo time, seconds.
        time_s: f64,
    },
}
