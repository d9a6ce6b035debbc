//! The Dark Channel Prior dehazer (He, Sun and Tang, CVPR 2009), with the transmission
//! refined by the guided filter (He, Sun and Tang, ECCV 2010) instead of soft matting.
//!
//! Haze-free outdoor patches have some channel near zero; haze lifts that dark channel
//! towards the airlight, so `1 - omega * dark(I / A)` estimates the transmission.

use image::RgbImage;

use super::Dehaze;
use crate::error::{Error, Result};

/// DCP settings; the defaults are the published ones.
#[derive(Debug, Clone, PartialEq)]
pub struct DcpConfig {
    /// Side of the square min-filter patch (15).
    pub patch: usize,
    /// Fraction of haze removed, keeping some for depth perception (0.95).
    pub omega: f32,
    /// Lower bound on the transmission, against noise in dense haze and sky (0.1).
    pub t0: f32,
    /// Fraction of the brightest dark-channel pixels searched for the airlight (0.001).
    pub airlight_fraction: f32,
    /// Guided-filter radius (60).
    pub radius: usize,
    /// Guided-filter regularisation on a [0, 1] grey guide (1e-4).
    pub eps: f32,
    /// Largest frame accepted, pixels ([`crate::limits::MAX_IMAGE_PIXELS`]).
    pub max_pixels: u64,
}

impl Default for DcpConfig {
    fn default() -> Self {
        DcpConfig {
            patch: 15,
            omega: 0.95,
            t0: 0.1,
            airlight_fraction: 0.001,
            radius: 60,
            eps: 1e-4,
            max_pixels: crate::limits::MAX_IMAGE_PIXELS,
        }
    }
}

/// The Dark Channel Prior dehazer.
#[derive(Debug, Clone, Default)]
pub struct DarkChannelPrior {
    /// The dark channel's patch, the haze kept (omega), the transmission floor, the airlight's
    /// pixels and the guided filter.
    pub config: DcpConfig,
}

/// What the DCP estimated for a frame, for inspection.
#[derive(Debug, Clone)]
pub struct DcpEstimate {
    /// Airlight per channel, in [0, 1].
    pub airlight: [f32; 3],
    /// Refined transmission per pixel, row-major.
    pub transmission: Vec<f32>,
    /// The recovered frame.
    pub output: RgbImage,
}

/// Minimum over a `(2r + 1)` square window, clipped at the borders (separable).
fn min_filter(src: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut tmp = vec![0f32; w * h];
    for y in 0..h {
        let row = &src[y * w..][..w];
        for x in 0..w {
            let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
            tmp[y * w + x] = row[a..=b].iter().copied().fold(f32::INFINITY, f32::min);
        }
    }
    let mut out = vec![0f32; w * h];
    for x in 0..w {
        for y in 0..h {
            let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
            out[y * w + x] = (a..=b)
                .map(|yy| tmp[yy * w + x])
                .fold(f32::INFINITY, f32::min);
        }
    }
    out
}

/// Mean over a `(2r + 1)` square window clipped at the borders, in O(1) per pixel
/// (summed-area table in f64).
fn box_mean(src: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut sat = vec![0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut run = 0f64;
        for x in 0..w {
            run += src[y * w + x] as f64;
            sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + run;
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let s = sat[y1 * (w + 1) + x1] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0]
                + sat[y0 * (w + 1) + x0];
            out[y * w + x] = (s / ((y1 - y0) * (x1 - x0)) as f64) as f32;
        }
    }
    out
}

/// The guided filter: an edge-preserving smoothing of `p` that follows the edges of `guide`.
pub fn guided_filter(guide: &[f32], p: &[f32], w: usize, h: usize, r: usize, eps: f32) -> Vec<f32> {
    let mul = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).collect::<Vec<_>>();
    let mean_i = box_mean(guide, w, h, r);
    let mean_p = box_mean(p, w, h, r);
    let corr_ip = box_mean(&mul(guide, p), w, h, r);
    let corr_ii = box_mean(&mul(guide, guide), w, h, r);
    let mut a = vec![0f32; w * h];
    let mut b = vec![0f32; w * h];
    for i in 0..w * h {
        let var = corr_ii[i] - mean_i[i] * mean_i[i];
        let cov = corr_ip[i] - mean_i[i] * mean_p[i];
        a[i] = cov / (var + eps);
        b[i] = mean_p[i] - a[i] * mean_i[i];
    }
    let mean_a = box_mean(&a, w, h, r);
    let mean_b = box_mean(&b, w, h, r);
    (0..w * h)
        .map(|i| mean_a[i] * guide[i] + mean_b[i])
        .collect()
}

