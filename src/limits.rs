//! Upper bounds on what the crate will allocate for one input, so a corrupt file, a glitching
//! camera or a hostile header is refused with an error instead of exhausting memory.

use crate::error::{Error, Result};

/// Largest image, in pixels, decoded, letterboxed, detected or dehazed by the DCP unless
/// configured otherwise: 40 MP (a 4K frame is 8.3 MP).
pub const MAX_IMAGE_PIXELS: u64 = 40_000_000;

/// Largest frame, in pixels, the GAN dehazes unless configured otherwise: 4 MP. The
/// generator's activations take tens of floats per pixel; larger frames are refused rather
/// than tiled, which would change the output at tile seams.
pub const MAX_GAN_PIXELS: u64 = 4_000_000;

/// Largest weights file read: 4 GiB (yolov5x in fp32 is 350 MB).
pub const MAX_WEIGHTS_BYTES: u64 = 4 << 30;

/// Refuses an image of `width x height` above `limit` pixels; `what` names it.
pub fn check_pixels(what: &str, width: u64, height: u64, limit: u64) -> Result<()> {
    let pixels = width.saturating_mul(height);
    if pixels > limit {
        Err(Error::TooLarge {
            what: format!("{what} of {width}x{height}"),
            found: pixels,
            limit,
            unit: "pixels",
        })
    } else {
        Ok(())
    }
}
