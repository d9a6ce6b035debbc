//! Dehaze frames with the paper's GAN or the Dark Channel Prior.
//!
//! ```text
//! cargo run --release --example dehaze -- --method gan|dcp [--weights W.safetensors] \
//!     [--device cpu] [--resize-mode reference|pad] [--side-by-side] --output DIR IMAGE...
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, ValueEnum};
use image::RgbImage;
use usv_vision::dehaze::{DarkChannelPrior, Dehaze, GanDehazer, ResizeMode};
use usv_vision::device::select_device;
use usv_vision::error::exit_with;
use usv_vision::fsutil::{output_paths, write_png};
use usv_vision::imageio::load_rgb;
use usv_vision::progress::files_bar;
use usv_vision::{Error, Result};

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Method {
    /// The paper's generator (needs --weights).
    Gan,
    /// Dark Channel Prior with guided-filter refinement (no weights).
    Dcp,
}

#[derive(Parser, Debug)]
#[command(about = "Remove fog and sand haze from frames")]
struct Args {
    /// Dehazing method.
    #[arg(long, value_enum)]
    method: Method,
    /// Generator weights (safetensors, PyTorch names) for --method gan.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Backend: cpu (= flex), flex, ndarray or wgpu.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// How the GAN handles sides that are not multiples of 32.
    #[arg(long, default_value = "reference")]
    resize_mode: String,
    /// Also write DIR/<stem>.compare.png (input | output).
    #[arg(long)]
    side_by_side: bool,
    /// Output directory: DIR/<stem>.png per image.
    #[arg(long)]
    output: PathBuf,
    /// Frames to dehaze.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

fn side_by_side(a: &RgbImage, b: &RgbImage) -> RgbImage {
    let mut out = RgbImage::new(a.width() + b.width(), a.height().max(b.height()));
    image::imageops::replace(&mut out, a, 0, 0);
    image::imageops::replace(&mut out, b, a.width() as i64, 0);
    out
}

fn run(args: &Args) -> Result<()> {
    let dehazer: Box<dyn Dehaze> = match args.method {
        Method::Dcp => Box::new(DarkChannelPrior::default()),
        Method::Gan => {
            let weights = args.weights.as_ref().ok_or_else(|| {
                Error::InvalidInput("--method gan needs --weights GENERATOR.safetensors".into())
            })?;
            let device = select_device(&args.device)?;
            let mut gan = GanDehazer::load(weights, &device)?;
            gan.mode = args.resize_mode.parse::<ResizeMode>()?;
            Box::new(gan)
        }
    };
    let bar = files_bar(args.images.len());
    let outputs = output_paths(&args.output, &args.images, ".png")?;
    let compares = output_paths(&args.output, &args.images, ".compare.png")?;
    for ((path, dest), compare_dest) in args.images.iter().zip(outputs).zip(compares) {
        bar.set_message(path.display().to_string());
        let frame = load_rgb(path)?;
        // Everything is computed before anything is written: a failed frame leaves no file.
        let out = dehazer.dehaze(&frame).map_err(|e| match e {
            Error::InvalidInput(reason) => Error::BadImage {
                path: path.clone(),
                reason,
            },
            other => other,
        })?;
        write_png(&dest, &out)?;
        if args.side_by_side {
            write_png(&compare_dest, &side_by_side(&frame, &out))?;
        }
        bar.suspend(|| println!("{} -> {}", path.display(), dest.display()));
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    exit_with("dehaze", run(&args))
}
