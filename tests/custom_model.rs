//! Bring your own model: a custom-class ultralytics checkpoint converts and matches PyTorch.

mod common;

use std::process::Command;

use common::*;
use usv_vision::device::select_device;
use usv_vision::yolo::Yolov5;

#[test]
fn custom_six_class_checkpoint_converts_and_matches_the_reference() {
    let dir = scratch("custom");
    let out = dir.join("custom6.safetensors");
    let result = Command::new("python3")
        .arg(root().join("tools/convert_yolov5.py"))
        .arg(fixture("yolo/custom6.pt"))
        .arg(&out)
        .output()
        .expect("python3 runs");
    assert!(
        result.status.success(),
        "convert_yolov5.py failed: {}",
        String::from_utf8_lossy(&result.stderr)
    );
    let device = select_device("cpu").unwrap();
    let loaded = Yolov5::load(&out, &device).unwrap();
    assert_eq!(loaded.config.num_classes, 6);
    assert_eq!(loaded.config.width_multiple, 0.125);
    assert_eq!(
        loaded.names,
        ["boat", "ship", "dhow", "yacht", "tugboat", "patrol_vessel"]
    );
    // The checkpoint's own anchors, not the COCO ones.
    assert_eq!(
        loaded.config.anchors[0],
        [12.0, 10.0, 20.0, 24.0, 40.0, 18.0]
    );
    check_raw(
        &loaded.model,
        &device,
        "raw_custom6",
        "custom 6-class model",
    );
}

#[test]
fn converter_refuses_what_is_not_a_yolov5_checkpoint() {
    let dir = scratch("convert-bad");
    let junk = dir.join("junk.pt");
    std::fs::write(&junk, b"definitely not a zip").unwrap();
    let out = dir.join("junk.safetensors");
    let result = Command::new("python3")
        .arg(root().join("tools/convert_yolov5.py"))
        .arg(&junk)
        .arg(&out)
        .output()
        .unwrap();
    assert!(!result.status.success());
    assert!(String::from_utf8_lossy(&result.stderr).contains("not a zip-format torch checkpoint"));
    assert!(
        !out.exists(),
        "nothing may be written for a failed conversion"
    );
}
