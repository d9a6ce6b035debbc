//! Aligned training pairs from a dataset's own clear frames: haze fitted to the condition's real
//! hazy frames (`usv_vision::haze::fit`), laid over each clear frame with the flat sea's depth
//! and the vessel (found by YOLOv5 on the clear frame) at the range of its waterline.
//!
//! ```text
//! cargo run --release --example haze_pairs -- --data ../shared/data/usv_dataset_train/Foggy \
//!     --weather fog --out data/fog-pairs [--exclude 251-275] [--per-frame 2] [--spread 0.3]
//!     [--airlight-jitter 0.15]
//!     [--fy F] [--camera-height 0.96] [--crop WxH] [--detector weights/yolov5s.safetensors]
//!     [--seed 0]
//! ```
//!
//! With `--crop WxH` each pair is a window of that size at the frame's own scale, placed at
//! random so that it holds the whole vessel: every sample then shows the detector's target.
//!
//! Writes `OUT/Clear/K_indoor_GT.jpg` and `OUT/Hazed/K_indoor_hazy.jpg` (the layout
//! `train_dehazer --data` reads), `OUT/fit.json` (the fitted haze and, per pair, its source
//! frame, horizon, vessel box, visibility and the transmission at the vessel) and
//! `OUT/samples.png` (real hazy | synthetic hazy | clear, three frames). A clear frame in which
//! YOLOv5 finds no boat is left out: its vessel would be hazed as if it were sky.

use std::path::{Path, PathBuf};

use clap::Parser;
use image::RgbImage;
use image::codecs::jpeg::JpegEncoder;
use usv_vision::annotate::{hstack, vstack};
use usv_vision::device::Backend;
use usv_vision::fsutil::{write_atomic, write_png};
use usv_vision::haze::fit::{FittedHaze, SeaCamera, fit, horizon_row, vessel_depth};
use usv_vision::haze::{Depth, HazeConfig, Weather, synthesize};
use usv_vision::train::Rng;
use usv_vision::train::data::{PairedDataset, parse_range};
use usv_vision::yolo::Detector;
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Aligned hazy pairs from a dataset's clear frames, with haze fitted to its real hazy frames"
)]
struct Args {
    /// Dataset folder with Clear/ and Hazed/ (USV_Dataset layout).
    #[arg(long)]
    data: PathBuf,
    /// The dataset's condition.
    #[arg(long, value_enum)]
    weather: Weather,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Leave these frame numbers out (the validation block), e.g. 251-275.
    #[arg(long)]
    exclude: Option<String>,
    /// Synthetic hazy frames per clear frame, each at its own visibility.
    #[arg(long, default_value_t = 2)]
    per_frame: usize,
    /// Visibilities drawn log-uniformly within this factor of exp(+-spread) of the fitted one.
    #[arg(long, default_value_t = 0.3)]
    spread: f32,
    /// Each channel of the fitted airlight is scaled by its own draw within exp(+-jitter): the
    /// real haze's colour drifts within a run, and a generator that has seen one colour only
    /// repaints every other one.
    #[arg(long, default_value_t = 0.15)]
    airlight_jitter: f32,
    /// Focal length in pixels [default: the MBZIRC camera's 554.3 at 640 px, scaled to the frame].
    #[arg(long)]
    fy: Option<f32>,
    /// Camera height above the water, metres.
    #[arg(long, default_value_t = 0.96)]
    camera_height: f32,
    /// Write windows of WxH holding the vessel instead of whole frames.
    #[arg(long)]
    crop: Option<String>,
    /// YOLOv5 weights [fetched and converted on first use where this default is missing].
    #[arg(long, default_value = support::YOLOV5S)]
    detector: PathBuf,
    /// Seed of the visibilities and the haze texture.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
}

