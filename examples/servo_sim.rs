//! The project's main job: a USV finds a dhow through fog or a sandstorm and steers to it,
//! in closed loop (render -> dehaze -> detect -> servo -> thrust -> 3-DOF motion).
//!
//! ```text
//! cargo run --release --example servo_sim -- [--weather clear|fog|sand] [--visibility M]
//!     [--dehaze none|dcp|gan|contrast] [--weights G] [--detector weights/yolov5s.safetensors]
//!     [--start-range M] [--seed S] [--max-time T] [--device cpu] [--json OUT.json] [--frames DIR] [--plot OUT.png|OUT.svg]
//!     [--drop-frames FRACTION] [--frozen-frames FRACTION] [--latency SECONDS|measured]
//!     [--distractor none|crossing|anchored] [--false-boxes PER_FRAME] [--thrust-left FRACTION]
//!     [--thrust-right FRACTION] [--current MPS]
//!     [--gyro-bias DEG_PER_S] [--gyro-noise DEG_PER_S] [--cue DEG] [--precision f32|bf16]
//! ```
//!
//! With no arguments: fog at 150 m visibility, the paper's pipeline (the GAN dehazer of
//! `weights/dehaze-fog.safetensors`), seed 0.
//! `--latency measured` is the one option that makes a seeded run differ from run to run: each
//! frame waits the wall time its dehazing and detection took here.

use std::path::PathBuf;

use clap::Parser;
use image::{Rgb, RgbImage};
use usv_vision::annotate::{draw_detections, draw_text, hstack};
use usv_vision::dehaze::{DehazeMethod, Dehazer};
use usv_vision::device::Backend;
use usv_vision::fsutil::{write_atomic, write_png};
use usv_vision::haze::Weather;
use usv_vision::pipeline::Pipeline;
use usv_vision::plot::{Chart, Figure, Series};
use usv_vision::precision::Precision;
use usv_vision::sim::{
    Distractor, Faults, FrameRecord, Latency, ScenarioConfig, SimOutcome, TargetCue, run,
};
use usv_vision::yolo::Detector;
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Closed-loop visual servoing of a USV towards a dhow in fog or sand"
)]
struct Args {
    /// Weather.
    #[arg(long, value_enum, default_value_t = Weather::Fog)]
    weather: Weather,
    /// Meteorological visibility, metres.
    #[arg(long, default_value_t = 150.0)]
    visibility: f32,
    /// Dehazer before detection (gan: the paper's; contrast: a local-contrast stretch).
    #[arg(long, value_enum, default_value_t = DehazeMethod::Gan)]
    dehaze: DehazeMethod,
    /// Generator weights for --dehaze gan [default: weights/dehaze-sand.safetensors in sand,
    /// weights/dehaze-fog.safetensors otherwise].
    #[arg(long)]
    weights: Option<PathBuf>,
    /// YOLOv5 weights [fetched and converted on first use where this default is missing].
    #[arg(long, default_value = support::YOLOV5S)]
    detector: PathBuf,
    /// Initial distance to the target, metres [default: drawn by the seed from 100-140].
    #[arg(long)]
    start_range: Option<f32>,
    /// Seed of the scenario (the geometry that --start-range leaves, camera noise, sea motion).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Longest run, simulated seconds.
    #[arg(long, default_value_t = 150.0)]
    max_time: f32,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
    /// Write the outcome as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write DIR/frame_NNNN.png per processed frame: hazy | dehazed | boxes.
    #[arg(long)]
    frames: Option<PathBuf>,
    /// Write a figure: the top view of the tracks to scale, the pixel error and the thrusts
    /// over time (SVG where the name ends in .svg, else PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Fault: fraction of camera frames lost before perception.
    #[arg(long, default_value_t = 0.0)]
    drop_frames: f32,
    /// Fault: fraction of camera frames that repeat the one before (a frozen camera).
    #[arg(long, default_value_t = 0.0)]
    frozen_frames: f32,
    /// Fault: seconds from a frame's capture to its boxes acting on the servo, or `measured`
    /// (the wall time of dehazing and detection on this machine, frame by frame); frames
    /// that arrive meanwhile are skipped.
    #[arg(long, default_value = "0")]
    latency: Latency,
    /// Fault: a second, smaller dhow in the scene, crossing the line of sight 30-150 m ahead or
    /// anchored 20-40 degrees off it.
    #[arg(long, value_enum, default_value_t = Distractor::None)]
    distractor: Distractor,
    /// Fault: spurious `boat` boxes added to each frame's detections, on average (0.2: one in
    /// five frames).
    #[arg(long, default_value_t = 0.0)]
    false_boxes: f32,
    /// Fault: fraction of its command the left thruster delivers.
    #[arg(long, default_value_t = 1.0)]
    thrust_left: f32,
    /// Fault: fraction of its command the right thruster delivers.
    #[arg(long, default_value_t = 1.0)]
    thrust_right: f32,
    /// Fault: a steady current across the initial line of sight, m/s (positive: to the USV's
    /// left at the start).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    current: f32,
    /// Fault: the gyro's bias, degrees per second.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    gyro_bias: f32,
    /// Fault: the gyro's extra white noise (one standard deviation), degrees per second.
    #[arg(long, default_value_t = 0.0)]
    gyro_noise: f32,
    /// Half-width, degrees, of the window around the target's bearing that the mission
    /// gives at the start (drawn within 3 degrees of the truth); 0: no cue, the servo takes
    /// the first boat it sees.
    #[arg(long, default_value_t = TargetCue::DEFAULT_TOLERANCE_DEG)]
    cue: f32,
    /// Float type: f32, or bf16 on the CPU core (the convolutions multiply in bf16, as
    /// PyTorch's CPU autocast; f16 on wgpu).
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    precision: Precision,
}

