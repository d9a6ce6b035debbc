//! Fine-tuning from a generator file trains that generator, the term through the detector
//! changes its updates, and gradients pass through the loaded yolov5s. (Its own process: the backend's random generator is global, and the
//! exactness tests beside it must not share it.)

mod common;

use burn::module::Module;

use common::*;
use usv_vision::device::select_device;
use usv_vision::train::detection::DetectionLoss;
use usv_vision::train::{TrainConfig, Trainer};
use usv_vision::yolo::Yolov5Config;

#[test]
fn a_generator_loaded_with_init_trains_and_the_detection_term_steers_it() {
    let (dir, data, device) = tiny_training_set("train-finetune");
    let base = |detection_weight| TrainConfig {
        size: (96, 96),
        seed: 5,
        detection_weight,
        ..TrainConfig::default()
    };
    let start = dir.join("start.safetensors");
    Trainer::new(base(0.0), None, &device)
        .unwrap()
        .save_generator(&start, false)
        .unwrap();
    let tuned = |detection_weight: f32| {
        device.seed(11);
        let yolo = Yolov5Config::preset("yolov5n")
            .unwrap()
            .init(&device)
            .unwrap();
        let mut t = Trainer::new(base(detection_weight), None, &device)
            .unwrap()
            .with_detection(DetectionLoss::new(yolo, &device));
        t.init_generator(&start).unwrap();
        let before = generator_values(&t, true);
        t.epoch(&data, |_| {}).unwrap();
        let after = generator_values(&t, true);
        let moved = max_abs_diff(&before, &after);
        eprintln!("detection weight {detection_weight}: weights moved up to {moved:e}");
        assert!(
            moved > 0.0,
            "the generator loaded by init_generator did not train"
        );
        after
    };
    let (plain, steered) = (tuned(0.0), tuned(100.0));
    let d = max_abs_diff(&plain, &steered);
    assert!(d > 0.0, "the detection term did not change a single update");
}

/// The loaded, folded yolov5s (whose folded weights the CPU core shares with its packed
/// copies) passes gradients back to its input like the freshly built one.
#[test]
fn gradients_reach_the_generator_through_the_loaded_yolov5s() {
    use burn::tensor::{Distribution, Tensor};
    let cpu = select_device("cpu").unwrap();
    let loss = DetectionLoss::load(yolov5s_weights(), &cpu).unwrap();
    let device = cpu.autodiff();
    let g = burn::nn::conv::Conv2dConfig::new([3, 3], [1, 1])
        .init(&device)
        .train();
    let hazy = Tensor::<4>::random([1, 3, 64, 96], Distribution::Uniform(-1.0, 1.0), &device);
    let clear = Tensor::<4>::random([1, 3, 64, 96], Distribution::Uniform(-1.0, 1.0), &device);
    let l = loss.loss(g.forward(hazy), clear).unwrap();
    let grads = l.backward();
    let gw = g.weight.grad(&grads).expect("a gradient for the generator");
    let norm: f32 = gw.abs().sum().into_scalar();
    eprintln!("gradient norm through yolov5s: {norm:e}");
    assert!(norm > 0.0 && norm.is_finite(), "{norm}");
}
