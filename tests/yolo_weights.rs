//! Loading YOLOv5 weights: real checkpoints load, bad files are clear errors, never panics.

mod common;

use std::collections::HashMap;
use std::path::Path;

use common::*;
use usv_vision::Error;
use usv_vision::device::select_device;
use usv_vision::weights::{WeightsFile, write_safetensors};
use usv_vision::yolo::{Yolov5, Yolov5Config};

type Tensors = Vec<usv_vision::weights::NamedTensor>;

fn read_all(path: &Path) -> (Tensors, HashMap<String, String>) {
    let file = WeightsFile::open(path).unwrap();
    let tensors = file
        .names()
        .into_iter()
        .filter(|n| !n.ends_with("num_batches_tracked"))
        .map(|n| {
            let (v, s) = file.read_f32(&n).unwrap();
            (n, s, v)
        })
        .collect();
    let mut meta = HashMap::new();
    for k in ["usv_vision.model", "usv_vision.config", "usv_vision.names"] {
        meta.insert(k.to_string(), file.metadata(k).unwrap().to_string());
    }
    (tensors, meta)
}

fn load_err(path: &Path) -> Error {
    Yolov5::load(path, &select_device("cpu").unwrap()).unwrap_err()
}

#[test]
fn f32_copy_of_the_fp16_file_loads_to_the_same_model() {
    let dir = scratch("f32");
    let (tensors, meta) = read_all(&yolov5s_weights());
    let f32_path = dir.join("yolov5s-f32.safetensors");
    write_safetensors(&f32_path, &tensors, meta, false).unwrap();
    let device = select_device("cpu").unwrap();
    let a = Yolov5::load(yolov5s_weights(), &device).unwrap();
    let b = Yolov5::load(&f32_path, &device).unwrap();
    assert_eq!(a.config, b.config);
    assert_eq!(a.names.len(), 80);
    assert_eq!(a.names[8], "boat");
    let x = || pattern_input(3, 64, 64, &device);
    let ya = a
        .model
        .forward(x())
        .unwrap()
        .try_into_vec_as::<f32>()
        .unwrap();
    let yb = b
        .model
        .forward(x())
        .unwrap()
        .try_into_vec_as::<f32>()
        .unwrap();
    assert_eq!(ya, yb);
}

#[test]
fn a_state_dict_without_metadata_infers_its_config() {
    let dir = scratch("nometa");
    let (tensors, _) = read_all(&yolov5s_weights());
    let path = dir.join("plain.safetensors");
    write_safetensors(&path, &tensors, HashMap::new(), true).unwrap();
    let loaded = Yolov5::load(&path, &select_device("cpu").unwrap()).unwrap();
    assert_eq!(loaded.config, Yolov5Config::preset("s").unwrap());
    assert_eq!(loaded.names[0], "class0");
}

