//! Add synthetic fog or sandstorm to clear frames, as a camera over a flat sea sees it.
//!
//! ```text
//! cargo run --release --example synth_haze -- --weather fog|sand --visibility M \
//!     [--camera-height 0.96] [--pitch-deg 0] [--fy 554.3] [--seed S] --output DIR IMAGE...
//! ```
//! `fy` is the focal length in pixels at the frame's own width (554.3 for the MBZIRC VGA camera
//! at 640 px; it is scaled with the frame width).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use usv_vision::Result;
use usv_vision::fsutil::write_png;
use usv_vision::haze::{Depth, HazeConfig, Weather, synthesize};
use usv_vision::imageio::load_rgb;

mod support;

#[derive(Parser, Debug)]
#[command(version, about = "Synthesise fog or sandstorm haze over a flat sea")]
struct Args {
    /// The haze.
    #[arg(long, value_enum, default_value_t = Weather::Fog)]
    weather: Weather,
    /// Meteorological visibility in metres.
    #[arg(long)]
    visibility: f32,
    /// Camera height above the water in metres.
    #[arg(long, default_value_t = 0.96)]
    camera_height: f32,
    /// Downward tilt of the camera in degrees (negative: looking up).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pitch_deg: f32,
    /// Focal length in pixels for a 640 px wide frame.
    #[arg(long, default_value_t = 554.3)]
    fy: f32,
    /// Texture seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory: DIR/<stem>.png per frame.
    #[arg(long)]
    output: PathBuf,
    /// Clear frames.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

fn run(args: &Args) -> Result<()> {
    let weather = args.weather;
    let outputs = support::output_paths(&args.output, &args.images, ".png")?;
    for (path, dest) in args.images.iter().zip(outputs) {
        let clear = load_rgb(path)?;
        let depth = Depth::FlatSea {
            height_m: args.camera_height,
            pitch_rad: args.pitch_deg.to_radians(),
            fy: args.fy * clear.width() as f32 / 640.0,
            cy: None,
        };
        let cfg = HazeConfig {
            seed: args.seed,
            ..HazeConfig::new(weather, args.visibility)
        };
        write_png(&dest, &synthesize(&clear, &depth, &cfg)?.image)?;
        println!("{} -> {}", path.display(), dest.display());
    }
    Ok(())
}

fn main() -> ExitCode {
    support::exit_with("synth_haze", run(&Args::parse()))
}
