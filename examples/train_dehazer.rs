//! Train the dehazing GAN on clear / hazy pairs.
//!
//! ```text
//! cargo run --release --example train_dehazer -- --data DIR --epochs N --size WxH [--device cpu] \
//!     [--resume CKPT | --init G.safetensors] [--detector Y.safetensors --detection-weight W
//!     [--detection-head-weight H]]
//!     [--identity-fraction F] [--vessel-weight W] [--lr-g R] [--lr-d R] [--refine-lr-scale S]
//!     [--train-only quarter|half|refinement] [--keep-epochs] [--burn-ops] [--precision f32|bf16]
//!     --out OUT.safetensors
//! ```
//! DIR holds `Clear/N_indoor_GT.jpg` and `Hazed/N_indoor_hazy.jpg` (or `.png`); `--data` may be
//! given more than once (one generator for several conditions). Writes OUT (the generator, fp16,
//! PyTorch names), OUT's checkpoint `OUT.ckpt.safetensors` after every epoch (both nets and
//! optimisers: `--resume` it), and the losses as `OUT.losses.csv` and `OUT.losses.png`; with
//! `--keep-epochs` also each epoch's generator as `OUT.eN.safetensors`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use usv_vision::cpu::with_burn_operations;
use usv_vision::dehaze::generator::Tail;
use usv_vision::device::Backend;
use usv_vision::fsutil::write_atomic;
use usv_vision::precision::Precision;
use usv_vision::train::data::{PairedDataset, parse_range};
use usv_vision::train::detection::DetectionLoss;
use usv_vision::train::perceptual::Perceptual;
use usv_vision::train::{StepLosses, TrainConfig, Trainer};
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(version, about = "Train the paper's dehazing GAN")]
struct Args {
    /// Data directory with Clear/ and Hazed/ (repeatable).
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Epochs to train in total (a resumed run continues up to this).
    #[arg(long)]
    epochs: usize,
    /// Training size WxH, multiples of 32 (the paper: 1024x1024).
    #[arg(long, default_value = "256x192")]
    size: String,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
    /// Continue from this checkpoint.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Start the generator from these weights (fine-tuning) instead of a random init.
    #[arg(long, conflicts_with = "resume")]
    init: Option<PathBuf>,
    /// Generator weights to write.
    #[arg(long)]
    out: PathBuf,
    /// Leave these frame numbers out (a validation block), e.g. 251-275.
    #[arg(long)]
    exclude: Option<String>,
    /// Frames per step.
    #[arg(long, default_value_t = 1)]
    batch_size: usize,
    /// Weight of the L1 loss.
    #[arg(long, default_value_t = 1.0)]
    l1_weight: f32,
    /// Weight of the pixel MSE loss.
    #[arg(long, default_value_t = 1.0)]
    mse_weight: f32,
    /// Weight of the adversarial loss.
    #[arg(long, default_value_t = 1.0)]
    adv_weight: f32,
    /// VGG-16 feature weights (torchvision names) for the perceptual term.
    #[arg(long)]
    perceptual: Option<PathBuf>,
    /// Weight of the perceptual term (the code uses 0.6).
    #[arg(long, default_value_t = 0.6)]
    perceptual_weight: f32,
    /// YOLOv5 weights for the term through the frozen detector (P3-P5 features of the output
    /// against the clear frame's); give it again with --resume.
    #[arg(long)]
    detector: Option<PathBuf>,
    /// Weight of the term through the detector.
    #[arg(long, default_value_t = 1.0)]
    detection_weight: f32,
    /// Weight of the detector's head term: its objectness and boat class on the output
    /// against the clear frame's (needs --detector).
    #[arg(long, default_value_t = 0.0)]
    detection_head_weight: f32,
    /// Fraction of the samples given the clear frame as input (identity pairs).
    #[arg(long, default_value_t = 0.0)]
    identity_fraction: f32,
    /// Extra weight of the L1 and MSE inside the vessel's box, for data sets that record it
    /// (`boxes.csv`, from sim_dataset): a pixel there counts 1 + W times.
    #[arg(long, default_value_t = 0.0)]
    vessel_weight: f32,
    /// Learning-rate multiplier of the generator's two refinement layers (conv_refin, refout),
    /// which alone see the input at full resolution.
    #[arg(long, default_value_t = 1.0)]
    refine_lr_scale: f64,
    /// Train this tail of the generator alone, the rest frozen: its trunk then runs in
    /// inference form, for a fraction of a full step's cost (the discriminator trains only
    /// with --adv-weight above 0).
    #[arg(long, value_enum)]
    train_only: Option<Tail>,
    /// Generator learning rate (Adam).
    #[arg(long, default_value_t = TrainConfig::default().lr_g)]
    lr_g: f64,
    /// Discriminator learning rate (Adam).
    #[arg(long, default_value_t = TrainConfig::default().lr_d)]
    lr_d: f64,
    /// No joint random 90-degree rotations (the paper's augmentation): a vessel on an upright
    /// sea is what the detector must keep finding.
    #[arg(long)]
    no_rotate: bool,
    /// Random crops of the training size instead of resizing whole frames.
    #[arg(long)]
    crop: bool,
    /// With --crop: windows that hold the vessel's box, where the data set records it
    /// (`boxes.csv`), so that the detector's terms see the vessel in each step.
    #[arg(long, requires = "crop")]
    crop_vessel: bool,
    /// Weight of the seam term: the mean step of the generator's change along the frame's
    /// outermost 48 lines on each side, against its trend from the lines inward (what
    /// `evaluate` reports as the border seam). Needs frames of 64 px a side.
    #[arg(long, default_value_t = 0.0)]
    seam_weight: f32,
    /// Weight of the edge term: the mean shift, along the 48 lines nearest the cut, between the
    /// output of the frame cut 64 px short on a side drawn each step and the output of the
    /// whole frame there (what `evaluate --edge-shift` reports). A second generator pass per
    /// step; needs frames of 128 px a side.
    #[arg(long, default_value_t = 0.0)]
    edge_weight: f32,
    /// Reflect-pad each input by 64 px on every side, as the margin resize does when the
    /// generator runs, and score only the frame inside: no band learned along the frame's edges.
    #[arg(long)]
    margin: bool,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the generator in f32 instead of fp16.
    #[arg(long)]
    f32: bool,
    /// Also keep each epoch's generator as `OUT.eN.safetensors`: the best epoch on held-out
    /// frames is not always the last.
    #[arg(long)]
    keep_epochs: bool,
    /// Train on burn's own operations (convolutions, BatchNorms, LeakyReLUs) instead of the
    /// crate's core (the path before the core's, to compare a run with).
    #[arg(long)]
    burn_ops: bool,
    /// What the convolutions multiply in: bf16 rounds their operands and sums in f32, as
    /// PyTorch's CPU autocast (on the CPU core; weights and optimisers stay f32). A resumed
    /// run keeps its checkpoint's [default: f32].
    #[arg(long, value_enum)]
    precision: Option<Precision>,
}

