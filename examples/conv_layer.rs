//! Times one convolution of the CPU core (`usv_vision::conv::PackedConv`) alone: the layer
//! shapes `bench --layers` lists, on the path the core picks for them, so that two builds can
//! be compared layer by layer.
//!
//! ```text
//! cargo run --release --example conv_layer -- --c-in 128 --c-out 128 --kernel 3 --stride 1
//!     --size 40x40 [--pad P] [--winograd off|both|only|lazy] [--precision f32|bf16] [--runs N]
//!     [--layout nchw|blocked] [--cold]
//! ```
//!
//! `--layout blocked` times the same layer on channel-blocked images instead
//! (`PackedConv::forward_layouts`: the broadcast path's tile, input and output in NCHW16c,
//! the input converted before the clock starts), to measure what that layout gives a layer.
//! `--cold` evicts the caches before each run (64 MiB written, untimed), so that the layer
//! reads its input and writes its output from and to memory, as it does inside a model when
//! the host's other tenants fill the shared L3.
//!
//! Prints one line: the path taken, `median_ms=<m> min_ms=<m>` and the direct convolution's
//! GFLOP/s at the median. Weights, bias and input are fixed pseudo-random values, the bias
//! followed by SiLU (YOLOv5's); two inputs alternate, so that a run never repeats the last one's
//! cache state exactly, after 2 warm-ups.

use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, ValueEnum};
use usv_vision::conv::{
    Activation, Isa, Layout, PackedConv, Winograd, to_blocked, with_products_in,
};
use usv_vision::precision::Precision;
use usv_vision::{Error, Result};

mod support;

#[derive(Parser, Debug)]
#[command(version, about = "Time one convolution layer of the CPU core")]
struct Args {
    /// Input channels.
    #[arg(long)]
    c_in: usize,
    /// Output channels.
    #[arg(long)]
    c_out: usize,
    /// Kernel size (square).
    #[arg(long)]
    kernel: usize,
    /// Stride.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Padding (default: kernel / 2, "same" at stride 1).
    #[arg(long)]
    pad: Option<usize>,
    /// Input size WxH.
    #[arg(long)]
    size: String,
    /// Winograd forms kept for a 3x3, stride-1, padding-1 layer (as the models keep them:
    /// yolov5s `both`, the generator `lazy` or `only`).
    #[arg(long, value_enum, default_value = "both")]
    winograd: Winograd,
    /// Products in f32, or in bf16 (the core's bf16 path where the CPU has AVX512_BF16); f16 is
    /// wgpu's, refused here.
    #[arg(long, value_enum, default_value = "f32")]
    precision: Precision,
    /// Timed runs (after 2 warm-ups).
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// The images' memory layout.
    #[arg(long, value_enum, default_value = "nchw")]
    layout: LayoutArg,
    /// Evict the caches before each run (untimed): input and output in memory, not in L3.
    #[arg(long)]
    cold: bool,
}

/// `--layout`: how the layer's input and output lie in memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum LayoutArg {
    /// `[c][h][w]`, as the models keep them: the path the core picks.
    Nchw,
    /// `[c / 16][h][w][16]`, the input with its zero padding: the blocked path (f32, AVX-512).
    Blocked,
}

fn main() -> ExitCode {
    support::exit_with("conv_layer", run(&Args::parse()))
}

fn run(a: &Args) -> Result<()> {
    // The allocator as the model-running examples set it, so that a layer's buffers come
    // from where they come in a model.
    usv_vision::cpu::malloc_for_the_pool();
    let (w, h) = support::parse_size("--size", &a.size)?;
    let (w, h) = (w as usize, h as usize);
    let (k, s) = (a.kernel, a.stride);
    let pad = a.pad.unwrap_or(k / 2);
    if a.runs == 0 || k == 0 || s == 0 || a.c_in == 0 || a.c_out == 0 {
        return Err(Error::InvalidInput(
            "--runs, --kernel, --stride, --c-in and --c-out must be at least 1".into(),
        ));
    }
    if a.precision == Precision::F16 {
        return Err(Error::InvalidInput(
            "--precision f16 runs on wgpu only; the CPU core multiplies in f32 or bf16".into(),
        ));
    }
    // Fixed pseudo-random values in [-0.05, 0.05) and [0, 1).
    let value = |i: usize, m: usize| ((i * m) % 1000) as f32 * 1e-3;
    let weight: Vec<f32> = (0..a.c_out * a.c_in * k * k)
        .map(|i| value(i, 7919) * 0.1 - 0.05)
        .collect();
    let bias: Vec<f32> = (0..a.c_out).map(|i| i as f32 * 1e-3).collect();
    let conv = PackedConv::new(
        &weight,
        [a.c_out, a.c_in, k, k],
        Some(&bias),
        s,
        pad,
        Activation::Silu,
        Isa::detect(),
    )?;
    let conv = if k == 3 && s == 1 && pad == 1 {
        conv.with_winograd(a.winograd)
    } else {
        conv
    };
    let g = conv.geometry(h, w)?;
    let (oh, ow) = (g.oh(), g.ow());
    let inputs: [Vec<f32>; 2] =
        std::array::from_fn(|n| (0..a.c_in * h * w).map(|i| value(i + n, 104_729)).collect());
    let mut out = vec![0f32; a.c_out * oh * ow];
    let precision = a.precision;
    let blocked = a.layout == LayoutArg::Blocked;
    let (from, into) = (Layout::Blocked { pad }, Layout::Blocked { pad: 0 });
    // What else the blocked path needs, `forward_layouts` names when it refuses the layer.
    if blocked && precision != Precision::F32 {
        return Err(Error::InvalidInput(format!(
            "--layout blocked runs f32 products, not {}",
            precision.name()
        )));
    }
    let inputs = if blocked {
        let [x0, x1] = &inputs;
        let block = |x: &[f32]| to_blocked(x, a.c_in, (h, w), pad);
        [block(x0)?, block(x1)?]
    } else {
        inputs
    };
    let mut times = Vec::with_capacity(a.runs);
    // Larger than any L3 here: writing it leaves none of the layer's lines cached.
    let mut evict = if a.cold {
        vec![0u8; 64 << 20]
    } else {
        Vec::new()
    };
    for i in 0..a.runs + 2 {
        for (j, line) in evict.chunks_exact_mut(64).enumerate() {
            line[0] = (i + j) as u8;
        }
        std::hint::black_box(&evict);
        let t = Instant::now();
        with_products_in(precision, || {
            if blocked {
                conv.forward_layouts((&inputs[i % 2], from), h, w, (&mut out, into))
            } else {
                conv.forward_image(&inputs[i % 2], h, w, &mut out)
            }
        })?;
        if i >= 2 {
            times.push(t.elapsed().as_secs_f64());
        }
        std::hint::black_box(&out);
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let flop = 2.0 * (a.c_out * a.c_in * k * k * oh * ow) as f64;
    println!(
        "layer {}->{} k{k}x{k} s{s} @{h}x{w} precision={} path={:?} layout={} caches={} runs={} median_ms={:.3} min_ms={:.3} gflops={:.1}",
        a.c_in,
        a.c_out,
        precision.name(),
        if blocked {
            usv_vision::conv::profile::Path::Blocked
        } else {
            with_products_in(precision, || conv.path_for(h, w))?
        },
        if blocked { "blocked" } else { "nchw" },
        if a.cold { "cold" } else { "warm" },
        a.runs,
        median * 1e3,
        times[0] * 1e3,
        flop / median / 1e9,
    );
    Ok(())
}
