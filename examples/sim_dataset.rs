//! Aligned clear / hazy training pairs from the simulator: the same rendered scene with and
//! without fog or dust, at random ranges, aspects, bearings and visibilities, written in the
//! USV_Dataset layout (`DIR/Clear/N_indoor_GT.jpg`, `DIR/Hazed/N_indoor_hazy.jpg`) that
//! `train_dehazer` and `evaluate` read. Unlike the paper's dataset, every pair is
//! pixel-aligned, so a generator cannot lower its loss by erasing the vessel. `DIR/boxes.csv`
//! records the vessel's box in each frame that shows it (`n,x1,y1,x2,y2`, pixels), for
//! `train_dehazer --vessel-weight`.
//!
//! ```text
//! cargo run --release --example sim_dataset -- --out DIR [--pairs 400] [--weather fog|sand]
//!     [--visibility 50-400] [--range 30-220] [--size 256x192] [--png] [--seed 0]
//! ```

use std::path::{Path, PathBuf};

use std::f64::consts::PI;

use clap::Parser;
use image::RgbImage;
use usv_vision::fsutil::{write_atomic, write_png};
use usv_vision::haze::{HazeConfig, Weather};
use usv_vision::rng::Rng;
use usv_vision::sim::{CameraPose, Dhow, DhowConfig, PinholeCamera, Pose, Renderer};
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Render aligned clear / hazy pairs of the simulator's scene"
)]
struct Args {
    /// Output directory (Clear/ and Hazed/ are created in it).
    #[arg(long)]
    out: PathBuf,
    /// How many pairs.
    #[arg(long, default_value_t = 400)]
    pairs: usize,
    /// The haze.
    #[arg(long, value_enum, default_value_t = Weather::Fog)]
    weather: Weather,
    /// Visibility range LO-HI in metres, drawn log-uniformly.
    #[arg(long, default_value = "50-400")]
    visibility: String,
    /// Distance to the vessel LO-HI in metres, drawn uniformly: narrow it to the band where
    /// detection starts to fail.
    #[arg(long, default_value = "30-220")]
    range: String,
    /// Frame size WxH, at the VGA camera's focal length (a window of its view).
    #[arg(long, default_value = "256x192")]
    size: String,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write lossless PNGs instead of JPEGs (quality 95): a vessel a few levels above the haze
    /// is of the size of JPEG's quantisation.
    #[arg(long)]
    png: bool,
}

fn parse_pair<T: std::str::FromStr>(s: &str, sep: char, what: &str) -> Result<(T, T)> {
    s.split_once(sep)
        .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)))
        .ok_or_else(|| Error::InvalidInput(format!("{what} `{s}` is not A{sep}B")))
}

/// A band `LO-HI` of positive metres.
fn parse_band(s: &str, what: &str) -> Result<(f64, f64)> {
    let (lo, hi): (f64, f64) = parse_pair(s, '-', what)?;
    if !(lo > 0.0 && hi >= lo && hi.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "{what} {lo}-{hi} must be 0 < LO <= HI"
        )));
    }
    Ok((lo, hi))
}

fn write_jpeg(path: &Path, img: &RgbImage) -> Result<()> {
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95)
        .encode_image(img)
        .map_err(|e| Error::InvalidInput(format!("{}: {e}", path.display())))?;
    write_atomic(path, &bytes)
}

/// Writes `STEM.png` or `STEM.jpg`.
fn write_frame(stem: &Path, img: &RgbImage, png: bool) -> Result<()> {
    if png {
        write_png(&stem.with_extension("png"), img)
    } else {
        write_jpeg(&stem.with_extension("jpg"), img)
    }
}

fn generate(args: &Args) -> Result<()> {
    let weather = args.weather;
    let (lo, hi) = parse_band(&args.visibility, "--visibility")?;
    let (near, far) = parse_band(&args.range, "--range")?;
    let (w, h): (u32, u32) = parse_pair(&args.size, 'x', "--size")?;
    let vga = PinholeCamera::default();
    let camera = PinholeCamera {
        width: w,
        height: h,
        hfov_rad: 2.0 * (w as f32 / 2.0 / vga.focal_px()).atan(),
        ..vga
    };
    let renderer = Renderer::new(camera.clone())?;
    let dhow = Dhow::new(DhowConfig::default())?;
    for sub in ["Clear", "Hazed"] {
        let d = args.out.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| Error::Io { path: d, source: e })?;
    }
    let mut rng = Rng::new(args.seed);
    let bar = support::files_bar(args.pairs);
    let mut boxes = String::from("n,x1,y1,x2,y2\n");
    for n in 1..=args.pairs {
        // The vessel anywhere in view, in the range band, at any aspect; the sky's clouds and
        // the camera's yaw vary with it.
        let range = rng.uniform(near, far) as f32;
        let half_fov = camera.hfov_rad / 2.0;
        let bearing = rng.uniform(-0.8, 0.8) as f32 * half_fov;
        let yaw = rng.uniform(-PI, PI) as f32;
        let target = Pose {
            x: range * (yaw + bearing).cos(),
            y: range * (yaw + bearing).sin(),
            yaw: rng.uniform(-PI, PI) as f32,
        };
        let pose = CameraPose {
            pose: Pose {
                x: 0.0,
                y: 0.0,
                yaw,
            },
            pitch: rng.uniform(-0.01, 0.01) as f32,
            roll: rng.uniform(-0.01, 0.01) as f32,
        };
        let visibility = (lo.ln() + (hi.ln() - lo.ln()) * rng.unit()).exp() as f32;
        let haze = HazeConfig {
            seed: rng.next_u64(),
            ..HazeConfig::new(weather, visibility)
        };
        let noise = rng.next_u64();
        let frame = renderer.render(&pose, &target, &dhow, Some(&haze), noise)?;
        write_frame(
            &args.out.join(format!("Clear/{n}_indoor_GT")),
            &frame.clear,
            args.png,
        )?;
        write_frame(
            &args.out.join(format!("Hazed/{n}_indoor_hazy")),
            &frame.image,
            args.png,
        )?;
        if let Some([x1, y1, x2, y2]) = frame.truth {
            boxes += &format!("{n},{x1:.1},{y1:.1},{x2:.1},{y2:.1}\n");
        }
        bar.inc(1);
    }
    write_atomic(&args.out.join("boxes.csv"), boxes.as_bytes())?;
    bar.finish_and_clear();
    println!("{} pairs in {}", args.pairs, args.out.display());
    Ok(())
}

fn main() -> std::process::ExitCode {
    support::exit_with("sim_dataset", generate(&Args::parse()))
}
