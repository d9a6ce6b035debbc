//! The detection-aware training run, in its own process: the backend's random generator that
//! seeds the nets is global, so another training test running beside it would change its
//! draws.

mod common;

use burn::module::Module;
use common::*;
use usv_vision::dehaze::generator::GeneratorNames;
use usv_vision::device::select_device;
use usv_vision::train::data::PairedDataset;
use usv_vision::train::detection::DetectionLoss;
use usv_vision::train::{TrainConfig, Trainer};
use usv_vision::weights::state_dict;
use usv_vision::yolo::Yolov5Config;

fn generator_values(t: &Trainer) -> Vec<f32> {
    state_dict(&t.generator.valid(), &GeneratorNames)
        .unwrap()
        .into_iter()
        .flat_map(|(_, _, v)| v)
        .collect()
}

/// The detection-aware run: the term through the frozen detector (a seeded yolov5n here) is
/// recorded each step, identity pairs are drawn, and the run still resumes exactly.
/// (`train::detection`'s unit test shows that no gradient reaches the detector.)
#[test]
fn the_detection_term_and_identity_pairs_train_and_resume_exactly() {
    let dir = scratch("train-detection");
    tiny_dataset(&dir.join("data"));
    let data = PairedDataset::open(&dir.join("data"), None, None).unwrap();
    let device = select_device("cpu").unwrap();
    let detector = || {
        device.seed(11);
        let model = Yolov5Config::preset("yolov5n")
            .unwrap()
            .init(&device)
            .unwrap();
        DetectionLoss::new(model, &device)
    };
    let config = TrainConfig {
        detection_weight: 0.5,
        identity_fraction: 0.5,
        size: (96, 96),
        seed: 5,
        ..TrainConfig::default()
    };
    let mut straight = Trainer::new(config.clone(), None, &device)
        .unwrap()
        .with_detection(detector());
    for _ in 0..2 {
        straight.epoch(&data, |_| {}).unwrap();
    }
    assert!(
        straight
            .history
            .iter()
            .all(|h| h.det > 0.0 && h.det.is_finite()),
        "{:?}",
        straight.history
    );
    let mut first = Trainer::new(config, None, &device)
        .unwrap()
        .with_detection(detector());
    first.epoch(&data, |_| {}).unwrap();
    let ckpt = dir.join("run.ckpt.safetensors");
    first.save_checkpoint(&ckpt).unwrap();
    drop(first);
    let mut resumed = Trainer::resume(&ckpt, None, &device)
        .unwrap()
        .with_detection(detector());
    resumed.epoch(&data, |_| {}).unwrap();
    assert_eq!(resumed.history, straight.history);
    assert_eq!(generator_values(&straight), generator_values(&resumed));
    assert!(
        resumed
            .history_csv()
            .starts_with("epoch,step,g_loss,d_loss,l1,mse,adv,det")
    );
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
