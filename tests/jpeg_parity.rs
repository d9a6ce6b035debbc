//! JPEG frames decoded as `cv2.imread` decodes them, and detected as detect.py detects them
//! (goldens from tools/make_jpeg_goldens.py).

mod common;

use common::*;
use usv_vision::imageio::load_rgb;
use usv_vision::yolo::Detector;

fn detector() -> Detector {
    let device = usv_vision::device::select_device("cpu").unwrap();
    Detector::load(yolov5s_weights(), &device).unwrap()
}

#[test]
fn jpeg_files_decode_and_detect_as_cv2_and_detect_py() {
    // Real photos with their EXIF, every chroma subsampling, grey, progressive, restart
    // markers, partial MCUs, low quality, an EXIF rotation.
    let matched = check_detections(
        &detector(),
        &fixture("jpeg/detections.json"),
        &fixture("jpeg/images"),
    );
    assert!(matched >= 20, "only {matched} golden detections checked");
}

#[test]
fn the_datasets_jpeg_frames_decode_and_detect_as_cv2_and_detect_py() {
    let Some(data) = shared_data() else { return };
    let matched = check_detections(&detector(), &fixture("jpeg/dataset.json"), &data);
    assert!(matched >= 16, "only {matched} golden detections checked");
}

#[test]
fn an_exif_rotation_turns_the_frame() {
    let rotated = load_rgb(fixture("jpeg/images/horses_rotated.jpg")).unwrap();
    assert_eq!(rotated.dimensions(), (213, 320));
}

#[test]
fn a_broken_jpeg_is_an_error_naming_the_file() {
    let dir = scratch("broken-jpeg");
    let good = std::fs::read(fixture("jpeg/images/dog_420.jpg")).unwrap();
    // A header cut short, and one whose frame header is garbage.
    let mut garbled = good.clone();
    let sof = garbled.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    garbled[sof + 5..sof + 9].fill(0);
    for (name, bytes) in [("cut.jpg", &good[..200]), ("garbled.jpg", &garbled[..])] {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        let e = load_rgb(&path).unwrap_err().to_string();
        assert!(e.contains(name), "{e}");
    }
    // Cut inside the scan: libjpeg fills the rest, as cv2 does.
    let path = dir.join("short.jpg");
    std::fs::write(&path, &good[..good.len() * 2 / 3]).unwrap();
    assert_eq!(load_rgb(&path).unwrap().dimensions(), (387, 291));
}

#[test]
fn mutated_jpeg_files_never_panic() {
    let dir = scratch("mutated-jpeg");
    let good = std::fs::read(fixture("jpeg/images/dog_progressive.jpg")).unwrap();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut decoded, mut refused) = (0, 0);
    for i in 0..300 {
        let mut bytes = good.clone();
        // A few bytes set anywhere, the header more often, sometimes a cut.
        for _ in 0..1 + next() % 6 {
            let span = if next() % 2 == 0 { 700 } else { bytes.len() };
            let at = (next() as usize) % span.min(bytes.len());
            bytes[at] = next() as u8;
        }
        if next() % 4 == 0 {
            bytes.truncate(2 + (next() as usize) % bytes.len());
        }
        let path = dir.join(format!("m{i}.jpg"));
        std::fs::write(&path, &bytes).unwrap();
        match load_rgb(&path) {
            Ok(_) => decoded += 1,
            Err(e) => {
                assert!(e.to_string().contains(&format!("m{i}.jpg")), "{e}");
                refused += 1;
            }
        }
    }
    assert!(
        decoded > 0 && refused > 0,
        "{decoded} decoded, {refused} refused"
    );
}
