//! Reading images as the reference does (`cv2.imread`): any format and depth the `image`
//! crate decodes becomes 8-bit RGB, and JPEG is decoded by libjpeg-turbo as cv2 decodes it
//! (feature `jpeg-turbo`, on by default).

#[cfg(feature = "jpeg-turbo")]
mod jpeg;

use std::path::Path;

use image::{DynamicImage, RgbImage};

use crate::error::{Error, Result};
use crate::limits::{MAX_IMAGE_PIXELS, check_pixels};

/// Converts any decoded image to 8-bit RGB the way `cv2.imread(path, IMREAD_COLOR)` does:
/// grey is replicated, alpha is dropped (not composited), 16-bit samples keep their high byte.
pub fn to_rgb8(image: DynamicImage) -> RgbImage {
    fn from_u16(w: u32, h: u32, px: impl Iterator<Item = [u16; 3]>) -> RgbImage {
        let raw = px.flat_map(|p| p.map(|v| (v >> 8) as u8)).collect();
        RgbImage::from_raw(w, h, raw).expect("sized for the image")
    }
    let (w, h) = (image.width(), image.height());
    match image {
        DynamicImage::ImageRgb8(img) => img,
        DynamicImage::ImageLuma16(img) => from_u16(w, h, img.pixels().map(|p| [p.0[0]; 3])),
        DynamicImage::ImageLumaA16(img) => from_u16(w, h, img.pixels().map(|p| [p.0[0]; 3])),
        DynamicImage::ImageRgb16(img) => from_u16(w, h, img.pixels().map(|p| p.0)),
        DynamicImage::ImageRgba16(img) => {
            from_u16(w, h, img.pixels().map(|p| [p.0[0], p.0[1], p.0[2]]))
        }
        // 8-bit grey and alpha, and float images (clamped and rounded), convert as usual.
        other => other.to_rgb8(),
    }
}

/// Reads an image file as 8-bit RGB; an undecodable or empty image is an error naming it, and
/// so is one above [`MAX_IMAGE_PIXELS`] (refused from its header, before decoding).
pub fn load_rgb(path: impl AsRef<Path>) -> Result<RgbImage> {
    load_rgb_with_limit(path, MAX_IMAGE_PIXELS)
}

/// [`load_rgb`] with a pixel limit of its own.
pub fn load_rgb_with_limit(path: impl AsRef<Path>, max_pixels: u64) -> Result<RgbImage> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_rgb(&bytes, max_pixels).map_err(|e| match e {
        Error::InvalidInput(reason) => Error::BadImage {
            path: path.to_path_buf(),
            reason,
        },
        Error::TooLarge {
            what: _,
            found,
            limit,
            unit,
        } => Error::TooLarge {
            what: path.display().to_string(),
            found,
            limit,
            unit,
        },
        other => other,
    })
}

/// Decodes an encoded image (PNG, JPEG, ...) held in memory to 8-bit RGB; one above
/// `max_pixels` is refused from its header, before decoding, and the decoder's allocations
/// are bounded too.
pub fn decode_rgb(bytes: &[u8], max_pixels: u64) -> Result<RgbImage> {
    let bad = |reason: String| Error::InvalidInput(reason);
    if bytes.is_empty() {
        return Err(bad("the file is empty".into()));
    }
    #[cfg(feature = "jpeg-turbo")]
    if jpeg::is_jpeg(bytes)
        && let Some(rgb) = jpeg::decode(bytes, max_pixels)?
    {
        return Ok(rgb);
    }
    let reader = || {
        image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| bad(e.to_string()))
    };
    let (w, h) = reader()?
        .into_dimensions()
        .map_err(|e| bad(format!("cannot decode: {e}")))?;
    check_pixels("image", w as u64, h as u64, max_pixels)?;
    let mut reader = reader()?;
    let mut limits = image::Limits::default();
    // 16-bit RGBA is the widest sample layout: 8 bytes a pixel.
    limits.max_alloc = Some(max_pixels.saturating_mul(8).max(1 << 20));
    reader.limits(limits);
    let image = reader
        .decode()
        .map_err(|e| bad(format!("cannot decode: {e}")))?;
    if image.width() == 0 || image.height() == 0 {
        return Err(bad("the image has no pixels".into()));
    }
    Ok(to_rgb8(image))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sixteen_bit_keeps_the_high_byte_and_grey_replicates() {
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(2, 1, vec![0x12ff, 0xff00])
            .unwrap();
        let rgb = to_rgb8(DynamicImage::ImageLuma16(img));
        assert_eq!(rgb.as_raw(), &[0x12, 0x12, 0x12, 0xff, 0xff, 0xff]);
    }

    #[test]
    fn garbage_and_empty_files_name_the_file() {
        let dir = crate::scratch::scratch("imageio");
        let junk = dir.join("junk.png");
        std::fs::write(&junk, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let e = load_rgb(&junk).unwrap_err().to_string();
        assert!(e.contains("junk.png"), "{e}");
        let empty = dir.join("empty.jpg");
        std::fs::write(&empty, b"").unwrap();
        let e = load_rgb(&empty).unwrap_err().to_string();
        assert!(e.contains("empty.jpg") && e.contains("empty"), "{e}");
    }
}
