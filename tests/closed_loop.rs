//! Closed-loop runs of the whole chain (render -> detector -> servo -> thrust -> dynamics)
//! with the real yolov5s COCO model: clear weather from several headings and ranges, a
//! detection dropout the lost-target policy recovers from, and determinism for a seed.

mod common;

use std::cell::Cell;
use std::process::Command;

use image::RgbImage;
use usv_vision::Result;
use usv_vision::dehaze::Dehazer;
use usv_vision::device::select_device;
use usv_vision::haze::Weather;
use usv_vision::pipeline::{Detect, Pipeline};
use usv_vision::servo::{Arrival, Servo, ServoConfig, ServoEvent};
use usv_vision::sim::{Distractor, Faults, Latency, ScenarioConfig, SimOutcome, run};
use usv_vision::yolo::{Detection, Detector};

use common::*;

fn detector() -> Detector {
    Detector::load(yolov5s_weights(), &select_device("cpu").unwrap()).unwrap()
}

fn servo() -> Servo {
    Servo::new(ServoConfig::default()).unwrap()
}

/// A clear-weather scenario; the camera processed once a second keeps the test short (the
/// servo carries the error forward with the gyro between frames).
fn clear(range: f32, bearing: f32, course: f32) -> ScenarioConfig {
    ScenarioConfig {
        start_range_m: range,
        bearing_deg: bearing,
        target_course_deg: course,
        camera_hz: 1.0,
        max_time_s: 120.0,
        ..ScenarioConfig::new(Weather::Clear, 1000.0, 3)
    }
}

fn check_reached(label: &str, o: &SimOutcome) {
    assert!(
        o.reached && !o.collision,
        "{label}: reached {} collision {} final {:.1} m min {:.1} m detected {:.2} events {:?}",
        o.reached,
        o.collision,
        o.final_distance_m,
        o.min_distance_m,
        o.detected_fraction,
        o.events
    );
    // It stopped near the target, short of it.
    assert!(
        o.final_distance_m > 20.0 && o.final_distance_m < 60.0,
        "{label}: {o:?}"
    );
}

#[test]
fn clear_weather_reaches_the_target_from_several_headings_and_ranges() {
    let mut pipeline = Pipeline::new(Dehazer::None, detector(), servo());
    for (range, bearing, course) in [
        (80.0, 30.0, 90.0),
        (130.0, -30.0, -60.0),
        (150.0, 0.0, 120.0),
        (100.0, 20.0, 40.0),
    ] {
        pipeline.servo.reset();
        let o = run(&clear(range, bearing, course), &mut pipeline, |_| Ok(())).unwrap();
        let label = format!("range {range} bearing {bearing} course {course}");
        eprintln!(
            "{label}: time {:.1} s final {:.1} m detected {:.2}",
            o.time_s, o.final_distance_m, o.detected_fraction
        );
        check_reached(&label, &o);
        assert!(
            o.detected_fraction > 0.8,
            "{label}: {}",
            o.detected_fraction
        );
        // Frames can be missed close to the target (at about 50 m in one of these runs the
        // detector drops the dhow for a few frames): the lost-target policy must bring it back
        // within its hold and a short search, never give up.
        for e in &o.events {
            let recovered = match e {
                ServoEvent::Reacquired { after_s, .. } => *after_s <= 6.0,
                ServoEvent::GaveUp { .. } => false,
                _ => true,
            };
            assert!(recovered, "{label}: {e:?} in {:?}", o.events);
        }
        assert!(o.lost_events <= 3, "{label}: {:?}", o.events);
    }
}

/// The real detector with every frame in a time window blanked, as a camera glitch would.
struct Dropout {
    inner: Detector,
    frame: Cell<usize>,
    blank: std::ops::Range<usize>,
}

impl Detect for Dropout {
    fn detect(&self, frame: &RgbImage) -> Result<Vec<Detection>> {
        let k = self.frame.get();
        self.frame.set(k + 1);
        if self.blank.contains(&k) {
            Ok(Vec::new())
        } else {
            self.inner.detect(frame)
        }
    }
}

