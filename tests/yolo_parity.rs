//! Parity with the ultralytics reference (goldens from tools/make_yolo_goldens.py).

mod common;

use common::*;
use usv_vision::imageio::load_rgb;
use usv_vision::yolo::{Detector, Yolov5};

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
    let device = usv_vision::device::select_device("cpu").unwrap();
    let detector = Detector::load(yolov5s_weights(), &device).unwrap();
    let matched = check_detections(
        &detector,
        &fixture("yolo/detections.json"),
        &fixture("yolo/images"),
    );
    assert!(matched >= 30, "only {matched} golden detections checked");
}

/// bf16 on the CPU core: the same detections as detect.py's f32 ones (count and classes),
/// confidence within 0.03 and IoU at least 0.95 (issue #18's bounds; measured: within 0.005,
/// and 0.99 and more, the smallest box, 3 x 6 px, at 0.993).
#[test]
fn bf16_detections_match_detect_py_in_count_class_and_confidence() {
    use usv_vision::precision::Precision;
    let device = usv_vision::device::select_device("cpu").unwrap();
    let detector = Detector::load(yolov5s_weights(), &device)
        .unwrap()
        .with_precision(Precision::Bf16)
        .unwrap();
    assert_eq!(detector.precision(), Precision::Bf16);
    let matched = check_detections_within(
        &detector,
        &fixture("yolo/detections.json"),
        &fixture("yolo/images"),
        (0.95, 0.03),
    );
    assert!(matched >= 30, "only {matched} golden detections checked");
}

/// With one malloc arena the forward pass runs on the CPU pool's first thread whoever calls it
/// (`usv_vision::cpu::malloc_for_the_pool`, `on_pool`): the same rows bit for bit from the main
/// thread, from that thread itself, from another of the pool's and from a thread of the
/// caller's own; and a bf16 detector's choice travels with it (its rows are not the f32 ones).
#[test]
fn a_forward_pass_gives_the_same_rows_from_any_calling_thread_and_keeps_its_precision() {
    use usv_vision::precision::Precision;
    // This test binary's other tests then run their passes on the pool too: the same outputs.
    usv_vision::cpu::malloc_for_the_pool();
    let device = usv_vision::device::select_device("cpu").unwrap();
    let image = load_rgb(fixture("yolo/images/giraffe.png")).unwrap();
    let f32_detector = Detector::load(yolov5s_weights(), &device).unwrap();
    let bf16_detector = Detector::load(yolov5s_weights(), &device)
        .unwrap()
        .with_precision(Precision::Bf16)
        .unwrap();
    let mut rows = Vec::new();
    for detector in [&f32_detector, &bf16_detector] {
        let rows_of = || detector.predict(&image).unwrap().0;
        let here = rows_of();
        let on_first = usv_vision::cpu::on_pool(rows_of);
        let on_other = rayon::broadcast(|ctx| (ctx.index() == 1).then(rows_of))
            .into_iter()
            .flatten()
            .next();
        let own_thread = std::thread::scope(|s| s.spawn(rows_of).join().unwrap());
        assert!(
            here == on_first && here == own_thread,
            "{:?}",
            detector.precision()
        );
        if rayon::current_num_threads() > 1 {
            assert!(
                on_other.as_ref() == Some(&here),
                "{:?}",
                detector.precision()
            );
        }
        rows.push(here);
    }
    let differ = rows[0].iter().zip(&rows[1]).filter(|(a, b)| a != b).count();
    assert!(
        differ > rows[0].len() / 10,
        "bf16 rows equal f32's: {differ} of {} differ",
        rows[0].len()
    );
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

/// f16 on wgpu (lavapipe in CI): yolov5s's decoded head against PyTorch's f32 output, and the
/// detector's detections against the CPU's, within what half precision keeps; refused on the
/// CPU backends.
#[test]
fn f16_on_wgpu_stays_within_half_precision_of_pytorch() {
    use usv_vision::precision::{Precision, cast};
    let cpu = usv_vision::device::select_device("cpu").unwrap();
    let err = Detector::load(yolov5s_weights(), &cpu)
        .unwrap()
        .with_precision(Precision::F16)
        .unwrap_err();
    assert!(err.to_string().contains("wgpu only"), "{err}");
    let Some(device) = wgpu_f16_device("f16 on wgpu") else {
        return;
    };
    // The decoded head on the golden input: boxes (pixels) and scores ([0, 1]).
    let meta: RawMeta =
        serde_json::from_str(&std::fs::read_to_string(fixture("yolo/raw_s.json")).unwrap())
            .unwrap();
    let want = read_f32_file(&fixture("yolo/raw_s.bin"));
    let model = cast(
        Yolov5::load(yolov5s_weights(), &device)
            .unwrap()
            .model
            .fuse(),
        Precision::F16,
        &device,
    )
    .unwrap();
    let [_, c, h, w] = meta.input;
    let x = Precision::F16.apply(pattern_input(c, h, w, &device));
    let got = model.forward(x).unwrap().try_into_vec_as::<f32>().unwrap();
    let no = meta.shape[2];
    let (mut boxes, mut scores) = (0f32, 0f32);
    for (a, b) in got.chunks_exact(no).zip(want.chunks_exact(no)) {
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            let d = (x - y).abs();
            if i < 4 {
                boxes = boxes.max(d);
            } else {
                scores = scores.max(d);
            }
        }
    }
    eprintln!("yolov5s f16 on wgpu: boxes max abs diff {boxes:.3e} px, scores {scores:.3e}");
    // Measured on lavapipe: 1.5 px (1 % of the boxes' range, 160 px) and 0.025 (f16 keeps 11
    // significant bits, and the head's sums run over up to 4608 products); twice that is the
    // bound.
    let range = meta.max - meta.min;
    assert!(boxes <= 2e-2 * range, "boxes differ by {boxes} px");
    assert!(scores <= 5e-2, "scores differ by {scores}");
    // The detector end to end, against the CPU's f32 detections.
    let image = load_rgb(fixture("yolo/images/giraffe.png")).unwrap();
    let reference = Detector::load(yolov5s_weights(), &cpu)
        .unwrap()
        .detect(&image)
        .unwrap();
    let half = Detector::load(yolov5s_weights(), &device)
        .unwrap()
        .with_precision(Precision::F16)
        .unwrap();
    assert_eq!(half.precision(), Precision::F16);
    let dets = half.detect(&image).unwrap();
    assert_eq!(dets.len(), reference.len(), "{dets:?} vs {reference:?}");
    for (a, b) in dets.iter().zip(&reference) {
        assert_eq!(a.class_id, b.class_id);
        assert!(
            iou(&a.bbox, &b.bbox) > 0.95 && (a.confidence - b.confidence).abs() < 5e-2,
            "{a:?} vs {b:?}"
        );
    }
}
