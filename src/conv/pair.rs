//! Two layers a band of rows at a time: each task makes the rows of the first layer's output
//! that a band of the second's output rows reads, into a buffer of its own (in its core's L2),
//! and runs the second layer on them at once, so the first layer's output never exists
//! whole: yolov5s's stem writes 13 MB at 640x640 that its first stride-2 layer reads back,
//! from memory on a busy machine. A band's first rows are those the band before it read last
//! (one for a 3x3 stride-2 second layer), made again: the same sums, so the same values. The
//! band is channel-blocked (`conv::blocked`) with the second layer's padding as its border.
//! Both layers run on the broadcast path's tiles, whose outputs are the same whatever the
//! rows a task runs and whatever the layout: the pair's output is the two calls' in turn, bit
//! for bit.

#[cfg(target_arch = "x86_64")]
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::tiles::{CH, Rows, Tiles};
use super::*;

/// Bytes of the first layer's output a band holds, within L2 beside the rest a task reads.
const BAND_BYTES: usize = 512 * 1024;

impl PackedConv {
    /// Whether [`Self::forward_pair`] runs `self` and then `next` on an `h x w` image a band
    /// of rows at a time: both take the broadcast path (f32 products, in either precision)
    /// from and into NCHW planes, neither is pointwise, and `next` reads `self`'s channels.
    pub fn pairs_with(&self, next: &PackedConv, h: usize, w: usize) -> bool {
        let Ok(g) = self.geometry(h, w) else {
            return false;
        };
        let Ok(g2) = next.geometry(g.oh(), g.ow()) else {
            return false;
        };
        next.c_in == self.c_out && self.runs_in_bands(&g) && next.runs_in_bands(&g2)
    }

    /// Whether a call on `g` can run a band of output rows at a time on the broadcast path's
    /// tiles, from and into NCHW planes: it takes that path, reads its input as it lies (not
    /// blocked) and is not pointwise (whose tiles run across rows).
    fn runs_in_bands(&self, g: &Geometry) -> bool {
        self.path(g, false) == profile::Path::Broadcast
            && !self.reads_blocked(g)
            && !g.is_pointwise()
    }

    /// This convolution of one `h x w` image `x` (`[c_in][h][w]`), a band of output rows at a
    /// time where its tiles run so (the broadcast path from NCHW planes, as for
    /// [`Self::pairs_with`]): for each of `bands` (ranges of output rows), on the pool's
    /// threads, the band's rows are made into a buffer of the task's own (`[c_out][rows][ow]`)
    /// and handed to `consume` with the band's index, so that the next layer reads them from
    /// the cache and the whole output never exists. The values are the whole call's, bit for
    /// bit (the same tiles). `Ok(false)`, with nothing run, where the tiles do not run in
    /// bands.
    pub fn forward_bands(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        bands: &[std::ops::Range<usize>],
        consume: impl Fn(usize, &[f32]) + Sync,
    ) -> Result<bool> {
        let g = self.geometry(h, w)?;
        check_len("the input", x.len(), self.c_in * h * w)?;
        if let Some(bad) = bands.iter().find(|b| b.start >= b.end || b.end > g.oh()) {
            return Err(Error::InvalidInput(format!(
                "a band of output rows {bad:?} of a map of {} rows",
                g.oh()
            )));
        }
        if !cfg!(target_arch = "x86_64") || !self.runs_in_bands(&g) {
            return Ok(false);
        }
        #[cfg(target_arch = "x86_64")]
        {
            let layer = || self.layer_time(&g, profile::Path::Banded);
            profile::timed(layer, || {
                bands.par_iter().enumerate().for_each(|(i, band)| {
                    let rows = Rows {
                        first: band.start,
                        count: band.len(),
                    };
                    let len = self.c_out * rows.count * g.ow();
                    let mut buf = Vec::<f32>::with_capacity(len);
                    let input = (x, Layout::Planes, Rows::whole(g.h));
                    let into = (OutPtr(buf.as_mut_ptr()), Layout::Planes, rows);
                    // SAFETY: the buffer's capacity holds rows `band` of the output, every
                    // value of which the band's tiles write; the input is whole (checked);
                    // `runs_in_bands` checked the tiles.
                    unsafe {
                        Tiles::new(self, g, input, into).rows(band.clone(), (0, self.c_out / CH));
                        buf.set_len(len);
                    }
                    consume(i, &buf);
                })
            });
        }
        Ok(true)
    }

    /// `next`'s convolution of `self`'s convolution of a batch of `n` images `x`
    /// (`[n][c_in][h][w]`): `next`'s output and its height and width, as [`Self::forward`]
    /// gives them; a band at a time where [`Self::pairs_with`], else the two calls in turn; the
    /// same values either way, bit for bit.
    pub fn forward_pair(
        &self,
        next: &PackedConv,
        x: &[f32],
        n: usize,
        (h, w): (usize, usize),
    ) -> Result<(Vec<f32>, usize, usize)> {
        self.forward_pair_in(next, x, n, (h, w), BAND_BYTES)
    }

