//! Whole models on each compiled backend, each iteration on a fresh random input read back to
//! the host: yolov5n and yolov5s (BatchNorm folded, as the detector runs them) at 640x640, the
//! generator at 512x384 and the discriminator at 256x256. `examples/bench.rs` times the same
//! models at any size and prints the line BENCHMARKS.md quotes.
//!
//! `cargo bench --features ndarray --bench models`

use burn::tensor::{Device, Distribution, Tensor};
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use usv_vision::dehaze::{DiscriminatorConfig, GeneratorConfig};
use usv_vision::device::Backend;
use usv_vision::yolo::Yolov5Config;

fn run(
    c: &mut Criterion,
    group: &str,
    name: &str,
    device: &Device,
    (h, w): (usize, usize),
    f: impl Fn(Tensor<4>) -> Vec<f32>,
) {
    let mut g = c.benchmark_group(format!("{group}/{name}"));
    g.sample_size(10);
    g.warm_up_time(std::time::Duration::from_secs(1));
    g.bench_function(format!("{w}x{h}"), |b| {
        b.iter_batched(
            || Tensor::<4>::random([1, 3, h, w], Distribution::Uniform(0.0, 1.0), device),
            &f,
            BatchSize::PerIteration,
        )
    });
    g.finish();
}

fn bench_models(c: &mut Criterion) {
    let read = |t: Tensor<3>| t.into_data().try_into_vec_as::<f32>().expect("readback");
    let read4 = |t: Tensor<4>| t.into_data().try_into_vec_as::<f32>().expect("readback");
    for (backend, device) in Backend::available() {
        let name = backend.name();
        for preset in ["n", "s"] {
            let model = Yolov5Config::preset(preset)
                .unwrap()
                .init(&device)
                .unwrap()
                .fuse();
            run(
                c,
                &format!("yolov5{preset}"),
                name,
                &device,
                (640, 640),
                |x| read(model.forward(x).unwrap()),
            );
        }
        let g = GeneratorConfig::new().init(&device);
        run(c, "generator", name, &device, (384, 512), |x| {
            read4(g.forward(x).unwrap())
        });
        let d = DiscriminatorConfig::new().init(&device).unwrap();
        run(c, "discriminator", name, &device, (256, 256), |x| {
            read4(d.forward(x).unwrap())
        });
    }
}

criterion_group!(benches, bench_models);
criterion_main!(benches);
