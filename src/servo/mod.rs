//! Image-based visual servoing (IBVS), the paper's controller made fit for a real vessel.
//!
//! The paper steers on `e = F_d - F_o`, the image centre minus the target box's centre, with a
//! PID. [`Servo`] does that in an outer loop ([`ServoConfig::heading`]: error to yaw-rate
//! command), closes inner loops on the gyro's yaw rate and the measured speed, and allocates
//! surge force and yaw moment to the two thrusters within their limits ([`ThrustAllocator`]).
//! Between camera frames the error is carried forward with the gyro (turning left by `dpsi`
//! moves the target right by `f tan`), so a slow detector does not make the loop oscillate.
//! It also does what the paper leaves out: forward speed that slows as the box grows, arrival
//! at a box size or estimated range, target selection with the mission's cue and a track
//! gate against other vessels and false boxes, boxes of late frames placed with the yaw
//! turned since their capture, a lost-target policy (hold heading, then turn towards where it was last seen, then stop),
//! and a LiDAR safety layer that brakes for any hull ahead and runs clear of one on a
//! collision course ([`safety`]); their transitions are reported as [`ServoEvent`]s. Every
//! command is finite and within the limits.

pub mod allocator;
mod config;
mod events;
pub mod pid;
pub mod safety;
pub mod target;

pub use config::{Arrival, ErrorUnits, LostPolicy, ServoConfig};
pub use events::{ServoEvent, TrackState};

pub use allocator::{Thrust, ThrustAllocator};
pub use pid::{Pid, PidConfig};
pub use safety::{LidarScan, SafetyConfig};
pub use target::{Expected, TargetSelector, iou};

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::detection::Detection;
use crate::error::{Error, Result};
use pid::check_finite;
use safety::{Avoidance, SafetyLayer};

/// The vessel's own motion, from the IMU and GPS/odometry.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Odometry {
    /// Yaw rate, rad/s, counter-clockwise positive (IMU `angular_velocity.z`).
    pub yaw_rate_rps: f32,
    /// Forward speed through the water, m/s.
    pub surge_mps: f32,
}

/// One control output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Command {
    /// Thrusts for the two thrusters.
    pub thrust: Thrust,
    /// Yaw-rate command of the outer loop, rad/s.
    pub yaw_rate_cmd: f32,
    /// Speed command, m/s.
    pub speed_cmd: f32,
    /// State after this step.
    pub state: TrackState,
    /// The current pixel error `cx - box centre` (carried forward with the gyro), pixels.
    pub pixel_error_px: Option<f32>,
    /// The safety layer holds control: a hull ahead is too close ([`ServoEvent::ObstacleAhead`]).
    pub avoiding: bool,
}

impl Command {
    /// Whether every number is finite and both thrusts lie within `limits`: what a node can
    /// check before it publishes.
    pub fn is_safe(&self, limits: &ThrustAllocator) -> bool {
        let within =
            |v: f32| v.is_finite() && v >= limits.reverse_limit_n && v <= limits.forward_limit_n;
        within(self.thrust.left_n)
            && within(self.thrust.right_n)
            && self.yaw_rate_cmd.is_finite()
            && self.speed_cmd.is_finite()
            && self.pixel_error_px.is_none_or(f32::is_finite)
    }
}

/// What one camera frame told the servo ([`Default`]: no target).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// The box chosen as the target.
    pub target: Option<Detection>,
    /// Its pixel error `cx - box centre`.
    pub pixel_error_px: Option<f32>,
    /// The range estimate, metres (with [`Arrival::Range`]).
    pub range_estimate_m: Option<f32>,
}

/// An angle in (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    let w = a.rem_euclid(tau);
    if w > std::f32::consts::PI { w - tau } else { w }
}

/// Most events kept until [`Servo::take_events`] drains them.
pub const MAX_PENDING_EVENTS: usize = 256;

/// The widest bearing off the bow the servo steers on or cues, radians (beyond it `tan`
/// blows up and the camera sees nothing).
const MAX_BEARING_RAD: f32 = 1.5;

/// Most control steps of gyro yaw kept to carry a late frame's box to the present
/// ([`Servo::observe_captured`]): a minute at 60 Hz.
pub const YAW_HISTORY_STEPS: usize = 3600;