    /// [`Self::forward_pair`] with bands of about `band_bytes` of the first layer's output.
    pub(super) fn forward_pair_in(
        &self,
        next: &PackedConv,
        x: &[f32],
        n: usize,
        (h, w): (usize, usize),
        band_bytes: usize,
    ) -> Result<(Vec<f32>, usize, usize)> {
        let g = self.geometry(h, w)?;
        if next.c_in != self.c_out {
            return Err(Error::InvalidInput(format!(
                "a pair of convolutions: the second reads {} channels, the first makes {}",
                next.c_in, self.c_out
            )));
        }
        let g2 = next.geometry(g.oh(), g.ow())?;
        check_len("the input", x.len(), n * self.c_in * h * w)?;
        #[cfg(target_arch = "x86_64")]
        if self.pairs_with(next, h, w) {
            let (in_len, out_len) = (self.c_in * h * w, next.c_out * g2.oh() * g2.ow());
            // Not zeroed: the tiles write every value.
            let mut out = Vec::<f32>::with_capacity(n * out_len);
            let layer = || {
                let mut both = self.layer_time(&g, profile::Path::Banded);
                both.flop += next.layer_time(&g2, profile::Path::Banded).flop;
                both
            };
            for i in 0..n {
                let x = &x[i * in_len..][..in_len];
                // SAFETY: image i of the checked input, into its part of the capacity;
                // `pairs_with` checked both layers' tiles.
                profile::timed(layer, || unsafe {
                    let at = out.as_mut_ptr().add(i * out_len);
                    self.compute_pair(next, x, (&g, &g2), at, band_bytes)
                });
            }
            // SAFETY: every value of the `n` outputs is written above.
            unsafe { out.set_len(n * out_len) };
            return Ok((out, g2.oh(), g2.ow()));
        }
        let (y, h1, w1) = self.forward(x, n, h, w)?;
        next.forward(&y, n, h1, w1)
    }

    /// The bands of [`Self::forward_pair_in`]: tasks of a few of `next`'s output rows, each
    /// making the rows of `self`'s output they read into its thread's band first.
    ///
    /// # Safety
    /// `x` must hold `g`'s input and `out` be valid for writes of `g2`'s output; both layers'
    /// tiles must apply (`pairs_with`).
    #[cfg(target_arch = "x86_64")]
    unsafe fn compute_pair(
        &self,
        next: &PackedConv,
        x: &[f32],
        (g, g2): (&Geometry, &Geometry),
        out: *mut f32,
        band_bytes: usize,
    ) {
        let (h1, w1) = (g.oh(), g.ow());
        let oh = g2.oh();
        let pad = g2.pad;
        let bordered = Layout::Blocked { pad };
        // The rows of the first layer's output, its border's counted, that a band of output
        // rows `r0 .. r1` reads; and those of them inside the map, by the map's count.
        let reads = |r0: usize, r1: usize| {
            let first = r0 * g2.stride;
            let end = ((r1 - 1) * g2.stride + g2.kh).min(h1 + 2 * pad);
            Rows {
                first,
                count: end - first,
            }
        };
        let made =
            |rows: Rows| (rows.first.max(pad) - pad)..(rows.first + rows.count - pad).min(h1);
        let row_bytes = self.c_out * (w1 + 2 * pad) * size_of::<f32>();
        let held = (band_bytes / row_bytes.max(1)).max(g2.kh);
        let threads = rayon::current_num_threads();
        let band = ((held - g2.kh) / g2.stride + 1)
            .min(oh.div_ceil(4 * threads))
            .max(1);
        let out = OutPtr(out);
        (0..oh.div_ceil(band)).into_par_iter().for_each(|task| {
            let (r0, r1) = (task * band, ((task + 1) * band).min(oh));
            let rows = reads(r0, r1);
            // A task's own band, blocked with the second layer's padding as its border (its
            // windows then read whole cache lines, and the first layer's tiles store as they
            // are, untransposed), freed as it ends (a buffer held by each thread would sit in
            // the heap between a pass's maps and raise its peak); not zeroed: the first
            // layer's tiles and the border write every value of its rows.
            let len = self.c_out * rows.count * (w1 + 2 * pad);
            let mut buf = Vec::<f32>::with_capacity(len);
            let input = (x, Layout::Planes, Rows::whole(g.h));
            let band = (OutPtr(buf.as_mut_ptr()), bordered, rows);
            // SAFETY: the band's capacity holds rows `rows` of the first layer's blocked
            // output, which this task alone writes, every value (the border, then the tiles of
            // its rows inside the map); the input is whole (the caller's contract).
            unsafe {
                blocked::zero_border(buf.as_mut_ptr(), self.c_out, (h1, w1), pad, rows);
                Tiles::new(self, *g, input, band).rows(made(rows), (0, self.c_out / CH));
                buf.set_len(len);
            }
            let band = (&buf[..], bordered, rows);
            let into = (out, Layout::Planes, Rows::whole(oh));
            // SAFETY: output rows `r0 .. r1` are this task's and read only rows `rows` of the
            // first layer's output (`reads`); `out` holds the whole output.
            unsafe { Tiles::new(next, *g2, band, into).rows(r0..r1, (0, next.c_out / CH)) };
        });
    }
}
