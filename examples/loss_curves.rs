//! Draws training runs' losses in one picture, one series per run: the generator's and the
//! discriminator's loss per step, from the `OUT.losses.csv` files `train_dehazer` writes (to
//! see whether two runs, or two builds, train alike).
//!
//! ```text
//! cargo run --release --example loss_curves -- --out both.png old=a.losses.csv new=b.losses.csv
//! ```

use std::path::{Path, PathBuf};

use clap::Parser;
use image::Rgb;
use usv_vision::plot::{Chart, Figure, Series};
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Draw training runs' generator and discriminator losses per step, a series per run"
)]
struct Args {
    /// The picture to write (PNG, or SVG where the name ends in `.svg`).
    #[arg(long)]
    out: PathBuf,
    /// The runs, each `LABEL=FILE` (a `losses.csv` of `train_dehazer`).
    #[arg(required = true, num_args = 1..)]
    runs: Vec<String>,
}

/// One run's `(step, generator loss, discriminator loss)` rows.
fn read_losses(path: &Path) -> Result<Vec<(f64, f64, f64)>> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |line: usize, what: String| {
        Error::InvalidInput(format!("{}, line {line}: {what}", path.display()))
    };
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let column = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| bad(1, format!("no `{name}` column in the header")))
    };
    let (step, g, d) = (column("step")?, column("g_loss")?, column("d_loss")?);
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split(',').collect();
        let value = |c: usize| {
            fields
                .get(c)
                .and_then(|f| f.trim().parse::<f64>().ok())
                .ok_or_else(|| bad(i + 2, format!("column {} is not a number", header[c])))
        };
        rows.push((value(step)?, value(g)?, value(d)?));
    }
    if rows.is_empty() {
        return Err(bad(2, "no losses".into()));
    }
    Ok(rows)
}

const COLORS: [Rgb<u8>; 6] = [
    Rgb([220, 50, 47]),
    Rgb([38, 139, 210]),
    Rgb([133, 153, 0]),
    Rgb([211, 54, 130]),
    Rgb([181, 137, 0]),
    Rgb([42, 161, 152]),
];

fn run(args: &Args) -> Result<()> {
    let mut runs = Vec::new();
    for spec in &args.runs {
        let (label, file) = spec.split_once('=').ok_or_else(|| {
            Error::InvalidInput(format!("run `{spec}` is not LABEL=FILE.losses.csv"))
        })?;
        runs.push((label.to_string(), read_losses(Path::new(file))?));
    }
    let chart = |title, pick: fn(&(f64, f64, f64)) -> f64| Chart {
        title,
        x_label: "step",
        y_label: "loss",
        series: runs
            .iter()
            .zip(COLORS.iter().cycle())
            .map(|((label, rows), &color)| Series {
                label,
                color,
                points: rows.iter().map(|r| (r.0, pick(r))).collect(),
            })
            .collect(),
        equal_axes: false,
    };
    let figure = Figure {
        size: (1240, 460),
        columns: vec![
            vec![chart("generator loss", |r| r.1)],
            vec![chart("discriminator loss", |r| r.2)],
        ],
    };
    figure.save(&args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn main() -> std::process::ExitCode {
    support::exit_with("loss_curves", run(&Args::parse()))
}
