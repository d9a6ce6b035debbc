//! Haze synthesis with the atmospheric scattering model (Koschmieder):
//! `I = J t + A (1 - t)`, `t = exp(-beta d)`, `beta = 3.912 / V` for a visibility of `V` metres.
//!
//! Fog and sandstorm airlights follow the MBZIRC simulator's particle colours (fog a grey ramp
//! 253 -> 172, dust a brown ramp (165, 110, 68) -> (70, 47, 29)), brighter at the top of the
//! frame; a sandstorm adds fine, seeded texture.

pub mod fit;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::rng::hash01;

/// Koschmieder's constant: contrast falls to 2 % at the visibility distance.
pub const KOSCHMIEDER: f32 = 3.912;

/// The weather over the sea: what the simulator renders and haze synthesis adds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Weather {
    /// No haze: [`synthesize`] returns the frame as it is, with a transmission of 1.
    Clear,
    /// Grey fog.
    Fog,
    /// Brown dust with fine texture.
    Sand,
}

named_values!(Weather, "weather", {
    Clear => "clear",
    Fog => "fog",
    Sand => "sand" | "sandstorm",
});

/// Where the distance along each pixel's ray comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum Depth {
    /// A depth map in metres, row-major, one value per pixel (`f32::INFINITY` for sky).
    Map(Vec<f32>),
    /// A flat sea seen by a pinhole camera: rows below the horizon hit the water at
    /// `d = h / sin(pitch + atan((y - cy) / fy))`, the rest is sky at infinity.
    FlatSea {
        /// Camera height above the water, metres (0.96 for the MBZIRC USV's camera).
        height_m: f32,
        /// Downward tilt of the optical axis, radians.
        pitch_rad: f32,
        /// Focal length in pixels (554.3 for the MBZIRC VGA camera).
        fy: f32,
        /// Principal point row, pixels (the image centre row when `None`).
        cy: Option<f32>,
    },
}

/// Haze settings.
#[derive(Debug, Clone, PartialEq)]
pub struct HazeConfig {
    /// Fog or sand.
    pub weather: Weather,
    /// Meteorological visibility in metres.
    pub visibility_m: f32,
    /// Airlight `[top, bottom]` colours in [0, 1]; the weather's when `None`.
    pub airlight: Option<[[f32; 3]; 2]>,
    /// Amplitude of the fine texture in [0, 1]; the weather's (fog 0, sand 0.06) when `None`.
    pub texture: Option<f32>,
    /// Seed of the texture.
    pub seed: u64,
}

impl HazeConfig {
    /// Haze of this weather at this visibility, with the simulator's colours.
    pub fn new(weather: Weather, visibility_m: f32) -> Self {
        HazeConfig {
            weather,
            visibility_m,
            airlight: None,
            texture: None,
            seed: 0,
        }
    }

    fn airlight_ramp(&self) -> [[f32; 3]; 2] {
        self.airlight.unwrap_or(match self.weather {
            // Clear weather has no airlight; fog's stands in where the caller gave none.
            Weather::Clear | Weather::Fog => [[253.0 / 255.0; 3], [172.0 / 255.0; 3]],
            Weather::Sand => [
                [165.0 / 255.0, 110.0 / 255.0, 68.0 / 255.0],
                [70.0 / 255.0, 47.0 / 255.0, 29.0 / 255.0],
            ],
        })
    }
}

/// A synthesised frame and the transmission that made it.
#[derive(Debug, Clone)]
pub struct Hazed {
    /// The hazy frame.
    pub image: RgbImage,
    /// Transmission per pixel, row-major.
    pub transmission: Vec<f32>,
}

/// Smooth value noise in [-1, 1]: bilinear between seeded lattice values `cell` px apart,
/// plus a little per-pixel grain.
fn texture(seed: u64, x: usize, y: usize, cell: usize) -> f32 {
    let (cx, cy) = (x / cell, y / cell);
    let (fx, fy) = (
        (x % cell) as f32 / cell as f32,
        (y % cell) as f32 / cell as f32,
    );
    let v = |i: usize, j: usize| hash01(seed, i as u64, j as u64);
    let top = v(cx, cy) * (1.0 - fx) + v(cx + 1, cy) * fx;
    let bottom = v(cx, cy + 1) * (1.0 - fx) + v(cx + 1, cy + 1) * fx;
    let smooth = top * (1.0 - fy) + bottom * fy;
    let grain = hash01(seed ^ 0x5A5A, x as u64, y as u64);
    (0.8 * smooth + 0.2 * grain) * 2.0 - 1.0
}