/// The controller and its memory.
#[derive(Debug, Clone)]
pub struct Servo {
    config: ServoConfig,
    heading: Pid,
    yaw: Pid,
    surge: Pid,
    state: TrackState,
    time_s: f64,
    last_seen_s: Option<f64>,
    lost_since_s: f64,
    last_box: Option<[f32; 4]>,
    /// Bearing of the target to the right of the optical axis at its last sighting (or as
    /// cued), and the yaw turned since.
    bearing: Option<(f32, f32)>,
    /// The mission's cue: the half-width of the window around the bearing, radians, and the
    /// servo time it was given.
    cue: Option<(f32, f64)>,
    /// Distance run towards the target since its last sighting, metres (from the log).
    closed_m: f32,
    /// The gyro's yaw integrated over the steps, radians, with the servo time of each step.
    yaw_history: VecDeque<(f64, f64)>,
    frame: (f32, f32),
    closeness: f32,
    safety: SafetyLayer,
    events: Vec<ServoEvent>,
}

impl Servo {
    /// A servo at rest, not yet having seen the target.
    pub fn new(config: ServoConfig) -> Result<Self> {
        config.validate()?;
        Ok(Servo {
            heading: Pid::new(config.heading.clone())?,
            yaw: Pid::new(config.yaw_rate.clone())?,
            surge: Pid::new(config.surge.clone())?,
            config,
            state: TrackState::Acquiring,
            time_s: 0.0,
            last_seen_s: None,
            lost_since_s: 0.0,
            last_box: None,
            bearing: None,
            cue: None,
            closed_m: 0.0,
            yaw_history: VecDeque::from([(0.0, 0.0)]),
            frame: (640.0, 480.0),
            closeness: 0.0,
            safety: SafetyLayer::default(),
            events: Vec::new(),
        })
    }

    /// Its settings.
    pub fn config(&self) -> &ServoConfig {
        &self.config
    }

    /// What it is doing.
    pub fn state(&self) -> TrackState {
        self.state
    }

    /// Seconds of servo time (the sum of the steps' `dt`).
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The events since the last call, oldest first.
    pub fn take_events(&mut self) -> Vec<ServoEvent> {
        std::mem::take(&mut self.events)
    }

    /// Back to the state of [`Servo::new`].
    pub fn reset(&mut self) {
        *self = Servo::new(self.config.clone()).expect("validated at construction");
    }

    fn range_estimate(&self, b: [f32; 4]) -> Option<f32> {
        match self.config.arrival {
            Arrival::Range {
                vessel_height_m, ..
            } => Some(self.config.focal_px * vessel_height_m / (b[3] - b[1]).max(1e-3)),
            Arrival::BoxFraction(_) => None,
        }
    }

    /// The yaw turned since servo time `t`, from the gyro: 0 for the present or the future,
    /// the oldest yaw kept for a time before it.
    fn yaw_turned_since(&self, t: f64) -> f32 {
        let &(_, now) = self.yaw_history.back().expect("never empty");
        let at = self.yaw_history.partition_point(|&(time, _)| time <= t);
        let (_, then) = self.yaw_history[at.saturating_sub(1)];
        ((now - then) as f32).clamp(-10.0, 10.0)
    }

    /// The mission's word on which vessel is the target: its bearing off the bow now,
    /// radians, left positive, within `tolerance_rad`. From then on the servo takes no box
    /// outside that window to start or restart a track (another vessel in view is never
    /// acquired), the window widening by [`LostPolicy::bearing_drift_rps`] while the target
    /// is unseen; acquiring turns the bow towards it instead of sweeping. A track held is
    /// dropped: past acquisition, the servo stops until a box shows in the window.
    pub fn cue(&mut self, bearing_rad: f32, tolerance_rad: f32) -> Result<()> {
        if !(bearing_rad.is_finite() && bearing_rad.abs() < MAX_BEARING_RAD) {
            return Err(Error::InvalidInput(format!(
                "cued bearing {bearing_rad} rad: must be finite and within {MAX_BEARING_RAD} rad of the bow"
            )));
        }
        if !(tolerance_rad.is_finite() && tolerance_rad > 0.0) {
            return Err(Error::InvalidInput(format!(
                "cue tolerance {tolerance_rad} rad: must be finite and positive"
            )));
        }
        self.bearing = Some((-bearing_rad, 0.0));
        self.cue = Some((tolerance_rad, self.time_s));
        self.last_box = None;
        self.last_seen_s = None;
        if self.state != TrackState::Acquiring {
            self.state = TrackState::Stopped;
        }
        Ok(())
    }

