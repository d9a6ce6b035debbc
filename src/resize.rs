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

/// OpenCV's bicubic kernel (`A = -0.75`) weights for a fractional offset `x` in [0, 1).
fn cubic_weights(x: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let c0 = ((A * (x + 1.0) - 5.0 * A) * (x + 1.0) + 8.0 * A) * (x + 1.0) - 4.0 * A;
    let c1 = ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = ((A + 2.0) * (1.0 - x) - (A + 3.0)) * (1.0 - x) * (1.0 - x) + 1.0;
    [c0, c1, c2, 1.0 - c0 - c1 - c2]
}

/// Source indices (clamped at the borders) and weights of each output coordinate.
fn cubic_taps(src: usize, dst: usize) -> Vec<([usize; 4], [f32; 4])> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            let idx = [-1i64, 0, 1, 2].map(|k| (s as i64 + k).clamp(0, src as i64 - 1) as usize);
            (idx, cubic_weights(f - s))
        })
        .collect()
}

/// Resizes an interleaved `channels`-channel f32 image (row-major, `width x height`) with
/// OpenCV's `INTER_CUBIC` on float data (matches `cv2.resize` to about 5e-5).
pub fn resize_bicubic_f32(
    src: &[f32],
    (width, height): (usize, usize),
    channels: usize,
    (new_width, new_height): (usize, usize),
) -> Vec<f32> {
    assert_eq!(
        src.len(),
        width * height * channels,
        "buffer does not match its size"
    );
    if (width, height) == (new_width, new_height) {
        return src.to_vec();
    }
    let xs = cubic_taps(width, new_width);
    let mut rows = vec![0f32; height * new_width * channels];
    for y in 0..height {
        let line = &src[y * width * channels..][..width * channels];
        let out = &mut rows[y * new_width * channels..][..new_width * channels];
        for (d, (idx, w)) in xs.iter().enumerate() {
            for c in 0..channels {
                let mut acc = 0.0f32;
                for k in 0..4 {
                    acc += line[idx[k] * channels + c] * w[k];
                }
                out[d * channels + c] = acc;
            }
        }
    }
    let ys = cubic_taps(height, new_height);
    let stride = new_width * channels;
    let mut dst = vec![0f32; new_height * stride];
    for (d, (idx, w)) in ys.iter().enumerate() {
        let out = &mut dst[d * stride..][..stride];
        for k in 0..4 {
            let row = &rows[idx[k] * stride..][..stride];
            for (o, v) in out.iter_mut().zip(row) {
                *o += v * w[k];
            }
        }
    }
    dst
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