fn sibling(out: &Path, suffix: &str) -> PathBuf {
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    out.with_file_name(format!("{stem}{suffix}"))
}

/// Writes the generator, the loss CSV and the loss plot beside `--out`.
fn export(trainer: &Trainer, args: &Args) -> Result<()> {
    trainer.save_generator(&args.out, !args.f32)?;
    write_atomic(
        &sibling(&args.out, ".losses.csv"),
        trainer.history_csv().as_bytes(),
    )?;
    trainer
        .loss_figure()
        .save(&sibling(&args.out, ".losses.png"))
}

/// A term's weight where the weights it needs were given, else 0 (the term is off).
fn weight_if(given: bool, weight: f32) -> f32 {
    if given { weight } else { 0.0 }
}

fn run(args: &Args) -> Result<()> {
    let device = args.device.device()?;
    let exclude = args.exclude.as_deref().map(parse_range).transpose()?;
    let mut data = PairedDataset { pairs: Vec::new() };
    for dir in &args.data {
        data.pairs
            .extend(PairedDataset::open(dir, exclude.as_ref(), None)?.pairs);
    }
    let perceptual = args
        .perceptual
        .as_ref()
        .map(|p| Perceptual::load(p, &device.clone().autodiff()))
        .transpose()?;
    let checkpoint = sibling(&args.out, ".ckpt.safetensors");
    let mut trainer = match &args.resume {
        Some(ckpt) => Trainer::resume(ckpt, perceptual, &device)?,
        None => {
            let config = TrainConfig {
                size: {
                    let (w, h) = support::parse_size("--size", &args.size)?;
                    (w as usize, h as usize)
                },
                batch_size: args.batch_size,
                l1_weight: args.l1_weight,
                mse_weight: args.mse_weight,
                adv_weight: args.adv_weight,
                perceptual_weight: weight_if(args.perceptual.is_some(), args.perceptual_weight),
                crop: args.crop,
                crop_vessel: args.crop_vessel,
                margin: args.margin,
                rotate: !args.no_rotate,
                seed: args.seed,
                detection_weight: weight_if(args.detector.is_some(), args.detection_weight),
                detection_head_weight: weight_if(
                    args.detector.is_some(),
                    args.detection_head_weight,
                ),
                identity_fraction: args.identity_fraction,
                vessel_weight: args.vessel_weight,
                refine_lr_scale: args.refine_lr_scale,
                train_only: args.train_only,
                seam_weight: args.seam_weight,
                edge_weight: args.edge_weight,
                lr_g: args.lr_g,
                lr_d: args.lr_d,
                precision: args.precision.unwrap_or_default(),
                ..TrainConfig::default()
            };
            let mut t = Trainer::new(config, perceptual, &device)?;
            if let Some(init) = &args.init {
                t.init_generator(init)?;
            }
            t
        }
    };
    if let Some(path) = &args.detector {
        if !trainer.config.uses_detector() {
            eprintln!("train_dehazer: this run's detection weight is 0: --detector is not used");
        }
        trainer = trainer.with_detection(DetectionLoss::load(path, &device)?);
    } else if trainer.config.uses_detector() {
        return Err(Error::InvalidInput(
            "this checkpoint trains with the detection term: give --detector again".into(),
        ));
    }
    if let Some(given) = args.precision.filter(|&p| p != trainer.config.precision) {
        eprintln!(
            "train_dehazer: the checkpoint trains in {}: --precision {given} is not used",
            trainer.config.precision
        );
    }
    eprintln!(
        "training on {} pairs at {}x{} in {}, epochs {}..={}, checkpoint {}",
        data.pairs.len(),
        trainer.config.size.0,
        trainer.config.size.1,
        trainer.config.precision,
        trainer.epoch + 1,
        args.epochs,
        checkpoint.display()
    );
    let steps_per_epoch = data.pairs.len().div_ceil(trainer.config.batch_size) as u64;
    let remaining = args.epochs.saturating_sub(trainer.epoch) as u64 * steps_per_epoch;
    let bar = ProgressBar::new(remaining).with_style(
        ProgressStyle::with_template("{bar:25} {pos}/{len} steps {msg} eta {eta}")
            .expect("valid template"),
    );
    let started = Instant::now();
    // Without a terminal the bar is hidden: log a line every 25 steps instead.
    let log_lines = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    while trainer.epoch < args.epochs {
        let epoch = trainer.epoch + 1;
        let on_step = |l: &StepLosses| {
            let rate = bar.position() as f64 / started.elapsed().as_secs_f64().max(1e-9);
            let msg = format!(
                "epoch {epoch}/{} step {} G {:.3} (L1 {:.3} det {:.3} head {:.3} seam {:.4} \
                 edge {:.4}) D {:.3} {rate:.2} steps/s",
                args.epochs, l.step, l.g, l.l1, l.det, l.det_head, l.seam, l.edge, l.d
            );
            if log_lines && l.step.is_multiple_of(25) {
                eprintln!("{msg}");
            }
            bar.set_message(msg);
            bar.inc(1);
        };
        if args.burn_ops {
            with_burn_operations(|| trainer.epoch(&data, on_step))?;
        } else {
            trainer.epoch(&data, on_step)?;
        }
        trainer.save_checkpoint(&checkpoint)?;
        export(&trainer, args)?;
        if args.keep_epochs {
            trainer.save_generator(
                &sibling(&args.out, &format!(".e{epoch}.safetensors")),
                !args.f32,
            )?;
        }
        bar.suspend(|| eprintln!("epoch {epoch} done in {:.0?}", started.elapsed()));
    }
    bar.finish_and_clear();
    if remaining == 0 {
        // Nothing left to train (a resumed, finished run): export the checkpoint's generator.
        export(&trainer, args)?;
    }
    println!(
        "wrote {} ({} epochs), {}",
        args.out.display(),
        trainer.epoch,
        checkpoint.display()
    );
    Ok(())
}

fn main() -> ExitCode {
    usv_vision::cpu::malloc_for_the_pool();
    support::exit_with("train_dehazer", run(&Args::parse()))
}
