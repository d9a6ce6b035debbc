//! Bounded resources and output safety: oversized inputs are refused with an error before
//! anything is allocated for them, and every command the servo emits is finite and within the
//! thrust limits whatever the detector returned.

mod common;

use std::collections::HashMap;

use image::RgbImage;
use usv_vision::Error;
use usv_vision::dehaze::{
    DarkChannelPrior, DcpConfig, Dehaze, GanDehazer, Generator, GeneratorConfig,
};
use usv_vision::device::select_device;
use usv_vision::imageio::decode_rgb;
use usv_vision::servo::{MAX_PENDING_EVENTS, Odometry, Servo, ServoConfig, ThrustAllocator};
use usv_vision::weights::{WeightsFile, write_safetensors};
use usv_vision::yolo::{Detection, Detector, Letterbox, Yolov5, Yolov5Config};

use common::*;

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 == 1 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A PNG whose header claims `w x h` but carries no pixel data.
fn png_header(w: u32, h: u32) -> Vec<u8> {
    let mut body = b"IHDR".to_vec();
    body.extend(w.to_be_bytes());
    body.extend(h.to_be_bytes());
    body.extend([8, 2, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    // IHDR, a tiny IDAT (a zlib stream of nothing) and IEND.
    for body in [
        body,
        b"IDAT\x78\x9c\x03\x00\x00\x00\x00\x01".to_vec(),
        b"IEND".to_vec(),
    ] {
        out.extend((body.len() as u32 - 4).to_be_bytes());
        out.extend(&body);
        out.extend(crc32(&body).to_be_bytes());
    }
    out
}

#[test]
fn an_image_header_claiming_huge_dimensions_is_refused_before_decoding() {
    let e = decode_rgb(&png_header(200_000, 200_000), 40_000_000).unwrap_err();
    assert!(
        matches!(
            e,
            Error::TooLarge {
                found: 40_000_000_000,
                limit: 40_000_000,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("200000x200000"), "{e}");
    // The same file from disk names the file.
    let dir = scratch("huge-png");
    let p = dir.join("claims.png");
    std::fs::write(&p, png_header(100_000, 100_000)).unwrap();
    let e = usv_vision::imageio::load_rgb(&p).unwrap_err().to_string();
    assert!(
        e.contains("claims.png") && e.contains("above the limit"),
        "{e}"
    );
}

#[test]
fn a_weights_header_claiming_huge_tensors_is_rejected_before_allocation() {
    // 40 GB claimed, 8 bytes present.
    let header = br#"{"model.0.conv.weight":{"dtype":"F32","shape":[100000,100000],"data_offsets":[0,40000000000]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend([0u8; 8]);
    let e = WeightsFile::from_bytes("claims.safetensors", bytes).unwrap_err();
    assert!(matches!(e, Error::CorruptWeights { .. }), "{e}");
    // A file over the size limit is not even read.
    let dir = scratch("big-weights");
    let p = dir.join("big.safetensors");
    std::fs::write(&p, vec![0u8; 4096]).unwrap();
    let e = WeightsFile::open_with_limit(&p, 1024).unwrap_err();
    assert!(
        matches!(
            e,
            Error::TooLarge {
                found: 4096,
                limit: 1024,
                unit: "bytes",
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn a_config_far_larger_than_its_file_is_refused_before_the_model_is_built() {
    // A real stem tensor and metadata claiming width 16 and 100000 classes.
    let dir = scratch("huge-config");
    let p = dir.join("huge.safetensors");
    let tensors = vec![
        (
            "model.0.conv.weight".to_string(),
            vec![8, 3, 6, 6],
            vec![0.1f32; 8 * 3 * 36],
        ),
        (
            "model.24.m.0.weight".to_string(),
            vec![18, 32, 1, 1],
            vec![0.1f32; 18 * 32],
        ),
    ];
    let config = r#"{"depth_multiple": 1.0, "width_multiple": 16.0, "nc": 100000, "anchors": [[10,13,16,30,33,23],[30,61,62,45,59,119],[116,90,156,198,373,326]]}"#;
    let names: Vec<String> = (0..100_000).map(|i| format!("c{i}")).collect();
    let meta = HashMap::from([
        ("usv_vision.model".to_string(), "yolov5".to_string()),
        ("usv_vision.config".to_string(), config.to_string()),
        (
            "usv_vision.names".to_string(),
            serde_json::to_string(&names).unwrap(),
        ),
    ]);
    write_safetensors(&p, &tensors, meta, false).unwrap();
    let e = Yolov5::load(&p, &select_device("cpu").unwrap()).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(e, Error::WrongModel { .. }) && msg.contains("needs about"),
        "{msg}"
    );
    // The estimate is close for the real family (published 1.9 / 7.2 / 21.2 / 46.5 / 86.7 M).
    for (preset, published) in [
        ("n", 1.9e6),
        ("s", 7.2e6),
        ("m", 21.2e6),
        ("l", 46.5e6),
        ("x", 86.7e6),
    ] {
        let est = Yolov5Config::preset(preset).unwrap().approx_params();
        assert!(
            (est / published - 1.0).abs() < 0.1,
            "{preset}: {est} vs {published}"
        );
    }
}

#[test]
fn frames_above_the_pixel_limits_are_refused_by_detector_and_dehazers() {
    let device = select_device("cpu").unwrap();
    let mut detector = Detector::load(yolov5s_weights(), &device).unwrap();
    detector.config.max_pixels = 10_000;
    let frame = RgbImage::new(200, 100);
    let e = detector.detect(&frame).unwrap_err();
    assert!(
        matches!(
            e,
            Error::TooLarge {
                found: 20_000,
                limit: 10_000,
                ..
            }
        ),
        "{e}"
    );
    detector.config.max_pixels = u64::MAX;
    detector.config.letterbox = Letterbox::fixed(100_000);
    assert!(matches!(
        detector.detect(&frame),
        Err(Error::TooLarge { .. })
    ));
    let dcp = DarkChannelPrior {
        config: DcpConfig {
            max_pixels: 1000,
            ..DcpConfig::default()
        },
    };
    assert!(matches!(dcp.dehaze(&frame), Err(Error::TooLarge { .. })));
    let mut gan = GanDehazer::new(GeneratorConfig::new().init(&device), &device);
    gan.max_pixels = 64 * 64;
    assert!(matches!(
        gan.dehaze(&RgbImage::new(96, 64)),
        Err(Error::TooLarge { .. })
    ));
    let _: Option<Generator> = None;
}

fn det(confidence: f32, bbox: [f32; 4]) -> Detection {
    Detection {
        class_id: 8,
        class_name: "boat".into(),
        confidence,
        bbox,
    }
}

#[test]
fn every_command_is_finite_and_within_limits_whatever_the_detector_says() {
    let limits = ThrustAllocator::default();
    let inf = f32::INFINITY;
    let nan = f32::NAN;
    let big = 1e30f32;
    let boxes: Vec<Vec<Detection>> = vec![
        vec![],
        vec![det(0.9, [nan, nan, nan, nan])],
        vec![det(0.9, [-inf, -inf, inf, inf])],
        vec![det(nan, [100.0, 100.0, 200.0, 200.0])],
        vec![det(inf, [100.0, 100.0, 200.0, 200.0])],
        vec![det(-1.0, [100.0, 100.0, 200.0, 200.0])],
        vec![det(0.9, [300.0, 300.0, 100.0, 100.0])],
        vec![det(0.9, [5.0, 5.0, 5.0, 5.0])],
        vec![det(0.9, [-big, -big, big, big])],
        vec![det(0.9, [big, 0.0, big * 1.0001, 1.0])],
        vec![det(0.9, [-1e6, 239.0, -1e6 + 1.0, 241.0])],
        vec![det(0.9, [0.0, 0.0, 1e-30, 1e-30])],
        vec![det(0.9, [0.0, 0.0, 640.0, 480.0])],
        (0..5000)
            .map(|i| {
                det(
                    0.3 + (i % 7) as f32 * 0.1,
                    [i as f32 % 640.0, 10.0, i as f32 % 640.0 + 3.0, 20.0],
                )
            })
            .collect(),
    ];
    let frames = [(1, 1), (640, 480), (u32::MAX, u32::MAX)];
    let odometry = [
        Odometry::default(),
        Odometry {
            yaw_rate_rps: big,
            surge_mps: -big,
        },
        Odometry {
            yaw_rate_rps: -3.0,
            surge_mps: 50.0,
        },
    ];
    let dts = [1e-9f32, 1e-3, 0.05, 10.0, 1e6];
    let mut commands = 0;
    for (i, dets) in boxes.iter().enumerate() {
        for &frame in &frames {
            for odo in odometry {
                for &dt in &dts {
                    let mut servo = Servo::new(ServoConfig::default()).unwrap();
                    for step in 0..6 {
                        // Alternate the pathological frame with a normal one and with nothing.
                        let seen: &[Detection] = match step % 3 {
                            0 => dets,
                            1 => &boxes[12],
                            _ => &[],
                        };
                        servo.observe(seen, frame).unwrap();
                        let c = servo.step(odo, dt).unwrap();
                        assert!(
                            c.is_safe(&limits),
                            "case {i} frame {frame:?} {odo:?} dt {dt}: {c:?}"
                        );
                        commands += 1;
                    }
                }
            }
        }
    }
    assert_eq!(commands, boxes.len() * 3 * 3 * 5 * 6);
    // Events pile up only to a bound when nobody drains them.
    let mut servo = Servo::new(ServoConfig::default()).unwrap();
    let small = [det(0.9, [300.0, 230.0, 340.0, 250.0])];
    for _ in 0..2000 {
        servo.observe(&small, (640, 480)).unwrap();
        servo.step(Odometry::default(), 0.05).unwrap();
        servo.observe(&[], (640, 480)).unwrap();
        servo.step(Odometry::default(), 0.05).unwrap();
    }
    assert_eq!(servo.take_events().len(), MAX_PENDING_EVENTS);
}