    /// Where the target should be in a frame `width` pixels wide: its box while a track is
    /// held; once the servo has given up (or before the first sighting), the cue's window
    /// around its bearing, or anywhere without a cue.
    fn expected(&self, width: f32) -> Expected {
        let cold = matches!(self.state, TrackState::Acquiring | TrackState::Stopped);
        if let (false, Some(b)) = (cold, self.expected_box(width)) {
            return Expected::Box(b);
        }
        let (Some((tolerance, cued_at)), Some(error)) = (self.cue, self.pixel_error()) else {
            return Expected::Anywhere;
        };
        let unseen_s = (self.time_s - self.last_seen_s.unwrap_or(cued_at)).max(0.0) as f32;
        let half = (tolerance + self.config.lost.bearing_drift_rps * unseen_s).min(MAX_BEARING_RAD);
        Expected::Column {
            column_px: width / 2.0 - error,
            half_width_px: self.config.focal_px * half.tan(),
        }
    }

    /// Feeds one camera frame's detections (`frame` is its `(width, height)`), as a frame
    /// captured now.
    pub fn observe(&mut self, detections: &[Detection], frame: (u32, u32)) -> Result<Observation> {
        self.observe_captured(detections, frame, self.time_s)
    }

    /// Feeds the detections of a frame captured at servo time `captured_at_s` ([`Servo::time_s`]
    /// then), perceived only now: the box is where the target was at capture, and the yaw the
    /// gyro measured since carries it to the present. A capture time after now counts as now;
    /// one before the kept history ([`YAW_HISTORY_STEPS`]) as its oldest step.
    pub fn observe_captured(
        &mut self,
        detections: &[Detection],
        frame: (u32, u32),
        captured_at_s: f64,
    ) -> Result<Observation> {
        if captured_at_s.is_nan() {
            return Err(Error::InvalidInput(
                "a frame's capture time is NaN".to_string(),
            ));
        }
        if frame.0 == 0 || frame.1 == 0 {
            return Err(Error::InvalidInput(format!(
                "frame {}x{} has no pixels",
                frame.0, frame.1
            )));
        }
        let (w, h) = (frame.0 as f32, frame.1 as f32);
        self.frame = (w, h);
        let expected = self.expected(w);
        let target = self
            .config
            .selector
            .select(detections, expected, w)
            .cloned();
        let Some(t) = target else {
            if self.state == TrackState::Tracking {
                self.state = TrackState::Holding;
                self.lost_since_s = self.time_s;
                self.push_event(ServoEvent::Lost {
                    time_s: self.time_s,
                });
            }
            return Ok(Observation::default());
        };
        let b = t.bbox;
        let cx = (b[0] + b[2]) / 2.0;
        let f = self.config.focal_px;
        let turned = self.yaw_turned_since(captured_at_s);
        self.bearing = Some((((cx - w / 2.0) / f).atan(), turned));
        self.last_box = Some(b);
        self.closed_m = 0.0;
        let range = self.range_estimate(b);
        self.closeness = match (self.config.arrival, range) {
            (Arrival::Range { range_m, .. }, Some(r)) => {
                let slow = range_m * self.config.slow_down_factor;
                ((slow - r) / (slow - range_m)).clamp(0.0, 1.0)
            }
            (Arrival::BoxFraction(frac), _) => {
                let seen = (b[3] - b[1]) / h;
                let slow = frac / self.config.slow_down_factor;
                ((seen - slow) / (frac - slow)).clamp(0.0, 1.0)
            }
            _ => 0.0,
        };
        match self.state {
            TrackState::Acquiring => self.push_event(ServoEvent::Acquired {
                time_s: self.time_s,
            }),
            TrackState::Holding | TrackState::Searching | TrackState::Stopped => {
                self.push_event(ServoEvent::Reacquired {
                    time_s: self.time_s,
                    after_s: self.time_s - self.lost_since_s,
                })
            }
            TrackState::Tracking | TrackState::Arrived => {}
        }
        if self.state != TrackState::Arrived {
            self.state = TrackState::Tracking;
            if self.closeness >= 1.0 {
                self.state = TrackState::Arrived;
                self.push_event(ServoEvent::Arrived {
                    time_s: self.time_s,
                    range_estimate_m: range,
                });
            }
        }
        self.last_seen_s = Some(self.time_s);
        Ok(Observation {
            pixel_error_px: Some(w / 2.0 - cx),
            target: Some(t),
            range_estimate_m: range,
        })
    }

