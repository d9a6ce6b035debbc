//! Shared helpers of the integration tests: fixtures, the reference weights, backends.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use serde::Deserialize;
use usv_vision::device::Backend;
use usv_vision::yolo::Yolov5;

#[path = "scratch.rs"]
mod scratch_dir;
pub use scratch_dir::{Scratch, scratch};

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A file under tests/fixtures.
pub fn fixture(rel: &str) -> PathBuf {
    root().join("tests/fixtures").join(rel)
}

/// weights/yolov5s.safetensors, which the README's set-up (tools/fetch_yolov5s.sh) writes.
pub fn yolov5s_weights() -> PathBuf {
    let p = root().join("weights/yolov5s.safetensors");
    assert!(
        p.exists(),
        "{} is missing: run `bash tools/fetch_yolov5s.sh` (the README's test command does)",
        p.display()
    );
    p
}

/// A directory for files a whole test process shares (written once, read by several tests):
/// one per name, reused by every run instead of one per process, so none piles up.
pub fn shared_scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("usv-vision-test-shared-{name}"));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The deterministic input `tools/make_yolo_goldens.py` feeds the reference.
pub fn pattern_input(c: usize, h: usize, w: usize, device: &Device) -> Tensor<4> {
    let mut v = Vec::with_capacity(c * h * w);
    for ci in 0..c as u64 {
        for hi in 0..h as u64 {
            for wi in 0..w as u64 {
                let x = (ci * 7919 + hi * 104729 + wi * 31337).wrapping_mul(2654435761) % (1 << 32);
                v.push((x >> 24) as f32 / 255.0);
            }
        }
    }
    Tensor::from_data(TensorData::new(v, [1, c, h, w]), device)
}

/// A little-endian f32 file.
pub fn read_f32_file(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// Whether `USV_REQUIRE_WGPU=1` (CI) turns a skipped wgpu test into a failure.
pub fn wgpu_required() -> bool {
    std::env::var("USV_REQUIRE_WGPU").as_deref() == Ok("1")
}

/// Skips (with a note) what `what` needs and this machine lacks, or fails under
/// `USV_REQUIRE_WGPU=1`.
pub fn skip_wgpu(what: &str, why: &str) {
    assert!(
        !wgpu_required(),
        "USV_REQUIRE_WGPU=1 but {what} cannot run: {why}"
    );
    eprintln!("skipping {what}: {why}");
}

/// The backends to check: every one compiled in, with the wgpu adapter named in the test's
/// output. wgpu is skipped (with a note) where no adapter exists, unless `USV_REQUIRE_WGPU=1`
/// (CI) makes that a failure.
pub fn backends() -> Vec<(Backend, Device)> {
    let mut out = Vec::new();
    for b in Backend::VALUES.iter().copied().filter(|b| b.is_compiled()) {
        match b.device() {
            Ok(d) => {
                if let Some(adapter) = usv_vision::device::adapter(&d) {
                    eprintln!("{b}: adapter {adapter}");
                }
                out.push((b, d));
            }
            Err(e) if b == Backend::Wgpu => skip_wgpu("wgpu", &e.to_string()),
            Err(e) => panic!("backend {b}: {e}"),
        }
    }
    if wgpu_required() {
        assert!(
            out.iter().any(|(b, _)| *b == Backend::Wgpu),
            "USV_REQUIRE_WGPU=1 but wgpu is not compiled in"
        );
    }
    out
}

/// The wgpu device of [`backends`], or `None` (with a note) where it is skipped.
pub fn wgpu_device(what: &str) -> Option<Device> {
    let found = backends()
        .into_iter()
        .find_map(|(b, d)| (b == Backend::Wgpu).then_some(d));
    if found.is_none() {
        eprintln!("skipping {what}: no wgpu adapter");
    }
    found
}

/// The wgpu device where its adapter computes in f16, or `None` (with a note saying which
/// adapter lacks it) where `what` is skipped; a failure under `USV_REQUIRE_WGPU=1`.
pub fn wgpu_f16_device(what: &str) -> Option<Device> {
    let device = wgpu_device(what)?;
    let adapter = usv_vision::device::adapter(&device).expect("opened by select_device");
    if adapter.shader_f16 {
        return Some(device);
    }
    skip_wgpu(what, &format!("adapter {adapter} has no shader-f16"));
    None
}

/// Max abs difference between two equally long slices.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// IoU of two `[x1, y1, x2, y2]` boxes.
pub fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |r: &[f32; 4]| (r[2] - r[0]) * (r[3] - r[1]);
    inter / (area(a) + area(b) - inter)
}

#[derive(Deserialize)]
pub struct RawMeta {
    pub input: [usize; 4],
    pub shape: Vec<usize>,
    pub min: f32,
    pub max: f32,
}

