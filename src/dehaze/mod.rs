//! Dehazing: the paper's GAN (generator and discriminator, exact to the PyTorch reference),
//! the Dark Channel Prior baseline, a local-contrast stretch, and the frame handling they share.

pub mod blocks;
pub mod contrast;
pub mod dcp;
pub mod densenet;
pub mod discriminator;
pub mod generator;
#[cfg(test)]
mod gradient_parity;

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;

pub use contrast::LocalContrast;
pub use dcp::{DarkChannelPrior, DcpConfig};
pub use discriminator::{Discriminator, DiscriminatorConfig, DiscriminatorHead};
pub use generator::{Generator, GeneratorConfig};

use crate::error::{Error, Result};
use crate::precision::Precision;
use crate::resize::resize_bicubic_f32;

/// Smallest frame side the generator accepts: its encoder downsamples by 32.
pub const MIN_SIDE: u32 = 32;

/// Anything that turns a hazy frame into a clearer one of the same size.
pub trait Dehaze {
    /// Dehazes one 8-bit RGB frame; the output has the input's size.
    fn dehaze(&self, frame: &RgbImage) -> Result<RgbImage>;
}

/// How the GAN handles frames whose sides are not multiples of 32, and its own borders.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ResizeMode {
    /// Reflect-pad all four sides by at least [`MARGIN`] px, up to the next multiple of 32, run,
    /// crop the middle: every pixel kept, and the generator's own border (the zero padding of
    /// its convolutions, which trained weights answer with a seam a few pixels wide, reaching
    /// as far in as its coarsest maps' two outermost 32 px cells) falls outside the frame.
    #[default]
    Margin,
    /// The reference demo: bicubic resize to the nearest lower multiple of 32, run, bicubic
    /// resize back.
    Reference,
    /// Reflect-pad right and bottom up to the next multiple of 32, run, crop: every pixel kept.
    Pad,
}

/// The least reflected margin [`ResizeMode::Margin`] puts around a frame, pixels: two of the
/// coarsest maps' cells, since a generator's answer to its zero padding can darken both (one
/// cell let a 6-level seam through, weights/README.md, stage H' for sand).
pub const MARGIN: usize = 64;

named_values!(ResizeMode, "resize mode", {
    Margin => "margin",
    Reference => "reference",
    Pad => "pad",
});

/// The generator applied to whole frames of any size.
#[derive(Debug)]
pub struct GanDehazer {
    generator: Generator,
    device: Device,
    /// Frame-size handling.
    pub mode: ResizeMode,
    /// Largest frame accepted, pixels ([`crate::limits::MAX_GAN_PIXELS`] by default).
    pub max_pixels: u64,
}

/// 8-bit RGB to an interleaved f32 frame in [-1, 1]: `(v / 255 - 0.5) / 0.5`.
pub fn to_unit_range(frame: &RgbImage) -> Vec<f32> {
    frame
        .as_raw()
        .iter()
        .map(|&v| (v as f32 / 255.0 - 0.5) / 0.5)
        .collect()
}

/// An interleaved frame in [-1, 1] back to 8-bit as the reference does: `(y + 1) * 127.5`,
/// clipped to [0, 255], truncated.
pub fn from_unit_range(data: &[f32], width: u32, height: u32) -> RgbImage {
    let raw = data
        .iter()
        .map(|&y| ((y + 1.0) * 127.5).clamp(0.0, 255.0) as u8)
        .collect();
    RgbImage::from_raw(width, height, raw).expect("sized for the frame")
}

fn hwc_to_tensor(data: &[f32], (w, h): (usize, usize), device: &Device) -> Tensor<4> {
    let mut chw = vec![0f32; data.len()];
    for (i, px) in data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * w * h + i] = px[c];
        }
    }
    Tensor::from_data(TensorData::new(chw, [1, 3, h, w]), device)
}

fn tensor_to_hwc(t: Tensor<4>) -> Result<Vec<f32>> {
    let [_, _, h, w] = t.dims();
    let chw = t
        .try_into_vec_as::<f32>()
        .map_err(|e| Error::Readback(format!("{e:?}")))?;
    let mut hwc = vec![0f32; chw.len()];
    for i in 0..h * w {
        for c in 0..3 {
            hwc[i * 3 + c] = chw[c * h * w + i];
        }
    }
    Ok(hwc)
}

/// Reflect-pads an interleaved 3-channel `w x h` frame into `nw x nh`
/// with its top-left corner at `(left, top)` (no edge repeat, numpy's `reflect`, repeated where
/// a margin is wider than the frame).
pub(crate) fn reflect_pad(
    data: &[f32],
    (w, h): (usize, usize),
    (nw, nh): (usize, usize),
    (left, top): (usize, usize),
) -> Vec<f32> {
    let reflect = |i: usize, at: usize, n: usize| {
        if n == 1 {
            return 0;
        }
        let period = 2 * (n - 1);
        let i = i.abs_diff(at) % period;
        if i < n { i } else { period - i }
    };
    let mut out = Vec::with_capacity(nw * nh * 3);
    for y in 0..nh {
        let sy = reflect(y, top, h);
        for x in 0..nw {
            let sx = reflect(x, left, w);
            out.extend_from_slice(&data[(sy * w + sx) * 3..][..3]);
        }
    }
    out
}

