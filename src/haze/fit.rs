//! Haze fitted to a condition's real hazy frames, so that the dataset's own clear frames can be
//! given aligned hazy partners that contain the vessel where it is.
//!
//! The dataset's clear and hazy frames come from separate runs, so no pixel matches its
//! partner, but each row of the frame sees the sea at the same distance in both runs. Over many
//! frames, haze scales a row's contrast by its transmission (`std_hazy = t std_clear`) and moves
//! its mean towards the airlight (`mean_hazy = t mean_clear + (1 - t) A`). The per-row
//! transmissions of the sea rows, set against the flat sea's distance for each row, give the
//! density (`t = exp(-beta d)`, least squares on `ln t`); the sky (at infinity, `t = 0`) and
//! the sea rows give the airlight, as the top-to-bottom ramp that [`synthesize`] takes.
//!
//! [`synthesize`]: super::synthesize

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::{Depth, KOSCHMIEDER, Weather, depth_map};
use crate::error::{Error, Result};

/// A camera over a flat sea, as far as the depth of each row needs it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeaCamera {
    /// The horizon's row, pixels from the top (the optical axis is taken as level there).
    pub horizon_row: f32,
    /// Focal length, pixels.
    pub fy: f32,
    /// Height above the water, metres.
    pub height_m: f32,
}

impl SeaCamera {
    /// The flat sea this camera sees: water below the horizon, sky at infinity above it.
    pub fn depth(&self) -> Depth {
        Depth::FlatSea {
            height_m: self.height_m,
            pitch_rad: 0.0,
            fy: self.fy,
            cy: Some(self.horizon_row),
        }
    }

    /// The distance to the water seen at `row` (infinite at and above the horizon).
    pub fn sea_distance(&self, row: f32) -> f32 {
        let angle = ((row - self.horizon_row) / self.fy).atan();
        if angle > 0.0 {
            self.height_m / angle.sin()
        } else {
            f32::INFINITY
        }
    }

    /// The distance to a vessel whose box ends at row `bottom`: the sea under its waterline.
    /// A box ending at or above the horizon has no sea under it; it is put one row below.
    pub fn waterline_distance(&self, bottom: f32) -> f32 {
        self.sea_distance(bottom.max(self.horizon_row + 1.0))
    }
}

/// The horizon of a clear sea frame: the row where the mean brightness of the rows changes
/// most sharply (over a 5-row window), searched between 20 % and 98 % of the height.
pub fn horizon_row(frame: &RgbImage) -> Result<f32> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    if w == 0 || h < 16 {
        return Err(Error::InvalidInput(format!(
            "a {w}x{h} frame is too small to find a horizon in"
        )));
    }
    let rows: Vec<f32> = frame
        .as_raw()
        .chunks_exact(w * 3)
        .map(|row| row.iter().map(|&v| v as f32).sum::<f32>() / (w * 3) as f32)
        .collect();
    const K: usize = 5;
    let mean = |a: usize, b: usize| rows[a..b].iter().sum::<f32>() / (b - a) as f32;
    let (lo, hi) = ((h / 5).max(K), (h * 49 / 50).min(h - K));
    let best = (lo..hi)
        .max_by(|&a, &b| {
            let step = |y: usize| (mean(y - K, y) - mean(y, y + K)).abs();
            step(a).total_cmp(&step(b))
        })
        .expect("a non-empty search range");
    Ok(best as f32)
}

