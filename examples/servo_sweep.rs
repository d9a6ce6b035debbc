//! The closed loop over a grid: weather x visibility x start range x dehazer x seed, each cell
//! run as `servo_sim --start-range` runs it, to show where detection starts to fail and which
//! dehazer still brings the USV to the target there.
//!
//! ```text
//! cargo run --release --example servo_sweep -- --out DIR [--weather fog,sand]
//!     [--visibilities 100,120,150] [--ranges 60,90,120] [--dehazers none,dcp,gan]
//!     [--seeds 0,1,2] [--fog-weights G] [--sand-weights G]
//!     [--detector weights/yolov5s.safetensors] [--max-time T] [--device cpu]
//! ```
//!
//! Each run's JSON (the keys of `servo_sim --json`) goes to `DIR/runs/`, and a run whose file is
//! already there is read instead of run again, so a stopped sweep resumes where it stopped. At
//! the end: `DIR/sweep.json` (every cell's counts and means), `DIR/table.md`, and
//! `DIR/sweep-WEATHER.png` (the arrival rate per cell, one panel per dehazer).

use std::path::{Path, PathBuf};

use clap::Parser;
use image::{Rgb, RgbImage};
use usv_vision::annotate::{draw_text, hstack};
use usv_vision::dehaze::{DehazeMethod, Dehazer};
use usv_vision::device::Backend;
use usv_vision::fsutil::{write_atomic, write_png};
use usv_vision::haze::Weather;
use usv_vision::pipeline::Pipeline;
use usv_vision::sim::{PinholeCamera, ScenarioConfig, run};
use usv_vision::yolo::Detector;
use usv_vision::{Error, Result};

mod support;

use support::Report;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "The closed loop over weather x visibility x start range x dehazer x seed"
)]
struct Args {
    /// Output folder: runs/, sweep.json, table.md, sweep-WEATHER.png.
    #[arg(long)]
    out: PathBuf,
    /// Weathers.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "fog,sand")]
    weather: Vec<Weather>,
    /// Meteorological visibilities, metres.
    #[arg(long, value_delimiter = ',', default_value = "100,120,150")]
    visibilities: Vec<f32>,
    /// Initial distances to the target, metres.
    #[arg(long, value_delimiter = ',', default_value = "60,90,120")]
    ranges: Vec<f32>,
    /// Dehazers.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "none,dcp,gan"
    )]
    dehazers: Vec<DehazeMethod>,
    /// Seeds per cell (each draws the bearing, the target's course, noise and sea motion).
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    seeds: Vec<u64>,
    /// Generator for --dehaze gan in fog (and clear weather).
    #[arg(long, default_value = "weights/dehaze-fog.safetensors")]
    fog_weights: PathBuf,
    /// Generator for --dehaze gan in sand.
    #[arg(long, default_value = "weights/dehaze-sand.safetensors")]
    sand_weights: PathBuf,
    /// YOLOv5 weights [fetched and converted on first use where this default is missing].
    #[arg(long, default_value = support::YOLOV5S)]
    detector: PathBuf,
    /// Longest run, simulated seconds.
    #[arg(long, default_value_t = 150.0)]
    max_time: f32,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
}

/// One cell of the grid: its runs over the seeds, summed up.
#[derive(Debug, serde::Serialize)]
struct Cell {
    weather: String,
    visibility_m: f32,
    start_range_m: f32,
    dehaze: String,
    runs: usize,
    arrived: usize,
    collisions: usize,
    mean_detected_fraction: f32,
    /// Over the runs that arrived; `None` where none did.
    mean_time_to_arrive_s: Option<f32>,
}

impl Cell {
    fn new(runs: &[&Report]) -> Self {
        let first = runs[0];
        let n = runs.len() as f32;
        let arrived: Vec<_> = runs.iter().filter(|r| r.reached).collect();
        Cell {
            weather: first.weather.clone(),
            visibility_m: first.visibility_m,
            start_range_m: first.start_range_m,
            dehaze: first.dehaze.clone(),
            runs: runs.len(),
            arrived: arrived.len(),
            collisions: runs.iter().filter(|r| r.collision).count(),
            mean_detected_fraction: runs.iter().map(|r| r.detected_fraction).sum::<f32>() / n,
            mean_time_to_arrive_s: (!arrived.is_empty())
                .then(|| arrived.iter().map(|r| r.time_s).sum::<f32>() / arrived.len() as f32),
        }
    }
}

