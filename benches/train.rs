//! The training passes outside the convolutions, on the generator's and the discriminator's
//! shapes at 256x192: a BatchNorm on the batch's statistics with its activation, forward and
//! backward, as the core's operation ([`usv_vision::nn::batch_norm_act`]) and as burn's
//! `BatchNorm` and activation (inside [`usv_vision::cpu::with_burn_operations`]). Each iteration
//! runs one forward pass and its backward pass on a fresh random input (set up outside the
//! timing).
//!
//! `cargo bench --bench train`

use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::{Device, Distribution, Tensor};
use criterion::{BatchSize, BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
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

criterion_group!(benches, bench_batch_norm);
criterion_main!(benches);