fn labelled(img: &RgbImage, label: &str) -> RgbImage {
    let mut out = img.clone();
    let w = label.len() as i64 * 16 + 8;
    for y in 0..22u32.min(out.height()) {
        for x in 0..(w as u32).min(out.width()) {
            out.put_pixel(x, y, Rgb([0, 0, 0]));
        }
    }
    draw_text(&mut out, 4, 3, label, 2, Rgb([255, 255, 255]));
    out
}

fn frame_panel(rec: &FrameRecord, dehaze: &str) -> RgbImage {
    let p = rec.perception;
    let cleaned = p.dehazed.as_ref().unwrap_or(rec.camera);
    let mut boxes = cleaned.clone();
    draw_detections(&mut boxes, &p.detections);
    let hud = format!(
        "t {:.1} s{}  range {:.0} m  error {}",
        rec.time_s,
        if rec.latency_s > 0.0 {
            format!(" (+{:.2} s)", rec.latency_s)
        } else {
            String::new()
        },
        rec.distance_m,
        p.observation
            .pixel_error_px
            .map_or("-".to_string(), |e| format!("{e:+.0} px"))
    );
    let mut boxes = labelled(&boxes, "boxes");
    let y = boxes.height() as i64 - 20;
    draw_text(&mut boxes, 6, y, &hud, 2, Rgb([255, 255, 0]));
    let middle = if dehaze == "none" {
        "no dehazing".to_string()
    } else {
        format!("dehazed ({dehaze})")
    };
    hstack(&[
        &labelled(rec.camera, "camera"),
        &labelled(cleaned, &middle),
        &boxes,
    ])
}

/// The run's figure: the top view of the tracks to scale, beside the pixel error and the
/// thrusts over time.
fn plot<'a>(outcome: &SimOutcome, title: &'a str) -> Figure<'a> {
    let tr = &outcome.trace;
    let mut tracks = vec![
        Series {
            label: "USV",
            color: Rgb([20, 90, 200]),
            points: tr
                .iter()
                .map(|s| (s.usv.x as f64, s.usv.y as f64))
                .collect(),
        },
        Series {
            label: "target",
            color: Rgb([200, 60, 30]),
            points: tr
                .iter()
                .map(|s| (s.target.x as f64, s.target.y as f64))
                .collect(),
        },
    ];
    let other: Vec<(f64, f64)> = tr
        .iter()
        .filter_map(|s| s.distractor.map(|d| (d.x as f64, d.y as f64)))
        .collect();
    if !other.is_empty() {
        tracks.push(Series {
            label: "other vessel",
            color: Rgb([120, 120, 120]),
            points: other,
        });
    }
    let t = |f: &dyn Fn(&usv_vision::sim::TraceSample) -> Option<f32>| -> Vec<(f64, f64)> {
        tr.iter()
            .filter_map(|s| f(s).map(|v| (s.time_s as f64, v as f64)))
            .collect()
    };
    let top = Chart {
        title,
        x_label: "east (m)",
        y_label: "north (m)",
        series: tracks,
        equal_axes: true,
    };
    let error = Chart {
        title: "pixel error",
        x_label: "time (s)",
        y_label: "image centre - box centre (px)",
        series: vec![Series {
            label: "error",
            color: Rgb([120, 40, 160]),
            points: t(&|s| s.pixel_error_px),
        }],
        equal_axes: false,
    };
    let thrust = Chart {
        title: "thrust",
        x_label: "time (s)",
        y_label: "thrust (N)",
        series: vec![
            Series {
                label: "left",
                color: Rgb([30, 140, 60]),
                points: t(&|s| Some(s.thrust.left_n)),
            },
            Series {
                label: "right",
                color: Rgb([220, 120, 0]),
                points: t(&|s| Some(s.thrust.right_n)),
            },
        ],
        equal_axes: false,
    };
    Figure {
        size: (1240, 560),
        columns: vec![vec![top], vec![error, thrust]],
    }
}

