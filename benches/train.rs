//! Training's passes on the generator's and the discriminator's shapes at 256x192:
//! - a BatchNorm on the batch's statistics with its activation, forward and backward, as the
//!   core's operation ([`usv_vision::nn::batch_norm_act`]) and as burn's `BatchNorm` and
//!   activation (inside [`usv_vision::cpu::with_burn_operations`]), each iteration on a fresh
//!   random input (set up outside the timing);
//! - a convolution's weight gradient ([`usv_vision::conv::weight_grad`]) on the CPU's kernels
//!   (`Isa::detect()`: AVX-512's correlations where there) and on the portable path (GEMMs).
//!
//! `cargo bench --bench train`

use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::{Device, Distribution, Tensor};
use criterion::{BatchSize, BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use usv_vision::conv::{Geometry, Isa, Operands, weight_grad};
use usv_vision::cpu::with_burn_operations;
use usv_vision::nn::batch_norm_act;

/// `(label, channels, height, width, negative slope)`.
const NORMS: &[(&str, usize, usize, usize, f64)] = &[
    ("generator.dense1 norm1", 160, 48, 64, 0.0),
    ("generator.dense1 norm2", 128, 48, 64, 0.0),
    ("generator.dense2 norm1", 320, 24, 32, 0.0),
    ("generator.dense3 norm1", 640, 12, 16, 0.0),
    ("discriminator.block2 bn", 128, 48, 64, 0.2),
];

fn bench_batch_norm(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = c.benchmark_group("train/batch-norm");
    group.sample_size(20);
    group.warm_up_time(std::time::Duration::from_secs(1));
    group.measurement_time(std::time::Duration::from_secs(3));
    for &(label, ch, h, w, slope) in NORMS {
        let norm: BatchNorm = BatchNormConfig::new(ch).init(&device);
        group.throughput(Throughput::Elements((ch * h * w) as u64));
        let step = |x: Tensor<4>| {
            let x = x.require_grad();
            let grads = batch_norm_act(&norm, x.clone(), slope).sum().backward();
            x.grad(&grads).map(Tensor::into_data)
        };
        let input = || Tensor::<4>::random([1, ch, h, w], Distribution::Default, &device);
        for (path, on_burn) in [("core", false), ("burn", true)] {
            let id = BenchmarkId::new(path, label);
            group.bench_function(id, |b| {
                b.iter_batched(
                    input,
                    |x| {
                        if on_burn {
                            with_burn_operations(|| step(x))
                        } else {
                            step(x)
                        }
                    },
                    BatchSize::PerIteration,
                )
            });
        }
    }
    group.finish();
}

/// A square-kernel layer's geometry: `c_in`, height, width, kernel, stride, padding.
const fn layer(c_in: usize, h: usize, w: usize, k: usize, stride: usize, pad: usize) -> Geometry {
    Geometry {
        c_in,
        h,
        w,
        kh: k,
        kw: k,
        stride,
        pad,
    }
}

/// `(label, output channels, geometry)`: the layers whose weight gradients take the longest
/// in a step.
const WEIGHT_GRADS: &[(&str, usize, Geometry)] = &[
    ("generator.dense1 conv2", 32, layer(128, 48, 64, 3, 1, 1)),
    ("generator.dense3 conv2", 32, layer(128, 12, 16, 3, 1, 1)),
    ("generator.dense1 conv1", 128, layer(224, 48, 64, 1, 1, 0)),
    ("generator.decoder 35", 35, layer(35, 96, 128, 3, 1, 1)),
    ("generator.decoder 387", 387, layer(387, 12, 16, 3, 1, 1)),
    ("generator.decoder 512", 512, layer(512, 6, 8, 3, 1, 1)),
    ("discriminator.stem", 36, layer(3, 192, 256, 4, 2, 1)),
    ("discriminator.block1", 72, layer(36, 96, 128, 3, 2, 1)),
    ("generator.last", 3, layer(20, 192, 256, 3, 1, 1)),
    ("generator.first 3x3", 20, layer(19, 192, 256, 3, 1, 1)),
];

fn bench_weight_grad(c: &mut Criterion) {
    let mut group = c.benchmark_group("train/weight-grad");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_secs(1));
    group.measurement_time(std::time::Duration::from_secs(3));
    for &(label, c_out, g) in WEIGHT_GRADS {
        let values = |len: usize| {
            (0..len)
                .map(|i| (i % 97) as f32 / 97.0 - 0.5)
                .collect::<Vec<_>>()
        };
        let (x, gy) = (values(g.c_in * g.h * g.w), values(c_out * g.oh() * g.ow()));
        group.throughput(Throughput::Elements(
            (2 * c_out * g.k() * g.oh() * g.ow()) as u64,
        ));
        for (path, isa) in [("cpu", Isa::detect()), ("portable", Isa::Portable)] {
            group.bench_function(BenchmarkId::new(path, label), |b| {
                b.iter(|| weight_grad(&x, &gy, &g, 1, c_out, isa, Operands::F32).unwrap())
            });
        }
        // The operands of `--precision bf16`, multiplied as bf16 pairs where the CPU has
        // AVX512_BF16.
        let round = |v: &[f32]| {
            v.iter()
                .map(|&v| half::bf16::from_f32(v).to_f32())
                .collect::<Vec<_>>()
        };
        let (xr, gyr) = (round(&x), round(&gy));
        group.bench_function(BenchmarkId::new("cpu-bf16", label), |b| {
            b.iter(|| weight_grad(&xr, &gyr, &g, 1, c_out, Isa::detect(), Operands::Bf16).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench_batch_norm, bench_weight_grad);
criterion_main!(benches);
