//! How far the detector sees the simulator's dhow: renders it at a sweep of ranges and
//! aspects and prints the best `boat` confidence for each.
//!
//! `cargo run --release --example detect_range -- [--detector weights/yolov5s.safetensors]
//!  [--ranges 20,50,...] [--aspects 0,45,...] [--weather clear|fog|sand] [--visibility M]
//!  [--device cpu] [--frames DIR]`

use std::path::PathBuf;

use clap::Parser;
use usv_vision::Result;
use usv_vision::dehaze::{DehazeMethod, Dehazer};
use usv_vision::device::Backend;
use usv_vision::haze::{HazeConfig, Weather};
use usv_vision::sim::{CameraPose, Dhow, DhowConfig, Pose, Renderer};
use usv_vision::yolo::Detector;

mod support;

#[derive(Parser)]
#[command(
    version,
    about = "How far YOLOv5 sees the simulator's dhow: the best boat confidence per range and aspect"
)]
struct Args {
    /// YOLOv5 weights [fetched and converted on first use where this default is missing].
    #[arg(long, default_value = support::YOLOV5S)]
    detector: PathBuf,
    /// Ranges, metres.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "25,50,75,100,125,150,175,200"
    )]
    ranges: Vec<f32>,
    /// The dhow's headings, degrees (0: along the line of sight, away from the camera).
    #[arg(long, value_delimiter = ',', default_value = "0,45,90,135,180")]
    aspects: Vec<f32>,
    /// Weather.
    #[arg(long, value_enum, default_value_t = Weather::Clear)]
    weather: Weather,
    /// Visibility, metres.
    #[arg(long, default_value_t = 300.0)]
    visibility: f32,
    /// Dehazer before detection.
    #[arg(long, value_enum, default_value_t = DehazeMethod::None)]
    dehaze: DehazeMethod,
    /// Generator weights for --dehaze gan.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
    /// Also write each rendered frame here.
    #[arg(long)]
    frames: Option<PathBuf>,
}

fn run(args: Args) -> Result<()> {
    support::ensure_yolov5s("detect_range", &args.detector)?;
    let device = args.device.device()?;
    let detector = Detector::load(&args.detector, &device)?;
    let boat = detector.class_id("boat");
    let renderer = Renderer::default();
    let haze =
        (args.weather != Weather::Clear).then(|| HazeConfig::new(args.weather, args.visibility));
    let dehazer = Dehazer::load(args.dehaze, args.weights.as_deref(), &device)?;
    let dhow = Dhow::new(DhowConfig::default())?;
    print!("range_m");
    for a in &args.aspects {
        print!("\taspect{a}");
    }
    println!();
    for &r in &args.ranges {
        print!("{r}");
        for &a in &args.aspects {
            let target = Pose {
                x: r,
                y: 0.0,
                yaw: a.to_radians(),
            };
            let frame =
                renderer.render(&CameraPose::default(), &target, &dhow, haze.as_ref(), 1)?;
            let seen = dehazer.apply(&frame.image)?.unwrap_or(frame.image);
            let dets = detector.detect(&seen)?;
            let best = dets
                .iter()
                .filter(|d| Some(d.class_id) == boat)
                .map(|d| d.confidence)
                .fold(0.0, f32::max);
            let others: Vec<String> = dets
                .iter()
                .filter(|d| Some(d.class_id) != boat)
                .map(|d| format!("{}:{:.2}", d.class_name, d.confidence))
                .collect();
            print!(
                "\t{best:.2}{}",
                if others.is_empty() {
                    String::new()
                } else {
                    format!("({})", others.join(","))
                }
            );
            if let Some(dir) = &args.frames {
                std::fs::create_dir_all(dir).map_err(|e| usv_vision::Error::Io {
                    path: dir.clone(),
                    source: e,
                })?;
                let mut img = seen.clone();
                usv_vision::annotate::draw_detections(&mut img, &dets);
                usv_vision::fsutil::write_png(&dir.join(format!("r{r}_a{a}.png")), &img)?;
            }
        }
        println!();
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    // The models run frame after frame: one malloc arena, the heap on huge pages, as `bench`.
    usv_vision::cpu::malloc_for_the_pool();
    support::exit_with("detect_range", run(Args::parse()))
}
