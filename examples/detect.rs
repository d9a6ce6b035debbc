//! YOLOv5 detection on image files, as ultralytics' detect.py.
//!
//! ```text
//! cargo run --release --example detect -- --weights weights/yolov5s.safetensors \
//!     [--img-size 640] [--conf 0.25] [--iou 0.45] [--device cpu] [--json OUT.json] \
//!     [--annotate DIR] [--precision f32|bf16] IMAGE...
//! ```

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;
use serde::Serialize;
use usv_vision::annotate::draw_detections;
use usv_vision::device::Backend;
use usv_vision::fsutil::{write_atomic, write_png};
use usv_vision::imageio::load_rgb;
use usv_vision::precision::Precision;
use usv_vision::yolo::{Detection, Detector, Letterbox};
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Detect objects with YOLOv5 (exact to ultralytics detect.py)"
)]
struct Args {
    /// Converted checkpoint; weights/yolov5s.safetensors is fetched and converted on first use
    /// where it is missing (tools/fetch_yolov5s.sh).
    #[arg(long)]
    weights: PathBuf,
    /// Inference size: the longer side is scaled to this, padded to a multiple of 32.
    #[arg(long, default_value_t = 640)]
    img_size: u32,
    /// Confidence threshold (objectness x class).
    #[arg(long, default_value_t = 0.25)]
    conf: f32,
    /// NMS IoU threshold.
    #[arg(long, default_value_t = 0.45)]
    iou: f32,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
    /// Write all detections to this JSON file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write DIR/<stem>.png with labelled boxes for each image.
    #[arg(long)]
    annotate: Option<PathBuf>,
    /// Float type: f32, or bf16 on the CPU core (the convolutions multiply in bf16, as
    /// PyTorch's CPU autocast; f16 on wgpu).
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    precision: Precision,
    /// Images to run on.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

#[derive(Serialize)]
struct ImageResult<'a> {
    image: &'a str,
    width: u32,
    height: u32,
    detections: Vec<Detection>,
}

fn run(args: &Args) -> Result<()> {
    if args.img_size == 0 || !args.img_size.is_multiple_of(32) {
        return Err(Error::InvalidInput(format!(
            "--img-size {} must be a positive multiple of 32",
            args.img_size
        )));
    }
    if !(0.0..=1.0).contains(&args.conf) || !(0.0..=1.0).contains(&args.iou) {
        return Err(Error::InvalidInput(
            "--conf and --iou must lie in [0, 1]".into(),
        ));
    }
    support::ensure_yolov5s("detect", &args.weights)?;
    let device = args.device.device()?;
    let mut detector = Detector::load(&args.weights, &device)?.with_precision(args.precision)?;
    detector.config.letterbox = Letterbox::auto(args.img_size);
    detector.config.nms.conf_threshold = args.conf;
    detector.config.nms.iou_threshold = args.iou;

    let bar = support::files_bar(args.images.len());
    let annotations = match &args.annotate {
        Some(dir) => support::output_paths(dir, &args.images, ".png")?
            .into_iter()
            .map(Some)
            .collect(),
        None => vec![None; args.images.len()],
    };
    let mut results = Vec::with_capacity(args.images.len());
    for (path, annotation) in args.images.iter().zip(annotations) {
        bar.set_message(path.display().to_string());
        let image = load_rgb(path)?;
        let detections = detector.detect(&image)?;
        bar.suspend(|| {
            println!(
                "{}: {}x{}, {} detections",
                path.display(),
                image.width(),
                image.height(),
                detections.len()
            );
            for d in &detections {
                let [x1, y1, x2, y2] = d.bbox;
                println!(
                    "  {:<14} {:.3}  [{x1:.1}, {y1:.1}, {x2:.1}, {y2:.1}]",
                    d.class_name, d.confidence
                );
            }
        });
        if let Some(dest) = annotation {
            let mut out = image.clone();
            draw_detections(&mut out, &detections);
            write_png(&dest, &out)?;
        }
        results.push((path, image.width(), image.height(), detections));
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(json) = &args.json {
        let entries: Vec<ImageResult> = results
            .iter()
            .map(|(p, w, h, d)| ImageResult {
                image: path_str(p),
                width: *w,
                height: *h,
                detections: d.clone(),
            })
            .collect();
        let text = serde_json::to_string_pretty(&entries).expect("serialisable");
        write_atomic(json, text.as_bytes())?;
    }
    Ok(())
}

fn path_str(p: &Path) -> &str {
    p.to_str().unwrap_or("<non-UTF-8 path>")
}

fn main() -> ExitCode {
    let args = Args::parse();
    support::exit_with("detect", run(&args))
}
