//! One closed-loop run: render the camera frame, run the pipeline, apply its thrust to the
//! USV, move the target, repeat; with the outcome measured the way the JSON reports it.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::camera::PinholeCamera;
use super::dynamics::{UsvParams, UsvState, rectangles_gap};
use super::faults::{DistractorTrack, FaultDraws, Faults};
use super::lidar::Lidar;
use super::render::{CameraPose, Pose, RenderedFrame, Renderer};
use super::vessel::{Dhow, DhowConfig};
use crate::error::{Error, Result};
use crate::haze::{HazeConfig, Weather};
use crate::pipeline::{Detect, Perception, Pipeline, Sighting, StageTimes};
use crate::rng::Rng;
use crate::servo::{Odometry, ServoEvent, Thrust, TrackState, iou};

/// The mission's designation of the target at the start ([`crate::servo::Servo::cue`]): in
/// MBZIRC the operator names the vessel to reach, so the USV is told roughly where it lies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetCue {
    /// Error of the cued bearing, degrees, left positive (the mission's position is rough).
    pub error_deg: f32,
    /// Half-width of the window around the cued bearing, degrees.
    pub tolerance_deg: f32,
}

impl TargetCue {
    /// The window's half-width unless told otherwise, degrees.
    pub const DEFAULT_TOLERANCE_DEG: f32 = 10.0;
}

/// Everything that defines a run.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioConfig {
    /// The weather the camera sees the scene through.
    pub weather: Weather,
    /// Meteorological visibility, metres (ignored in clear weather).
    pub visibility_m: f32,
    /// Initial distance between the vessels' centres, metres.
    pub start_range_m: f32,
    /// Initial bearing of the target off the USV's bow, degrees, left positive.
    pub bearing_deg: f32,
    /// Target's course relative to the initial line of sight from the USV, degrees (90:
    /// crossing from right to left, 0: heading straight away).
    pub target_course_deg: f32,
    /// Target's speed, m/s (about one knot).
    pub target_speed_mps: f32,
    /// Seed of the camera noise, the sea state and the sand texture.
    pub seed: u64,
    /// Longest run, simulated seconds.
    pub max_time_s: f32,
    /// Physics step, seconds.
    pub physics_dt_s: f32,
    /// Control rate, Hz.
    pub control_hz: f32,
    /// Camera frames processed per second (the detector's rate, not the sensor's 60 Hz).
    pub camera_hz: f32,
    /// Simulated seconds after arrival, to check that the USV stops short of the target.
    pub settle_s: f32,
    /// The run ends this long after the servo gives up.
    pub give_up_s: f32,
    /// Arrival counts as reaching the target only within this true distance, metres.
    pub reach_distance_m: f32,
    /// Amplitude of the hull's pitch and roll in the waves, degrees.
    pub sea_motion_deg: f32,
    /// The camera.
    pub camera: PinholeCamera,
    /// The target.
    pub dhow: DhowConfig,
    /// The second vessel, when [`Faults::distractor`] puts one in the scene.
    pub distractor_dhow: DhowConfig,
    /// The USV.
    pub usv: UsvParams,
    /// The USV's LiDAR, whose scans feed the servo's safety layer.
    pub lidar: Lidar,
    /// What goes wrong at sea in this run ([`Faults::NONE`]: nothing).
    pub faults: Faults,
    /// Where the mission says the target is (`None`: the servo takes the first boat it sees).
    pub cue: Option<TargetCue>,
}

impl ScenarioConfig {
    /// A run in this weather: the target 120 m away, 15 degrees off the bow, crossing.
    pub fn new(weather: Weather, visibility_m: f32, seed: u64) -> Self {
        ScenarioConfig {
            weather,
            visibility_m,
            start_range_m: 120.0,
            bearing_deg: 15.0,
            target_course_deg: 75.0,
            target_speed_mps: 0.514,
            seed,
            max_time_s: 150.0,
            physics_dt_s: 0.01,
            control_hz: 20.0,
            camera_hz: 2.0,
            settle_s: 8.0,
            give_up_s: 10.0,
            reach_distance_m: 60.0,
            sea_motion_deg: 0.4,
            camera: PinholeCamera::default(),
            dhow: DhowConfig::default(),
            distractor_dhow: DhowConfig {
                length_m: 10.0,
                beam_m: 3.4,
                freeboard_m: 1.3,
                sail_peak_m: 10.0,
                ..DhowConfig::default()
            },
            usv: UsvParams::default(),
            lidar: Lidar::default(),
            faults: Faults::NONE,
            cue: Some(TargetCue {
                error_deg: 0.0,
                tolerance_deg: TargetCue::DEFAULT_TOLERANCE_DEG,
            }),
        }
    }