/// The depth of `frame` with a vessel in its box `[x1, y1, x2, y2]` (pixels): the flat sea up
/// to the horizon, the sky at infinity, and the vessel's own pixels at the distance of its
/// waterline, the sea under the box's bottom edge. The vessel's pixels are those of the box
/// that stand out from the row's background just left and right of it (by more than 24 levels
/// summed over the channels), so the sky between mast and sail stays sky.
pub fn vessel_depth(
    camera: &SeaCamera,
    frame: &RgbImage,
    vessel: Option<[f32; 4]>,
) -> Result<Vec<f32>> {
    let (width, height) = frame.dimensions();
    let mut d = depth_map(&camera.depth(), width, height)?;
    let Some([x1, y1, x2, y2]) = vessel else {
        return Ok(d);
    };
    if !(x1 < x2 && y1 < y2 && [x1, y1, x2, y2].iter().all(|v| v.is_finite())) {
        return Err(Error::InvalidInput(format!(
            "vessel box {:?} is not a box",
            [x1, y1, x2, y2]
        )));
    }
    let waterline = camera.waterline_distance(y2);
    let clip = |v: f32, n: u32| (v.max(0.0) as u32).min(n);
    let (x1, x2) = (clip(x1.floor(), width), clip(x2.ceil(), width));
    let (y1, y2) = (clip(y1.floor(), height), clip(y2.ceil(), height));
    const MARGIN: u32 = 3;
    for y in y1..y2 {
        let mut background = [0f32; 3];
        let mut n = 0.0;
        for x in (x1.saturating_sub(MARGIN)..x1).chain(x2..(x2 + MARGIN).min(width)) {
            let p = frame.get_pixel(x, y).0;
            for c in 0..3 {
                background[c] += p[c] as f32;
            }
            n += 1.0;
        }
        for x in x1..x2 {
            let p = frame.get_pixel(x, y).0;
            let differs = n == 0.0
                || (0..3)
                    .map(|c| (p[c] as f32 - background[c] / n).abs())
                    .sum::<f32>()
                    > 24.0;
            if differs {
                d[(y * width + x) as usize] = waterline;
            }
        }
    }
    Ok(d)
}

/// One condition's haze as fitted to its real frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FittedHaze {
    /// The weather (decides the texture [`synthesize`](super::synthesize) adds).
    pub weather: Weather,
    /// The visibility whose density fits the sea rows best, metres.
    pub visibility_m: f32,
    /// Airlight `[top, bottom]` colours in [0, 1], as [`HazeConfig::airlight`](super::HazeConfig).
    pub airlight: [[f32; 3]; 2],
    /// The camera the depths were taken from.
    pub camera: SeaCamera,
    /// The measured transmission of each row (`NaN` where it could not be measured).
    pub row_transmission: Vec<f32>,
    /// How many sea rows the density was fitted on.
    pub rows_fitted: usize,
}

impl FittedHaze {
    /// The haze to synthesise with, at `visibility_m` (the fitted one, or a draw around it).
    pub fn config(&self, visibility_m: f32, seed: u64) -> super::HazeConfig {
        super::HazeConfig {
            airlight: Some(self.airlight),
            seed,
            ..super::HazeConfig::new(self.weather, visibility_m)
        }
    }
}

/// Per-row statistics of one frame: the mean colour and the luma's standard deviation.
fn row_stats(frame: &RgbImage) -> Vec<([f32; 3], f32)> {
    let w = frame.width() as usize;
    frame
        .as_raw()
        .chunks_exact(w * 3)
        .map(|row| {
            let mut mean = [0f64; 3];
            let (mut s, mut s2) = (0f64, 0f64);
            for px in row.chunks_exact(3) {
                for c in 0..3 {
                    mean[c] += px[c] as f64;
                }
                let l = 0.299 * px[0] as f64 + 0.587 * px[1] as f64 + 0.114 * px[2] as f64;
                s += l;
                s2 += l * l;
            }
            let n = w as f64;
            let var = (s2 / n - (s / n).powi(2)).max(0.0);
            (
                mean.map(|m| (m / n / 255.0) as f32),
                (var.sqrt() / 255.0) as f32,
            )
        })
        .collect()
}

/// The median over frames of each row's statistics.
fn median_rows(frames: &[RgbImage]) -> Vec<([f32; 3], f32)> {
    let stats: Vec<_> = frames.iter().map(row_stats).collect();
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    (0..stats[0].len())
        .map(|y| {
            let mean = [0, 1, 2].map(|c| median(stats.iter().map(|s| s[y].0[c]).collect()));
            (mean, median(stats.iter().map(|s| s[y].1).collect()))
        })
        .collect()
}