/// The distance in metres along each pixel's ray.
pub fn depth_map(depth: &Depth, width: u32, height: u32) -> Result<Vec<f32>> {
    let n = width as usize * height as usize;
    match depth {
        Depth::Map(d) if d.len() == n => Ok(d.clone()),
        Depth::Map(d) => Err(Error::InvalidInput(format!(
            "depth map has {} values for a {width}x{height} frame",
            d.len()
        ))),
        Depth::FlatSea {
            height_m,
            pitch_rad,
            fy,
            cy,
        } => {
            if !(*height_m > 0.0 && *fy > 0.0 && pitch_rad.is_finite()) {
                return Err(Error::InvalidInput(
                    "flat-sea camera needs height > 0 and fy > 0".into(),
                ));
            }
            let cy = cy.unwrap_or(height as f32 / 2.0);
            let mut out = Vec::with_capacity(n);
            for y in 0..height {
                let angle = pitch_rad + ((y as f32 + 0.5 - cy) / fy).atan();
                let d = if angle > 0.0 {
                    height_m / angle.sin()
                } else {
                    f32::INFINITY
                };
                out.extend(std::iter::repeat_n(d, width as usize));
            }
            Ok(out)
        }
    }
}

/// Adds haze to a clear frame; deterministic for a seed.
pub fn synthesize(clear: &RgbImage, depth: &Depth, cfg: &HazeConfig) -> Result<Hazed> {
    if !(cfg.visibility_m > 0.0 && cfg.visibility_m.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "visibility {} m must be positive and finite",
            cfg.visibility_m
        )));
    }
    let (w, h) = (clear.width(), clear.height());
    if w == 0 || h == 0 {
        return Err(Error::InvalidInput("frame has no pixels".into()));
    }
    let d = depth_map(depth, w, h)?;
    if let Some(bad) = d.iter().find(|v| v.is_nan() || **v < 0.0) {
        return Err(Error::InvalidInput(format!(
            "depth {bad} is not a distance"
        )));
    }
    if cfg.weather == Weather::Clear {
        return Ok(Hazed {
            image: clear.clone(),
            transmission: vec![1.0; d.len()],
        });
    }
    let beta = KOSCHMIEDER / cfg.visibility_m;
    let [top, bottom] = cfg.airlight_ramp();
    let amp = cfg.texture.unwrap_or(match cfg.weather {
        Weather::Clear | Weather::Fog => 0.0,
        Weather::Sand => 0.06,
    });
    // Fine grain: lattice cells of a few pixels.
    let cell = (w.max(h) as usize / 256).max(2);
    let mut transmission = Vec::with_capacity(d.len());
    let mut out = Vec::with_capacity(d.len() * 3);
    for (i, px) in clear.as_raw().chunks_exact(3).enumerate() {
        let (x, y) = (i % w as usize, i / w as usize);
        let t = (-beta * d[i]).exp();
        let s = y as f32 / (h.max(2) - 1) as f32;
        let grain = if amp > 0.0 {
            1.0 + amp * texture(cfg.seed, x, y, cell)
        } else {
            1.0
        };
        for c in 0..3 {
            let a = (top[c] * (1.0 - s) + bottom[c] * s) * grain;
            let v = px[c] as f32 / 255.0 * t + a * (1.0 - t);
            out.push((v * 255.0).round().clamp(0.0, 255.0) as u8);
        }
        transmission.push(t);
    }
    Ok(Hazed {
        image: RgbImage::from_raw(w, h, out).expect("sized for the frame"),
        transmission,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn visibility_sets_two_percent_contrast() {
        let clear = RgbImage::from_pixel(4, 4, image::Rgb([0, 0, 0]));
        let cfg = HazeConfig {
            airlight: Some([[1.0; 3]; 2]),
            ..HazeConfig::new(Weather::Fog, 500.0)
        };
        let hazed = synthesize(&clear, &Depth::Map(vec![500.0; 16]), &cfg).unwrap();
        assert!((hazed.transmission[0] - 0.02).abs() < 1e-3);
        assert_eq!(hazed.image.get_pixel(0, 0).0, [250; 3]);
    }

    #[test]
    fn flat_sea_has_sky_above_the_horizon_and_is_deterministic() {
        let clear = RgbImage::from_pixel(8, 48, image::Rgb([20, 60, 90]));
        let depth = Depth::FlatSea {
            height_m: 0.96,
            pitch_rad: 0.0,
            fy: 554.3,
            cy: None,
        };
        let d = depth_map(&depth, 8, 48).unwrap();
        assert!(d[0].is_infinite() && d[47 * 8].is_finite() && d[47 * 8] > 0.0);
        let cfg = HazeConfig {
            seed: 3,
            ..HazeConfig::new(Weather::Sand, 200.0)
        };
        let a = synthesize(&clear, &depth, &cfg).unwrap();
        let b = synthesize(&clear, &depth, &cfg).unwrap();
        assert_eq!(a.image, b.image);
        assert_eq!(a.transmission[0], 0.0);
        assert!(synthesize(&clear, &depth, &HazeConfig::new(Weather::Fog, 0.0)).is_err());
        // Clear weather adds nothing.
        let same = synthesize(&clear, &depth, &HazeConfig::new(Weather::Clear, 100.0)).unwrap();
        assert_eq!(same.image, clear);
        assert!(same.transmission.iter().all(|&t| t == 1.0));
    }
}