    /// A run whose geometry is drawn from the seed: range 100-140 m, bearing within 30
    /// degrees, the target crossing at 45-135 degrees to the line of sight, cued within 3
    /// degrees.
    pub fn random(weather: Weather, visibility_m: f32, seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ 0x5CE7_A210);
        let side = if rng.unit() < 0.5 { 1.0 } else { -1.0 };
        let start_range_m = rng.uniform(100.0, 140.0) as f32;
        let bearing_deg = rng.uniform(-30.0, 30.0) as f32;
        let target_course_deg = side * rng.uniform(45.0, 135.0) as f32;
        let cue = TargetCue {
            error_deg: rng.uniform(-3.0, 3.0) as f32,
            tolerance_deg: TargetCue::DEFAULT_TOLERANCE_DEG,
        };
        ScenarioConfig {
            start_range_m,
            bearing_deg,
            target_course_deg,
            cue: Some(cue),
            ..ScenarioConfig::new(weather, visibility_m, seed)
        }
    }

    fn validate(&self) -> Result<()> {
        let pos = |v: f32| v.is_finite() && v > 0.0;
        let fin = |v: f32| v.is_finite();
        let ok = pos(self.start_range_m)
            && fin(self.bearing_deg)
            && fin(self.target_course_deg)
            && fin(self.target_speed_mps)
            && pos(self.max_time_s)
            && self.max_time_s <= 86_400.0
            && pos(self.physics_dt_s)
            && pos(self.control_hz)
            && pos(self.camera_hz)
            && self.control_hz * self.physics_dt_s <= 1.0
            && self.camera_hz * self.physics_dt_s <= 1.0
            && self.settle_s >= 0.0
            && self.give_up_s >= 0.0
            && pos(self.reach_distance_m)
            && fin(self.sea_motion_deg)
            && (self.weather == Weather::Clear || pos(self.visibility_m))
            && self
                .cue
                .is_none_or(|c| fin(c.error_deg) && pos(c.tolerance_deg) && c.tolerance_deg < 90.0);
        if !ok {
            return Err(Error::InvalidConfig(format!(
                "scenario: times, rates, ranges and visibility must be positive and finite, the run at most a day, rates at most 1 / physics step, a cue's error finite and its tolerance in (0, 90) degrees ({self:?})"
            )));
        }
        self.camera.validate()?;
        self.faults.validate()?;
        self.lidar.validate()?;
        if self.lidar.rate_hz * self.physics_dt_s > 1.0 {
            return Err(Error::InvalidConfig(format!(
                "scenario: the LiDAR's {} Hz exceeds 1 / physics step",
                self.lidar.rate_hz
            )));
        }
        self.usv.validate()
    }

    fn haze(&self) -> Option<HazeConfig> {
        (self.weather != Weather::Clear).then(|| HazeConfig {
            seed: self.seed,
            ..HazeConfig::new(self.weather, self.visibility_m)
        })
    }
}

/// The state of both vessels at one control step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceSample {
    /// Simulated time, seconds.
    pub time_s: f32,
    /// The USV.
    pub usv: Pose,
    /// The target.
    pub target: Pose,
    /// The second vessel, when there is one ([`Faults::distractor`]).
    #[serde(default)]
    pub distractor: Option<Pose>,
    /// The pixel error the servo steered on.
    pub pixel_error_px: Option<f32>,
    /// The thrust applied.
    pub thrust: Thrust,
    /// The servo's state.
    pub state: TrackState,
}

/// One processed camera frame, handed to the caller as it happens.
#[derive(Debug)]
pub struct FrameRecord<'a> {
    /// Frame number, from 0.
    pub index: usize,
    /// Simulated time of the frame's capture, seconds.
    pub time_s: f32,
    /// How long after its capture the frame acted on the servo, seconds
    /// ([`crate::sim::Faults::latency`]).
    pub latency_s: f32,
    /// What the camera delivered.
    pub camera: &'a RgbImage,
    /// What the pipeline made of it.
    pub perception: &'a Perception,
    /// The target's true box at capture, when it is in view.
    pub truth: Option<[f32; 4]>,
    /// True distance between the vessels' centres at capture, metres.
    pub distance_m: f32,
}

