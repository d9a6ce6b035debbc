//! A training pair as a step takes it: rotated, cropped or resized to the training size, the
//! frames in [-1, 1] and the vessel's mask beside them.

use image::RgbImage;

use super::TrainConfig;
use super::data::Pair;
use super::window::{rotate_box, window_start};
use crate::dehaze::to_unit_range;
use crate::resize::resize_bicubic_f32;
use crate::rng::Rng;

/// One pair as a step takes it: see [`sample`].
pub(super) type Sample = [Vec<f32>; 3];

/// The clear target, the input and (with a vessel weight) the vessel's mask, each rotated,
/// cropped or resized alike to the training size, as HWC values: the frames in [-1, 1],
/// the mask in [0, 1].
pub(super) fn sample(config: &TrainConfig, pair: &Pair, rng: &mut Rng) -> Sample {
    let (w, h) = config.size;
    let (fw, fh) = pair.clear.dimensions();
    let mut hazy = &pair.hazy;
    // Drawn only when asked for, so that runs without identity pairs keep their stream.
    if config.identity_fraction > 0.0 && rng.unit() < config.identity_fraction as f64 {
        hazy = &pair.clear;
    }
    let mask = (config.vessel_weight > 0.0).then(|| {
        let inside = |x: u32, y: u32| {
            pair.vessel.is_some_and(|[x1, y1, x2, y2]| {
                let (cx, cy) = (x as f32 + 0.5, y as f32 + 0.5);
                (x1..=x2).contains(&cx) && (y1..=y2).contains(&cy)
            })
        };
        RgbImage::from_fn(fw, fh, |x, y| image::Rgb([255 * inside(x, y) as u8; 3]))
    });
    let mut images = [pair.clear.clone(), hazy.clone()]
        .into_iter()
        .chain(mask)
        .collect::<Vec<_>>();
    let mut vessel = pair.vessel;
    if config.rotate {
        let k = rng.below(4);
        vessel = vessel.map(|b| rotate_box(b, k, (fw as f32, fh as f32)));
        for img in &mut images {
            *img = match k {
                1 => image::imageops::rotate90(img),
                2 => image::imageops::rotate180(img),
                3 => image::imageops::rotate270(img),
                _ => continue,
            };
        }
    }
    let (fw, fh) = (images[0].width() as usize, images[0].height() as usize);
    let mut out: Vec<Vec<f32>> = if config.crop && fw >= w && fh >= h {
        let held = vessel.filter(|_| config.crop_vessel);
        let x0 = window_start(rng, fw, w, held.map(|b| (b[0], b[2])));
        let y0 = window_start(rng, fh, h, held.map(|b| (b[1], b[3])));
        let (x0, y0) = (x0 as u32, y0 as u32);
        images
            .iter()
            .map(|img| {
                to_unit_range(
                    &image::imageops::crop_imm(img, x0, y0, w as u32, h as u32).to_image(),
                )
            })
            .collect()
    } else {
        images
            .iter()
            .map(|img| resize_bicubic_f32(&to_unit_range(img), (fw, fh), 3, (w, h)))
            .collect()
    };
    // No vessel weight: an empty mask. Bicubic overshoot at the box's edges stays a weight
    // in [0, 1].
    out.resize_with(3, Vec::new);
    out[2].iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
    out.try_into().expect("clear, hazy and mask")
}