/// One written pair and how it was made.
#[derive(serde::Serialize)]
struct Made {
    index: usize,
    source_frame: u32,
    horizon_row: f32,
    /// The window's top-left corner in the frame (0, 0 without `--crop`).
    window: [u32; 2],
    /// In the frame's pixels.
    vessel_box: [f32; 4],
    vessel_confidence: f32,
    visibility_m: f32,
    /// The airlight `[top, bottom]` this pair was hazed with (the fitted one, jittered).
    airlight: [[f32; 3]; 2],
    vessel_transmission: f32,
}

fn write_jpeg(path: &Path, img: &RgbImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_with_encoder(JpegEncoder::new_with_quality(&mut bytes, 95))
        .map_err(|e| Error::BadImage {
            path: path.to_path_buf(),
            reason: format!("JPEG encoding failed: {e}"),
        })?;
    write_atomic(path, &bytes)
}

/// A window of `size` in a `frame`-sized image that holds `bbox` whole where it fits (else
/// centred on it), placed at random.
fn window((fw, fh): (u32, u32), (w, h): (u32, u32), bbox: [f32; 4], rng: &mut Rng) -> [u32; 2] {
    let mut axis = |lo: f32, hi: f32, size: u32, frame: u32| -> u32 {
        let max_start = frame.saturating_sub(size) as f32;
        let (a, b) = ((hi - size as f32).max(0.0), lo.min(max_start));
        let start = if a <= b {
            rng.uniform(a as f64, b as f64) as f32
        } else {
            ((lo + hi - size as f32) / 2.0).clamp(0.0, max_start)
        };
        start.round() as u32
    };
    [axis(bbox[0], bbox[2], w, fw), axis(bbox[1], bbox[3], h, fh)]
}

