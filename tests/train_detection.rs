//! The detection-aware training run, in its own process: the backend's random generator that
//! seeds the nets is global, so another training test running beside it would change its
//! draws.

mod common;

use common::*;
use usv_vision::train::detection::DetectionLoss;
use usv_vision::train::{TrainConfig, Trainer};
use usv_vision::yolo::Yolov5Config;

/// The detection-aware run: the term through the frozen detector (a seeded yolov5n here) is
/// recorded each step, identity pairs are drawn, and the run still resumes exactly.
/// (`train::detection`'s unit test shows that no gradient reaches the detector.)
#[test]
fn the_detection_term_and_identity_pairs_train_and_resume_exactly() {
    let (dir, data, device) = tiny_training_set("train-detection");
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
    assert_eq!(
        generator_values(&straight, false),
        generator_values(&resumed, false)
    );
    assert!(
        resumed
            .history_csv()
            .starts_with("epoch,step,g_loss,d_loss,l1,mse,adv,det")
    );
}
