//! Parity with the ultralytics reference (goldens from tools/make_yolo_goldens.py).

mod common;

use common::*;
use serde::Deserialize;
use sha2::{Digest, Sha256};
use usv_vision::imageio::load_rgb;
use usv_vision::yolo::{Detector, Letterbox, Yolov5};

#[derive(Deserialize)]
struct Golden {
    images: Vec<GoldenImage>,
}

#[derive(Deserialize)]
struct GoldenImage {
    image: String,
    width: u32,
    height: u32,
    rgb_sha256: String,
    input_shape: [u32; 2],
    input_sha256: String,
    detections: Vec<GoldenDet>,
}

#[derive(Deserialize, Debug)]
struct GoldenDet {
    class_id: usize,
    confidence: f32,
    #[serde(rename = "box")]
    bbox: [f32; 4],
}

fn sha(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

#[test]
fn raw_head_output_matches_pytorch_on_every_backend() {
    for (backend, device) in backends() {
        let loaded = Yolov5::load(yolov5s_weights(), &device).unwrap();
        check_raw(
            &loaded.model,
            &device,
            "raw_s",
            &format!("yolov5s on {backend}"),
        );
        // The inference form the detector runs: norms folded, the CPU core on flex.
        check_raw(
            &loaded.model.fuse(),
            &device,
            "raw_s",
            &format!("yolov5s fused on {backend}"),
        );
    }
}

#[test]
fn detections_match_detect_py() {
    let golden: Golden =
        serde_json::from_str(&std::fs::read_to_string(fixture("yolo/detections.json")).unwrap())
            .unwrap();
    let device = usv_vision::device::select_device("cpu").unwrap();
    let detector = Detector::load(yolov5s_weights(), &device).unwrap();
    let mut matched = 0;
    for g in &golden.images {
        let image = load_rgb(fixture(&format!("yolo/images/{}", g.image))).unwrap();
        assert_eq!(
            (image.width(), image.height()),
            (g.width, g.height),
            "{}",
            g.image
        );
        assert_eq!(
            sha(image.as_raw()),
            g.rgb_sha256,
            "{}: pixels differ from cv2.imread's",
            g.image
        );
        let (boxed, _) = Letterbox::default().apply(&image).unwrap();
        assert_eq!(
            [boxed.height(), boxed.width()],
            g.input_shape,
            "{}: letterbox shape",
            g.image
        );
        assert_eq!(
            sha(boxed.as_raw()),
            g.input_sha256,
            "{}: letterboxed pixels differ",
            g.image
        );

        let ours = detector.detect(&image).unwrap();
        assert_eq!(
            ours.len(),
            g.detections.len(),
            "{}: {} detections, reference has {}:\nours {ours:#?}\nreference {:#?}",
            g.image,
            ours.len(),
            g.detections.len(),
            g.detections
        );
        for want in &g.detections {
            let best = ours
                .iter()
                .filter(|d| d.class_id == want.class_id)
                .max_by(|a, b| iou(&a.bbox, &want.bbox).total_cmp(&iou(&b.bbox, &want.bbox)))
                .unwrap_or_else(|| panic!("{}: no detection of class {}", g.image, want.class_id));
            let overlap = iou(&best.bbox, &want.bbox);
            assert!(
                overlap >= 0.99,
                "{}: {want:?} best IoU {overlap}: {best:?}",
                g.image
            );
            assert!(
                (best.confidence - want.confidence).abs() <= 1e-3,
                "{}: confidence {} vs {}",
                g.image,
                best.confidence,
                want.confidence
            );
            matched += 1;
        }
        // Sorted by confidence, best first.
        assert!(ours.windows(2).all(|w| w[0].confidence >= w[1].confidence));
    }
    assert!(matched >= 30, "only {matched} golden detections checked");
}

#[test]
fn every_backend_gives_the_same_detections() {
    let image = load_rgb(fixture("yolo/images/giraffe.png")).unwrap();
    let mut first: Option<Vec<usv_vision::yolo::Detection>> = None;
    for (backend, device) in backends() {
        let detector = Detector::load(yolov5s_weights(), &device).unwrap();
        let dets = detector.detect(&image).unwrap();
        assert!(!dets.is_empty(), "{backend}: nothing detected");
        match &first {
            None => first = Some(dets),
            Some(f) => {
                assert_eq!(f.len(), dets.len(), "{backend}");
                for (a, b) in f.iter().zip(&dets) {
                    assert_eq!(a.class_id, b.class_id, "{backend}");
                    assert!(
                        iou(&a.bbox, &b.bbox) > 0.999 && (a.confidence - b.confidence).abs() < 1e-4,
                        "{backend}: {a:?} vs {b:?}"
                    );
                }
            }
        }
    }
}
