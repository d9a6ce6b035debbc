//! The convolution core on the real layer shapes of yolov5s at 640x640 and of the generator at
//! 512x384, on each compiled CPU backend (and wgpu when an adapter exists), and on this crate's
//! own CPU core ([`usv_vision::conv`]) with each kernel the CPU runs. Each iteration convolves a
//! fresh random input (set up outside the timing) and reads the result back.
//!
//! `cargo bench --features ndarray --bench conv` (`-- conv/core` for the core alone)

use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Distribution, Tensor};
use criterion::{BatchSize, BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use usv_vision::device::Backend;

/// `(label, c_in, c_out, kernel, stride, padding, input height, input width)`.
type Layer = (
    &'static str,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
);

/// yolov5s's stem is padded 2, every other layer `kernel / 2`.
const LAYERS: &[Layer] = &[
    ("yolov5s.stem k6s2", 3, 32, 6, 2, 2, 640, 640),
    ("yolov5s.down1 k3s2", 32, 64, 3, 2, 1, 320, 320),
    ("yolov5s.stage1 1x1", 64, 32, 1, 1, 0, 160, 160),
    ("yolov5s.stage1 k3", 32, 32, 3, 1, 1, 160, 160),
    ("yolov5s.stage2 k3", 64, 64, 3, 1, 1, 80, 80),
    ("yolov5s.down3 k3s2", 128, 256, 3, 2, 1, 80, 80),
    ("yolov5s.stage3 k3", 128, 128, 3, 1, 1, 40, 40),
    ("yolov5s.stage4 k3", 256, 256, 3, 1, 1, 20, 20),
    ("yolov5s.sppf 1x1", 1024, 512, 1, 1, 0, 20, 20),
    ("generator.conv0 k7s2", 3, 64, 7, 2, 3, 384, 512),
    ("generator.dense1 1x1", 160, 128, 1, 1, 0, 96, 128),
    ("generator.dense1 k3", 128, 32, 3, 1, 1, 96, 128),
    ("generator.dense3 k3", 128, 32, 3, 1, 1, 24, 32),
    ("generator.decoder k3", 384, 256, 3, 1, 1, 48, 64),
    ("generator.res5 k3", 259, 259, 3, 1, 1, 48, 64),
    ("generator.res4 k3", 387, 387, 3, 1, 1, 24, 32),
    ("generator.res3 k3", 512, 512, 3, 1, 1, 12, 16),
    ("yolov5s@320.stage4 k3", 256, 256, 3, 1, 1, 10, 10),
];

/// Ten samples in about four seconds; throughput in FLOP (multiply-adds times two) of the
/// layer `(c_in, c_out, kernel, stride, padding, h, w)`.
fn configure(
    group: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    (ci, co, k, s, p, h, w): (usize, usize, usize, usize, usize, usize, usize),
) {
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_secs(1));
    group.measurement_time(std::time::Duration::from_secs(3));
    let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
    group.throughput(Throughput::Elements((2 * co * ci * k * k * oh * ow) as u64));
}

fn bench_conv(c: &mut Criterion) {
    for (backend, device) in Backend::available() {
        let name = backend.name();
        let mut group = c.benchmark_group(format!("conv/{name}"));
        for &(label, ci, co, k, s, p, h, w) in LAYERS {
            configure(&mut group, (ci, co, k, s, p, h, w));
            let weight = Tensor::<4>::random([co, ci, k, k], Distribution::Default, &device);
            let bias = Tensor::<1>::random([co], Distribution::Default, &device);
            let options = ConvOptions::new([s, s], [p, p], [1, 1], 1);
            group.bench_function(BenchmarkId::from_parameter(label), |b| {
                b.iter_batched(
                    || Tensor::<4>::random([1, ci, h, w], Distribution::Default, &device),
                    |x| conv2d(x, weight.clone(), Some(bias.clone()), options.clone()).into_data(),
                    BatchSize::PerIteration,
                )
            });
        }
        group.finish();
    }
}

/// The same layers on the crate's core: packed weights, fused bias (+ SiLU, as in YOLOv5);
/// `conv/core-*` the direct convolution, `conv/winograd-*` Winograd's F(4x4, 3x3) on the 3x3
/// stride-1 layers with its weights transformed at load time, `conv/lazy-*` with them
/// transformed at each call (`Winograd::Lazy`; throughputs count the direct convolution's FLOP,
/// as the whole-model figures do).
fn bench_core(c: &mut Criterion) {
    use usv_vision::conv::{Activation, Isa, PackedConv, Winograd};
    let mut rng = usv_vision::rng::Rng::new(1);
    let algorithms = [Isa::Avx512, Isa::Avx2, Isa::Portable]
        .into_iter()
        .filter(|isa| isa.supported())
        .flat_map(|isa| {
            [
                (isa, Winograd::Off),
                (isa, Winograd::Only),
                (isa, Winograd::Lazy),
            ]
        });
    for (isa, form) in algorithms {
        let winograd = form != Winograd::Off;
        let algorithm = match form {
            Winograd::Only => "winograd",
            Winograd::Lazy => "lazy",
            _ => "core",
        };
        let mut group = c.benchmark_group(format!("conv/{algorithm}-{isa:?}").to_lowercase());
        for &(label, ci, co, k, s, p, h, w) in LAYERS {
            if winograd && (k, s) != (3, 1) {
                continue;
            }
            configure(&mut group, (ci, co, k, s, p, h, w));
            let weight: Vec<f32> = (0..co * ci * k * k)
                .map(|_| rng.uniform(-0.1, 0.1) as f32)
                .collect();
            let bias: Vec<f32> = (0..co).map(|_| rng.uniform(-0.1, 0.1) as f32).collect();
            let conv = PackedConv::new(
                &weight,
                [co, ci, k, k],
                Some(&bias),
                s,
                p,
                Activation::Silu,
                isa,
            )
            .expect("a valid layer");
            let conv = conv.with_winograd(form);
            group.bench_function(BenchmarkId::from_parameter(label), |b| {
                b.iter_batched(
                    || {
                        (0..ci * h * w)
                            .map(|_| rng.uniform(-1.0, 1.0) as f32)
                            .collect::<Vec<_>>()
                    },
                    |x| conv.forward(&x, 1, h, w).expect("valid input").0,
                    BatchSize::PerIteration,
                )
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench_core, bench_conv);
criterion_main!(benches);
