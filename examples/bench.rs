//! Times one model on one backend, each run on a fresh random input (a backend may reuse the
//! result of a repeated input: that is never timed), with 2 warm-up runs, as
//! `../shared/peers/ort_bench.py` times ONNX Runtime.
//!
//! ```text
//! cargo run --release --example bench -- --model yolov5n|yolov5s|generator|discriminator|train-step
//!     --size WxH [--device cpu|flex|ndarray|wgpu] [--runs N] [--unfused] [--precision f32|f16|bf16]
//!     [--burn-ops] [--layers]
//! ```
//!
//! Prints one line with `median_ms=<m> min_ms=<m> gflops=<g>` (achieved GFLOP/s). The
//! FLOP counts: YOLOv5 as ultralytics reports them at 640x640 (n 4.5, s 16.5 GFLOP), the
//! generator as measured for issue #6 at 512x384 (77 GFLOP), both scaled by the pixel count
//! (every layer is a convolution over the frame); the discriminator counted layer by layer; a
//! training step as three times the forward passes of G (once) and of D (three times). The line
//! ends with the peak of the multiply-add the run's convolutions are built on (`peak_unit=f32`:
//! `VFMADD231PS`; `bf16`: `VDPBF16PS`), measured in the same process before the runs, and the
//! run's fraction of it (`of_peak`); `--layers` adds one line per convolution layer shape.

use std::cell::RefCell;
use std::time::Instant;

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Distribution, Tensor};
use clap::{Parser, ValueEnum};
use image::RgbImage;
use usv_vision::conv::peak::{self, Unit};
use usv_vision::conv::profile;
use usv_vision::cpu::with_burn_operations;
use usv_vision::dehaze::{Discriminator, DiscriminatorConfig, GeneratorConfig};
use usv_vision::device::Backend;
use usv_vision::precision::{Precision, cast};
use usv_vision::train::data::Pair;
use usv_vision::train::{Rng, TrainConfig, Trainer};
use usv_vision::yolo::Yolov5Config;
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Time a model on a backend: median and min over fresh random inputs"
)]
struct Args {
    /// The model to time.
    #[arg(long, value_enum)]
    model: Model,
    /// Input size WxH (multiples of 32).
    #[arg(long)]
    size: String,
    /// Backend (`cpu` is flex).
    #[arg(long, value_enum, default_value = "cpu")]
    device: Backend,
    /// Timed runs (after 2 warm-ups).
    #[arg(long, default_value_t = 10)]
    runs: usize,
    /// The checkpoint's form, on burn's own operations: YOLOv5 without BatchNorm folding, the
    /// generator without its inference form (on the CPU backend the default forms run this
    /// crate's convolution core, `usv_vision::conv`).
    #[arg(long)]
    unfused: bool,
    /// Float type (f16 on wgpu only; bf16 on the CPU core: the convolutions multiply in bf16,
    /// as PyTorch's CPU autocast, in inference and in `train-step`).
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    precision: Precision,
    /// `train-step` on burn's own operations (convolutions, BatchNorms, LeakyReLUs) instead of
    /// the core's (the path to compare with).
    #[arg(long)]
    burn_ops: bool,
    /// After the result line, one line per convolution layer shape of the CPU core: its path,
    /// calls and milliseconds per run, GFLOP/s (the timed runs, not the warm-ups).
    #[arg(long)]
    layers: bool,
}

/// The models `--model` times.
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum Model {
    /// YOLOv5 nano.
    Yolov5n,
    /// YOLOv5 small, the pipeline's detector.
    Yolov5s,
    /// The dehazing generator.
    Generator,
    /// The GAN's discriminator.
    Discriminator,
    /// One training step of the GAN (`usv_vision::train::Trainer::step`: D and G, forward,
    /// backward, Adam) on a fresh random pair, batch 1, the paper's losses.
    TrainStep,
}

impl std::fmt::Display for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(
            self.to_possible_value()
                .expect("no variant is skipped")
                .get_name(),
        )
    }
}

/// The generator's FLOP over `area` pixels: 77 GFLOP at 512x384 (issue #6), scaled.
fn generator_flops(area: f64) -> f64 {
    77e9 * area / (512.0 * 384.0)
}