/// Compares a model's decoded output with a golden file: max abs diff within 1e-4 of the range.
pub fn check_raw(model: &Yolov5, device: &burn::tensor::Device, golden: &str, label: &str) {
    let meta: RawMeta = serde_json::from_str(
        &std::fs::read_to_string(fixture(&format!("yolo/{golden}.json"))).unwrap(),
    )
    .unwrap();
    let want = read_f32_file(&fixture(&format!("yolo/{golden}.bin")));
    let [_, c, h, w] = meta.input;
    let out = model.forward(pattern_input(c, h, w, device)).unwrap();
    assert_eq!(out.dims().to_vec(), meta.shape, "{label}: output shape");
    let got = out.try_into_vec_as::<f32>().unwrap();
    let diff = max_abs_diff(&got, &want);
    let tol = 1e-4 * (meta.max - meta.min);
    eprintln!("{label}: max abs diff {diff:.3e} (tolerance {tol:.3e})");
    assert!(diff <= tol, "{label}: max abs diff {diff} > {tol}");
    // Objectness and class probabilities on their own [0, 1] range: the same 1e-4 bound.
    let no = meta.shape[2];
    let score_diff = got
        .chunks_exact(no)
        .zip(want.chunks_exact(no))
        .flat_map(|(a, b)| a[4..].iter().zip(&b[4..]).map(|(x, y)| (x - y).abs()))
        .fold(0.0f32, f32::max);
    eprintln!("{label}: scores max abs diff {score_diff:.3e}");
    assert!(score_diff <= 1e-4, "{label}: scores differ by {score_diff}");
}

/// A golden output: its `.json` (shape, range) and `.bin` (f32 values).
#[derive(Deserialize)]
pub struct GoldenMeta {
    pub shape: Vec<usize>,
    pub min: f32,
    pub max: f32,
}

/// Compares values with a golden `.bin` under tests/fixtures: max abs diff <= `tol`.
pub fn check_golden(got: &[f32], rel: &str, tol: f32, label: &str) {
    let meta: GoldenMeta =
        serde_json::from_str(&std::fs::read_to_string(fixture(&format!("{rel}.json"))).unwrap())
            .unwrap();
    let want = read_f32_file(&fixture(&format!("{rel}.bin")));
    assert_eq!(
        got.len(),
        meta.shape.iter().product::<usize>(),
        "{label}: element count"
    );
    let diff = max_abs_diff(got, &want);
    eprintln!(
        "{label}: max abs diff {diff:.3e} (range {:.3}..{:.3}, tolerance {tol:.1e})",
        meta.min, meta.max
    );
    assert!(diff <= tol, "{label}: max abs diff {diff} > {tol}");
}

/// The dehazing tests' input: the same pattern mapped to [-1, 1].
pub fn unit_pattern(c: usize, h: usize, w: usize, device: &Device) -> Tensor<4> {
    pattern_input(c, h, w, device)
        .mul_scalar(2.0)
        .sub_scalar(1.0)
}

/// Writes the seeded (PyTorch-reproducible) weights of a module to a safetensors file.
pub fn write_seeded<M: burn::module::Module>(
    module: &M,
    names: &impl usv_vision::weights::TorchNames,
    family: &str,
    path: &Path,
) {
    let tensors = usv_vision::weights::seeded::state_dict(module, names);
    let meta = [("usv_vision.model".to_string(), family.to_string())].into();
    usv_vision::weights::write_safetensors(path, &tensors, meta, false).unwrap();
}

/// An example binary cargo built beside the integration tests.
pub fn example_bin(name: &str) -> PathBuf {
    // Integration tests live in target/<profile>/deps; cargo builds examples beside them.
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().parent().unwrap();
    let bin = dir
        .join("examples")
        .join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(bin.exists(), "{} not built", bin.display());
    bin
}

/// A tiny paired dataset in the USV_Dataset layout, from fixture photos and synthetic fog.
pub fn tiny_dataset(dir: &Path) {
    std::fs::create_dir_all(dir.join("Clear")).unwrap();
    std::fs::create_dir_all(dir.join("Hazed")).unwrap();
    for (n, name) in [(1, "giraffe.png"), (2, "horses.png"), (3, "person.png")] {
        let clear = usv_vision::imageio::load_rgb(fixture(&format!("yolo/images/{name}"))).unwrap();
        let clear = image::imageops::resize(&clear, 96, 80, image::imageops::FilterType::Triangle);
        let depth = usv_vision::haze::Depth::Map(vec![120.0; 96 * 80]);
        let haze = usv_vision::haze::HazeConfig::new(usv_vision::haze::Weather::Fog, 200.0);
        let hazy = usv_vision::haze::synthesize(&clear, &depth, &haze)
            .unwrap()
            .image;
        clear
            .save(dir.join(format!("Clear/{n}_indoor_GT.jpg")))
            .unwrap();
        hazy.save(dir.join(format!("Hazed/{n}_indoor_hazy.jpg")))
            .unwrap();
    }
}

