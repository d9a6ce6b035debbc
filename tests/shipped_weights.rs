//! The trained dehazing generators in weights/: they load, and score as weights/README.md and
//! the README's table say (checked on the held-out frames when ../shared is beside the clone).

mod common;

use std::path::PathBuf;

use common::*;
use serde::Deserialize;
use usv_vision::dehaze::{Dehaze, GanDehazer, ResizeMode};
use usv_vision::device::select_device;
use usv_vision::imageio::load_rgb;
use usv_vision::metrics::{SsimWindow, mse, psnr, ssim};

const CONDITIONS: [(&str, &str); 2] = [("fog", "Foggy"), ("sand", "Sand_Storm")];

fn shipped(name: &str) -> PathBuf {
    root().join(format!("weights/dehaze-{name}.safetensors"))
}

#[test]
fn shipped_generators_load_and_dehaze() {
    let device = select_device("cpu").unwrap();
    let frame = load_rgb(fixture("yolo/images/giraffe.png")).unwrap();
    for (name, _) in CONDITIONS {
        let bytes = std::fs::metadata(shipped(name)).unwrap().len();
        assert!(bytes <= 60 * 1000 * 1000, "{name}: {bytes} bytes");
        // In the reference demo's resize, on a land photo far from what they were trained on:
        // an image must still come out (the first generators painted it almost white).
        let mut gan = GanDehazer::load(shipped(name), &device).unwrap();
        gan.mode = ResizeMode::Reference;
        let out = gan.dehaze(&frame).unwrap();
        assert_eq!(out.dimensions(), frame.dimensions());
        let first = out.get_pixel(0, 0).0;
        assert!(
            out.pixels().any(|p| p.0 != first),
            "{name}: a constant image"
        );
    }
}

#[derive(Deserialize)]
struct Eval {
    /// The mode the scores were recorded in (`reference` before `evaluate` wrote it).
    #[serde(default = "reference_mode", deserialize_with = "resize_mode")]
    resize_mode: ResizeMode,
    frames: Vec<FrameScore>,
}

fn reference_mode() -> ResizeMode {
    ResizeMode::Reference
}

fn resize_mode<'de, D: serde::Deserializer<'de>>(d: D) -> Result<ResizeMode, D::Error> {
    let name = String::deserialize(d)?;
    name.parse().map_err(serde::de::Error::custom)
}

#[derive(Deserialize)]
struct FrameScore {
    index: u32,
    psnr: f64,
    ssim: f64,
    mse: f64,
}

#[test]
fn shipped_generators_score_as_recorded_on_held_out_frames() {
    let Some(data) = shared_data() else {
        return;
    };
    let device = select_device("cpu").unwrap();
    for (name, dir) in CONDITIONS {
        let recorded: Eval = serde_json::from_str(
            &std::fs::read_to_string(root().join(format!("weights/eval/{name}-gan.json"))).unwrap(),
        )
        .unwrap();
        let mut gan = GanDehazer::load(shipped(name), &device).unwrap();
        gan.mode = recorded.resize_mode;
        // Every sixth held-out frame: a spot check of the recorded table, not a re-run of it.
        for want in recorded.frames.iter().step_by(6) {
            let clear =
                load_rgb(data.join(format!("{dir}/Clear/{}_indoor_GT.jpg", want.index))).unwrap();
            let hazy =
                load_rgb(data.join(format!("{dir}/Hazed/{}_indoor_hazy.jpg", want.index))).unwrap();
            let out = gan.dehaze(&hazy).unwrap();
            let got = [
                psnr(&out, &clear).unwrap(),
                ssim(&out, &clear, SsimWindow::Uniform7).unwrap(),
                mse(&out, &clear).unwrap(),
            ];
            eprintln!(
                "{name} frame {}: PSNR {:.3} SSIM {:.4} MSE {:.2}",
                want.index, got[0], got[1], got[2]
            );
            assert!(
                (got[0] - want.psnr).abs() < 0.05,
                "{name} {}: PSNR {} vs {}",
                want.index,
                got[0],
                want.psnr
            );
            assert!(
                (got[1] - want.ssim).abs() < 2e-3,
                "{name} {}: SSIM {} vs {}",
                want.index,
                got[1],
                want.ssim
            );
            assert!(
                (got[2] - want.mse).abs() < 0.01 * want.mse,
                "{name} {}: MSE {} vs {}",
                want.index,
                got[2],
                want.mse
            );
        }
    }
}

/// Issue #18's bound on bf16 inference: each shipped generator's bf16 output within 2 levels
/// of its f32 output on 99 % of the pixels of a held-out hazy frame of its condition (where
/// ../shared is beside the clone; measured: all of them). On a land photo, far from what they
/// were trained on, the sand generator stretches the differences most: 98.5 % measured, 98 %
/// held.
#[test]
fn bf16_outputs_stay_within_two_levels_of_f32_on_99_percent_of_pixels() {
    use usv_vision::precision::Precision;
    let device = select_device("cpu").unwrap();
    for (name, dir) in CONDITIONS {
        let mut frames = vec![(load_rgb(fixture("yolo/images/giraffe.png")).unwrap(), 0.98)];
        if let Some(data) = shared_data() {
            let path = data.join(format!("{dir}/Hazed/255_indoor_hazy.jpg"));
            frames.push((load_rgb(path).unwrap(), 0.99));
        }
        let f32 = GanDehazer::load(shipped(name), &device).unwrap();
        let bf16 = GanDehazer::load(shipped(name), &device)
            .unwrap()
            .with_precision(Precision::Bf16)
            .unwrap();
        assert_eq!(bf16.precision(), Precision::Bf16);
        let mut shares = Vec::new();
        for (frame, bound) in &frames {
            let (a, b) = (f32.dehaze(frame).unwrap(), bf16.dehaze(frame).unwrap());
            let pixels = a.as_raw().len() / 3;
            let pairs = || a.as_raw().chunks_exact(3).zip(b.as_raw().chunks_exact(3));
            let close = pairs()
                .filter(|(p, q)| p.iter().zip(*q).all(|(x, y)| x.abs_diff(*y) <= 2))
                .count();
            let differ = pairs().filter(|(p, q)| p != q).count();
            let share = close as f64 / pixels as f64;
            shares.push((share, *bound));
            eprintln!(
                "{name} {}x{}: {:.4} of the pixels within 2 levels of f32's, {:.4} differ at all",
                frame.width(),
                frame.height(),
                share,
                differ as f64 / pixels as f64
            );
        }
        assert!(
            shares.iter().all(|&(s, bound)| s >= bound),
            "{name}: (share within 2 levels, bound) {shares:?}"
        );
    }
}
