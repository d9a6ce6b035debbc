//! A pinhole camera fixed to the USV, like the MBZIRC front VGA camera.

use crate::error::{Error, Result};

/// Camera intrinsics and mounting.
#[derive(Debug, Clone, PartialEq)]
pub struct PinholeCamera {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal field of view, radians; `fx = fy = (width / 2) / tan(hfov / 2)`.
    pub hfov_rad: f32,
    /// Height of the optical centre above the water, metres.
    pub height_m: f32,
    /// Gaussian pixel noise, standard deviation in [0, 1] units.
    pub noise_sigma: f32,
    /// Far clip: beyond it nothing is drawn but sky and sea, metres.
    pub far_m: f32,
}

impl Default for PinholeCamera {
    /// The MBZIRC VGA camera: 640x480, 60 degrees, 0.96 m above the water, noise 0.007,
    /// far clip 300 m.
    fn default() -> Self {
        PinholeCamera {
            width: 640,
            height: 480,
            hfov_rad: 60f32.to_radians(),
            height_m: 0.96,
            noise_sigma: 0.007,
            far_m: 300.0,
        }
    }
}

impl PinholeCamera {
    /// Checks that the camera can form an image.
    pub fn validate(&self) -> Result<()> {
        let ok = self.width >= 32
            && self.height >= 32
            && self.hfov_rad > 0.0
            && self.hfov_rad < 3.0
            && self.height_m > 0.0
            && self.height_m.is_finite()
            && self.noise_sigma >= 0.0
            && self.noise_sigma.is_finite()
            && self.far_m > 0.0
            && (self.width as u64) * (self.height as u64) <= crate::limits::MAX_IMAGE_PIXELS / 16;
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "camera {}x{}, hfov {} rad, height {} m, noise {}, far {} m cannot form an image",
                self.width, self.height, self.hfov_rad, self.height_m, self.noise_sigma, self.far_m
            )))
        }
    }

    /// Focal length in pixels (554.3 for the VGA camera).
    pub fn focal_px(&self) -> f32 {
        self.width as f32 / 2.0 / (self.hfov_rad / 2.0).tan()
    }

    /// Principal point `(cx, cy)`: the image centre.
    pub fn centre(&self) -> (f32, f32) {
        (self.width as f32 / 2.0, self.height as f32 / 2.0)
    }

    /// Projects a point given in camera axes (forward, right, up; metres) to pixels;
    /// `None` behind the camera.
    pub fn project(&self, [f, r, u]: [f32; 3]) -> Option<(f32, f32)> {
        if f <= 1e-3 {
            return None;
        }
        let (cx, cy) = self.centre();
        let k = self.focal_px();
        Some((cx + k * r / f, cy - k * u / f))
    }
}