fn run_sim(args: &Args) -> Result<()> {
    let (weather, method) = (args.weather, args.dehaze);
    if !(args.max_time > 0.0 && args.max_time.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "--max-time {} must be positive",
            args.max_time
        )));
    }
    support::ensure_yolov5s("servo_sim", &args.detector)?;
    let device = args.device.device()?;
    let weights = args
        .weights
        .clone()
        .unwrap_or_else(|| support::default_generator(weather));
    let dehazer = Dehazer::load(method, Some(&weights), &device)?.with_precision(args.precision)?;
    let detector = Detector::load(&args.detector, &device)?.with_precision(args.precision)?;
    let mut config = ScenarioConfig::random(weather, args.visibility, args.seed);
    config.max_time_s = args.max_time;
    config.faults = Faults {
        drop_frames: args.drop_frames,
        frozen_frames: args.frozen_frames,
        latency: args.latency,
        distractor: args.distractor,
        false_boxes: args.false_boxes,
        thrust_left: args.thrust_left,
        thrust_right: args.thrust_right,
        current_mps: args.current,
        gyro_bias_dps: args.gyro_bias,
        gyro_noise_dps: args.gyro_noise,
    };
    config.cue = match args.cue {
        0.0 => None,
        t if t > 0.0 && t < 90.0 => config.cue.map(|c| TargetCue {
            tolerance_deg: t,
            ..c
        }),
        t => {
            return Err(Error::InvalidInput(format!(
                "--cue {t}: the window's half-width must be 0 (no cue) or between 0 and 90 degrees"
            )));
        }
    };
    if let Some(range) = args.start_range {
        if !(range > 0.0 && range.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "--start-range {range} must be a positive distance in metres"
            )));
        }
        config.start_range_m = range;
    }
    let servo = support::servo_for(&config.camera, &detector)?;
    let mut pipeline = Pipeline::new(dehazer, detector, servo);
    if let Some(dir) = &args.frames {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io {
            path: dir.clone(),
            source: e,
        })?;
    }
    let bar = support::sim_bar(config.max_time_s);
    let outcome = run(&config, &mut pipeline, |rec| {
        bar.set_position(rec.time_s as u64);
        bar.set_message(format!(
            "range {:.0} m, {}",
            rec.distance_m,
            if rec.perception.observation.target.is_some() {
                "target seen"
            } else {
                "no target"
            }
        ));
        if let Some(dir) = &args.frames {
            write_png(
                &dir.join(format!("frame_{:04}.png", rec.index)),
                &frame_panel(rec, method.name()),
            )?;
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    for e in &outcome.events {
        eprintln!("event: {e:?}");
    }
    let report = support::Report {
        precision: args.precision.name().into(),
        ..support::Report::new(&outcome, &config, method)
    };
    println!("{}", report.line());
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report).expect("plain data serialises");
        write_atomic(path, text.as_bytes())?;
    }
    if let Some(path) = &args.plot {
        let title = format!(
            "{} {} m, dehaze {}: {}",
            weather.name(),
            args.visibility,
            method.name(),
            if outcome.reached {
                "reached"
            } else {
                "not reached"
            }
        );
        plot(&outcome, &title).save(path)?;
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    // The models run frame after frame: one malloc arena, the heap on huge pages, as `bench`.
    usv_vision::cpu::malloc_for_the_pool();
    support::exit_with("servo_sim", run_sim(&Args::parse()))
}