/// Each single fault of issue #19 at the severity it names, in clear weather: the loop still
/// arrives, and each fault changes the run (it is applied, not ignored).
#[test]
fn clear_weather_reaches_the_target_under_each_single_fault() {
    let mut pipeline = Pipeline::new(Dehazer::None, detector(), servo());
    let scenario = |faults| ScenarioConfig {
        faults,
        ..clear(120.0, 15.0, 75.0)
    };
    // Every box the detector (and a false-box fault) handed the servo.
    let boxes = Cell::new(0usize);
    let count = |rec: &usv_vision::sim::FrameRecord| -> Result<()> {
        boxes.set(boxes.get() + rec.perception.detections.len());
        Ok(())
    };
    let baseline = run(&scenario(Faults::NONE), &mut pipeline, count).unwrap();
    let baseline_boxes = boxes.take();
    check_reached("no fault", &baseline);
    let rate = |o: &SimOutcome| o.frames as f32 / o.trace.last().unwrap().time_s;
    for (label, faults) in [
        (
            "30 % of frames dropped",
            Faults {
                drop_frames: 0.3,
                ..Faults::NONE
            },
        ),
        (
            "10 % of frames frozen",
            Faults {
                frozen_frames: 0.1,
                ..Faults::NONE
            },
        ),
        (
            "latency 0.5 s",
            Faults {
                latency: Latency::Seconds(0.5),
                ..Faults::NONE
            },
        ),
        (
            "latency 1.5 s, longer than a camera period",
            Faults {
                latency: Latency::Seconds(1.5),
                ..Faults::NONE
            },
        ),
        (
            "one false box per 5 frames",
            Faults {
                false_boxes: 0.2,
                ..Faults::NONE
            },
        ),
        (
            "left thruster at 60 %",
            Faults {
                thrust_left: 0.6,
                ..Faults::NONE
            },
        ),
        (
            "0.3 m/s side current",
            Faults {
                current_mps: 0.3,
                ..Faults::NONE
            },
        ),
        (
            "gyro bias 0.5 deg/s",
            Faults {
                gyro_bias_dps: 0.5,
                ..Faults::NONE
            },
        ),
    ] {
        pipeline.servo.reset();
        let o = run(&scenario(faults), &mut pipeline, count).unwrap();
        let run_boxes = boxes.take();
        eprintln!(
            "{label}: time {:.1} s final {:.1} m detected {:.2} frames {}",
            o.time_s, o.final_distance_m, o.detected_fraction, o.frames
        );
        check_reached(label, &o);
        if faults.false_boxes > 0.0 {
            // The servo ignores boxes away from its track, so the run may not change: the
            // boxes must have been there.
            assert!(run_boxes > baseline_boxes, "{label}: {run_boxes} boxes");
        } else {
            let trace = |o: &SimOutcome| serde_json::to_string(&o.trace).unwrap();
            assert!(
                trace(&o) != trace(&baseline),
                "{label}: the fault changed nothing"
            );
        }
        if faults.drop_frames > 0.0 {
            assert!(
                rate(&o) < 0.85 * rate(&baseline),
                "{label}: {} frames",
                o.frames
            );
        }
        assert_eq!(o.stale_frames > 0, faults.frozen_frames > 0.0, "{label}");
        let slow = faults.latency.seconds(0.0) > 1.0 / scenario(faults).camera_hz;
        assert_eq!(
            o.skipped_frames > 0,
            slow,
            "{label}: {} skipped",
            o.skipped_frames
        );
    }
}

/// `--latency measured` with the Dark Channel Prior: each frame acts on the servo after the
/// wall time its dehazing and detection took (the one fault that makes a run vary).
#[test]
fn clear_weather_reaches_the_target_with_the_measured_latency_of_dcp() {
    let device = select_device("cpu").unwrap();
    let dcp = Dehazer::load(usv_vision::dehaze::DehazeMethod::Dcp, None, &device).unwrap();
    let mut pipeline = Pipeline::new(dcp, detector(), servo());
    let config = ScenarioConfig {
        faults: Faults {
            latency: Latency::Measured,
            ..Faults::NONE
        },
        ..clear(120.0, 15.0, 75.0)
    };
    let mut latencies = Vec::new();
    let o = run(&config, &mut pipeline, |rec| {
        latencies.push(rec.latency_s);
        Ok(())
    })
    .unwrap();
    check_reached("measured latency, dcp", &o);
    let mean_ms = o.mean_times.dehaze_ms + o.mean_times.detect_ms;
    let mean_latency = latencies.iter().sum::<f32>() / latencies.len() as f32;
    eprintln!("mean latency {mean_latency:.3} s, stages {mean_ms:.0} ms");
    assert!(((mean_latency * 1e3) as f64 - mean_ms).abs() < 1.0);
}