impl DarkChannelPrior {
    /// A DCP dehazer with these settings.
    pub fn new(config: DcpConfig) -> Result<Self> {
        let c = &config;
        let ok = c.patch >= 1
            && (0.0..=1.0).contains(&c.omega)
            && c.t0 > 0.0
            && c.t0 <= 1.0
            && c.airlight_fraction > 0.0
            && c.airlight_fraction <= 1.0
            && c.eps > 0.0
            && c.eps.is_finite();
        if !ok {
            return Err(Error::InvalidConfig(format!(
                "DCP settings out of range: {c:?}"
            )));
        }
        Ok(DarkChannelPrior { config })
    }

    /// Runs the whole method and returns its intermediate estimates too.
    pub fn estimate(&self, frame: &RgbImage) -> Result<DcpEstimate> {
        let c = &self.config;
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        if w == 0 || h == 0 {
            return Err(Error::InvalidInput("frame has no pixels".into()));
        }
        crate::limits::check_pixels("frame", w as u64, h as u64, c.max_pixels)?;
        let img: Vec<f32> = frame.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
        let r = c.patch / 2;
        let min_rgb = |scale: [f32; 3]| -> Vec<f32> {
            img.chunks_exact(3)
                .map(|p| (p[0] / scale[0]).min(p[1] / scale[1]).min(p[2] / scale[2]))
                .collect()
        };
        let dark = min_filter(&min_rgb([1.0; 3]), w, h, r);

        // Airlight: among the brightest `fraction` of the dark channel, the brightest pixel.
        let n = ((w * h) as f32 * c.airlight_fraction).ceil().max(1.0) as usize;
        let mut order: Vec<usize> = (0..w * h).collect();
        order.select_nth_unstable_by(n - 1, |&a, &b| dark[b].total_cmp(&dark[a]));
        let intensity = |i: usize| img[3 * i] + img[3 * i + 1] + img[3 * i + 2];
        let best = order[..n]
            .iter()
            .copied()
            .max_by(|&a, &b| intensity(a).total_cmp(&intensity(b)))
            .expect("n >= 1");
        let airlight =
            [img[3 * best], img[3 * best + 1], img[3 * best + 2]].map(|a| a.max(1.0 / 255.0));

        let dark_norm = min_filter(&min_rgb(airlight), w, h, r);
        let coarse: Vec<f32> = dark_norm.iter().map(|d| 1.0 - c.omega * d).collect();
        let grey: Vec<f32> = img
            .chunks_exact(3)
            .map(|p| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2])
            .collect();
        let transmission = guided_filter(&grey, &coarse, w, h, c.radius, c.eps);

        let mut out = Vec::with_capacity(w * h * 3);
        for (i, px) in img.chunks_exact(3).enumerate() {
            let t = transmission[i].clamp(c.t0, 1.0);
            for k in 0..3 {
                let j = (px[k] - airlight[k]) / t + airlight[k];
                out.push((j * 255.0).round().clamp(0.0, 255.0) as u8);
            }
        }
        Ok(DcpEstimate {
            airlight,
            transmission,
            output: RgbImage::from_raw(w as u32, h as u32, out).expect("sized for the frame"),
        })
    }
}

impl Dehaze for DarkChannelPrior {
    fn dehaze(&self, frame: &RgbImage) -> Result<RgbImage> {
        Ok(self.estimate(frame)?.output)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guided_filter_keeps_a_constant() {
        let guide: Vec<f32> = (0..400).map(|i| (i % 7) as f32 / 7.0).collect();
        let p = vec![0.25f32; 400];
        let q = guided_filter(&guide, &p, 20, 20, 3, 1e-3);
        assert!(q.iter().all(|v| (v - 0.25).abs() < 1e-5));
    }

    #[test]
    fn min_filter_is_a_clipped_window_minimum() {
        let src: Vec<f32> = (0..25).map(|i| i as f32).collect();
        let m = min_filter(&src, 5, 5, 1);
        assert_eq!(m[0], 0.0);
        assert_eq!(m[24], 18.0);
        assert_eq!(m[12], 6.0);
    }
}
