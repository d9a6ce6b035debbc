//! JPEG decoded as `cv2.imread` decodes it, so that the detector sees the reference's pixels:
//! libjpeg-turbo (the `mozjpeg` build of it) with its accurate integer IDCT, its fancy
//! (triangle-filter) chroma upsampling and its fixed-point YCbCr conversion, and the EXIF
//! orientation applied. The `image` crate's decoder differs from it by a few levels, enough to
//! move YOLOv5's confidences by some hundredths.

use std::panic::{AssertUnwindSafe, catch_unwind};

use image::metadata::Orientation;
use image::{DynamicImage, RgbImage};
use mozjpeg::{ColorSpace, DctMethod, Decompress, Marker};

use crate::error::{Error, Result};
use crate::limits::check_pixels;

/// Whether `bytes` start as a JPEG file does (SOI and the next marker's prefix).
pub(super) fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8, 0xFF])
}

/// Decodes a JPEG file held in memory to 8-bit RGB; `None` for a colour space libjpeg does not
/// turn into RGB itself (CMYK, YCCK), which the caller hands to the `image` crate. One above
/// `max_pixels` is refused from its header.
pub(super) fn decode(bytes: &[u8], max_pixels: u64) -> Result<Option<RgbImage>> {
    // libjpeg reports a broken file through its error_exit, which the mozjpeg crate turns
    // into an unwind carrying the message: caught here, it becomes an error.
    match catch_unwind(AssertUnwindSafe(|| decode_unguarded(bytes, max_pixels))) {
        Ok(result) => result,
        Err(payload) => {
            let message = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied())
                .unwrap_or("libjpeg stopped");
            Err(Error::InvalidInput(format!(
                "cannot decode JPEG: {message}"
            )))
        }
    }
}

fn decode_unguarded(bytes: &[u8], max_pixels: u64) -> Result<Option<RgbImage>> {
    let bad = |e: std::io::Error| Error::InvalidInput(format!("cannot decode JPEG: {e}"));
    let mut jpeg = Decompress::with_markers(&[Marker::APP(1)])
        .from_mem(bytes)
        .map_err(bad)?;
    let (w, h) = jpeg.size();
    check_pixels("image", w as u64, h as u64, max_pixels)?;
    if w == 0 || h == 0 {
        return Err(Error::InvalidInput("the image has no pixels".into()));
    }
    if matches!(
        jpeg.color_space(),
        ColorSpace::JCS_CMYK | ColorSpace::JCS_YCCK
    ) {
        return Ok(None);
    }
    let orientation = jpeg
        .markers()
        .filter(|m| m.marker == Marker::APP(1))
        .find_map(|m| {
            m.data
                .strip_prefix(b"Exif\0\0")
                .and_then(Orientation::from_exif_chunk)
        });
    // libjpeg's defaults, which cv2 keeps; said here because they are the point.
    jpeg.dct_method(DctMethod::IntegerSlow);
    jpeg.do_fancy_upsampling(true);
    let mut started = jpeg.rgb().map_err(bad)?;
    let pixels = started.read_scanlines::<u8>().map_err(bad)?;
    // A file that ends early has had its rest filled by libjpeg, as for cv2; what follows the
    // image is not read.
    drop(started);
    let rgb = RgbImage::from_raw(w as u32, h as u32, pixels)
        .ok_or_else(|| Error::InvalidInput("libjpeg returned fewer rows than the header".into()))?;
    Ok(Some(match orientation {
        None | Some(Orientation::NoTransforms) => rgb,
        Some(o) => {
            let mut image = DynamicImage::ImageRgb8(rgb);
            image.apply_orientation(o);
            image.into_rgb8()
        }
    }))
}