#[test]
fn a_detection_dropout_is_recovered_by_the_lost_target_policy() {
    // Frames 10-16 (1 Hz) are empty: longer than the 4 s hold, so the servo searches.
    let detector = Dropout {
        inner: detector(),
        frame: Cell::new(0),
        blank: 10..17,
    };
    let mut pipeline = Pipeline::new(Dehazer::None, detector, servo());
    let o = run(&clear(130.0, 10.0, 80.0), &mut pipeline, |_| Ok(())).unwrap();
    check_reached("dropout", &o);
    assert_eq!(o.lost_events, 1, "{:?}", o.events);
    let kinds: Vec<&str> = o
        .events
        .iter()
        .map(|e| match e {
            ServoEvent::Acquired { .. } => "acquired",
            ServoEvent::Lost { .. } => "lost",
            ServoEvent::SearchStarted { .. } => "search",
            ServoEvent::GaveUp { .. } => "gave up",
            ServoEvent::Reacquired { .. } => "reacquired",
            ServoEvent::Arrived { .. } => "arrived",
            ServoEvent::ObstacleAhead { .. } => "obstacle",
            ServoEvent::Clear { .. } => "clear",
        })
        .collect();
    assert_eq!(
        kinds,
        ["acquired", "lost", "search", "reacquired", "arrived"]
    );
}

#[test]
fn a_run_is_deterministic_for_a_seed_and_differs_across_seeds() {
    let mut pipeline = Pipeline::new(Dehazer::None, detector(), servo());
    let short = |seed| ScenarioConfig {
        max_time_s: 4.0,
        ..ScenarioConfig::random(Weather::Sand, 300.0, seed)
    };
    let mut frames = Vec::new();
    let a = run(&short(5), &mut pipeline, |r| {
        frames.push(r.camera.clone());
        Ok(())
    })
    .unwrap();
    pipeline.servo.reset();
    let mut again = Vec::new();
    let b = run(&short(5), &mut pipeline, |r| {
        again.push(r.camera.clone());
        Ok(())
    })
    .unwrap();
    assert_eq!(frames, again);
    assert_eq!(
        serde_json::to_string(&a.trace).unwrap(),
        serde_json::to_string(&b.trace).unwrap()
    );
    pipeline.servo.reset();
    let mut other = Vec::new();
    run(&short(6), &mut pipeline, |r| {
        other.push(r.camera.clone());
        Ok(())
    })
    .unwrap();
    assert_ne!(frames[0], other[0]);
}

#[test]
fn servo_sim_writes_the_json_plot_and_frames_of_the_interface() {
    let dir = scratch("servo-sim");
    let (json, plot, frames) = (
        dir.join("out.json"),
        dir.join("plot.png"),
        dir.join("frames"),
    );
    let out = Command::new(example_bin("servo_sim"))
        .current_dir(root())
        .args([
            "--weather",
            "sand",
            "--visibility",
            "300",
            "--dehaze",
            "dcp",
            "--seed",
            "2",
            "--start-range",
            "75",
            "--max-time",
            "2",
            "--device",
            "cpu",
            "--json",
        ])
        .arg(&json)
        .arg("--plot")
        .arg(&plot)
        .arg("--frames")
        .arg(&frames)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for key in ["reached", "collision"] {
        assert!(v[key].is_boolean(), "{key}: {v}");
    }
    for key in [
        "time_s",
        "final_distance_m",
        "min_distance_m",
        "detected_fraction",
    ] {
        assert!(v[key].is_number(), "{key}: {v}");
    }
    assert!(v["lost_events"].is_u64());
    assert_eq!(
        v["start_range_m"], 75.0,
        "--start-range sets the initial distance"
    );
    assert_eq!(v["reached"], false, "2 s is too short to arrive");
    let plot = image::open(&plot).unwrap();
    assert!(plot.width() > 800 && plot.height() > 400);
    let first = image::open(frames.join("frame_0000.png")).unwrap();
    assert_eq!((first.width(), first.height()), (3 * 640, 480));
    assert!(frames.join("frame_0003.png").exists() && !frames.join("frame_0005.png").exists());
    // Wrong input is an error naming it, not a panic.
    for (flag, value, needle) in [
        ("--weather", "snow", "snow"),
        ("--dehaze", "magic", "magic"),
        ("--max-time", "-1", "max-time"),
        ("--start-range", "0", "start-range"),
    ] {
        let out = Command::new(example_bin("servo_sim"))
            .current_dir(root())
            .arg(format!("{flag}={value}"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle) && !err.contains("panicked"),
            "{err}"
        );
    }
}

