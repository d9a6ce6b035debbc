//! One layer on a band of a map's rows, for blocks that run several layers a band at a time
//! so that their maps stay in the cache between layers (YOLOv5's C3, `nn::in_place::csp`):
//! a band of Winograd's tile rows from a buffer of the input rows they read into a buffer of
//! output rows, each value that of the whole map's call, bit for bit (a tile reads the same
//! rows and sums in the same order wherever its band starts, as long as it starts on the
//! whole map's 4-row tiles).

use std::ops::Range;

use super::pack::Prologue;
use super::tiles::Rows;
use super::*;

impl PackedConv {
    /// Whether [`Self::forward_rows`] runs on an `h x w` map: the whole map's call takes
    /// Winograd's form.
    pub fn runs_rows(&self, h: usize, w: usize) -> bool {
        self.geometry(h, w)
            .is_ok_and(|g| self.path(&g, false) == profile::Path::Winograd)
    }

    /// Output rows `rows` of this layer over an `h x w` map, from `x` holding the input's rows
    /// `x_first ..` (`[c_in][rows][w]`: every row inside the map that the output rows read,
    /// one above and one below, among them) into `out` holding the output's rows `out_first
    /// ..` (`[c_out][rows][w]`, the rows `rows` among them); with `adding`, added to the values
    /// there (a residual block's sum). Rows of `out` outside `rows` are left as they are.
    /// `rows` starts and ends on Winograd's 4-row tiles (or at the map's last row), and the
    /// whole map's call must take Winograd's form ([`Self::runs_rows`]); errors say which
    /// of these does not hold.
    pub fn forward_rows(
        &self,
        (x, x_first): (&[f32], usize),
        (h, w): (usize, usize),
        rows: Range<usize>,
        (out, out_first): (&mut [f32], usize),
        adding: bool,
    ) -> Result<()> {
        self.forward_rows_with((x, x_first), (h, w), rows, (out, out_first), None, adding)
    }

    /// [`Self::forward_rows`] with a prologue applied to the input first.
    pub(crate) fn forward_rows_with(
        &self,
        (x, x_first): (&[f32], usize),
        (h, w): (usize, usize),
        rows: Range<usize>,
        (out, out_first): (&mut [f32], usize),
        prologue: Option<Prologue>,
        adding: bool,
    ) -> Result<()> {
        let g = self.geometry(h, w)?;
        let path = self.path(&g, prologue.is_some());
        if path != profile::Path::Winograd {
            return Err(Error::InvalidInput(format!(
                "a band of rows runs on Winograd's form; this layer takes {path:?} on {h}x{w}"
            )));
        }
        let tile = winograd::TILE;
        if rows.is_empty() || rows.end > h {
            return Err(Error::InvalidInput(format!(
                "a band of rows {rows:?} of a map of {h} rows"
            )));
        }
        if !rows.start.is_multiple_of(tile) || !(rows.end.is_multiple_of(tile) || rows.end == h) {
            return Err(Error::InvalidInput(format!(
                "a band of rows {rows:?} must start and end on Winograd's {tile}-row tiles"
            )));
        }
        let held = held_rows("the input", x.len(), self.c_in * w, x_first, h)?;
        let reads = winograd::rows_read(rows.clone(), h);
        let into = held_rows("the output", out.len(), self.c_out * w, out_first, h)?;
        for (what, buffer, need) in [("input", held, reads), ("output", into, rows.clone())] {
            if need.start < buffer.first || need.end > buffer.first + buffer.count {
                return Err(Error::InvalidInput(format!(
                    "the {what} buffer holds rows {}..{}; the band needs rows {need:?}",
                    buffer.first,
                    buffer.first + buffer.count
                )));
            }
        }
        let band = self.geometry(rows.len(), w)?;
        let tile_rows = rows.start / tile..rows.end.div_ceil(tile);
        profile::timed(
            || self.layer_time(&band, path),
            || {
                // SAFETY: `held` holds every input row the tiles read inside the map and
                // `into` their output rows (both checked above), in buffers of those lengths.
                unsafe {
                    self.compute_winograd_rows(
                        (x, held),
                        &g,
                        prologue,
                        (out.as_mut_ptr(), into, adding),
                        tile_rows,
                    )
                }
            },
        );
        Ok(())
    }
}

/// The rows a buffer of `len` values, `row_len` a row (all channels), holds from row `first`
/// of an `h`-row map; an error where that is not a whole number of rows inside the map.
fn held_rows(what: &str, len: usize, row_len: usize, first: usize, h: usize) -> Result<Rows> {
    let count = len / row_len.max(1);
    if count * row_len != len || first + count > h {
        return Err(Error::InvalidInput(format!(
            "{what}: {len} values are not whole rows of {row_len} within the map's {h} rows \
             from row {first}"
        )));
    }
    Ok(Rows { first, count })
}

impl PackedConv {
    /// A pointwise layer on `pixels` pixels of each channel, from `x` holding its input planes
    /// `in_plane` values apart into `out` holding its output planes `out_plane` apart: a band of
    /// a map's rows read and written where they lie in larger planes (a block's band buffer,
    /// the block's whole output), with no copy. The direct paths' values, so the whole map's
    /// call's bit for bit. `Ok(false)`, nothing written, where the call takes another path
    /// (one that reads whole planes only); an error where the layer is not pointwise or `x`
    /// is short.
    ///
    /// # Safety
    /// `out` must be valid for writes of `c_out` runs of `pixels` values, `out_plane` apart,
    /// which nothing else reads or writes meanwhile.
    pub(crate) unsafe fn forward_pointwise_planes(
        &self,
        (x, in_plane): (&[f32], usize),
        pixels: usize,
        prologue: Option<Prologue>,
        (out, out_plane): (*mut f32, usize),
    ) -> Result<bool> {
        let g = self.geometry(1, pixels)?;
        if !g.is_pointwise() || pixels == 0 {
            return Err(Error::InvalidInput(format!(
                "planes of a band run a pointwise layer; this one is {}x{} at stride {} on {pixels} pixels",
                g.kh, g.kw, g.stride
            )));
        }
        let fits = in_plane >= pixels && out_plane >= pixels;
        if !fits || x.len() < (self.c_in - 1) * in_plane + pixels {
            return Err(Error::InvalidInput(format!(
                "{} input values for {} channels of {pixels} pixels, planes {in_plane} apart \
                 (output planes {out_plane} apart)",
                x.len(),
                self.c_in
            )));
        }
        let path = self.path(&g, prologue.is_some());
        if !matches!(path, profile::Path::Direct | profile::Path::DirectBf16) {
            return Ok(false);
        }
        profile::timed(
            || self.layer_time(&g, path),
            // SAFETY: `x` holds the planes (checked above); `out` the caller's contract.
            || unsafe { self.compute_direct((x, in_plane), &g, prologue, (out, out_plane)) },
        );
        Ok(true)
    }
}
