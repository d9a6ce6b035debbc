//! Entry points for fuzzing, shared by the cargo-fuzz targets in `fuzz/` and the regression
//! tests that replay their corpora (`tests/fuzz_regressions.rs`). Each takes arbitrary bytes,
//! must never panic on them, and panics only when one of the crate's promises is broken: a
//! finite command within the thrust limits, boxes that are finite and ordered, outputs of the
//! size they claim.

use burn::tensor::Device;
use image::{DynamicImage, ImageBuffer, RgbImage};

use crate::dehaze::{Discriminator, DiscriminatorConfig, Generator};
use crate::servo::{Odometry, Pid, PidConfig, Servo, ServoConfig, ThrustAllocator};
use crate::weights::WeightsFile;
use crate::yolo::letterbox::{image_to_tensor, scale_boxes};
use crate::yolo::nms::{NmsConfig, non_max_suppression};
use crate::yolo::weights::read_config;
use crate::yolo::{Detection, Letterbox, Yolov5};

/// Reads little pieces off the input; past its end everything is zero.
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn u8(&mut self) -> u8 {
        match self.0.split_first() {
            Some((b, rest)) => {
                self.0 = rest;
                *b
            }
            None => 0,
        }
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }
    /// Any f32 bit pattern, with the special values made likely.
    fn f32(&mut self) -> f32 {
        match self.u8() % 8 {
            0 => f32::NAN,
            1 => f32::INFINITY,
            2 => f32::NEG_INFINITY,
            3 => 0.0,
            4 => self.u16() as f32 / 64.0 - 256.0,
            _ => f32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()]),
        }
    }
    fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// Safetensors bytes into every model loader: the header, the metadata config, the size
/// guard and the parameter mapping.
pub fn weights(data: &[u8]) {
    let Ok(file) = WeightsFile::from_bytes("fuzz.safetensors", data.to_vec()) else {
        return;
    };
    for name in file.names() {
        if let Ok((values, shape)) = file.read_f32(&name) {
            assert_eq!(
                values.len() as u64,
                shape.iter().map(|&d| d as u64).product::<u64>()
            );
        }
    }
    let device = Device::flex();
    if let Ok((config, names)) = read_config(&file) {
        assert_eq!(names.len(), config.num_classes);
        let _ = Yolov5::load_weights(&file, &config, &device);
    }
    let _ = Generator::load_file(&file, &device);
    let _ = Discriminator::load_file(&file, &DiscriminatorConfig::new(), &device);
}

/// An image of any size and sample format (or an encoded file) through decoding, the
/// conversion to 8-bit RGB, the letterbox, the tensor and the box mapping back.
pub fn letterbox(data: &[u8]) {
    let mut b = Bytes(data);
    let mode = b.u8();
    let image: RgbImage = if mode & 1 == 1 {
        match crate::imageio::decode_rgb(b.0, 1 << 20) {
            Ok(img) => img,
            Err(_) => return,
        }
    } else {
        let (w, h) = (b.u8() as u32 % 97 + 1, b.u8() as u32 % 83 + 1);
        let mut samples = b.0.iter().copied().cycle().chain(std::iter::repeat(0));
        let mut take =
            |n: usize| -> Vec<u8> { (0..n).map(|_| samples.next().unwrap_or(0)).collect() };
        let n = (w * h) as usize;
        let u16s = |v: Vec<u8>| {
            v.chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect::<Vec<_>>()
        };
        let dynamic = match (mode >> 1) % 7 {
            0 => DynamicImage::ImageRgb8(ImageBuffer::from_raw(w, h, take(n * 3)).expect("sized")),
            1 => DynamicImage::ImageLuma8(ImageBuffer::from_raw(w, h, take(n)).expect("sized")),
            2 => DynamicImage::ImageRgba8(ImageBuffer::from_raw(w, h, take(n * 4)).expect("sized")),
            3 => {
                DynamicImage::ImageLumaA8(ImageBuffer::from_raw(w, h, take(n * 2)).expect("sized"))
            }
            4 => DynamicImage::ImageLuma16(
                ImageBuffer::from_raw(w, h, u16s(take(n * 2))).expect("sized"),
            ),
            5 => DynamicImage::ImageRgba16(
                ImageBuffer::from_raw(w, h, u16s(take(n * 8))).expect("sized"),
            ),
            _ => {
                let f: Vec<f32> = take(n * 12)
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
                DynamicImage::ImageRgb32F(ImageBuffer::from_raw(w, h, f).expect("sized"))
            }
        };
        crate::imageio::to_rgb8(dynamic)
    };
    let lb = Letterbox {
        new_shape: (b.u16() as u32 % 700, b.u16() as u32 % 700),
        auto: b.u8() & 1 == 1,
        scale_up: b.u8() & 1 == 1,
        stride: b.u8() as u32 % 65,
        color: b.u8(),
    };
    let Ok((boxed, info)) = lb.apply(&image) else {
        return;
    };
    assert_eq!((boxed.height(), boxed.width()), info.input);
    assert_eq!(info.original, (image.height(), image.width()));
    let (nh, nw) = lb.new_shape;
    assert!(
        info.input.0 <= nh.max(1) && info.input.1 <= nw.max(1),
        "{lb:?} {info:?}"
    );
    if lb.auto {
        // detect.py's minimum rectangle: what is left of the target is whole strides.
        assert_eq!((nh - info.input.0) % lb.stride, 0, "{lb:?} {info:?}");
        assert_eq!((nw - info.input.1) % lb.stride, 0, "{lb:?} {info:?}");
    } else {
        assert_eq!(info.input, lb.new_shape, "{lb:?} {info:?}");
    }
    let t = image_to_tensor(&boxed, &Device::flex());
    assert_eq!(
        t.dims(),
        [1, 3, info.input.0 as usize, info.input.1 as usize]
    );
    let mut boxes = [
        [b.f32(), b.f32(), b.f32(), b.f32()],
        [0.0, 0.0, info.input.1 as f32, info.input.0 as f32],
    ];
    scale_boxes(&info, &mut boxes);
    let [x1, y1, x2, y2] = boxes[1];
    assert!(
        x1 >= 0.0 && y1 >= 0.0 && x2 <= image.width() as f32 && y2 <= image.height() as f32,
        "{boxes:?}"
    );
}