#[test]
fn servo_sweep_writes_its_runs_table_and_picture_and_resumes() {
    let dir = scratch("servo-sweep");
    let sweep = || {
        let out = Command::new(example_bin("servo_sweep"))
            .current_dir(root())
            .arg("--out")
            .arg(&dir)
            .args(["--weather", "clear", "--visibilities", "200"])
            .args(["--ranges", "60,90", "--dehazers", "none", "--seeds", "0"])
            .args(["--max-time", "2", "--device", "cpu"])
            .output()
            .unwrap();
        String::from_utf8(succeeded(out).stdout).unwrap()
    };
    let table = sweep();
    assert_eq!(
        table.lines().count(),
        2 + 2,
        "a header and one row per cell: {table}"
    );
    assert_eq!(std::fs::read_dir(dir.join("runs")).unwrap().count(), 2);
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("sweep.json")).unwrap()).unwrap();
    let cells = v["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 2);
    assert_eq!(cells[1]["start_range_m"], 90.0);
    assert_eq!(cells[0]["arrived"], 0, "2 s is too short to arrive");
    for key in ["reached", "detected_fraction", "collision", "start_range_m"] {
        assert!(!v["runs"][0][key].is_null(), "{key}: {v}");
    }
    let picture = image::open(dir.join("sweep-clear.png")).unwrap();
    assert!(picture.width() > 200 && picture.height() > 100);
    // A run whose file is there is read, not run again: a sweep resumes where it stopped.
    let run = dir.join("runs/clear-v200-r60-none-s0.json");
    let mut r: serde_json::Value = serde_json::from_slice(&std::fs::read(&run).unwrap()).unwrap();
    r["detected_fraction"] = serde_json::json!(0.123);
    std::fs::write(&run, serde_json::to_vec(&r).unwrap()).unwrap();
    assert!(sweep().contains("| 0.12 |"), "the kept run was not read");
}

/// A second dhow crossing the line of sight, or at anchor off it: the servo keeps its target
/// (the mission's cue, then the track gate), and the LiDAR's safety layer keeps the hulls
/// apart. In seed 4 the anchored dhow is the most confident boat of the first frame.
#[test]
fn a_second_vessel_is_never_followed_nor_hit() {
    let mut pipeline = Pipeline::new(Dehazer::None, detector(), servo());
    for (distractor, seed) in [
        (Distractor::Crossing, 1),
        (Distractor::Crossing, 2),
        (Distractor::Anchored, 1),
        (Distractor::Anchored, 4),
    ] {
        let config = ScenarioConfig {
            faults: Faults {
                distractor,
                ..Faults::NONE
            },
            ..ScenarioConfig::random(Weather::Clear, 1000.0, seed)
        };
        pipeline.servo.reset();
        let o = run(&config, &mut pipeline, |_| Ok(())).unwrap();
        let label = format!("{distractor:?} seed {seed}");
        eprintln!(
            "{label}: reached {} time {:.1} s clearance {:.1} m wrong {} events {:?}",
            o.reached, o.time_s, o.min_clearance_m, o.wrong_target, o.events
        );
        check_reached(&label, &o);
        assert!(!o.wrong_target, "{label}");
        assert!(
            o.min_clearance_m > 5.0,
            "{label}: {:.2} m",
            o.min_clearance_m
        );
        // The crossing one comes close enough for the safety layer to brake for it.
        let braked = o
            .events
            .iter()
            .any(|e| matches!(e, ServoEvent::ObstacleAhead { .. }));
        assert!(braked || distractor != Distractor::Crossing, "{label}");
    }
}

/// A servo told to close to 5 m would drive into a target that stops dead ahead: the safety
/// layer stops it short, on the LiDAR alone.
#[test]
fn the_safety_layer_stops_short_of_a_vessel_dead_ahead() {
    let config = ServoConfig {
        arrival: Arrival::Range {
            vessel_height_m: 15.0,
            range_m: 5.0,
        },
        ..ServoConfig::default()
    };
    let mut pipeline = Pipeline::new(Dehazer::None, detector(), Servo::new(config).unwrap());
    let scenario = ScenarioConfig {
        target_speed_mps: 0.0,
        bearing_deg: 0.0,
        start_range_m: 60.0,
        max_time_s: 60.0,
        ..clear(60.0, 0.0, 90.0)
    };
    let o = run(&scenario, &mut pipeline, |_| Ok(())).unwrap();
    eprintln!(
        "clearance {:.1} m, final {:.1} m, events {:?}",
        o.min_clearance_m, o.final_distance_m, o.events
    );
    assert!(!o.collision && o.min_clearance_m > 2.0, "{o:?}");
    assert!(
        o.events
            .iter()
            .any(|e| matches!(e, ServoEvent::ObstacleAhead { .. })),
        "{:?}",
        o.events
    );
}