    /// Feeds one LiDAR revolution to the safety layer; it counts for
    /// [`SafetyConfig::max_scan_age_s`] of servo time.
    pub fn observe_scan(&mut self, scan: &LidarScan) -> Result<()> {
        let step_ok = scan.angle_increment_rad.is_finite() && scan.angle_min_rad.is_finite();
        if !step_ok {
            return Err(Error::InvalidInput(format!(
                "LiDAR scan: angle_min {} and angle_increment {} must be finite",
                scan.angle_min_rad, scan.angle_increment_rad
            )));
        }
        self.safety.scan(scan, &self.config.safety);
        Ok(())
    }

    /// The last box, moved sideways by the yaw turned since it was seen and grown by the
    /// distance run towards it (with [`Arrival::Range`]'s range estimate).
    fn expected_box(&self, width: f32) -> Option<[f32; 4]> {
        let b = self.last_box?;
        let cx = width / 2.0 - self.pixel_error()?;
        let grow = self
            .range_estimate(b)
            .map_or(1.0, |r| r / (r - self.closed_m).clamp(0.5 * r, 2.0 * r));
        let (half_w, half_h) = ((b[2] - b[0]) / 2.0 * grow, (b[3] - b[1]) / 2.0 * grow);
        let cy = (b[1] + b[3]) / 2.0;
        Some([cx - half_w, cy - half_h, cx + half_w, cy + half_h])
    }

    /// The target's bearing right of the optical axis now: at its last sighting (or as cued)
    /// plus the yaw turned since.
    fn bearing_now(&self) -> Option<f32> {
        self.bearing.map(|(bearing, turned)| bearing + turned)
    }

    /// The current pixel error, carried forward from the last sighting with the yaw turned.
    fn pixel_error(&self) -> Option<f32> {
        let b = self.bearing_now()?.clamp(-MAX_BEARING_RAD, MAX_BEARING_RAD);
        Some(-self.config.focal_px * b.tan())
    }

