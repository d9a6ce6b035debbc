//! The dehazing GAN against the PyTorch reference (tools/make_dehaze_goldens.py), with the
//! seeded weights both sides derive, on every backend.

mod common;

use std::path::PathBuf;
use std::sync::OnceLock;

use common::*;
use usv_vision::dehaze::discriminator::DiscriminatorNames;
use usv_vision::dehaze::generator::GeneratorNames;
use usv_vision::dehaze::{
    Dehaze, Discriminator, DiscriminatorConfig, DiscriminatorHead, GanDehazer, Generator,
    GeneratorConfig, MARGIN, ResizeMode,
};
use usv_vision::device::select_device;
use usv_vision::imageio::load_rgb;
use usv_vision::weights::Family;

/// The seeded generator as a safetensors file, written once per test process.
pub fn seeded_generator() -> PathBuf {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        let path = shared_scratch("seeded-generator").join("generator.safetensors");
        let device = select_device("cpu").unwrap();
        write_seeded(
            &GeneratorConfig::new().init(&device),
            &GeneratorNames,
            Family::Generator.tag(),
            &path,
        );
        path
    })
    .clone()
}

#[test]
fn generator_matches_pytorch_on_every_backend() {
    let weights = seeded_generator();
    for (backend, device) in backends() {
        let g = Generator::load(&weights, &device).unwrap();
        // The checkpoint's form on burn's operations, and the inference form (norms folded,
        // the CPU convolution core on flex) that the dehazer runs.
        for (form, g) in [("", g.clone()), (" (inference form)", g.for_inference())] {
            let y = g.forward(unit_pattern(3, 64, 96, &device)).unwrap();
            assert_eq!(y.dims(), [1, 3, 64, 96]);
            check_golden(
                &y.try_into_vec_as::<f32>().unwrap(),
                "dehaze/generator",
                1e-4,
                &format!("generator{form} on {backend}"),
            );
        }
    }
}

#[test]
fn discriminators_match_pytorch_on_every_backend() {
    let dir = scratch("seeded-disc");
    let cpu = select_device("cpu").unwrap();
    for (head, golden) in [
        (DiscriminatorHead::Patch, "dehaze/disc_patch"),
        (
            DiscriminatorHead::FullyConnected {
                height: 160,
                width: 224,
            },
            "dehaze/disc_fc",
        ),
    ] {
        let config = DiscriminatorConfig::new().with_head(head);
        let path = dir.join(format!("{}.safetensors", golden.replace('/', "_")));
        write_seeded(
            &config.init(&cpu).unwrap(),
            &DiscriminatorNames,
            Family::Discriminator.tag(),
            &path,
        );
        for (backend, device) in backends() {
            let d = Discriminator::load(&path, &config, &device).unwrap();
            let y = d.forward(unit_pattern(3, 160, 224, &device)).unwrap();
            check_golden(
                &y.try_into_vec_as::<f32>().unwrap(),
                golden,
                1e-4,
                &format!("{golden} on {backend}"),
            );
        }
    }
}

#[test]
fn parameter_counts_match_the_reference() {
    let device = select_device("cpu").unwrap();
    assert_eq!(
        GeneratorConfig::new().init(&device).trainable_param_count(),
        29_025_263
    );
    let d = DiscriminatorConfig::new().init(&device).unwrap();
    assert_eq!(usv_vision::weights::trainable_param_count(&d), 2_571_408);
}

fn max_level_diff(a: &image::RgbImage, b: &image::RgbImage) -> u8 {
    assert_eq!(a.dimensions(), b.dimensions());
    a.as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap()
}

#[test]
fn whole_frames_match_the_pytorch_images_within_one_level() {
    let device = select_device("cpu").unwrap();
    let mut gan = GanDehazer::load(seeded_generator(), &device).unwrap();
    let frame = load_rgb(fixture("yolo/images/horses.png")).unwrap();
    for (mode, golden) in [
        (ResizeMode::Reference, "frame_reference.png"),
        (ResizeMode::Pad, "frame_pad.png"),
    ] {
        gan.mode = mode;
        let out = gan.dehaze(&frame).unwrap();
        let want = load_rgb(fixture(&format!("dehaze/{golden}"))).unwrap();
        let d = max_level_diff(&out, &want);
        eprintln!("{mode:?}: max difference {d} levels");
        assert!(d <= 1, "{mode:?}: {d} levels off the PyTorch image");
    }
}

/// `ResizeMode::Margin` is the PyTorch-checked generator (above) on the frame reflected at least
/// `MARGIN` px beyond each edge, up to multiples of 32, cropped back: built here by hand, by
/// mirror coordinates, and run in `Pad` mode, which on multiples of 32 is the generator alone.
#[test]
fn the_margin_mode_is_the_generator_on_the_mirrored_frame_cropped_back() {
    let device = select_device("cpu").unwrap();
    let mut gan = GanDehazer::load(seeded_generator(), &device).unwrap();
    let frame = load_rgb(fixture("yolo/images/horses.png")).unwrap();
    let (w, h) = frame.dimensions();
    let m = MARGIN as u32;
    let outer = |n: u32| (n + 2 * m).div_ceil(32) * 32;
    let (ow, oh) = (outer(w), outer(h));
    let (left, top) = ((ow - w) / 2, (oh - h) / 2);
    assert!(left >= m && top >= m && ow - w - left >= m && oh - h - top >= m);
    let mirror = |i: i64, n: u32| {
        let i = i.unsigned_abs() as u32;
        if i < n { i } else { 2 * (n - 1) - i }
    };
    let canvas = image::RgbImage::from_fn(ow, oh, |x, y| {
        *frame.get_pixel(
            mirror(x as i64 - left as i64, w),
            mirror(y as i64 - top as i64, h),
        )
    });
    gan.mode = ResizeMode::Pad;
    let whole = gan.dehaze(&canvas).unwrap();
    let want = image::imageops::crop_imm(&whole, left, top, w, h).to_image();
    gan.mode = ResizeMode::Margin;
    let got = gan.dehaze(&frame).unwrap();
    eprintln!("{w}x{h} in {ow}x{oh} at ({left}, {top})");
    assert_eq!(max_level_diff(&got, &want), 0);
}