/// How a run went.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SimOutcome {
    /// The servo arrived, within [`ScenarioConfig::reach_distance_m`] of the target, with no
    /// collision.
    pub reached: bool,
    /// Simulated time at arrival, or at the end of the run when it did not arrive, seconds.
    pub time_s: f32,
    /// Centre-to-centre distance at the end, metres.
    pub final_distance_m: f32,
    /// Smallest centre-to-centre distance, metres.
    pub min_distance_m: f32,
    /// Fraction of processed frames in which the servo found its target.
    pub detected_fraction: f32,
    /// The USV's hull touched another.
    pub collision: bool,
    /// The servo steered on the distractor ([`Faults::distractor`]) in some frame: the box it
    /// chose overlapped the distractor's true box (IoU at least 0.3) more than the target's.
    pub wrong_target: bool,
    /// Smallest clearance between the USV's hull and any other, edge to edge, metres.
    pub min_clearance_m: f32,
    /// How often the target was lost after being tracked.
    pub lost_events: usize,
    /// Every servo event, in order.
    pub events: Vec<ServoEvent>,
    /// Frames processed.
    pub frames: usize,
    /// Frames the pipeline found stale (a frozen camera, [`crate::sim::Faults::frozen_frames`])
    /// and did not process.
    pub stale_frames: usize,
    /// Frames the camera delivered while the one before was still being perceived
    /// ([`crate::sim::Faults::latency`]), and that perception skipped.
    pub skipped_frames: usize,
    /// Mean stage times over the frames, milliseconds.
    pub mean_times: StageTimes,
    /// Both vessels at every control step.
    pub trace: Vec<TraceSample>,
}

fn gaussian(rng: &mut Rng, sigma: f32) -> f32 {
    rng.normal() as f32 * sigma
}

/// A frame whose sighting waits to act on the servo until its latency has passed.
struct InFlight {
    /// The physics step at which it acts.
    due_step: usize,
    latency_s: f32,
    /// Simulated time of capture.
    time_s: f32,
    /// The servo's clock at capture.
    captured_at_s: f64,
    sighting: Sighting,
    distance_m: f32,
}

/// The frames of a run as perception met them, and the one being perceived.
#[derive(Default)]
struct FrameLog {
    in_flight: Option<InFlight>,
    frames: usize,
    detected: usize,
    stale: usize,
    skipped: usize,
    times: StageTimes,
    wrong_target: bool,
}

/// Whether `chosen` is the distractor's box rather than the target's.
fn on_distractor(chosen: [f32; 4], target: Option<[f32; 4]>, distractor: Option<[f32; 4]>) -> bool {
    let Some(other) = distractor else {
        return false;
    };
    let with_other = iou(chosen, other);
    with_other >= 0.3 && with_other > target.map_or(0.0, |t| iou(chosen, t))
}

impl FrameLog {
    /// Hands the frame in flight to the servo if its latency has passed by step `k`;
    /// `camera` is the frame captured last, which is the one in flight.
    fn deliver<D: Detect>(
        &mut self,
        k: usize,
        pipeline: &mut Pipeline<D>,
        camera: Option<&RenderedFrame>,
        events: &mut Vec<ServoEvent>,
        on_frame: &mut impl FnMut(&FrameRecord) -> Result<()>,
    ) -> Result<()> {
        if self.in_flight.as_ref().is_none_or(|f| f.due_step > k) {
            return Ok(());
        }
        let f = self.in_flight.take().expect("checked above");
        let frame = camera.expect("a frame in flight was captured");
        let perception = pipeline.observe(f.sighting, f.captured_at_s)?;
        events.extend(perception.events.iter().cloned());
        self.frames += 1;
        self.detected += perception.observation.target.is_some() as usize;
        if let Some(chosen) = &perception.observation.target {
            let other = frame.others.first().copied().flatten();
            self.wrong_target |= on_distractor(chosen.bbox, frame.truth, other);
        }
        self.times.dehaze_ms += perception.times.dehaze_ms;
        self.times.detect_ms += perception.times.detect_ms;
        self.times.servo_ms += perception.times.servo_ms;
        on_frame(&FrameRecord {
            index: self.frames - 1,
            time_s: f.time_s,
            latency_s: f.latency_s,
            camera: &frame.image,
            perception: &perception,
            truth: frame.truth,
            distance_m: f.distance_m,
        })
    }
}

