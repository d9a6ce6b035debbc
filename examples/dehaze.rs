//! Dehaze frames with the paper's GAN, the Dark Channel Prior or a local-contrast stretch.
//!
//! ```text
//! cargo run --release --example dehaze -- --method gan|dcp|contrast|none [--weights W.safetensors] \
//!     [--device cpu] [--resize-mode margin|reference|pad] [--flatten-seam LINES] [--side-by-side] \
//!     [--precision f32|bf16] \
//!     --output DIR IMAGE...
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use usv_vision::annotate::hstack;
use usv_vision::dehaze::{DehazeMethod, Dehazer, ResizeMode};
use usv_vision::device::Backend;
use usv_vision::fsutil::write_png;
use usv_vision::imageio::load_rgb;
use usv_vision::metrics::flatten_seam;
use usv_vision::precision::Precision;
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(version, about = "Remove fog and sand haze from frames")]
struct Args {
    /// Dehazer: the paper's GAN (needs --weights), the Dark Channel Prior, a local-contrast
    /// stretch, or none (the frames written unchanged).
    #[arg(long, value_enum)]
    method: DehazeMethod,
    /// Generator weights (safetensors, PyTorch names) for --method gan.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Backend of the GAN (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
    /// How the GAN meets frame sizes and its own borders (reference: the PyTorch demo's
    /// resize).
    #[arg(long, value_enum, default_value_t = ResizeMode::Margin)]
    resize_mode: ResizeMode,
    /// Take the band along the edges out of each output's LINES outermost lines a side
    /// (`metrics::flatten_seam`): for training targets made by a generator that leaves one.
    #[arg(long, value_name = "LINES")]
    flatten_seam: Option<usize>,
    /// Also write DIR/<stem>.compare.png (input | output).
    #[arg(long)]
    side_by_side: bool,
    /// Float type: f32, or bf16 on the CPU core (the convolutions multiply in bf16, as
    /// PyTorch's CPU autocast; f16 on wgpu).
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    precision: Precision,
    /// Output directory: DIR/<stem>.png per image.
    #[arg(long)]
    output: PathBuf,
    /// Frames to dehaze.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

fn run(args: &Args) -> Result<()> {
    let method = args.method;
    if method == DehazeMethod::Gan && args.weights.is_none() {
        return Err(Error::InvalidInput(
            "--method gan needs --weights GENERATOR.safetensors".into(),
        ));
    }
    let device = match method {
        DehazeMethod::Gan => args.device.device()?,
        _ => burn::tensor::Device::flex(),
    };
    let mut dehazer =
        Dehazer::load(method, args.weights.as_deref(), &device)?.with_precision(args.precision)?;
    dehazer.set_resize_mode(args.resize_mode);
    let bar = support::files_bar(args.images.len());
    let outputs = support::output_paths(&args.output, &args.images, ".png")?;
    let compares = support::output_paths(&args.output, &args.images, ".compare.png")?;
    for ((path, dest), compare_dest) in args.images.iter().zip(outputs).zip(compares) {
        bar.set_message(path.display().to_string());
        let frame = load_rgb(path)?;
        // Everything is computed before anything is written: a failed frame leaves no file.
        let out = dehazer
            .apply(&frame)
            .map(|o| o.unwrap_or_else(|| frame.clone()))
            .and_then(|o| match args.flatten_seam {
                Some(lines) => flatten_seam(&o, &frame, lines),
                None => Ok(o),
            })
            .map_err(|e| match e {
                Error::InvalidInput(reason) => Error::BadImage {
                    path: path.clone(),
                    reason,
                },
                other => other,
            })?;
        write_png(&dest, &out)?;
        if args.side_by_side {
            write_png(&compare_dest, &hstack(&[&frame, &out]))?;
        }
        bar.suspend(|| println!("{} -> {}", path.display(), dest.display()));
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    support::exit_with("dehaze", run(&args))
}