/// The `w x h` window at `(left, top)` of an interleaved 3-channel frame `stride` pixels wide.
pub(crate) fn crop(
    data: &[f32],
    stride: usize,
    (w, h): (usize, usize),
    (left, top): (usize, usize),
) -> Vec<f32> {
    let mut out = Vec::with_capacity(w * h * 3);
    for row in top..top + h {
        out.extend_from_slice(&data[(row * stride + left) * 3..][..w * 3]);
    }
    out
}

impl GanDehazer {
    /// Wraps a loaded generator, in its inference form ([`Generator::for_inference`]).
    pub fn new(generator: Generator, device: &Device) -> Self {
        GanDehazer {
            generator: generator.for_inference(),
            device: device.clone(),
            mode: ResizeMode::default(),
            max_pixels: crate::limits::MAX_GAN_PIXELS,
        }
    }

    /// Loads generator weights.
    pub fn load(weights: impl AsRef<Path>, device: &Device) -> Result<Self> {
        Ok(Self::new(Generator::load(weights, device)?, device))
    }

    /// The generator in `precision` (f16 on wgpu only, bf16 on the CPU core only: an error
    /// elsewhere); frames go in as f32, the generator casts them where its layers need, and
    /// the results are read back as f32.
    pub fn with_precision(mut self, precision: Precision) -> Result<Self> {
        self.generator = self.generator.with_precision(precision, &self.device)?;
        Ok(self)
    }

    /// The float type the generator computes in ([`Generator::precision`]).
    pub fn precision(&self) -> Precision {
        self.generator.precision()
    }

    /// Dehazes an interleaved RGB frame in [-1, 1]; returns the same layout and size.
    pub fn dehaze_unit(&self, data: &[f32], (w, h): (usize, usize)) -> Result<Vec<f32>> {
        if w < MIN_SIDE as usize || h < MIN_SIDE as usize {
            return Err(Error::InvalidInput(format!(
                "frame {w}x{h} is smaller than {MIN_SIDE} px on a side: the generator downsamples by 32"
            )));
        }
        crate::limits::check_pixels("frame", w as u64, h as u64, self.max_pixels)?;
        if data.len() != w * h * 3 {
            return Err(Error::InvalidInput(format!(
                "{} values for a {w}x{h} RGB frame",
                data.len()
            )));
        }
        let run = |data: &[f32], size: (usize, usize)| {
            tensor_to_hwc(
                self.generator
                    .forward(hwc_to_tensor(data, size, &self.device))?,
            )
        };
        match self.mode {
            ResizeMode::Reference => {
                let inner = (w / 32 * 32, h / 32 * 32);
                let small = resize_bicubic_f32(data, (w, h), 3, inner);
                Ok(resize_bicubic_f32(&run(&small, inner)?, inner, 3, (w, h)))
            }
            ResizeMode::Pad | ResizeMode::Margin => {
                let centred = self.mode == ResizeMode::Margin;
                let margin = if centred { 2 * MARGIN } else { 0 };
                let outer = (
                    (w + margin).div_ceil(32) * 32,
                    (h + margin).div_ceil(32) * 32,
                );
                let at = if centred {
                    ((outer.0 - w) / 2, (outer.1 - h) / 2)
                } else {
                    (0, 0)
                };
                let y = run(&reflect_pad(data, (w, h), outer, at), outer)?;
                Ok(crop(&y, outer.0, (w, h), at))
            }
        }
    }
}

impl Dehaze for GanDehazer {
    fn dehaze(&self, frame: &RgbImage) -> Result<RgbImage> {
        let (w, h) = (frame.width(), frame.height());
        let y = self.dehaze_unit(&to_unit_range(frame), (w as usize, h as usize))?;
        Ok(from_unit_range(&y, w, h))
    }
}

/// Which dehazer runs before detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DehazeMethod {
    /// None: the camera frame goes to the detector as it is.
    None,
    /// The Dark Channel Prior (no weights).
    Dcp,
    /// The paper's GAN generator (needs weights).
    Gan,
    /// A local-contrast stretch ([`LocalContrast`], no weights).
    Contrast,
}

named_values!(DehazeMethod, "dehazer", {
    None => "none",
    Dcp => "dcp",
    Gan => "gan",
    Contrast => "contrast",
});

/// A dehazer chosen at run time.
#[derive(Debug)]
pub enum Dehazer {
    /// Pass frames through.
    None,
    /// Dark Channel Prior.
    Dcp(DarkChannelPrior),
    /// The GAN (boxed: it is large).
    Gan(Box<GanDehazer>),
    /// Local-contrast stretch.
    Contrast(LocalContrast),
}