#[test]
fn dehaze_cli_reproduces_the_pytorch_image() {
    let bin = example_bin("dehaze");
    let dir = scratch("dehaze-cli");
    let out = std::process::Command::new(bin)
        .args(["--method", "gan", "--weights"])
        .arg(seeded_generator())
        .args([
            "--device",
            "cpu",
            "--resize-mode",
            "reference",
            "--side-by-side",
            "--output",
        ])
        .arg(&dir)
        .arg(fixture("yolo/images/horses.png"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got = load_rgb(dir.join("horses.png")).unwrap();
    let want = load_rgb(fixture("dehaze/frame_reference.png")).unwrap();
    assert!(max_level_diff(&got, &want) <= 1);
    let compare = load_rgb(dir.join("horses.compare.png")).unwrap();
    assert_eq!(compare.dimensions(), (2 * got.width(), got.height()));
}

/// Max abs difference between the generator `weights` in f16 on `device` (wgpu) and in f32 on
/// the CPU (itself checked against PyTorch above), on an interleaved frame in [-1, 1].
fn f16_against_f32(
    weights: &str,
    frame: &[f32],
    size: (usize, usize),
    device: &burn::tensor::Device,
) -> f32 {
    use usv_vision::dehaze::GanDehazer;
    use usv_vision::precision::Precision;
    let weights = root().join(format!("weights/{weights}.safetensors"));
    let cpu = select_device("cpu").unwrap();
    let reference = GanDehazer::load(&weights, &cpu)
        .unwrap()
        .dehaze_unit(frame, size)
        .unwrap();
    let half = GanDehazer::load(&weights, device)
        .unwrap()
        .with_precision(Precision::F16)
        .unwrap();
    assert_eq!(half.precision(), Precision::F16);
    let got = half.dehaze_unit(frame, size).unwrap();
    max_abs_diff(&got, &reference)
}

/// The shipped fog generator in f16 on wgpu (lavapipe in CI) against the same in f32 on the
/// CPU: within half of an 8-bit level (the output is [-1, 1], a level 2/255). Random weights
/// would not do: their untrained activations are far wider than trained ones, and f16's
/// relative error grows with them.
#[test]
fn the_generator_in_f16_on_wgpu_stays_within_half_a_level() {
    let Some(device) = wgpu_f16_device("f16 on wgpu") else {
        return;
    };
    let cpu = select_device("cpu").unwrap();
    let frame: Vec<f32> = unit_pattern(3, 64, 96, &cpu)
        .permute([0, 2, 3, 1])
        .try_into_vec_as::<f32>()
        .unwrap();
    let diff = f16_against_f32("dehaze-fog", &frame, (96, 64), &device);
    eprintln!("generator in f16 on wgpu: max abs diff {diff:.3e} from f32");
    assert!(diff <= 1.0 / 255.0, "max abs diff {diff}");
}

/// A simulator frame in fog, 256x192 at the VGA camera's focal length, the dhow 100 m off at
/// 110 m of visibility: the kind of frame the fog generators are trained and run on.
fn fog_frame() -> image::RgbImage {
    use usv_vision::haze::{HazeConfig, Weather};
    use usv_vision::sim::{CameraPose, Dhow, DhowConfig, PinholeCamera, Pose, Renderer};
    let vga = PinholeCamera::default();
    let camera = PinholeCamera {
        width: 256,
        height: 192,
        hfov_rad: 2.0 * (128.0 / vga.focal_px()).atan(),
        ..vga
    };
    let pose = CameraPose {
        pose: Pose::default(),
        pitch: 0.0,
        roll: 0.0,
    };
    let target = Pose {
        x: 100.0,
        y: 5.0,
        yaw: 1.2,
    };
    let haze = HazeConfig::new(Weather::Fog, 110.0);
    let dhow = Dhow::new(DhowConfig::default()).unwrap();
    Renderer::new(camera)
        .unwrap()
        .render(&pose, &target, &dhow, Some(&haze), 7)
        .unwrap()
        .image
}

/// The shipped fog generator (`dehaze-fog-t1`) and its start `candidates/dehaze-fog-r1`, neither
/// of which saturates in fog, in f16 on wgpu, on a simulator fog frame: within half an 8-bit
/// level of f32 on the CPU. All in f16, even the first fog generator, which saturated, missed it
/// (4.2e-3); the f16 form computes only its coarse middle in f16 (`generator::F16_LAYERS`).
#[test]
fn fog_generators_in_f16_on_wgpu_stay_within_half_a_level_on_a_fog_frame() {
    let Some(device) = wgpu_f16_device("f16 on wgpu") else {
        return;
    };
    let frame = usv_vision::dehaze::to_unit_range(&fog_frame());
    for name in ["dehaze-fog", "candidates/dehaze-fog-r1"] {
        let diff = f16_against_f32(name, &frame, (256, 192), &device);
        eprintln!("{name} in f16 on wgpu, fog frame: max abs diff {diff:.3e} from f32");
        assert!(diff <= 1.0 / 255.0, "{name}: max abs diff {diff}");
    }
}