/// Runs one scenario with a pipeline, calling `on_frame` for every processed frame when it
/// acts on the servo.
pub fn run<D: Detect>(
    config: &ScenarioConfig,
    pipeline: &mut Pipeline<D>,
    mut on_frame: impl FnMut(&FrameRecord) -> Result<()>,
) -> Result<SimOutcome> {
    config.validate()?;
    let renderer = Renderer::new(config.camera.clone())?;
    let dhow = Dhow::new(config.dhow.clone())?;
    let distractor_dhow = Dhow::new(config.distractor_dhow.clone())?;
    let haze = config.haze();
    let dt = config.physics_dt_s;
    let control_every = (1.0 / (config.control_hz * dt)).round().max(1.0) as usize;
    let camera_every = (1.0 / (config.camera_hz * dt)).round().max(1.0) as usize;
    let lidar_every = (1.0 / (config.lidar.rate_hz * dt)).round().max(1.0) as usize;
    let mut lidar_rng = Rng::new(config.seed ^ 0x11DA_5CA7);
    // Every hull in the scene: the target, then the distractor.
    let hulls = |target: Pose, distractor: Option<DistractorTrack>| {
        let hull = |c: &DhowConfig| [c.length_m, c.beam_m];
        let mut hulls = vec![(target, hull(&config.dhow))];
        hulls.extend(distractor.map(|d| (d.start, hull(&config.distractor_dhow))));
        hulls
    };
    let control_dt = control_every as f32 * dt;
    let mut rng = Rng::new(config.seed);
    let mut fault_draws = FaultDraws::new(config.faults, config.seed);
    let mut last_frame: Option<RenderedFrame> = None;
    let mut log = FrameLog::default();
    let mut distractor = fault_draws.distractor();
    let phase = [rng.uniform(0.0, 6.3) as f32, rng.uniform(0.0, 6.3) as f32];

    // The USV at the origin; the target at the given bearing, crossing the line of sight.
    let bearing = config.bearing_deg.to_radians();
    let mut usv = UsvState {
        pose: Pose {
            x: 0.0,
            y: 0.0,
            yaw: -bearing,
        },
        ..UsvState::default()
    };
    let mut target = Pose {
        x: config.start_range_m,
        y: 0.0,
        yaw: config.target_course_deg.to_radians(),
    };
    let distance = |a: &Pose, b: &Pose| (a.x - b.x).hypot(a.y - b.y);
    let mut min_distance = distance(&usv.pose, &target);
    let mut final_distance = min_distance;
    let mut collision = false;
    let mut min_clearance = f32::INFINITY;
    let mut events = Vec::new();
    let mut trace = Vec::new();
    let mut command = pipeline.servo.step(Odometry::default(), control_dt)?;
    if let Some(cue) = config.cue {
        let bearing = (config.bearing_deg + cue.error_deg).to_radians();
        pipeline
            .servo
            .cue(bearing, cue.tolerance_deg.to_radians())?;
    }
    let mut arrived_at: Option<f32> = None;
    let mut gave_up_at: Option<f32> = None;
    let steps = (config.max_time_s / dt).ceil() as usize;
    let mut time = 0.0f32;
    for k in 0..steps {
        time = k as f32 * dt;
        // A frame whose latency ends now frees perception for this step's frame.
        log.deliver(k, pipeline, last_frame.as_ref(), &mut events, &mut on_frame)?;
        if k % camera_every == 0 && log.in_flight.is_some() {
            log.skipped += 1;
        } else if k % camera_every == 0 && !fault_draws.frame_lost() {
            let motion = config.sea_motion_deg.to_radians();
            let camera_pose = CameraPose {
                pose: usv.pose,
                pitch: motion * (time * std::f32::consts::TAU / 3.3 + phase[0]).sin(),
                roll: motion * (time * std::f32::consts::TAU / 2.7 + phase[1]).sin(),
            };
            let noise_seed = config.seed.wrapping_mul(0x9E37_79B9).wrapping_add(k as u64);
            let frame = match last_frame.take() {
                Some(last) if fault_draws.frame_frozen() => last,
                _ => {
                    let mut vessels = vec![(target, &dhow)];
                    vessels.extend(distractor.map(|d| (d.start, &distractor_dhow)));
                    renderer.render_scene(&camera_pose, &vessels, haze.as_ref(), noise_seed)?
                }
            };
            let captured_at_s = pipeline.servo.time_s();
            let mut sighting = pipeline.sight(&frame.image)?;
            last_frame = Some(frame);
            if sighting.stale {
                // Recognised at once: nothing ran on it.
                let perception = pipeline.observe(sighting, captured_at_s)?;
                events.extend(perception.events);
                log.stale += 1;
            } else {
                let class = pipeline.servo.config().selector.classes.first();
                let false_boxes =
                    fault_draws.false_boxes(sighting.size, (*class.unwrap_or(&8), "boat"));
                sighting.detections.extend(false_boxes);
                let t = &sighting.times;
                let latency_s = config.faults.latency.seconds(t.dehaze_ms + t.detect_ms);
                log.in_flight = Some(InFlight {
                    due_step: k + (latency_s / dt).round() as usize,
                    latency_s,
                    time_s: time,
                    captured_at_s,
                    sighting,
                    distance_m: distance(&usv.pose, &target),
                });
            }
        }
        log.deliver(k, pipeline, last_frame.as_ref(), &mut events, &mut on_frame)?;
        if k % lidar_every == 0 {
            let scan = config
                .lidar
                .scan(&usv.pose, &hulls(target, distractor), &mut lidar_rng);
            pipeline.servo.observe_scan(&scan)?;
        }
        if k % control_every == 0 {
            let odometry = Odometry {
                yaw_rate_rps: usv.r + gaussian(&mut rng, 0.002) + fault_draws.gyro_error_rps(),
                surge_mps: usv.u + gaussian(&mut rng, 0.02),
            };
            command = pipeline.control(odometry, control_dt)?;
            events.extend(pipeline.servo.take_events());
            trace.push(TraceSample {
                time_s: time,
                usv: usv.pose,
                target,
                distractor: distractor.map(|d| d.start),
                pixel_error_px: command.pixel_error_px,
                thrust: command.thrust,
                state: command.state,
            });
            match command.state {
                TrackState::Arrived if arrived_at.is_none() => arrived_at = Some(time),
                TrackState::Stopped if gave_up_at.is_none() => gave_up_at = Some(time),
                TrackState::Stopped => {}
                _ => gave_up_at = None,
            }
        }
        let thrust = config
            .faults
            .delivered(command.thrust, &config.usv.thrusters);
        usv = config.usv.step(&usv, thrust, dt);
        let (drift_x, drift_y) = config.faults.current_velocity();
        usv.pose.x += drift_x * dt;
        usv.pose.y += drift_y * dt;
        let (s, c) = target.yaw.sin_cos();
        target.x += config.target_speed_mps * c * dt;
        target.y += config.target_speed_mps * s * dt;
        final_distance = distance(&usv.pose, &target);
        min_distance = min_distance.min(final_distance);
        if let Some(d) = &mut distractor {
            let (s, c) = d.start.yaw.sin_cos();
            d.start.x += d.speed_mps * c * dt;
            d.start.y += d.speed_mps * s * dt;
        }
        // A gap of 0 is an overlap (`rectangles_gap`).
        let gaps = hulls(target, distractor)
            .into_iter()
            .map(|(pose, size)| rectangles_gap(&usv.pose, config.usv.hull_m, &pose, size));
        let nearest = gaps.fold(f32::INFINITY, f32::min);
        min_clearance = min_clearance.min(nearest);
        if nearest == 0.0 {
            collision = true;
            break;
        }
        if arrived_at.is_some_and(|t| time >= t + config.settle_s)
            || gave_up_at.is_some_and(|t| time >= t + config.give_up_s)
        {
            break;
        }
    }
    let (frames, times) = (log.frames, log.times);
    let n = frames.max(1) as f64;
    let lost_events = events
        .iter()
        .filter(|e| matches!(e, ServoEvent::Lost { .. }))
        .count();
    let reached = arrived_at.is_some() && !collision && final_distance <= config.reach_distance_m;
    Ok(SimOutcome {
        reached,
        time_s: arrived_at.unwrap_or(time),
        final_distance_m: final_distance,
        min_distance_m: min_distance,
        detected_fraction: log.detected as f32 / frames.max(1) as f32,
        collision,
        wrong_target: log.wrong_target,
        min_clearance_m: min_clearance,
        lost_events,
        events,
        frames,
        stale_frames: log.stale,
        skipped_frames: log.skipped,
        mean_times: StageTimes {
            dehaze_ms: times.dehaze_ms / n,
            detect_ms: times.detect_ms / n,
            servo_ms: times.servo_ms / n,
        },
        trace,
    })
}
