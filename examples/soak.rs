//! Soak run: drives the whole pipeline (render -> dehaze -> detect -> servo -> dynamics) over
//! thousands of frames, one closed-loop scenario after another, sampling resident memory, and
//! fails if memory grows.
//!
//! ```text
//! cargo run --release --example soak -- [--frames 3000] [--dehaze none|dcp|gan|contrast] [--weights G]
//!     [--detector weights/yolov5s.safetensors] [--size 320x240] [--device cpu]
//!     [--csv OUT.csv] [--plot OUT.png|OUT.svg]
//! ```

use std::path::PathBuf;

use clap::Parser;
use image::Rgb;
use usv_vision::dehaze::{DehazeMethod, Dehazer};
use usv_vision::device::Backend;
use usv_vision::fsutil::write_atomic;
use usv_vision::haze::Weather;
use usv_vision::pipeline::Pipeline;
use usv_vision::plot::{Chart, Figure, Series};
use usv_vision::servo::{Servo, ServoConfig};
use usv_vision::sim::{PinholeCamera, ScenarioConfig, run};
use usv_vision::yolo::{Detector, Letterbox};
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Run the pipeline over thousands of simulated frames and check memory stays flat"
)]
struct Args {
    /// Frames to process in all.
    #[arg(long, default_value_t = 3000)]
    frames: usize,
    /// Dehazer before detection.
    #[arg(long, value_enum, default_value_t = DehazeMethod::Dcp)]
    dehaze: DehazeMethod,
    /// Generator weights for --dehaze gan.
    #[arg(long, default_value = "weights/dehaze-fog.safetensors")]
    weights: PathBuf,
    /// YOLOv5 weights [fetched and converted on first use where this default is missing].
    #[arg(long, default_value = support::YOLOV5S)]
    detector: PathBuf,
    /// Camera size WxH (smaller is faster; 60 degrees either way).
    #[arg(long, default_value = "320x240")]
    size: String,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
    /// Write `frame,rss_mib` samples.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Plot resident memory over frames (SVG where the name ends in .svg, else PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
}

/// Resident set size of this process, MiB (Linux `/proc/self/statm`).
fn rss_mib() -> Result<f64> {
    let path = PathBuf::from("/proc/self/statm");
    let text = std::fs::read_to_string(&path).map_err(|e| Error::Io { path, source: e })?;
    let pages: f64 = text
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| Error::InvalidInput(format!("cannot read /proc/self/statm: {text}")))?;
    Ok(pages * 4096.0 / (1 << 20) as f64)
}

fn soak(args: &Args) -> Result<()> {
    let (w, h) = args
        .size
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
        .ok_or_else(|| Error::InvalidInput(format!("--size {} is not WxH", args.size)))?;
    support::ensure_yolov5s("soak", &args.detector)?;
    let device = args.device.device()?;
    let method = args.dehaze;
    let mut detector = Detector::load(&args.detector, &device)?;
    detector.config.letterbox = Letterbox::auto(w.max(h).div_ceil(32) * 32);
    let camera = PinholeCamera {
        width: w,
        height: h,
        ..PinholeCamera::default()
    };
    let servo = Servo::new(ServoConfig {
        focal_px: camera.focal_px(),
        ..ServoConfig::default()
    })?;
    let mut pipeline = Pipeline::new(
        Dehazer::load(method, Some(&args.weights), &device)?,
        detector,
        servo,
    );
    let bar = support::files_bar(args.frames);
    let mut samples: Vec<(usize, f64)> = Vec::new();
    let (mut frames, mut scenarios) = (0usize, 0u64);
    // Warm-up: the first scenario fills the allocator's pools and the backend's caches.
    let mut baseline: Option<(usize, f64)> = None;
    while frames < args.frames {
        let weather = [Weather::Clear, Weather::Fog, Weather::Sand][scenarios as usize % 3];
        let mut config = ScenarioConfig {
            camera: camera.clone(),
            ..ScenarioConfig::random(weather, 250.0, scenarios)
        };
        // No longer than the frames still wanted.
        config.max_time_s = (((args.frames - frames) as f32 - 0.5) / config.camera_hz).min(90.0);
        pipeline.servo.reset();
        let mut failure = None;
        run(&config, &mut pipeline, |_| {
            frames += 1;
            bar.inc(1);
            if frames % 50 == 0 {
                match rss_mib() {
                    Ok(m) => samples.push((frames, m)),
                    Err(e) => failure = Some(e),
                }
            }
            Ok(())
        })?;
        if let Some(e) = failure {
            return Err(e);
        }
        scenarios += 1;
        if baseline.is_none() {
            baseline = samples.last().copied();
        }
    }
    bar.finish_and_clear();
    let start = baseline
        .or(samples.first().copied())
        .unwrap_or((0, rss_mib()?));
    let end = *samples.last().unwrap_or(&start);
    let peak = samples.iter().map(|s| s.1).fold(0.0, f64::max);
    let growth = end.1 - start.1;
    // Flat: within 5 % (allocator noise), never a trend.
    let flat = growth <= start.1 * 0.05;
    println!(
        "frames={frames} scenarios={scenarios} rss_start_mib={:.1} (after frame {}) rss_end_mib={:.1} rss_peak_mib={peak:.1} growth_mib={growth:+.1} flat={flat}",
        start.1, start.0, end.1
    );
    if let Some(path) = &args.csv {
        let mut text = "frame,rss_mib\n".to_string();
        for (f, m) in &samples {
            text.push_str(&format!("{f},{m:.2}\n"));
        }
        write_atomic(path, text.as_bytes())?;
    }
    if let Some(path) = &args.plot {
        let points = samples.iter().map(|&(f, m)| (f as f64, m)).collect();
        let chart = Chart {
            title: "resident memory",
            x_label: "frames",
            y_label: "RSS (MiB)",
            series: vec![Series {
                label: "RSS",
                color: Rgb([30, 90, 200]),
                points,
            }],
            equal_axes: false,
        };
        Figure::single(chart, (800, 400)).save(path)?;
    }
    if flat {
        Ok(())
    } else {
        Err(Error::InvalidInput(format!(
            "resident memory grew by {growth:.1} MiB over {frames} frames"
        )))
    }
}

fn main() -> std::process::ExitCode {
    support::exit_with("soak", soak(&Args::parse()))
}
