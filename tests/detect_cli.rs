//! The `detect` example's interface, as issue #2 fixes it.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::*;

fn detect_bin() -> PathBuf {
    example_bin("detect")
}

#[test]
fn json_and_annotations_follow_the_interface() {
    let dir = scratch("cli");
    let json = dir.join("out.json");
    let ann = dir.join("ann");
    let images = [
        fixture("yolo/images/giraffe.png"),
        fixture("yolo/images/synth_tiny.png"),
    ];
    let out = Command::new(detect_bin())
        .args(["--weights"])
        .arg(yolov5s_weights())
        .args([
            "--img-size",
            "640",
            "--conf",
            "0.25",
            "--iou",
            "0.45",
            "--device",
            "cpu",
            "--json",
        ])
        .arg(&json)
        .arg("--annotate")
        .arg(&ann)
        .args(&images)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let list = v.as_array().unwrap();
    assert_eq!(list.len(), 2);
    assert_eq!(list[0]["image"], images[0].to_str().unwrap());
    assert_eq!(
        (list[0]["width"].as_u64(), list[0]["height"].as_u64()),
        (Some(300), Some(300))
    );
    let dets = list[0]["detections"].as_array().unwrap();
    assert!(!dets.is_empty());
    for d in dets {
        let keys: Vec<&str> = d.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(keys.len(), 4, "{keys:?}");
        for k in ["class_id", "class", "confidence", "box"] {
            assert!(d.get(k).is_some(), "missing {k}");
        }
        assert_eq!(d["box"].as_array().unwrap().len(), 4);
    }
    assert!(list[1]["detections"].as_array().unwrap().is_empty());
    let png = image::open(ann.join("giraffe.png")).unwrap();
    assert_eq!((png.width(), png.height()), (300, 300));
    assert!(ann.join("synth_tiny.png").exists());
}

#[test]
fn a_bad_image_is_an_error_that_names_it() {
    let dir = scratch("cli-bad");
    let bad = dir.join("broken.jpg");
    std::fs::write(&bad, b"\xff\xd8\xff\xe0 truncated").unwrap();
    let json = dir.join("out.json");
    let out = Command::new(detect_bin())
        .arg("--weights")
        .arg(yolov5s_weights())
        .arg("--json")
        .arg(&json)
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.jpg"), "{err}");
    assert!(!json.exists(), "no JSON for a failed run");
}
