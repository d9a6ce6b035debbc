//! Score a dehazing method on clear / hazy pairs, as the paper's Table II, and whether YOLOv5
//! finds the vessel before and after.
//!
//! ```text
//! cargo run --release --example evaluate -- --data DIR --method none|dcp|gan|contrast [--weights W] \
//!     [--detector weights/yolov5s.safetensors] [--device cpu] [--json OUT.json] [--samples OUT.png]
//!     [--resize-mode margin|reference|pad] [--edge-shift] [--precision f32|bf16]
//! ```
//! Each output is also scored for a band along its edges (`metrics::border_seam`), and with
//! `--edge-shift` for how much it depends on where the frame ends (`metrics::edge_shift`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use image::RgbImage;
use serde::Serialize;
use usv_vision::annotate::{draw_detections, draw_text};
use usv_vision::dehaze::{DehazeMethod, Dehazer, ResizeMode};
use usv_vision::device::Backend;
use usv_vision::fsutil::{write_atomic, write_png};
use usv_vision::metrics::{
    SEAM_SPAN, Side, SsimWindow, border_seam, cut_side, edge_shift, mse, psnr, ssim,
};
use usv_vision::precision::Precision;
use usv_vision::train::data::{PairedDataset, parse_range};
use usv_vision::yolo::{Detection, Detector};
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Evaluate a dehazer on clear / hazy pairs (PSNR, SSIM, MSE, detection)"
)]
struct Args {
    /// Directory with Clear/N_indoor_GT.jpg and Hazed/N_indoor_hazy.jpg (or .png).
    #[arg(long)]
    data: PathBuf,
    /// Dehazer to score: none scores the hazy frame itself; gan needs --weights.
    #[arg(long, value_enum)]
    method: DehazeMethod,
    /// Generator weights for --method gan.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// YOLOv5 weights: also report how often a `boat` (confidence >= 0.25) is found.
    #[arg(long)]
    detector: Option<PathBuf>,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
    /// Only these frame numbers, e.g. 251-275 (the held-out block).
    #[arg(long)]
    frames: Option<String>,
    /// Write the means as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write a strip of hazy frames at three distances, their outputs and detections.
    #[arg(long)]
    samples: Option<PathBuf>,
    /// How the GAN meets frame sizes and its own borders (reference: the PyTorch demo's
    /// resize).
    #[arg(long, value_enum, default_value_t = ResizeMode::Margin)]
    resize_mode: ResizeMode,
    /// Also measure how much each output depends on where the frame ends: each side cut by
    /// 64 px in turn and dehazed again (four more runs a frame; `metrics::edge_shift`).
    #[arg(long)]
    edge_shift: bool,
    /// Float type: f32, or bf16 on the CPU core (the convolutions multiply in bf16, as
    /// PyTorch's CPU autocast; f16 on wgpu).
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    precision: Precision,
}

#[derive(Serialize)]
struct Summary<'a> {
    n: usize,
    psnr: f64,
    ssim: f64,
    mse: f64,
    detect_clear: Option<f64>,
    detect_hazy: Option<f64>,
    detect_output: Option<f64>,
    /// The largest band along the output's edges, levels (`metrics::border_seam`).
    border_seam: f64,
    /// With --edge-shift: the largest shift of the output at a cut edge, levels
    /// (`metrics::edge_shift`, the worst side and frame).
    edge_shift: Option<f64>,
    /// The GAN's resize mode (`margin`, `reference` or `pad`; `-` for the other methods).
    resize_mode: &'a str,
    /// What the networks' convolutions multiplied in (`f32`, `bf16`).
    precision: &'a str,
    /// Per frame, for checking a subset later.
    frames: &'a [Row],
}

#[derive(Serialize)]
struct Row {
    index: u32,
    psnr: f64,
    ssim: f64,
    mse: f64,
    border_seam: f64,
    edge_shift: Option<f64>,
    found: Option<[bool; 3]>,
}

fn boats(detector: &Detector, frame: &RgbImage) -> Result<Vec<Detection>> {
    let boat = detector.class_id("boat");
    Ok(detector
        .detect(frame)?
        .into_iter()
        .filter(|d| Some(d.class_id) == boat && d.confidence >= 0.25)
        .collect())
}

fn thumb(img: &RgbImage, width: u32) -> RgbImage {
    let h = (img.height() as u64 * width as u64 / img.width() as u64) as u32;
    image::imageops::resize(img, width, h.max(1), image::imageops::FilterType::Triangle)
}