#[test]
fn wrong_shape_names_the_tensor_and_both_shapes() {
    let dir = scratch("shape");
    let (mut tensors, meta) = read_all(&yolov5s_weights());
    let t = tensors
        .iter_mut()
        .find(|t| t.0 == "model.9.cv2.conv.weight")
        .unwrap();
    t.1 = vec![512, 128, 1, 1];
    t.2.truncate(512 * 128);
    let path = dir.join("bad-shape.safetensors");
    write_safetensors(&path, &tensors, meta, true).unwrap();
    let e = load_err(&path);
    assert!(matches!(e, Error::ShapeMismatch { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("model.9.cv2.conv.weight")
            && msg.contains("[512, 128, 1, 1]")
            && msg.contains("[512, 1024, 1, 1]"),
        "{msg}"
    );
    assert!(msg.contains("bad-shape.safetensors"), "{msg}");
}

#[test]
fn config_that_does_not_match_the_tensors_is_an_error() {
    let device = select_device("cpu").unwrap();
    let file = WeightsFile::open(yolov5s_weights()).unwrap();
    let e = Yolov5::load_weights(&file, &Yolov5Config::preset("n").unwrap(), &device).unwrap_err();
    assert!(matches!(e, Error::ShapeMismatch { .. }), "{e}");
    let e = Yolov5::load_weights(&file, &Yolov5Config::preset("m").unwrap(), &device).unwrap_err();
    assert!(
        matches!(
            e,
            Error::ShapeMismatch { .. } | Error::MissingTensors { .. }
        ),
        "{e}"
    );
    let e =
        Yolov5::load_weights(&file, &Yolov5Config::new().with_num_classes(6), &device).unwrap_err();
    assert!(e.to_string().contains("model.24.m.0.weight"), "{e}");
}

#[test]
fn missing_and_unexpected_tensors_are_named() {
    let dir = scratch("names");
    let (tensors, meta) = read_all(&yolov5s_weights());
    let fewer: Tensors = tensors
        .iter()
        .filter(|t| t.0 != "model.17.cv3.bn.running_var")
        .cloned()
        .collect();
    let path = dir.join("fewer.safetensors");
    write_safetensors(&path, &fewer, meta.clone(), true).unwrap();
    let e = load_err(&path);
    assert!(
        matches!(e, Error::MissingTensors { .. })
            && e.to_string().contains("model.17.cv3.bn.running_var"),
        "{e}"
    );

    let mut more = tensors.clone();
    more.push(("model.25.conv.weight".into(), vec![2], vec![0.0, 1.0]));
    let path = dir.join("more.safetensors");
    write_safetensors(&path, &more, meta, true).unwrap();
    let e = load_err(&path);
    assert!(
        matches!(e, Error::UnusedTensors { .. }) && e.to_string().contains("model.25.conv.weight"),
        "{e}"
    );
}

#[test]
fn truncated_and_random_files_are_corrupt_errors() {
    let dir = scratch("corrupt");
    let bytes = std::fs::read(yolov5s_weights()).unwrap();
    for (name, data) in [
        ("truncated.safetensors", bytes[..bytes.len() / 2].to_vec()),
        ("header-only.safetensors", bytes[..100].to_vec()),
        ("empty.safetensors", Vec::new()),
        (
            "random.safetensors",
            (0..100_000u64)
                .map(|i| (i.wrapping_mul(6364136223846793005) >> 56) as u8)
                .collect(),
        ),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, data).unwrap();
        let e = load_err(&path);
        assert!(matches!(e, Error::CorruptWeights { .. }), "{name}: {e}");
        assert!(e.to_string().contains(name), "{e}");
    }
    let e = load_err(&dir.join("does-not-exist.safetensors"));
    assert!(
        matches!(e, Error::Io { .. }) && e.to_string().contains("does-not-exist"),
        "{e}"
    );
}

#[test]
fn another_model_family_is_refused() {
    let dir = scratch("family");
    let path = dir.join("generator.safetensors");
    let tensors = vec![(
        "features.conv0.weight".to_string(),
        vec![64, 3, 7, 7],
        vec![0.0; 64 * 3 * 49],
    )];
    write_safetensors(&path, &tensors, HashMap::new(), false).unwrap();
    let e = load_err(&path);
    assert!(
        matches!(e, Error::WrongModel { .. })
            && e.to_string().contains("not an ultralytics YOLOv5"),
        "{e}"
    );

    let (tensors, mut meta) = read_all(&yolov5s_weights());
    meta.insert("usv_vision.model".into(), "dehaze-generator".into());
    let path = dir.join("tagged.safetensors");
    write_safetensors(&path, &tensors, meta, true).unwrap();
    let e = load_err(&path);
    assert!(e.to_string().contains("dehaze-generator"), "{e}");
}

#[test]
fn fused_parameter_counts_match_the_published_ones() {
    // design/yolov5.md: parameters with BatchNorm folded into the convolutions.
    let device = select_device("cpu").unwrap();
    for (size, want) in [
        ("n", 1_867_405),
        ("s", 7_225_885),
        ("m", 21_172_173),
        ("l", 46_533_693),
        ("x", 86_705_005),
    ] {
        let model = Yolov5Config::preset(size).unwrap().init(&device).unwrap();
        assert_eq!(model.fused_param_count(), want, "yolov5{size}");
    }
}