fn run_file(dir: &Path, weather: &str, vis: f32, range: f32, dehaze: &str, seed: u64) -> PathBuf {
    dir.join("runs")
        .join(format!("{weather}-v{vis}-r{range}-{dehaze}-s{seed}.json"))
}

fn read_report(path: &Path) -> Option<Report> {
    serde_json::from_slice(&std::fs::read(path).ok()?).ok()
}

/// The arrival rate as a colour: red where none arrive, green where all do.
fn rate_color(rate: f32) -> Rgb<u8> {
    let mix = |a: f32, b: f32| (a + (b - a) * rate).round() as u8;
    Rgb([mix(190.0, 50.0), mix(60.0, 160.0), mix(60.0, 80.0)])
}

/// One dehazer's panel: visibility down, start range across, each cell's arrivals of its runs
/// and mean detected fraction; a collision is marked.
fn panel(title: &str, cells: &[&Cell], visibilities: &[f32], ranges: &[f32]) -> RgbImage {
    const CW: u32 = 110;
    const CH: u32 = 64;
    const LEFT: u32 = 70;
    const TOP: u32 = 62;
    let w = LEFT + CW * ranges.len() as u32 + 10;
    let h = TOP + CH * visibilities.len() as u32 + 10;
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let black = Rgb([0, 0, 0]);
    draw_text(&mut img, 8, 6, title, 2, black);
    draw_text(&mut img, LEFT as i64, 30, "start range (m)", 1, black);
    draw_text(&mut img, 4, TOP as i64 - 14, "vis (m)", 1, black);
    for (j, r) in ranges.iter().enumerate() {
        let x = (LEFT + CW * j as u32 + CW / 2 - 12) as i64;
        draw_text(&mut img, x, 44, &format!("{r}"), 1, black);
    }
    for (i, v) in visibilities.iter().enumerate() {
        let y0 = TOP + CH * i as u32;
        draw_text(
            &mut img,
            8,
            (y0 + CH / 2 - 4) as i64,
            &format!("{v}"),
            1,
            black,
        );
        for (j, r) in ranges.iter().enumerate() {
            let x0 = LEFT + CW * j as u32;
            let Some(cell) = cells
                .iter()
                .find(|c| c.visibility_m == *v && c.start_range_m == *r)
            else {
                continue;
            };
            let color = rate_color(cell.arrived as f32 / cell.runs.max(1) as f32);
            for y in y0 + 1..y0 + CH - 1 {
                for x in x0 + 1..x0 + CW - 1 {
                    img.put_pixel(x, y, color);
                }
            }
            let white = Rgb([255, 255, 255]);
            let (x, y) = (x0 as i64 + 8, y0 as i64 + 8);
            draw_text(
                &mut img,
                x,
                y,
                &format!("{}/{}", cell.arrived, cell.runs),
                2,
                white,
            );
            let detected = format!("det {:.2}", cell.mean_detected_fraction);
            draw_text(&mut img, x, y + 24, &detected, 1, white);
            if cell.collisions > 0 {
                let hit = format!("{} coll.", cell.collisions);
                draw_text(&mut img, x, y + 38, &hit, 1, black);
            }
        }
    }
    img
}

fn table(cells: &[Cell]) -> String {
    let mut md = String::from(
        "| weather | visibility (m) | start range (m) | dehazer | arrived | collisions | mean detected fraction | mean time to arrive (s) |\n|---|---|---|---|---|---|---|---|\n",
    );
    for c in cells {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {}/{} | {} | {:.2} | {} |\n",
            c.weather,
            c.visibility_m,
            c.start_range_m,
            c.dehaze,
            c.arrived,
            c.runs,
            c.collisions,
            c.mean_detected_fraction,
            c.mean_time_to_arrive_s
                .map_or("-".to_string(), |t| format!("{t:.1}"))
        ));
    }
    md
}

