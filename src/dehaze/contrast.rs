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

/// Per-channel box sums of an HWC frame reflect-padded by `pad` on every side (numpy's
/// `reflect`, as the Python tool pads): a summed-area table, so any window of radius up to `pad`
/// around a frame pixel is one lookup. Integer levels keep every sum exact in f64.
struct BoxSums {
    table: Vec<f64>,
    stride: usize,
    pad: usize,
}

impl BoxSums {
    fn new(frame: &RgbImage, pad: usize) -> Self {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        let levels: Vec<f32> = frame.as_raw().iter().map(|&v| v as f32).collect();
        let (pw, ph) = (w + 2 * pad, h + 2 * pad);
        let padded = super::reflect_pad(&levels, (w, h), (pw, ph), (pad, pad));
        let stride = pw + 1;
        let mut table = vec![0f64; stride * (ph + 1) * 3];
        for y in 0..ph {
            let mut run = [0f64; 3];
            for x in 0..pw {
                for c in 0..3 {
                    run[c] += padded[(y * pw + x) * 3 + c] as f64;
                    let above = table[(y * stride + x + 1) * 3 + c];
                    table[((y + 1) * stride + x + 1) * 3 + c] = above + run[c];
                }
            }
        }
        BoxSums { table, stride, pad }
    }

    /// The mean of channel `c` over the `(2r + 1)^2` window around frame pixel `(x, y)`.
    fn mean(&self, (x, y): (usize, usize), c: usize, r: usize) -> f64 {
        let (x0, y0) = (x + self.pad - r, y + self.pad - r);
        let (x1, y1) = (x + self.pad + r + 1, y + self.pad + r + 1);
        let at = |x: usize, y: usize| self.table[(y * self.stride + x) * 3 + c];
        let n = (2 * r + 1) as f64;
        (at(x1, y1) - at(x1, y0) - at(x0, y1) + at(x0, y0)) / (n * n)
    }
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
        if w == 0 || h == 0 {
            return Ok(frame.clone()); // nothing to reflect
        }
        let sums = BoxSums::new(frame, self.radius.max(1));
        let g = self.gain as f64;
        let out = (0..w * h * 3)
            .map(|i| {
                let (p, c) = ((i / 3 % w, i / 3 / w), i % 3);
                let (m, f) = (sums.mean(p, c, self.radius), sums.mean(p, c, 1));
                (m + g * (f - m)).clamp(0.0, 255.0).round_ties_even() as u8
            })
            .collect();
        Ok(RgbImage::from_raw(frame.width(), frame.height(), out).expect("same size"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_edges_are_reflected_without_repeating_the_edge_pixel() {
        // One row of levels 0, 10, 20, 30 (3 rows alike), radius 2, gain 2. At column 0 the
        // reflected row reads 20 10 | 0 10 20 30 | 20 10, so the 5x5 mean there is
        // (20 + 10 + 0 + 10 + 20) / 5 = 12 and the 3x3 mean (10 + 0 + 10) / 3; at column 3 they
        // are (10 + 20 + 30 + 20 + 10) / 5 = 18 and (20 + 30 + 20) / 3.
        let row = [0u8, 10, 20, 30];
        let frame = RgbImage::from_fn(4, 3, |x, _| image::Rgb([row[x as usize]; 3]));
        let out = LocalContrast {
            gain: 2.0,
            radius: 2,
        }
        .dehaze(&frame)
        .unwrap();
        let stretch = |m: f64, f: f64| (m + 2.0 * (f - m)).round_ties_even() as u8;
        assert_eq!(out.get_pixel(0, 1)[0], stretch(12.0, 20.0 / 3.0));
        assert_eq!(out.get_pixel(3, 1)[2], stretch(18.0, 70.0 / 3.0));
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