fn run(args: &Args) -> Result<()> {
    let device = args.device.device()?;
    let frames = args.frames.as_deref().map(parse_range).transpose()?;
    let data = PairedDataset::open(&args.data, None, frames.as_ref())?;
    let method = args.method;
    if method == DehazeMethod::Gan && args.weights.is_none() {
        return Err(Error::InvalidInput("--method gan needs --weights".into()));
    }
    let mut dehazer =
        Dehazer::load(method, args.weights.as_deref(), &device)?.with_precision(args.precision)?;
    dehazer.set_resize_mode(args.resize_mode);
    let detector = args
        .detector
        .as_ref()
        .map(|w| {
            support::ensure_yolov5s("evaluate", w)?;
            Detector::load(w, &device)?.with_precision(args.precision)
        })
        .transpose()?;
    // Three distances: the first, middle and last pair (the vessel approaches as N grows).
    let n = data.pairs.len();
    let sample_at = [0, n / 2, n - 1];
    let mut samples = Vec::new();
    let mut rows = Vec::new();
    let bar = support::files_bar(n);
    for (i, pair) in data.pairs.iter().enumerate() {
        bar.set_message(pair.hazy_path.display().to_string());
        let output = dehazer
            .apply(&pair.hazy)?
            .unwrap_or_else(|| pair.hazy.clone());
        let found = match &detector {
            Some(det) => {
                let out_boats = boats(det, &output)?;
                let f = [
                    !boats(det, &pair.clear)?.is_empty(),
                    !boats(det, &pair.hazy)?.is_empty(),
                    !out_boats.is_empty(),
                ];
                if args.samples.is_some() && sample_at.contains(&i) {
                    samples.push((pair.hazy.clone(), output.clone(), out_boats));
                }
                Some(f)
            }
            None => {
                if args.samples.is_some() && sample_at.contains(&i) {
                    samples.push((pair.hazy.clone(), output.clone(), Vec::new()));
                }
                None
            }
        };
        let shift = if args.edge_shift {
            let cut = SEAM_SPAN as u32;
            let mut worst = 0f64;
            for side in Side::ALL {
                let frame = cut_side(&pair.hazy, side, cut)?;
                let out = dehazer.apply(&frame)?.unwrap_or(frame);
                worst = worst.max(edge_shift(&out, &output, side, cut)?);
            }
            Some(worst)
        } else {
            None
        };
        rows.push(Row {
            index: pair.index,
            psnr: psnr(&output, &pair.clear)?,
            ssim: ssim(&output, &pair.clear, SsimWindow::Uniform7)?,
            mse: mse(&output, &pair.clear)?,
            border_seam: border_seam(&output, &pair.hazy)?,
            edge_shift: shift,
            found,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();

    let mean = |f: &dyn Fn(&Row) -> f64| rows.iter().map(f).sum::<f64>() / rows.len() as f64;
    let frac = |k: usize| {
        detector
            .as_ref()
            .map(|_| mean(&|r: &Row| r.found.map_or(0.0, |f| f[k] as u8 as f64)))
    };
    let summary = Summary {
        n: rows.len(),
        psnr: mean(&|r| r.psnr),
        ssim: mean(&|r| r.ssim),
        mse: mean(&|r| r.mse),
        detect_clear: frac(0),
        detect_hazy: frac(1),
        detect_output: frac(2),
        border_seam: rows.iter().map(|r| r.border_seam).fold(0.0, f64::max),
        edge_shift: rows
            .iter()
            .map(|r| r.edge_shift)
            .try_fold(0f64, |m, e| e.map(|e| m.max(e))),
        resize_mode: dehazer.resize_mode().map_or("-", ResizeMode::name),
        precision: args.precision.name(),
        frames: &rows,
    };
    let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.0}%", v * 100.0));
    println!(
        "frames {}-{} of {}",
        rows[0].index,
        rows[rows.len() - 1].index,
        args.data.display()
    );
    println!(
        "| method | n | PSNR (dB) | SSIM | MSE | boat found: clear | hazy | output | border seam (levels) | edge shift (levels) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {:?} | {} | {:.2} | {:.4} | {:.2} | {} | {} | {} | {:.1} | {} |",
        args.method,
        summary.n,
        summary.psnr,
        summary.ssim,
        summary.mse,
        pct(summary.detect_clear),
        pct(summary.detect_hazy),
        pct(summary.detect_output),
        summary.border_seam,
        summary
            .edge_shift
            .map_or("-".to_string(), |e| format!("{e:.1}"))
    );
    if let Some(json) = &args.json {
        write_atomic(
            json,
            serde_json::to_string_pretty(&summary)
                .expect("serialisable")
                .as_bytes(),
        )?;
    }
    if let Some(path) = &args.samples {
        let w = 380;
        let tiles: Vec<(RgbImage, RgbImage)> = samples
            .iter()
            .map(|(hazy, out, dets)| {
                let mut out = out.clone();
                draw_detections(&mut out, dets);
                (thumb(hazy, w), thumb(&out, w))
            })
            .collect();
        let th = tiles.iter().map(|t| t.0.height()).max().unwrap_or(1);
        let mut strip =
            RgbImage::from_pixel(w * tiles.len() as u32, 2 * th + 40, image::Rgb([255; 3]));
        for (k, (hazy, out)) in tiles.iter().enumerate() {
            image::imageops::replace(&mut strip, hazy, (k as u32 * w) as i64, 20);
            image::imageops::replace(&mut strip, out, (k as u32 * w) as i64, (th + 40) as i64);
        }
        let black = image::Rgb([0, 0, 0]);
        draw_text(&mut strip, 4, 4, "hazy (far -> near)", 1, black);
        draw_text(
            &mut strip,
            4,
            th as i64 + 24,
            &format!("{:?} output + YOLOv5 boats", args.method),
            1,
            black,
        );
        write_png(path, &strip)?;
    }
    Ok(())
}

fn main() -> ExitCode {
    // The models run frame after frame: one malloc arena, the heap on huge pages, as `bench`.
    usv_vision::cpu::malloc_for_the_pool();
    support::exit_with("evaluate", run(&Args::parse()))
}
