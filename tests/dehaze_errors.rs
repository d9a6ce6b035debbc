//! Bad input to the dehazers: each a clear error naming the problem, nothing written.

mod common;

use std::process::Command;

use common::*;
use usv_vision::Error;
use usv_vision::dehaze::discriminator::DiscriminatorNames;
use usv_vision::dehaze::generator::GeneratorNames;
use usv_vision::dehaze::{Dehaze, DiscriminatorConfig, GanDehazer, Generator, GeneratorConfig};
use usv_vision::device::select_device;
use usv_vision::weights::{Family, WeightsFile, seeded, write_safetensors};

#[test]
fn a_yolov5_file_is_not_a_generator() {
    let e = Generator::load(yolov5s_weights(), &select_device("cpu").unwrap()).unwrap_err();
    assert!(matches!(e, Error::WrongModel { .. }), "{e}");
    assert!(
        e.to_string().contains("YOLOv5") && e.to_string().contains("generator"),
        "{e}"
    );
}

#[test]
fn a_discriminator_file_is_not_a_generator() {
    let dir = scratch("disc-as-gen");
    let device = select_device("cpu").unwrap();
    let d = DiscriminatorConfig::new().init(&device).unwrap();
    for (tagged, name) in [(true, "tagged.safetensors"), (false, "plain.safetensors")] {
        let path = dir.join(name);
        let tensors = seeded::state_dict(&d, &DiscriminatorNames);
        let meta = if tagged {
            [(
                "usv_vision.model".to_string(),
                Family::Discriminator.tag().to_string(),
            )]
            .into()
        } else {
            Default::default()
        };
        write_safetensors(&path, &tensors, meta, true).unwrap();
        let e = Generator::load(&path, &device).unwrap_err();
        assert!(matches!(e, Error::WrongModel { .. }), "{e}");
        assert!(e.to_string().contains("discriminator"), "{e}");
    }
}

#[test]
fn a_wrong_shape_names_the_tensor() {
    let dir = scratch("gen-shape");
    let device = select_device("cpu").unwrap();
    let mut tensors = seeded::state_dict(&GeneratorConfig::new().init(&device), &GeneratorNames);
    let t = tensors
        .iter_mut()
        .find(|t| t.0 == "trans_block6.conv1.weight")
        .unwrap();
    assert_eq!(t.1, [387, 64, 1, 1]);
    t.1 = vec![64, 387, 1, 1];
    let path = dir.join("bad.safetensors");
    let meta = [(
        "usv_vision.model".to_string(),
        Family::Generator.tag().to_string(),
    )]
    .into();
    write_safetensors(&path, &tensors, meta, true).unwrap();
    let e = Generator::load(&path, &device).unwrap_err();
    assert!(matches!(e, Error::ShapeMismatch { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("trans_block6.conv1.weight")
            && msg.contains("[64, 387, 1, 1]")
            && msg.contains("[387, 64, 1, 1]"),
        "{msg}"
    );
}

#[test]
fn frames_smaller_than_32_pixels_are_errors() {
    let dir = scratch("gen-small");
    let device = select_device("cpu").unwrap();
    let path = dir.join("g.safetensors");
    write_seeded(
        &GeneratorConfig::new().init(&device),
        &GeneratorNames,
        Family::Generator.tag(),
        &path,
    );
    let gan = GanDehazer::load(&path, &device).unwrap();
    let e = gan.dehaze(&image::RgbImage::new(31, 200)).unwrap_err();
    assert!(e.to_string().contains("smaller than 32"), "{e}");

    // The CLI names the file and writes nothing for it.
    let tiny = dir.join("tiny.png");
    image::RgbImage::new(20, 20).save(&tiny).unwrap();
    let out_dir = dir.join("out");
    let out = Command::new(example_bin("dehaze"))
        .args(["--method", "gan", "--weights"])
        .arg(&path)
        .arg("--output")
        .arg(&out_dir)
        .arg(&tiny)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("tiny.png") && err.contains("smaller than 32"),
        "{err}"
    );
    assert!(!out_dir.join("tiny.png").exists());
}

#[test]
fn gan_without_weights_is_a_usage_error() {
    let dir = scratch("gan-noweights");
    let out = Command::new(example_bin("dehaze"))
        .args(["--method", "gan", "--output"])
        .arg(&dir)
        .arg(fixture("yolo/images/giraffe.png"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--weights"));
}

#[test]
fn a_torch_state_dict_converts_under_its_names() {
    let dir = scratch("convert-sd");
    let out = dir.join("partial.safetensors");
    let result = Command::new("python3")
        .arg(root().join("tools/convert_state_dict.py"))
        .arg(fixture("dehaze/partial_state_dict.pt"))
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        result.status.success(),
        "{}",
        String::from_utf8_lossy(&result.stderr)
    );
    let file = WeightsFile::open(&out).unwrap();
    assert_eq!(
        file.metadata("usv_vision.model"),
        Some(Family::Generator.tag())
    );
    for name in [
        "conv0.weight",
        "dense_block1.denselayer1.norm1.running_var",
        "dense_block1.denselayer1.conv1.weight",
    ] {
        let (values, shape) = file.read_f32(name).unwrap();
        let want: Vec<f32> = seeded::values(name, &shape)
            .into_iter()
            .map(|v| half::f16::from_f32(v).to_f32())
            .collect();
        assert_eq!(values, want, "{name}");
    }
}