fn make(args: &Args) -> Result<()> {
    let weather = args.weather;
    if args.per_frame == 0 || !(args.spread >= 0.0 && args.spread.is_finite()) {
        return Err(Error::InvalidInput(
            "--per-frame must be at least 1 and --spread finite and not negative".into(),
        ));
    }
    let crop = args
        .crop
        .as_deref()
        .map(|s| support::parse_size("--crop", s))
        .transpose()?;
    support::ensure_yolov5s("haze_pairs", &args.detector)?;
    let exclude = args.exclude.as_deref().map(parse_range).transpose()?;
    let data = PairedDataset::open(&args.data, exclude.as_ref(), None)?;
    // Taken apart, not copied: the fit wants the runs as slices, and frames are large.
    let indices: Vec<u32> = data.pairs.iter().map(|p| p.index).collect();
    let (clear, hazy): (Vec<RgbImage>, Vec<RgbImage>) =
        data.pairs.into_iter().map(|p| (p.clear, p.hazy)).unzip();
    let (w, h) = clear[0].dimensions();
    if let Some((cw, ch)) = crop
        && (cw > w || ch > h || cw == 0 || ch == 0)
    {
        return Err(Error::InvalidInput(format!(
            "--crop {cw}x{ch} does not fit in the {w}x{h} frames"
        )));
    }
    let mut horizons = clear.iter().map(horizon_row).collect::<Result<Vec<_>>>()?;
    let per_frame_horizon = horizons.clone();
    horizons.sort_by(f32::total_cmp);
    let camera = SeaCamera {
        horizon_row: horizons[horizons.len() / 2],
        fy: args.fy.unwrap_or(554.3 * w as f32 / 640.0),
        height_m: args.camera_height,
    };
    let fitted: FittedHaze = fit(weather, &clear, &hazy, camera)?;
    eprintln!(
        "haze_pairs: {} fitted on {} frames: visibility {:.0} m, airlight top {:?} bottom {:?} \
         ({} sea rows; horizon row {:.0})",
        weather.name(),
        clear.len(),
        fitted.visibility_m,
        fitted.airlight[0],
        fitted.airlight[1],
        fitted.rows_fitted,
        camera.horizon_row
    );
    let device = args.device.device()?;
    let detector = Detector::load(&args.detector, &device)?;
    let boat = detector.class_id("boat");
    for sub in ["Clear", "Hazed"] {
        let dir = args.out.join(sub);
        std::fs::create_dir_all(&dir).map_err(|e| Error::Io {
            path: dir.clone(),
            source: e,
        })?;
    }
    let mut rng = Rng::new(args.seed);
    let bar = support::files_bar(clear.len());
    let (mut made, mut skipped) = (Vec::new(), Vec::new());
    let mut samples: Vec<RgbImage> = Vec::new();
    for (i, frame) in clear.iter().enumerate() {
        bar.inc(1);
        let best = detector
            .detect(frame)?
            .into_iter()
            .filter(|d| Some(d.class_id) == boat)
            .max_by(|a, b| a.confidence.total_cmp(&b.confidence));
        let Some(vessel) = best else {
            skipped.push(indices[i]);
            continue;
        };
        // This frame's own horizon (the sea may pitch between frames).
        let frame_camera = SeaCamera {
            horizon_row: per_frame_horizon[i],
            ..camera
        };
        let depth = vessel_depth(&frame_camera, frame, Some(vessel.bbox))?;
        let waterline = frame_camera.waterline_distance(vessel.bbox[3]);
        let depth = Depth::Map(depth);
        for _ in 0..args.per_frame {
            let visibility =
                fitted.visibility_m * (rng.uniform(-1.0, 1.0) as f32 * args.spread).exp();
            let scale: [f32; 3] = std::array::from_fn(|_| {
                (rng.uniform(-1.0, 1.0) as f32 * args.airlight_jitter).exp()
            });
            let airlight = fitted
                .airlight
                .map(|colour| std::array::from_fn(|c| (colour[c] * scale[c]).min(1.0)));
            let cfg = HazeConfig {
                airlight: Some(airlight),
                ..fitted.config(visibility, rng.next_u64())
            };
            let hazed = synthesize(frame, &depth, &cfg)?;
            let index = made.len() + 1;
            let (at, clear_out, hazy_out) = match crop {
                Some(size) => {
                    let [x, y] = window((w, h), size, vessel.bbox, &mut rng);
                    let cut = |img: &RgbImage| {
                        image::imageops::crop_imm(img, x, y, size.0, size.1).to_image()
                    };
                    ([x, y], cut(frame), cut(&hazed.image))
                }
                None => ([0, 0], frame.clone(), hazed.image.clone()),
            };
            write_jpeg(
                &args.out.join(format!("Clear/{index}_indoor_GT.jpg")),
                &clear_out,
            )?;
            write_jpeg(
                &args.out.join(format!("Hazed/{index}_indoor_hazy.jpg")),
                &hazy_out,
            )?;
            if samples.len() < 3 && made.len() % args.per_frame == 0 && i % 20 == 0 {
                samples.push(hstack(&[&hazy[i], &hazed.image, frame]));
            }
            made.push(Made {
                index,
                source_frame: indices[i],
                horizon_row: frame_camera.horizon_row,
                window: at,
                vessel_box: vessel.bbox,
                vessel_confidence: vessel.confidence,
                visibility_m: visibility,
                airlight,
                vessel_transmission: (-usv_vision::haze::KOSCHMIEDER / visibility * waterline)
                    .exp(),
            });
        }
    }
    bar.finish_and_clear();
    let report = serde_json::json!({
        "fitted": fitted,
        "frames_without_a_boat": skipped,
        "pairs": made,
    });
    let text = serde_json::to_string_pretty(&report).expect("plain data serialises");
    write_atomic(&args.out.join("fit.json"), text.as_bytes())?;
    if !samples.is_empty() {
        let strip = vstack(&samples.iter().collect::<Vec<_>>());
        let small = image::imageops::resize(
            &strip,
            strip.width() / 3,
            strip.height() / 3,
            image::imageops::FilterType::Triangle,
        );
        write_png(&args.out.join("samples.png"), &small)?;
    }
    println!(
        "wrote {} pairs from {} frames to {} ({} frames without a boat left out)",
        made.len(),
        clear.len() - skipped.len(),
        args.out.display(),
        skipped.len()
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    support::exit_with("haze_pairs", make(&Args::parse()))
}