/// Fits `weather`'s haze to real `hazy` frames against `clear` frames of the same scene from
/// another run (all of one size), seen by `camera`.
pub fn fit(
    weather: Weather,
    clear: &[RgbImage],
    hazy: &[RgbImage],
    camera: SeaCamera,
) -> Result<FittedHaze> {
    if weather == Weather::Clear {
        return Err(Error::InvalidInput(
            "clear weather has no haze to fit: give fog or sand".into(),
        ));
    }
    let Some(first) = clear.first() else {
        return Err(Error::InvalidInput("no clear frames to fit haze on".into()));
    };
    if hazy.is_empty() {
        return Err(Error::InvalidInput("no hazy frames to fit haze to".into()));
    }
    let dims = first.dimensions();
    if let Some(other) = clear.iter().chain(hazy).find(|f| f.dimensions() != dims) {
        return Err(Error::InvalidInput(format!(
            "frames of {}x{} and {}x{}: the fit needs one frame size",
            dims.0,
            dims.1,
            other.width(),
            other.height()
        )));
    }
    let (c, h) = (median_rows(clear), median_rows(hazy));
    let height = dims.1 as usize;
    // The hazy run's own noise (sensor grain, JPEG, the haze's texture) is contrast that no
    // scene detail explains: its floor, the least-contrasted tenth of the hazy rows, is taken
    // out before the ratio (`std_hazy^2 = t^2 std_clear^2 + floor^2`).
    let mut hazy_std: Vec<f32> = h.iter().map(|r| r.1).collect();
    hazy_std.sort_by(f32::total_cmp);
    let floor = hazy_std[hazy_std.len() / 10];
    // Transmission per row, where the clear run has contrast enough to measure it by.
    let row_transmission: Vec<f32> = (0..height)
        .map(|y| {
            if c[y].1 > 2.0 / 255.0 {
                ((h[y].1.powi(2) - floor * floor).max(0.0).sqrt() / c[y].1).min(1.0)
            } else {
                f32::NAN
            }
        })
        .collect();
    // Density: the median over the measurable sea rows of each row's `-ln t / d` (a least
    // squares fit would be ruled by the rows nearest the horizon, whose distance is least sure).
    let mut betas: Vec<f32> = row_transmission
        .iter()
        .enumerate()
        .filter_map(|(y, &t)| {
            let d = camera.sea_distance(y as f32 + 0.5);
            (d.is_finite() && t > 0.03 && t < 0.97).then(|| -t.ln() / d)
        })
        .collect();
    let rows_fitted = betas.len();
    if rows_fitted < 3 {
        return Err(Error::InvalidInput(format!(
            "only {rows_fitted} sea rows below the horizon (row {}) show a measurable \
             transmission: is the horizon right, and are these frames hazy?",
            camera.horizon_row
        )));
    }
    betas.sort_by(f32::total_cmp);
    let beta = betas[rows_fitted / 2];
    // Airlight samples: the sky's rows are airlight alone; a sea row's is what its mean moved
    // towards. Fitted as a straight ramp from the top row to the bottom one, per channel.
    let mut samples: Vec<(f32, [f32; 3])> = Vec::new();
    let s = |y: usize| y as f32 / (height.max(2) - 1) as f32;
    for y in 0..height {
        let d = camera.sea_distance(y as f32 + 0.5);
        if !d.is_finite() {
            samples.push((s(y), h[y].0));
            continue;
        }
        let t = (-beta * d).exp();
        if t < 0.8 {
            let a = [0, 1, 2].map(|k| ((h[y].0[k] - t * c[y].0[k]) / (1.0 - t)).clamp(0.0, 1.0));
            samples.push((s(y), a));
        }
    }
    let airlight = ramp(&samples);
    Ok(FittedHaze {
        weather,
        visibility_m: KOSCHMIEDER / beta,
        airlight,
        camera,
        row_transmission,
        rows_fitted,
    })
}