    /// One control step of `dt` seconds with the vessel's measured motion.
    pub fn step(&mut self, odometry: Odometry, dt: f32) -> Result<Command> {
        pid::check_dt(dt)?;
        check_finite("yaw rate", odometry.yaw_rate_rps)?;
        check_finite("surge speed", odometry.surge_mps)?;
        self.time_s += dt as f64;
        // Bounded: a finite but absurd gyro reading times a long step would otherwise
        // overflow to infinity and then to NaN (found by fuzzing).
        let dpsi = (odometry.yaw_rate_rps * dt).clamp(-10.0, 10.0);
        if let Some((_, turned)) = &mut self.bearing {
            *turned = (*turned + dpsi).clamp(-10.0, 10.0);
        }
        if let Some(b) = self.bearing_now() {
            let towards = odometry.surge_mps * b.cos().max(0.0) * dt;
            self.closed_m = (self.closed_m + towards).clamp(-1e4, 1e4);
        }
        let &(_, yaw) = self.yaw_history.back().expect("never empty");
        if self.yaw_history.len() >= YAW_HISTORY_STEPS {
            self.yaw_history.pop_front();
        }
        self.yaw_history.push_back((self.time_s, yaw + dpsi as f64));
        let lost_for = (self.time_s - self.lost_since_s) as f32;
        let policy = self.config.lost.clone();
        match self.state {
            TrackState::Acquiring if self.time_s as f32 > policy.acquire_s => {
                self.state = TrackState::Stopped;
                self.push_event(ServoEvent::GaveUp {
                    time_s: self.time_s,
                });
            }
            TrackState::Holding if lost_for > policy.hold_s => {
                self.state = TrackState::Searching;
                self.push_event(ServoEvent::SearchStarted {
                    time_s: self.time_s,
                    towards_left: self.last_seen_left(),
                });
            }
            TrackState::Searching if lost_for > policy.hold_s + policy.search_s => {
                self.state = TrackState::Stopped;
                self.push_event(ServoEvent::GaveUp {
                    time_s: self.time_s,
                });
            }
            _ => {}
        }
        let c = &self.config;
        let (yaw_rate_cmd, mut speed_cmd, error) = match self.state {
            TrackState::Tracking => {
                let err = self.pixel_error().unwrap_or(0.0);
                let measured = match c.units {
                    ErrorUnits::Pixels => -err,
                    ErrorUnits::Normalized => -err / (self.frame.0 / 2.0),
                };
                let r = self.heading.update(0.0, measured, dt)?;
                // Slow down when close, and when the target is far off the bow.
                let off_axis = (err.abs() / (self.frame.0 / 2.0)).min(1.0);
                let v = c.cruise_speed_mps
                    + (c.approach_speed_mps - c.cruise_speed_mps) * self.closeness;
                (r, v * (1.0 - 0.6 * off_axis), Some(err))
            }
            TrackState::Acquiring if self.cue.is_some() => {
                // Bow towards the cued bearing (right of the axis: turn clockwise).
                let b = self.bearing_now().unwrap_or_default();
                let r = (-b).clamp(-policy.search_yaw_rate, policy.search_yaw_rate);
                (r, policy.search_speed_mps, None)
            }
            TrackState::Acquiring => {
                let phase = self.time_s as f32 / policy.acquire_s.max(1e-3);
                let sign = if (0.25..0.75).contains(&phase) {
                    -1.0
                } else {
                    1.0
                };
                (sign * policy.search_yaw_rate, policy.search_speed_mps, None)
            }
            TrackState::Holding => (0.0, policy.search_speed_mps, None),
            TrackState::Searching => {
                let sign = if self.last_seen_left() { 1.0 } else { -1.0 };
                (sign * policy.search_yaw_rate, policy.search_speed_mps, None)
            }
            TrackState::Stopped => (0.0, 0.0, None),
            TrackState::Arrived => (0.0, 0.0, self.pixel_error()),
        };
        let (avoidance, change) = self.safety.step(
            dt,
            &self.config.safety,
            speed_cmd,
            odometry.surge_mps,
            odometry.yaw_rate_rps,
        );
        match change {
            Some(true) => {
                let (bearing_rad, range_m) = self.safety.nearest().unwrap_or((0.0, 0.0));
                self.push_event(ServoEvent::ObstacleAhead {
                    time_s: self.time_s,
                    range_m,
                    bearing_rad,
                });
            }
            Some(false) => self.push_event(ServoEvent::Clear {
                time_s: self.time_s,
            }),
            None => {}
        }
        let c = &self.config;
        let avoiding = matches!(avoidance, Avoidance::Avoid { .. });
        if let Avoidance::Avoid { speed_mps } = avoidance {
            // The speed loop brakes; the heading stays on the target.
            speed_cmd = speed_mps;
        }
        if self.state != TrackState::Tracking {
            self.heading.reset();
        }
        let thrust = if self.state == TrackState::Stopped {
            self.yaw.reset();
            self.surge.reset();
            Thrust::default()
        } else {
            let [xu, xuu] = c.surge_drag;
            let surge_ff = xu * speed_cmd + xuu * speed_cmd * speed_cmd.abs();
            let surge = surge_ff + self.surge.update(speed_cmd, odometry.surge_mps, dt)?;
            let moment = c.yaw_drag * yaw_rate_cmd
                + self.yaw.update(yaw_rate_cmd, odometry.yaw_rate_rps, dt)?;
            c.allocator.allocate(surge, moment)?
        };
        Ok(Command {
            thrust,
            yaw_rate_cmd,
            speed_cmd,
            state: self.state,
            pixel_error_px: error,
            avoiding,
        })
    }

    /// Records an event; a caller that never drains them keeps only the latest
    /// [`MAX_PENDING_EVENTS`].
    fn push_event(&mut self, event: ServoEvent) {
        if self.events.len() >= MAX_PENDING_EVENTS {
            self.events.remove(0);
        }
        self.events.push(event);
    }

    /// Whether the target was last seen left of the bow (where to search).
    fn last_seen_left(&self) -> bool {
        self.bearing_now().is_some_and(|b| b < 0.0)
    }
}
