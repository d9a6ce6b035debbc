//! A local-contrast stretch: no weights, no haze model. Each pixel's 3x3 mean is moved away from
//! its (2R+1)^2 box mean by a gain. In thick fog a far vessel is a few grey levels off the
//! airlight; the stretch lifts it to where the detector sees it. It is the reference for what a
//! learned dehazer can recover from the same frame, and the target of a distillation set
//! (`tools/contrast_probe.py --targets` computes the same image).

use image::RgbImage;

use super::Dehaze;
use crate::error::{Error, Result};

/// The stretch's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalContrast {
    /// How far the 3x3 mean moves away from the box mean: 1 only smooths.
    pub gain: f32,
    /// Half side of the box whose mean is kept, pixels.
    pub radius: usize,
}

impl Default for LocalContrast {
    /// Gain 6 over a 33 px box: the setting that lets the closed loop arrive in fog where the
    /// plain detector never does (README, "closed loop").
    fn default() -> Self {
        LocalContrast {
            gain: 6.0,
            radius: 16,
        }
    }
}

/// Index `i` (may lie outside `0..n`) mirrored into `0..n` without repeating the edge, as
/// numpy's `reflect` padding does.
fn reflect(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let period = 2 * (n as isize - 1);
    let i = i.rem_euclid(period);
    (if i < n as isize { i } else { period - i }) as usize
}

/// The (2r+1)^2 box mean of each channel of an HWC f64 image, edges reflected.
fn box_mean(a: &[f64], (w, h): (usize, usize), r: usize) -> Vec<f64> {
    let n = (2 * r + 1) as f64;
    let mut rows = vec![0.0; a.len()];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let s: f64 = (-(r as isize)..=r as isize)
                    .map(|d| a[(y * w + reflect(x as isize + d, w)) * 3 + c])
                    .sum();
                rows[(y * w + x) * 3 + c] = s / n;
            }
        }
    }
    let mut out = vec![0.0; a.len()];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let s: f64 = (-(r as isize)..=r as isize)
                    .map(|d| rows[(reflect(y as isize + d, h) * w + x) * 3 + c])
                    .sum();
                out[(y * w + x) * 3 + c] = s / n;
            }
        }
    }
    out
}

impl Dehaze for LocalContrast {
    fn dehaze(&self, frame: &RgbImage) -> Result<RgbImage> {
        if !(self.gain.is_finite() && self.gain >= 0.0) {
            return Err(Error::InvalidConfig(format!(
                "local contrast gain {} must be finite and not negative",
                self.gain
            )));
        }
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        let a: Vec<f64> = frame.as_raw().iter().map(|&v| v as f64).collect();
        let (mean, fine) = (box_mean(&a, (w, h), self.radius), box_mean(&a, (w, h), 1));
        let g = self.gain as f64;
        let out = mean
            .iter()
            .zip(&fine)
            .map(|(m, f)| (m + g * (f - m)).clamp(0.0, 255.0).round_ties_even() as u8)
            .collect();
        Ok(RgbImage::from_raw(frame.width(), frame.height(), out).expect("same size"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflection_mirrors_without_the_edge_and_wraps_far_indices() {
        let idx: Vec<usize> = (-4..8).map(|i| reflect(i, 4)).collect();
        assert_eq!(idx, [2, 3, 2, 1, 0, 1, 2, 3, 2, 1, 0, 1]);
        assert_eq!(reflect(-7, 1), 0);
    }

    #[test]
    fn a_flat_frame_stays_and_a_faint_bar_is_stretched_by_the_gain() {
        let flat = RgbImage::from_pixel(40, 30, image::Rgb([200, 180, 150]));
        assert_eq!(LocalContrast::default().dehaze(&flat).unwrap(), flat);

        // A vertical bar 2 levels under a 200 background, 9 px wide: at its centre the 3x3 mean
        // is 198 and the box mean close to 200, so the stretch puts it near 200 - 2 x gain.
        let bar = RgbImage::from_fn(64, 48, |x, _| {
            image::Rgb([if (28..37).contains(&x) { 198 } else { 200 }; 3])
        });
        let out = LocalContrast::default().dehaze(&bar).unwrap();
        let centre = out.get_pixel(32, 24)[0] as f32;
        let box_mean = 200.0 - 2.0 * 9.0 / 33.0;
        let expected = box_mean + 6.0 * (198.0 - box_mean);
        assert!((centre - expected).abs() <= 0.5, "{centre} vs {expected}");
        assert!(out.get_pixel(2, 24)[0] >= 199, "background stays");

        for (w, h) in [(1, 1), (2, 1), (0, 5), (1, 40)] {
            let tiny = RgbImage::from_pixel(w, h, image::Rgb([9, 99, 199]));
            assert_eq!(
                LocalContrast::default().dehaze(&tiny).unwrap(),
                tiny,
                "{w}x{h}"
            );
        }

        let bad = LocalContrast {
            gain: f32::NAN,
            ..LocalContrast::default()
        };
        assert!(bad.dehaze(&bar).is_err());
    }
}
