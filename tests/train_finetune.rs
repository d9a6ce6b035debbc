//! Fine-tuning from a generator file trains that generator, and the term through the detector
//! changes its updates. (Its own process: the backend's random generator is global, and the
//! exactness tests beside it must not share it.)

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

/// The generator's trainable parameters (BatchNorm's running statistics move without any
/// gradient, so they are left out).
fn trainable_values(t: &Trainer) -> Vec<f32> {
    state_dict(&t.generator.valid(), &GeneratorNames)
        .unwrap()
        .into_iter()
        .filter(|(name, _, _)| !name.contains("running_"))
        .flat_map(|(_, _, v)| v)
        .collect()
}

#[test]
fn a_generator_loaded_with_init_trains_and_the_detection_term_steers_it() {
    let dir = scratch("train-finetune");
    tiny_dataset(&dir.join("data"));
    let data = PairedDataset::open(&dir.join("data"), None, None).unwrap();
    let device = select_device("cpu").unwrap();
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
        let before = trainable_values(&t);
        t.epoch(&data, |_| {}).unwrap();
        let after = trainable_values(&t);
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
