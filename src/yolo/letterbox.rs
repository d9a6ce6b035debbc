//! detect.py's `letterbox`: scale to fit, pad with grey to the network's input shape.

use burn::tensor::{Device, Tensor, TensorData};
use image::{Rgb, RgbImage};

use crate::error::{Error, Result};
use crate::resize::resize_bilinear_cv;

/// Letterbox settings; the default is detect.py's (640, auto, stride 32, grey 114).
#[derive(Debug, Clone, PartialEq)]
pub struct Letterbox {
    /// Target `(height, width)`.
    pub new_shape: (u32, u32),
    /// Pad only up to the next multiple of `stride` (detect.py) instead of to `new_shape`
    /// (the fixed input exported / ONNX models take).
    pub auto: bool,
    /// Allow enlarging images smaller than the target.
    pub scale_up: bool,
    /// Padding multiple in `auto` mode.
    pub stride: u32,
    /// Grey level of the padding.
    pub color: u8,
}

impl Default for Letterbox {
    fn default() -> Self {
        Letterbox {
            new_shape: (640, 640),
            auto: true,
            scale_up: true,
            stride: 32,
            color: 114,
        }
    }
}

/// Where the original image lies inside the letterboxed one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LetterboxInfo {
    /// Original `(height, width)`.
    pub original: (u32, u32),
    /// Letterboxed `(height, width)`: the network input.
    pub input: (u32, u32),
    /// The scale applied.
    pub ratio: f64,
    /// Padding added on the left and top.
    pub left_top: (u32, u32),
}

fn py_round(v: f64) -> i64 {
    v.round_ties_even() as i64
}

impl Letterbox {
    /// The fixed-size mode: scale and pad to exactly `size x size`.
    pub fn fixed(size: u32) -> Self {
        Letterbox {
            new_shape: (size, size),
            auto: false,
            ..Self::default()
        }
    }

    /// detect.py's mode for `--img-size size`.
    pub fn auto(size: u32) -> Self {
        Letterbox {
            new_shape: (size, size),
            ..Self::default()
        }
    }

    /// Letterboxes an image.
    pub fn apply(&self, image: &RgbImage) -> Result<(RgbImage, LetterboxInfo)> {
        let (h, w) = (image.height(), image.width());
        let (nh, nw) = self.new_shape;
        if h == 0 || w == 0 {
            return Err(Error::InvalidInput("image has no pixels".into()));
        }
        if nh == 0 || nw == 0 || (self.auto && self.stride == 0) {
            return Err(Error::InvalidInput(format!(
                "letterbox target {nh}x{nw} (stride {}) is empty",
                self.stride
            )));
        }
        crate::limits::check_pixels(
            "letterbox target",
            nw as u64,
            nh as u64,
            crate::limits::MAX_IMAGE_PIXELS,
        )?;
        let mut r = (nh as f64 / h as f64).min(nw as f64 / w as f64);
        if !self.scale_up {
            r = r.min(1.0);
        }
        let uw = py_round(w as f64 * r).max(1) as u32;
        let uh = py_round(h as f64 * r).max(1) as u32;
        let (mut dw, mut dh) = (nw as f64 - uw as f64, nh as f64 - uh as f64);
        if self.auto {
            // np.mod: the result takes the divisor's sign.
            dw = dw.rem_euclid(self.stride as f64);
            dh = dh.rem_euclid(self.stride as f64);
        }
        dw /= 2.0;
        dh /= 2.0;
        let resized = if (uw, uh) != (w, h) {
            resize_bilinear_cv(image, uw, uh)
        } else {
            image.clone()
        };
        let top = py_round(dh - 0.1).max(0) as u32;
        let bottom = py_round(dh + 0.1).max(0) as u32;
        let left = py_round(dw - 0.1).max(0) as u32;
        let right = py_round(dw + 0.1).max(0) as u32;
        let (ow, oh) = (uw + left + right, uh + top + bottom);
        let mut out = RgbImage::from_pixel(ow, oh, Rgb([self.color; 3]));
        image::imageops::replace(&mut out, &resized, left as i64, top as i64);
        Ok((
            out,
            LetterboxInfo {
                original: (h, w),
                input: (oh, ow),
                ratio: r,
                left_top: (left, top),
            },
        ))
    }
}

/// An RGB image as a `[1, 3, H, W]` tensor in [0, 1] (`/ 255` in f32, as detect.py).
pub fn image_to_tensor(image: &RgbImage, device: &Device) -> Tensor<4> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let mut chw = vec![0f32; 3 * h * w];
    for (i, p) in image.as_raw().chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * h * w + i] = p[c] as f32 / 255.0;
        }
    }
    Tensor::from_data(TensorData::new(chw, [1, 3, h, w]), device)
}

/// Maps `[x1, y1, x2, y2]` boxes from the network input back onto the original image and
/// clips them, as ultralytics' `scale_boxes` (gain and padding recomputed from the shapes).
pub fn scale_boxes(info: &LetterboxInfo, boxes: &mut [[f32; 4]]) {
    let (h1, w1) = (info.input.0 as f64, info.input.1 as f64);
    let (h0, w0) = (info.original.0 as f64, info.original.1 as f64);
    let gain = (h1 / h0).min(w1 / w0);
    let pad_x = ((w1 - w0 * gain) / 2.0) as f32;
    let pad_y = ((h1 - h0 * gain) / 2.0) as f32;
    let gain = gain as f32;
    for b in boxes {
        b[0] = ((b[0] - pad_x) / gain).clamp(0.0, w0 as f32);
        b[1] = ((b[1] - pad_y) / gain).clamp(0.0, h0 as f32);
        b[2] = ((b[2] - pad_x) / gain).clamp(0.0, w0 as f32);
        b[3] = ((b[3] - pad_y) / gain).clamp(0.0, h0 as f32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_mode_pads_to_the_stride() {
        let img = RgbImage::new(768, 576);
        let (out, info) = Letterbox::default().apply(&img).unwrap();
        assert_eq!((out.width(), out.height()), (640, 480));
        assert_eq!(info.left_top, (0, 0));
        let img = RgbImage::new(500, 375);
        let (out, info) = Letterbox::default().apply(&img).unwrap();
        // r = 1.28: 640 x 480, already multiples of 32.
        assert_eq!(
            (out.width(), out.height(), info.left_top),
            (640, 480, (0, 0))
        );
        let img = RgbImage::new(300, 100);
        let (out, info) = Letterbox::default().apply(&img).unwrap();
        // r = 2.133: 640 x 213, padded by 11 to 224 (5 top, 6 bottom).
        assert_eq!(
            (out.width(), out.height(), info.left_top),
            (640, 224, (0, 5))
        );
    }

    #[test]
    fn fixed_mode_is_square() {
        let img = RgbImage::new(300, 100);
        let (out, info) = Letterbox::fixed(640).apply(&img).unwrap();
        assert_eq!((out.width(), out.height()), (640, 640));
        assert_eq!(info.left_top, (0, 213));
        assert_eq!(out.get_pixel(0, 0).0, [114; 3]);
    }

    #[test]
    fn boxes_map_back_and_clip() {
        let img = RgbImage::new(300, 100);
        let (_, info) = Letterbox::fixed(640).apply(&img).unwrap();
        let r = 640.0 / 300.0;
        let mut b = [[0.0, 213.0 + 10.0 * r as f32, 64.0, 800.0]];
        scale_boxes(&info, &mut b);
        assert!((b[0][1] - 10.0).abs() < 0.2 && b[0][3] == 100.0, "{b:?}");
    }
}