/// The least-squares line through `(s, colour)` samples, as its values at `s = 0` and `s = 1`.
fn ramp(samples: &[(f32, [f32; 3])]) -> [[f32; 3]; 2] {
    let n = samples.len().max(1) as f32;
    let ms = samples.iter().map(|p| p.0).sum::<f32>() / n;
    let vs = samples.iter().map(|p| (p.0 - ms).powi(2)).sum::<f32>();
    // Per channel: the line's value at the top (s = 0) and at the bottom (s = 1).
    let ends = [0, 1, 2].map(|c| {
        let mc = samples.iter().map(|p| p.1[c]).sum::<f32>() / n;
        let cov = samples
            .iter()
            .map(|p| (p.0 - ms) * (p.1[c] - mc))
            .sum::<f32>();
        let slope = if vs > 1e-9 { cov / vs } else { 0.0 };
        (
            (mc - slope * ms).clamp(0.0, 1.0),
            (mc + slope * (1.0 - ms)).clamp(0.0, 1.0),
        )
    });
    [ends.map(|e| e.0), ends.map(|e| e.1)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::haze::{HazeConfig, synthesize};
    use crate::rng::Rng;

    /// A sea frame: sky above `horizon`, waves of random contrast below.
    fn sea(w: u32, h: u32, horizon: u32, seed: u64) -> RgbImage {
        let mut rng = Rng::new(seed);
        RgbImage::from_fn(w, h, |_, y| {
            if y < horizon {
                image::Rgb([150, 180, 220])
            } else {
                let v = rng.uniform(-40.0, 40.0) as f32;
                let base = [40.0, 80.0, 130.0];
                image::Rgb(base.map(|b: f32| (b + v).clamp(0.0, 255.0) as u8))
            }
        })
    }

    #[test]
    fn the_fit_recovers_the_haze_of_another_run() {
        let camera = SeaCamera {
            horizon_row: 60.0,
            fy: 300.0,
            height_m: 2.0,
        };
        let truth = HazeConfig {
            airlight: Some([[0.9, 0.9, 0.92], [0.6, 0.62, 0.65]]),
            ..HazeConfig::new(Weather::Fog, 80.0)
        };
        let depth = camera.depth();
        // The clear frames and the hazy ones come from different "runs" (other seeds).
        let clear: Vec<_> = (0..6).map(|s| sea(200, 160, 60, s)).collect();
        let hazy: Vec<_> = (10..16)
            .map(|s| {
                synthesize(&sea(200, 160, 60, s), &depth, &truth)
                    .unwrap()
                    .image
            })
            .collect();
        let fitted = fit(Weather::Fog, &clear, &hazy, camera).unwrap();
        assert!(
            (fitted.visibility_m - 80.0).abs() < 8.0,
            "visibility {}",
            fitted.visibility_m
        );
        let want = truth.airlight.unwrap();
        for (got, want) in fitted.airlight.iter().zip(want) {
            for c in 0..3 {
                assert!((got[c] - want[c]).abs() < 0.05, "{:?}", fitted.airlight);
            }
        }
        assert!(fitted.rows_fitted > 20);
        // Frames that are not hazy at all fit nothing, and say why.
        let err = fit(Weather::Fog, &clear, &clear, camera).unwrap_err();
        assert!(err.to_string().contains("transmission"), "{err}");
        let err = fit(Weather::Clear, &clear, &hazy, camera).unwrap_err();
        assert!(err.to_string().contains("no haze to fit"), "{err}");
    }

    #[test]
    fn the_horizon_is_found_and_the_vessel_sits_at_its_waterline() {
        let mut frame = sea(120, 90, 51, 1);
        assert!((horizon_row(&frame).unwrap() - 51.0).abs() <= 1.0);
        // A dark hull and mast in the box [40, 30, 60, 55]; the rest of the box is sky or sea.
        for y in 30..55 {
            for x in 48..52 {
                frame.put_pixel(x, y, image::Rgb([20, 15, 10]));
            }
        }
        for y in 50..55 {
            for x in 41..59 {
                frame.put_pixel(x, y, image::Rgb([20, 15, 10]));
            }
        }
        let camera = SeaCamera {
            horizon_row: 51.0,
            fy: 300.0,
            height_m: 2.0,
        };
        let d = vessel_depth(&camera, &frame, Some([40.0, 30.0, 60.0, 55.0])).unwrap();
        let waterline = camera.sea_distance(55.0);
        assert_eq!(d[40 * 120 + 50], waterline, "the mast, against the sky");
        assert_eq!(d[53 * 120 + 45], waterline, "the hull, over nearer water");
        assert!(
            d[40 * 120 + 42].is_infinite(),
            "sky inside the box stays sky"
        );
        assert!(d[40 * 120 + 10].is_infinite(), "sky beside it");
        assert!(d[70 * 120 + 50] < waterline, "sea in front of it");
        assert!(vessel_depth(&camera, &frame, Some([5.0, 5.0, 1.0, 9.0])).is_err());
    }
}