/// Arbitrary rows (NaN, infinities, inverted boxes) and thresholds through NMS.
pub fn nms(data: &[u8]) {
    let mut b = Bytes(data);
    let no = 6 + b.u8() as usize % 8;
    let cfg = NmsConfig {
        conf_threshold: b.f32(),
        iou_threshold: b.f32(),
        max_det: b.u8() as usize % 50,
        max_nms: b.u16() as usize % 600,
        agnostic: b.u8() & 1 == 1,
        classes: (b.u8() & 1 == 1).then(|| vec![b.u8() as usize % 4]),
    };
    let mut rows = Vec::new();
    while !b.is_empty() && rows.len() < 4096 {
        rows.push(b.f32());
    }
    let out = non_max_suppression(&rows, no, &cfg);
    assert!(out.len() <= cfg.max_det);
    for (i, d) in out.iter().enumerate() {
        assert!(d.bbox.iter().all(|v| v.is_finite()), "{d:?}");
        assert!(d.class_id < no - 5);
        assert!(
            d.confidence > cfg.conf_threshold || cfg.conf_threshold.is_nan(),
            "{d:?} below {}",
            cfg.conf_threshold
        );
        if let Some(keep) = &cfg.classes {
            assert!(keep.contains(&d.class_id));
        }
        if i > 0 {
            assert!(
                out[i - 1].confidence.partial_cmp(&d.confidence) != Some(std::cmp::Ordering::Less),
                "not sorted"
            );
        }
    }
}

/// Arbitrary detections, frame sizes, odometry and time steps through the servo, and
/// arbitrary gains and inputs through a PID: every command that comes out is finite and
/// within its limits; errors come only from bad time steps and non-finite measurements.
pub fn servo(data: &[u8]) {
    let mut b = Bytes(data);
    let limits = ThrustAllocator::default();
    let mut servo = Servo::new(ServoConfig::default()).expect("default config is valid");
    let pid_config = PidConfig {
        rate_limit: (b.u8() & 1 == 1).then(|| b.f32().abs()),
        integral_limit: (b.u8() & 1 == 1).then(|| b.f32().abs()),
        derivative_tau_s: b.f32().abs(),
        ..PidConfig::new(b.f32(), b.f32(), b.f32(), b.f32())
    };
    let mut pid = Pid::new(pid_config).ok();
    while !b.is_empty() {
        match b.u8() % 3 {
            0 => {
                let n = b.u8() % 6;
                let dets: Vec<Detection> = (0..n)
                    .map(|_| Detection {
                        class_id: b.u8() as usize % 10,
                        class_name: String::new(),
                        confidence: b.f32(),
                        bbox: [b.f32(), b.f32(), b.f32(), b.f32()],
                    })
                    .collect();
                let frame = (b.u16() as u32, b.u16() as u32);
                match servo.observe(&dets, frame) {
                    Ok(obs) => {
                        if let Some(e) = obs.pixel_error_px {
                            assert!(e.is_finite(), "{obs:?}");
                        }
                    }
                    Err(_) => assert!(frame.0 == 0 || frame.1 == 0),
                }
            }
            1 => {
                let odometry = Odometry {
                    yaw_rate_rps: b.f32(),
                    surge_mps: b.f32(),
                };
                let dt = b.f32();
                match servo.step(odometry, dt) {
                    Ok(c) => assert!(c.is_safe(&limits), "{c:?}"),
                    Err(_) => assert!(
                        !(dt.is_finite()
                            && dt > 0.0
                            && odometry.yaw_rate_rps.is_finite()
                            && odometry.surge_mps.is_finite())
                    ),
                }
            }
            _ => {
                if let Some(pid) = pid.as_mut() {
                    let (sp, m, dt) = (b.f32(), b.f32(), b.f32());
                    if let Ok(u) = pid.update(sp, m, dt) {
                        let [lo, hi] = pid.config().output_limits;
                        assert!(
                            u.is_finite() && u >= lo && u <= hi,
                            "{u} outside [{lo}, {hi}]"
                        );
                    }
                }
            }
        }
    }
}