fn sweep(args: &Args) -> Result<()> {
    let (weathers, methods) = (&args.weather, &args.dehazers);
    let positive = |v: &f32| *v > 0.0 && v.is_finite();
    if args
        .visibilities
        .iter()
        .chain(&args.ranges)
        .any(|v| !positive(v))
        || !positive(&args.max_time)
    {
        return Err(Error::InvalidInput(
            "--visibilities, --ranges and --max-time must be positive".into(),
        ));
    }
    if [args.visibilities.len(), args.ranges.len(), args.seeds.len()].contains(&0) {
        return Err(Error::InvalidInput(
            "the grid needs at least one visibility, range and seed".into(),
        ));
    }
    support::ensure_yolov5s("servo_sweep", &args.detector)?;
    let runs_dir = args.out.join("runs");
    std::fs::create_dir_all(&runs_dir).map_err(|e| Error::Io {
        path: runs_dir.clone(),
        source: e,
    })?;
    let device = args.device.device()?;
    let detector = Detector::load(&args.detector, &device)?;
    let servo = support::servo_for(&PinholeCamera::default(), &detector)?;
    let mut pipeline = Pipeline::new(Dehazer::None, detector, servo);
    let total = weathers.len()
        * methods.len()
        * args.visibilities.len()
        * args.ranges.len()
        * args.seeds.len();
    let bar = support::files_bar(total);
    let mut reports = Vec::with_capacity(total);
    for &weather in weathers {
        for &method in methods {
            let weights = match weather {
                Weather::Sand => &args.sand_weights,
                _ => &args.fog_weights,
            };
            pipeline.dehazer = Dehazer::load(method, Some(weights), &device)?;
            for &vis in &args.visibilities {
                for &range in &args.ranges {
                    for &seed in &args.seeds {
                        let path =
                            run_file(&args.out, weather.name(), vis, range, method.name(), seed);
                        bar.set_message(format!(
                            "{} {vis} m, from {range} m, {}, seed {seed}",
                            weather.name(),
                            method.name()
                        ));
                        let report = match read_report(&path) {
                            Some(done) => done,
                            None => {
                                let mut config = ScenarioConfig::random(weather, vis, seed);
                                config.max_time_s = args.max_time;
                                config.start_range_m = range;
                                pipeline.servo =
                                    support::servo_for(&config.camera, &pipeline.detector)?;
                                let outcome = run(&config, &mut pipeline, |_| Ok(()))?;
                                let report = Report::new(&outcome, &config, method);
                                let text = serde_json::to_string_pretty(&report)
                                    .expect("plain data serialises");
                                write_atomic(&path, text.as_bytes())?;
                                bar.println(report.line());
                                report
                            }
                        };
                        reports.push(report);
                        bar.inc(1);
                    }
                }
            }
        }
    }
    bar.finish_and_clear();
    // Cells in grid order: the seeds of one cell are consecutive.
    let cells: Vec<Cell> = reports
        .chunks(args.seeds.len())
        .map(|runs| Cell::new(&runs.iter().collect::<Vec<_>>()))
        .collect();
    let md = table(&cells);
    print!("{md}");
    write_atomic(&args.out.join("table.md"), md.as_bytes())?;
    let json = serde_json::json!({ "cells": cells, "runs": reports });
    let text = serde_json::to_string_pretty(&json).expect("plain data serialises");
    write_atomic(&args.out.join("sweep.json"), text.as_bytes())?;
    for weather in weathers {
        let panels: Vec<RgbImage> = methods
            .iter()
            .map(|m| {
                let mine: Vec<&Cell> = cells
                    .iter()
                    .filter(|c| c.weather == weather.name() && c.dehaze == m.name())
                    .collect();
                let title = format!("{}: {}", weather.name(), m.name());
                panel(&title, &mine, &args.visibilities, &args.ranges)
            })
            .collect();
        let path = args.out.join(format!("sweep-{}.png", weather.name()));
        write_png(&path, &hstack(&panels.iter().collect::<Vec<_>>()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    // The models run frame after frame: one malloc arena, the heap on huge pages, as `bench`.
    usv_vision::cpu::malloc_for_the_pool();
    support::exit_with("servo_sweep", sweep(&Args::parse()))
}
