//! Pictures of what the detector saw: labelled boxes drawn onto the frame.

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};

use crate::detection::Detection;

/// A distinct colour per class (ultralytics-like palette).
pub fn class_color(class_id: usize) -> Rgb<u8> {
    const PALETTE: [[u8; 3]; 10] = [
        [255, 56, 56],
        [255, 157, 151],
        [255, 112, 31],
        [255, 178, 29],
        [207, 210, 49],
        [72, 249, 10],
        [26, 147, 52],
        [0, 212, 187],
        [0, 194, 255],
        [52, 69, 147],
    ];
    Rgb(PALETTE[class_id % PALETTE.len()])
}

fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, color: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

/// Draws `text` with an 8x8 bitmap font scaled by `scale`, top-left at `(x, y)`.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: i64, color: Rgb<u8>) {
    for (i, ch) in text.chars().enumerate() {
        let glyph = font8x8::BASIC_FONTS.get(ch).unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits & (1 << col) != 0 {
                    let px = x + (i as i64 * 8 + col) * scale;
                    let py = y + row as i64 * scale;
                    fill_rect(img, px, py, px + scale, py + scale, color);
                }
            }
        }
    }
}

/// Draws each detection's box and a `name 0.91` label.
pub fn draw_detections(img: &mut RgbImage, detections: &[Detection]) {
    let thick = ((img.width().max(img.height()) as i64) / 400).max(2);
    let scale = (img.width().max(img.height()) as i64 / 320).max(1);
    for d in detections {
        let color = class_color(d.class_id);
        let [x1, y1, x2, y2] = d.bbox.map(|v| v.round() as i64);
        fill_rect(img, x1, y1, x2 + 1, y1 + thick, color);
        fill_rect(img, x1, y2 + 1 - thick, x2 + 1, y2 + 1, color);
        fill_rect(img, x1, y1, x1 + thick, y2 + 1, color);
        fill_rect(img, x2 + 1 - thick, y1, x2 + 1, y2 + 1, color);
        let label = format!("{} {:.2}", d.class_name, d.confidence);
        let (lw, lh) = (label.len() as i64 * 8 * scale + 4, 8 * scale + 4);
        let ly = if y1 - lh >= 0 { y1 - lh } else { y1 };
        fill_rect(img, x1, ly, x1 + lw, ly + lh, color);
        draw_text(img, x1 + 2, ly + 2, &label, scale, Rgb([255, 255, 255]));
    }
}

/// Places images side by side (top-aligned) on a white background.
pub fn hstack(images: &[&RgbImage]) -> RgbImage {
    let w = images.iter().map(|i| i.width()).sum();
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let mut out = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let mut x = 0i64;
    for img in images {
        image::imageops::replace(&mut out, *img, x, 0);
        x += img.width() as i64;
    }
    out
}

/// Stacks images top to bottom (left-aligned) on a white background.
pub fn vstack(images: &[&RgbImage]) -> RgbImage {
    let w = images.iter().map(|i| i.width()).max().unwrap_or(0);
    let h = images.iter().map(|i| i.height()).sum();
    let mut out = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let mut y = 0i64;
    for img in images {
        image::imageops::replace(&mut out, *img, 0, y);
        y += img.height() as i64;
    }
    out
}