impl Dehazer {
    /// Builds the dehazer of a method; `weights` is the generator for [`DehazeMethod::Gan`].
    pub fn load(method: DehazeMethod, weights: Option<&Path>, device: &Device) -> Result<Self> {
        Ok(match method {
            DehazeMethod::None => Dehazer::None,
            DehazeMethod::Dcp => Dehazer::Dcp(DarkChannelPrior::default()),
            DehazeMethod::Contrast => Dehazer::Contrast(LocalContrast::default()),
            DehazeMethod::Gan => {
                let w = weights.ok_or_else(|| {
                    Error::InvalidInput("the gan dehazer needs generator weights".into())
                })?;
                Dehazer::Gan(Box::new(GanDehazer::load(w, device)?))
            }
        })
    }

    /// The GAN in `precision` ([`GanDehazer::with_precision`]); the other methods have no
    /// network and compute as they do in any precision.
    pub fn with_precision(self, precision: Precision) -> Result<Self> {
        Ok(match self {
            Dehazer::Gan(gan) => Dehazer::Gan(Box::new(gan.with_precision(precision)?)),
            other => other,
        })
    }

    /// Which method this is.
    pub fn method(&self) -> DehazeMethod {
        match self {
            Dehazer::None => DehazeMethod::None,
            Dehazer::Dcp(_) => DehazeMethod::Dcp,
            Dehazer::Gan(_) => DehazeMethod::Gan,
            Dehazer::Contrast(_) => DehazeMethod::Contrast,
        }
    }

    /// Sets the GAN's [`ResizeMode`]; the other methods take frames of any size as they are.
    pub fn set_resize_mode(&mut self, mode: ResizeMode) {
        if let Dehazer::Gan(gan) = self {
            gan.mode = mode;
        }
    }

    /// The GAN's [`ResizeMode`]; `None` for the other methods.
    pub fn resize_mode(&self) -> Option<ResizeMode> {
        match self {
            Dehazer::Gan(gan) => Some(gan.mode),
            _ => None,
        }
    }

    /// The dehazed frame, or `None` when this is [`Dehazer::None`] (use the input).
    pub fn apply(&self, frame: &RgbImage) -> Result<Option<RgbImage>> {
        match self {
            Dehazer::None => Ok(None),
            Dehazer::Dcp(d) => d.dehaze(frame).map(Some),
            Dehazer::Gan(g) => g.dehaze(frame).map(Some),
            Dehazer::Contrast(c) => c.dehaze(frame).map(Some),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_range_round_trips_within_a_level() {
        let img = RgbImage::from_fn(5, 3, |x, y| {
            image::Rgb([(x * 50) as u8, (y * 100) as u8, 255])
        });
        let back = from_unit_range(&to_unit_range(&img), 5, 3);
        for (a, b) in img.as_raw().iter().zip(back.as_raw()) {
            assert!(a.abs_diff(*b) <= 1, "{a} {b}");
        }
    }

    #[test]
    fn reflect_pad_mirrors_without_repeating_the_edge() {
        let data: Vec<f32> = (0..3).flat_map(|v| [v as f32; 3]).collect();
        let padded = reflect_pad(&data, (3, 1), (5, 1), (0, 0));
        let row: Vec<f32> = padded.chunks(3).map(|p| p[0]).collect();
        assert_eq!(row, [0.0, 1.0, 2.0, 1.0, 0.0]);
    }

    #[test]
    fn reflect_pad_mirrors_on_all_four_sides_and_crop_takes_the_frame_back() {
        // A 3x2 frame whose pixel (x, y) holds 10 y + x, set at (2, 1) in a 7x4 canvas.
        let data: Vec<f32> = (0..2)
            .flat_map(|y| (0..3).flat_map(move |x| [(10 * y + x) as f32; 3]))
            .collect();
        let padded = reflect_pad(&data, (3, 2), (7, 4), (2, 1));
        let rows: Vec<Vec<f32>> = padded
            .chunks(7 * 3)
            .map(|r| r.chunks(3).map(|p| p[0]).collect())
            .collect();
        let mirrored = |y: f32| -> Vec<f32> {
            [2.0, 1.0, 0.0, 1.0, 2.0, 1.0, 0.0]
                .iter()
                .map(|x| 10.0 * y + x)
                .collect()
        };
        assert_eq!(
            rows,
            [mirrored(1.0), mirrored(0.0), mirrored(1.0), mirrored(0.0)]
        );
        assert_eq!(crop(&padded, 7, (3, 2), (2, 1)), data);
        // Margins wider than the frame mirror again.
        let row: Vec<f32> = reflect_pad(&data[..9], (3, 1), (11, 1), (5, 0))
            .chunks(3)
            .map(|p| p[0])
            .collect();
        assert_eq!(row, [1.0, 0.0, 1.0, 2.0, 1.0, 0.0, 1.0, 2.0, 1.0, 0.0, 1.0]);
    }
}