/// Where each training test starts: a scratch folder `name` holding [`tiny_dataset`] under
/// `data/`, that data set opened whole, and the CPU device.
pub fn tiny_training_set(name: &str) -> (Scratch, usv_vision::train::data::PairedDataset, Device) {
    let dir = scratch(name);
    tiny_dataset(&dir.join("data"));
    let data = usv_vision::train::data::PairedDataset::open(&dir.join("data"), None, None).unwrap();
    let device = usv_vision::device::select_device("cpu").unwrap();
    (dir, data, device)
}

/// A trainer's generator as one list of values, every tensor of its state (with BatchNorm's
/// running statistics) or, with `trainable_only`, the parameters alone (running statistics
/// move without any gradient).
pub fn generator_values(t: &usv_vision::train::Trainer, trainable_only: bool) -> Vec<f32> {
    use burn::module::Module;
    usv_vision::weights::state_dict(
        &t.generator.valid(),
        &usv_vision::dehaze::generator::GeneratorNames,
    )
    .unwrap()
    .into_iter()
    .filter(|(name, _, _)| !(trainable_only && name.contains("running_")))
    .flat_map(|(_, _, v)| v)
    .collect()
}

/// The paper's data beside the clone (`../shared/data/usv_dataset_train`), or `None` with a
/// note where it is not; a failure under `USV_REQUIRE_SHARED=1` (CI).
pub fn shared_data() -> Option<PathBuf> {
    let data = root().join("../shared/data/usv_dataset_train");
    if data.exists() {
        return Some(data);
    }
    assert!(
        std::env::var("USV_REQUIRE_SHARED").as_deref() != Ok("1"),
        "USV_REQUIRE_SHARED=1 but {} is missing",
        data.display()
    );
    eprintln!(
        "skipping: {} is not beside this clone (the paper's data is not shipped)",
        data.display()
    );
    None
}

/// A finished command's output, after checking that it succeeded (its stderr otherwise).
pub fn succeeded(out: std::process::Output) -> std::process::Output {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A file of detect.py goldens (`tools/make_yolo_goldens.py`, `tools/make_jpeg_goldens.py`).
#[derive(Deserialize)]
pub struct DetectGoldens {
    pub images: Vec<DetectGolden>,
}

/// One image's goldens: cv2.imread's pixels and the letterboxed input (hashes), detect.py's
/// detections.
#[derive(Deserialize)]
pub struct DetectGolden {
    pub image: String,
    pub width: u32,
    pub height: u32,
    pub rgb_sha256: String,
    pub input_shape: [u32; 2],
    pub input_sha256: String,
    pub detections: Vec<GoldenDetection>,
}

/// One of detect.py's detections, boxes in original-image pixels.
#[derive(Deserialize, Debug)]
pub struct GoldenDetection {
    pub class_id: usize,
    pub confidence: f32,
    #[serde(rename = "box")]
    pub bbox: [f32; 4],
}

/// Hex SHA-256, as the golden scripts write it.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Checks every image of a goldens file, read from `images` (its `image` names relative to
/// it), against detect.py: cv2's pixels bit for bit, the letterboxed input bit for bit, the
/// same number of detections, each matched at IoU >= 0.99 and within 1e-3 of its confidence.
/// Returns how many detections were matched.
pub fn check_detections(
    detector: &usv_vision::yolo::Detector,
    goldens: &Path,
    images: &Path,
) -> usize {
    check_detections_within(detector, goldens, images, (0.99, 1e-3))
}

/// [`check_detections`] with each golden's best match held to `(min_iou, max_confidence_diff)`.
pub fn check_detections_within(
    detector: &usv_vision::yolo::Detector,
    goldens: &Path,
    images: &Path,
    (min_iou, max_confidence_diff): (f32, f32),
) -> usize {
    use usv_vision::imageio::load_rgb;
    use usv_vision::yolo::Letterbox;
    let golden: DetectGoldens =
        serde_json::from_str(&std::fs::read_to_string(goldens).unwrap()).unwrap();
    let mut matched = 0;
    for g in &golden.images {
        let image = load_rgb(images.join(&g.image)).unwrap();
        assert_eq!(
            (image.width(), image.height()),
            (g.width, g.height),
            "{}",
            g.image
        );
        assert_eq!(
            sha256_hex(image.as_raw()),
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
            sha256_hex(boxed.as_raw()),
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
                overlap >= min_iou,
                "{}: {want:?} best IoU {overlap}: {best:?}",
                g.image
            );
            assert!(
                (best.confidence - want.confidence).abs() <= max_confidence_diff,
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
    matched
}