/// The discriminator's FLOP on an `h x w` input, counted layer by layer.
fn discriminator_flops(d: &Discriminator, size: (usize, usize)) -> f64 {
    let mut convs: Vec<&Conv2d> = vec![&d.stem];
    convs.extend(d.blocks.iter().map(|b| &b.conv));
    convs.push(&d.conv6);
    convs.extend(d.patch.iter());
    chain_flops(&convs, size)
}

/// Multiply-adds times two of a chain of convolutions on an `h x w` input.
fn chain_flops(convs: &[&Conv2d], (mut h, mut w): (usize, usize)) -> f64 {
    let mut flops = 0.0;
    for c in convs {
        let [co, ci, kh, kw] = c.weight.dims();
        let (pt, pl, pb, pr) = match c.padding {
            PaddingConfig2d::Explicit(t, l, b, r) => (t, l, b, r),
            _ => (0, 0, 0, 0),
        };
        h = (h + pt + pb - kh) / c.stride[0] + 1;
        w = (w + pl + pr - kw) / c.stride[1] + 1;
        flops += 2.0 * (co * ci * kh * kw * h * w) as f64;
    }
    flops
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

type Forward = Box<dyn Fn(Tensor<4>) -> Result<Vec<f32>>>;

/// A training pair of `size` whose clear and hazy frames are the random input's first and
/// second halves of values, as 8-bit pixels.
fn random_pair(x: Tensor<4>, (w, h): (usize, usize)) -> Result<Pair> {
    let values = x
        .into_data()
        .try_into_vec_as::<f32>()
        .map_err(|e| Error::Readback(format!("{e:?}")))?;
    let frame = |offset: usize| {
        let bytes = (0..w * h * 3)
            .map(|i| (values[(offset + i) % values.len()] * 255.0) as u8)
            .collect();
        RgbImage::from_raw(w as u32, h as u32, bytes).expect("w * h * 3 values")
    };
    Ok(Pair {
        index: 0,
        clear_path: "clear".into(),
        hazy_path: "hazy".into(),
        clear: frame(0),
        hazy: frame(values.len() / 2),
        vessel: None,
    })
}

/// The model `args` names, in precision `p` on `device`, as a timed forward, and its FLOP.
fn build(
    args: &Args,
    p: Precision,
    device: &Device,
    (h, w): (usize, usize),
) -> Result<(Forward, f64)> {
    let read = |t: burn::tensor::TensorData| {
        t.try_into_vec_as::<f32>()
            .map_err(|e| Error::Readback(format!("{e:?}")))
    };
    let area = (h * w) as f64;
    Ok(match args.model {
        Model::Yolov5n | Model::Yolov5s => {
            let preset = if args.model == Model::Yolov5n {
                "n"
            } else {
                "s"
            };
            let model = Yolov5Config::preset(preset)?.init(device)?;
            let model = cast(if args.unfused { model } else { model.fuse() }, p, device)?;
            let published = if preset == "n" { 4.5e9 } else { 16.5e9 };
            let f: Forward =
                Box::new(move |x| read(p.run(|| model.forward(p.apply(x)))?.into_data()));
            (f, published * area / (640.0 * 640.0))
        }
        Model::Generator => {
            let g = GeneratorConfig::new().init(device);
            let g = cast(if args.unfused { g } else { g.for_inference() }, p, device)?;
            let f: Forward = Box::new(move |x| read(p.run(|| g.forward(p.apply(x)))?.into_data()));
            (f, generator_flops(area))
        }
        Model::TrainStep => {
            let config = TrainConfig {
                size: (w, h),
                precision: p,
                ..TrainConfig::default()
            };
            let trainer = Trainer::new(config, None, device)?;
            // A step's multiply-adds are about three times its forward passes' (with the input
            // and weight gradients): G's once, D's on the real, the fake and G's own fake.
            let flops = 3.0
                * (generator_flops(area)
                    + 3.0 * discriminator_flops(&trainer.discriminator, (h, w)));
            let (trainer, rng) = (RefCell::new(trainer), RefCell::new(Rng::new(0)));
            let on_burn = args.burn_ops;
            let f: Forward = Box::new(move |x| {
                let pair = random_pair(x, (w, h))?;
                let step = || trainer.borrow_mut().step(&[&pair], &mut rng.borrow_mut());
                let losses = if on_burn {
                    with_burn_operations(step)
                } else {
                    step()
                }?;
                Ok(vec![losses.g, losses.d])
            });
            (f, flops)
        }
        Model::Discriminator => {
            let d = DiscriminatorConfig::new().init(device)?;
            let flops = discriminator_flops(&d, (h, w));
            let d = cast(d, p, device)?;
            let f: Forward = Box::new(move |x| read(p.run(|| d.forward(p.apply(x)))?.into_data()));
            (f, flops)
        }
    })
}

fn bench(args: &Args) -> Result<()> {
    let (w, h) = args
        .size
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
        .filter(|(w, h)| *w >= 32 && *h >= 32 && w % 32 == 0 && h % 32 == 0)
        .ok_or_else(|| {
            Error::InvalidInput(format!(
                "--size {} is not WxH in multiples of 32",
                args.size
            ))
        })?;
    if args.runs == 0 {
        return Err(Error::InvalidInput("--runs must be at least 1".into()));
    }
    let device = args.device.device()?;
    let precision = args.precision;
    let (forward, flops) = build(args, precision, &device, (h, w))?;
    // The generator and discriminator take [-1, 1], YOLOv5 [0, 1]; timing does not care.
    let input = || Tensor::<4>::random([1, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
    // The peak of the multiply-add the convolutions run on, measured before the runs.
    let unit = match precision {
        Precision::Bf16 if usv_vision::conv::bf16_kernel() == "amx" => Unit::Amx,
        Precision::Bf16 => Unit::Bf16,
        _ => Unit::F32,
    };
    let threads = rayon::current_num_threads();
    let (unit, peak) = match peak::gflops(unit, threads) {
        Some(p) => (unit, Some(p)),
        None => (Unit::F32, peak::gflops(Unit::F32, threads)),
    };
    let mut last: Option<Vec<f32>> = None;
    let mut times = Vec::with_capacity(args.runs);
    for run in 0..args.runs + 2 {
        if run == 2 && args.layers {
            profile::start();
        }
        let x = input();
        // Make sure the input exists before the clock starts.
        let _ = x.clone().slice([0..1, 0..1, 0..1, 0..1]).into_data();
        let t = Instant::now();
        let out = forward(x)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if out.iter().any(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "run {run}: the output has non-finite values"
            )));
        }
        // In f16 an untrained network's few significant bits can saturate to the same output
        // for every input: there only finiteness is checked.
        if precision == Precision::F32 && last.as_ref() == Some(&out) {
            return Err(Error::InvalidInput(format!(
                "run {run}: the output equals the previous one for a fresh input (a cached result?)"
            )));
        }
        last = Some(out);
        if run >= 2 {
            times.push(ms);
        }
    }
    times.sort_by(f64::total_cmp);
    let median = if times.len() % 2 == 1 {
        times[times.len() / 2]
    } else {
        (times[times.len() / 2 - 1] + times[times.len() / 2]) / 2.0
    };
    let gflops = flops / (median / 1e3) / 1e9;
    // The peak's fields, where the CPU has the instruction.
    let of_peak = peak.map_or(String::new(), |p| {
        format!(
            " peak_unit={} peak_gflops={p:.1} of_peak={:.2}",
            unit.name(),
            gflops / p
        )
    });
    println!(
        "model={} size={w}x{h} device={} precision={} fused={} runs={} threads={} gflop={:.2} peak_rss_mib={:.0} median_ms={median:.1} min_ms={:.1} gflops={gflops:.1}{of_peak}",
        args.model,
        args.device,
        args.precision,
        !args.unfused && !matches!(args.model, Model::Discriminator | Model::TrainStep),
        args.runs,
        threads,
        flops / 1e9,
        peak_rss_mib(),
        times[0],
    );
    if args.layers {
        for l in profile::stop() {
            let ms = l.seconds * 1e3 / args.runs as f64;
            println!(
                "layer {}->{} k{}x{} s{} @{}x{} path={:?} calls_per_run={} ms_per_run={ms:.3} gflops={:.1}",
                l.c_in,
                l.c_out,
                l.kernel[0],
                l.kernel[1],
                l.stride,
                l.input[0],
                l.input[1],
                l.path,
                l.calls / args.runs,
                l.flop * l.calls as f64 / l.seconds / 1e9
            );
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    usv_vision::cpu::malloc_for_the_pool();
    support::exit_with("bench", bench(&Args::parse()))
}
