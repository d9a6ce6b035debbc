//! The Dark Channel Prior baseline on synthetic haze whose transmission and airlight are known.

mod common;

use common::*;
use usv_vision::dehaze::{DarkChannelPrior, DcpConfig, Dehaze};
use usv_vision::haze::{Depth, HazeConfig, Weather, synthesize};
use usv_vision::imageio::load_rgb;
use usv_vision::metrics::{SsimWindow, mse, ssim};

#[test]
fn dcp_recovers_synthetic_haze_far_better_than_the_hazy_input() {
    const AIRLIGHT: [f32; 3] = [0.85, 0.85, 0.87];
    for name in ["dog.png", "horses.png", "giraffe.png"] {
        let clear = load_rgb(fixture(&format!("yolo/images/{name}"))).unwrap();
        let (w, h) = (clear.width(), clear.height());
        // Depth grows left to right and top to bottom: transmission from about 0.8 to 0.25.
        let depth: Vec<f32> = (0..h)
            .flat_map(|y| {
                (0..w).map(move |x| {
                    40.0 + 220.0 * (x as f32 / w as f32 * 0.7 + y as f32 / h as f32 * 0.3)
                })
            })
            .collect();
        let cfg = HazeConfig {
            airlight: Some([AIRLIGHT; 2]),
            ..HazeConfig::new(Weather::Fog, 700.0)
        };
        let hazed = synthesize(&clear, &Depth::Map(depth), &cfg).unwrap();
        let dcp = DarkChannelPrior::default();
        let est = dcp.estimate(&hazed.image).unwrap();
        let out = dcp.dehaze(&hazed.image).unwrap();
        assert_eq!(out, est.output);

        let (m_hazy, m_dcp) = (
            mse(&hazed.image, &clear).unwrap(),
            mse(&out, &clear).unwrap(),
        );
        let s_hazy = ssim(&hazed.image, &clear, SsimWindow::Uniform7).unwrap();
        let s_dcp = ssim(&out, &clear, SsimWindow::Uniform7).unwrap();
        let t_err: f32 = est
            .transmission
            .iter()
            .zip(&hazed.transmission)
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / hazed.transmission.len() as f32;
        eprintln!(
            "{name}: MSE {m_hazy:.0} -> {m_dcp:.0}, SSIM {s_hazy:.3} -> {s_dcp:.3}, airlight {:?}, mean |t error| {t_err:.3}",
            est.airlight
        );
        // At least 40 % less squared error and structural error (1 - SSIM) than the hazy input.
        assert!(m_dcp < 0.6 * m_hazy, "{name}: MSE {m_hazy} -> {m_dcp}");
        assert!(
            1.0 - s_dcp < 0.6 * (1.0 - s_hazy),
            "{name}: SSIM {s_hazy} -> {s_dcp}"
        );
        for (a, want) in est.airlight.iter().zip(AIRLIGHT) {
            assert!(
                (a - want).abs() < 0.15,
                "{name}: airlight {:?}",
                est.airlight
            );
        }
        assert!(t_err < 0.15, "{name}: mean transmission error {t_err}");
    }
}

#[test]
fn bad_dcp_settings_are_errors() {
    assert!(
        DarkChannelPrior::new(DcpConfig {
            t0: 0.0,
            ..DcpConfig::default()
        })
        .is_err()
    );
    assert!(
        DarkChannelPrior::new(DcpConfig {
            omega: 1.5,
            ..DcpConfig::default()
        })
        .is_err()
    );
    assert!(DarkChannelPrior::new(DcpConfig::default()).is_ok());
}
