//! Image resizing bit-exact to OpenCV's `cv2.resize(..., INTER_LINEAR)` on 8-bit images, so
//! the letterboxed input is the reference's to the last bit.
//!
//! OpenCV computes 11-bit fixed-point weights (`INTER_RESIZE_COEF_BITS`), sums horizontally
//! into ints, then vertically with a shift-and-round; source positions use half-pixel centres,
//! clamped at the borders.

use image::RgbImage;

const COEF_BITS: u32 = 11;
const COEF_SCALE: f32 = (1 << COEF_BITS) as f32;

/// One output coordinate: the first source index and the two fixed-point weights.
#[derive(Clone, Copy)]
struct Tap {
    index: usize,
    w0: i32,
    w1: i32,
    /// Past the last interior sample: only `index` contributes, at full weight.
    edge: bool,
}

fn round_i32(v: f32) -> i32 {
    // `saturate_cast<short>` rounds half to even.
    v.round_ties_even() as i32
}

fn horizontal_taps(src: usize, dst: usize) -> Vec<Tap> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| {
            let mut f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor() as i64;
            f -= s as f32;
            if s < 0 {
                f = 0.0;
                s = 0;
            }
            // Source positions only grow with `d`, so this marks OpenCV's `xmax` onwards.
            let edge = s + 1 >= src as i64;
            if s >= src as i64 - 1 {
                f = 0.0;
                s = src as i64 - 1;
            }
            Tap {
                index: s as usize,
                w0: round_i32((1.0 - f) * COEF_SCALE),
                w1: round_i32(f * COEF_SCALE),
                edge,
            }
        })
        .collect()
}

/// Resizes an RGB image to `width x height` exactly as OpenCV's `INTER_LINEAR` does.
pub fn resize_bilinear_cv(src: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (sw, sh) = (src.width() as usize, src.height() as usize);
    let (dw, dh) = (width as usize, height as usize);
    if sw == dw && sh == dh {
        return src.clone();
    }
    let xs = horizontal_taps(sw, dw);
    let s = src.as_raw();
    // Horizontal pass, every source row: values scaled by 2^11.
    let mut rows = vec![0i32; sh * dw * 3];
    for y in 0..sh {
        let line = &s[y * sw * 3..(y + 1) * sw * 3];
        let out = &mut rows[y * dw * 3..(y + 1) * dw * 3];
        for (d, t) in xs.iter().enumerate() {
            for c in 0..3 {
                let a = line[t.index * 3 + c] as i32;
                out[d * 3 + c] = if t.edge {
                    a << COEF_BITS
                } else {
                    a * t.w0 + line[(t.index + 1) * 3 + c] as i32 * t.w1
                };
            }
        }
    }
    let scale_y = sh as f64 / dh as f64;
    let mut dst = vec![0u8; dw * dh * 3];
    for y in 0..dh {
        let mut f = ((y as f64 + 0.5) * scale_y - 0.5) as f32;
        let sy = f.floor() as i64;
        f -= sy as f32;
        let b0 = round_i32((1.0 - f) * COEF_SCALE);
        let b1 = round_i32(f * COEF_SCALE);
        let clamp = |v: i64| v.clamp(0, sh as i64 - 1) as usize;
        let r0 = &rows[clamp(sy) * dw * 3..][..dw * 3];
        let r1 = &rows[clamp(sy + 1) * dw * 3..][..dw * 3];
        let out = &mut dst[y * dw * 3..(y + 1) * dw * 3];
        for x in 0..dw * 3 {
            let v = (((b0 * (r0[x] >> 4)) >> 16) + ((b1 * (r1[x] >> 4)) >> 16) + 2) >> 2;
            out[x] = v.clamp(0, 255) as u8;
        }
    }
    RgbImage::from_raw(width, height, dst).expect("buffer sized for the image")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_image_stays_constant() {
        let src = RgbImage::from_pixel(37, 23, image::Rgb([200, 13, 77]));
        for (w, h) in [(64, 48), (11, 7), (37, 50)] {
            let out = resize_bilinear_cv(&src, w, h);
            assert!(out.pixels().all(|p| p.0 == [200, 13, 77]), "{w}x{h}");
        }
    }
}
