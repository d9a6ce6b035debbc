//! PSNR, MSE and SSIM against scikit-image on real image pairs (tools/make_dehaze_goldens.py).

mod common;

use common::*;
use serde::Deserialize;
use usv_vision::imageio::load_rgb;
use usv_vision::metrics::{SsimWindow, mse, psnr, ssim};

#[derive(Deserialize)]
struct Golden {
    pairs: Vec<Pair>,
}

#[derive(Deserialize)]
struct Pair {
    clear: String,
    other: String,
    mse: f64,
    psnr: f64,
    ssim: f64,
    ssim_gaussian: f64,
}

#[test]
fn metrics_match_scikit_image() {
    let golden: Golden =
        serde_json::from_str(&std::fs::read_to_string(fixture("dehaze/metrics.json")).unwrap())
            .unwrap();
    assert!(!golden.pairs.is_empty());
    for p in &golden.pairs {
        let a = load_rgb(fixture(&format!("yolo/images/{}", p.clear))).unwrap();
        let b = load_rgb(fixture(&format!("dehaze/pairs/{}", p.other))).unwrap();
        let got = [
            ("mse", mse(&a, &b).unwrap(), p.mse),
            ("psnr", psnr(&a, &b).unwrap(), p.psnr),
            ("ssim", ssim(&a, &b, SsimWindow::Uniform7).unwrap(), p.ssim),
            (
                "ssim_gaussian",
                ssim(&a, &b, SsimWindow::Gaussian).unwrap(),
                p.ssim_gaussian,
            ),
        ];
        for (name, ours, theirs) in got {
            eprintln!(
                "{} vs {}: {name} {ours:.8} (scikit-image {theirs:.8})",
                p.clear, p.other
            );
            assert!(
                (ours - theirs).abs() <= 1e-4,
                "{}: {name} {ours} vs {theirs}",
                p.other
            );
        }
    }
}
