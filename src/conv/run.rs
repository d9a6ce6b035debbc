//! The packed convolution run on host slices: input pixels packed per block, the direct and
//! Winograd paths, and the threads they split over. No burn type appears here.

use std::cell::RefCell;

use rayon::prelude::*;

use super::pack::{Prologue, next_block_ahead, pack_pixels};
use super::*;

/// The most bytes of a call's pixel panels packed once for all its groups of output channels.
const SHARED_PANELS: usize = 8 << 20;

thread_local! {
    /// Each thread's packed pixel panels, reused from call to call.
    static PANELS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// Each thread's pixel panels as bf16 pairs (calls in bf16, [`PackedConv::with_operands`]).
    static PAIRED: RefCell<Vec<u32>> = const { RefCell::new(Vec::new()) };
    /// The calling thread's pixel panels packed once for all of a call's groups (f32, or bf16
    /// pairs).
    static SHARED: RefCell<(Vec<f32>, Vec<u32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

impl PackedConv {
    /// Convolves one image `x` (`[c_in][h][w]`) into `out` (`[c_out][oh][ow]`).
    pub fn forward_image(&self, x: &[f32], h: usize, w: usize, out: &mut [f32]) -> Result<()> {
        self.forward_image_with(x, h, w, None, out)
    }

    /// [`Self::forward_image`] with a prologue (a per-channel `max(0, scale * x + shift)`)
    /// applied to the input first.
    pub(crate) fn forward_image_with(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        prologue: Option<Prologue>,
        out: &mut [f32],
    ) -> Result<()> {
        self.convolve_image(x, h, w, prologue, out, false)
    }

    /// Adds the convolution of one image `x` (`[c_in][h][w]`) to `out` (`[c_out][oh][ow]`),
    /// after the activation: a residual block's `out + act(conv(x))`. Winograd's form adds as
    /// it writes each output, so the sum costs no pass of its own.
    pub fn forward_image_adding(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
    ) -> Result<()> {
        self.convolve_image(x, h, w, None, out, true)
    }

    /// [`Self::forward_image_with`], or with `adding` [`Self::forward_image_adding`] (with the
    /// prologue).
    pub(super) fn convolve_image(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        prologue: Option<Prologue>,
        out: &mut [f32],
        adding: bool,
    ) -> Result<()> {
        let g = self.checked(x, h, w, prologue, 1)?;
        if out.len() != self.c_out * g.oh() * g.ow() {
            return Err(Error::InvalidInput(format!(
                "convolution into {}x{}x{}: got {} output values",
                self.c_out,
                g.oh(),
                g.ow(),
                out.len()
            )));
        }
        // SAFETY: `out` holds the whole output (checked above), `x` the input (checked).
        unsafe { self.compute(x, &g, prologue, out.as_mut_ptr(), adding) };
        Ok(())
    }

    /// The geometry over a batch of `n` images `x`, after checking the input's length and the
    /// prologue's.
    fn checked(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        prologue: Option<Prologue>,
        n: usize,
    ) -> Result<Geometry> {
        let g = self.geometry(h, w)?;
        if x.len() != n * self.c_in * h * w {
            return Err(Error::InvalidInput(format!(
                "a batch of {n} {}x{h}x{w} images holds {} values, got {}",
                self.c_in,
                n * self.c_in * h * w,
                x.len()
            )));
        }
        if let Some(p) = prologue
            && (p.scale.len() != self.c_in || p.shift.len() != self.c_in)
        {
            return Err(Error::InvalidInput(
                "a prologue needs one scale and shift per input channel".into(),
            ));
        }
        Ok(g)
    }

    /// Convolves one checked image into `out`, writing every one of its `c_out * oh * ow`
    /// values (it never reads one it has not written, so `out` may be uninitialised); with
    /// `adding`, adds them to the values `out` holds instead.
    ///
    /// # Safety
    /// `x` must hold `c_in * h * w` values of `g` and `out` be valid for writes of the output
    /// (and reads, with `adding`).
    unsafe fn compute(
        &self,
        x: &[f32],
        g: &Geometry,
        prologue: Option<Prologue>,
        out: *mut f32,
        adding: bool,
    ) {
        let path = self.path(g, prologue.is_some());
        // SAFETY: the caller's contract, forwarded.
        profile::timed(
            || self.layer_time(g, path),
            || unsafe {
                if !adding || path == profile::Path::Winograd {
                    return self.compute_path(path, x, g, prologue, out, adding);
                }
                // The other paths write their tiles as they are: into a buffer, then added.
                let len = self.c_out * g.oh() * g.ow();
                let mut y = Vec::with_capacity(len);
                self.compute_path(path, x, g, prologue, y.as_mut_ptr(), false);
                y.set_len(len);
                crate::cpu::add_in_place(std::slice::from_raw_parts_mut(out, len), &y);
            },
        )
    }

    /// A call's record for [`profile`]: this layer on `g`'s input by `path`, no time yet.
    pub(super) fn layer_time(&self, g: &Geometry, path: profile::Path) -> profile::LayerTime {
        profile::LayerTime {
            c_in: self.c_in,
            c_out: self.c_out,
            kernel: self.kernel,
            stride: self.stride,
            input: [g.h, g.w],
            path,
            calls: 0,
            seconds: 0.0,
            flop: 2.0 * (self.c_out * g.k() * g.oh() * g.ow()) as f64,
        }
    }

    /// The path a call on one `h x w` image takes (inside [`with_products_in`]`(Precision::Bf16,
    /// ..)`, the one in bf16), as `bench --layers` records it.
    ///
    /// [`Precision::Bf16`]: crate::precision::Precision::Bf16
    pub fn path_for(&self, h: usize, w: usize) -> Result<profile::Path> {
        Ok(self.path(&self.geometry(h, w)?, false))
    }

    /// The path a call on `g` (with a prologue or not) takes.
    pub(super) fn path(&self, g: &Geometry, prologue: bool) -> profile::Path {
        if self.planes_apply(g) {
            return profile::Path::Planes;
        }
        if self.takes_winograd(g.h, g.w) {
            return profile::Path::Winograd;
        }
        // Whether pairs would run, without making them: a layer on another path never reads
        // them (the packed path makes them at its first bf16 call).
        let pairs = self.pairs_apply();
        if self.takes_broadcast(g, prologue, pairs) {
            profile::Path::Broadcast
        } else if pairs {
            profile::Path::DirectBf16
        } else {
            profile::Path::Direct
        }
    }

    /// [`Self::compute`] by `path`.
    ///
    /// # Safety
    /// As for [`Self::compute`], with `path` [`Self::path`]'s for the call.
    unsafe fn compute_path(
        &self,
        path: profile::Path,
        x: &[f32],
        g: &Geometry,
        prologue: Option<Prologue>,
        out: *mut f32,
        adding: bool,
    ) {
        debug_assert!(!adding || path == profile::Path::Winograd);
        match path {
            profile::Path::Winograd => {
                // SAFETY: the caller's contract, forwarded.
                unsafe { self.compute_winograd(x, g, prologue, (out, adding)) };
                return;
            }
            profile::Path::Planes => {
                // SAFETY: the caller's contract, forwarded; `path` checked `planes_apply`.
                unsafe { self.compute_planes(x, g, prologue, out) };
                return;
            }
            #[cfg(target_arch = "x86_64")]
            profile::Path::Broadcast => {
                // SAFETY: the caller's contract, forwarded.
                unsafe { self.compute_broadcast(x, g, out) };
                return;
            }
            _ => {}
        }
        let pixels = g.oh() * g.ow();
        // SAFETY: the caller's contract, forwarded (a whole image's planes).
        unsafe { self.compute_direct((x, g.h * g.w), g, prologue, (out, pixels)) }
    }

    /// [`Self::compute`] by the direct paths (packed, f32 or bf16 pairs), from an input whose
    /// channel planes are `in_plane` values apart into an output whose planes are `out_plane`
    /// apart (a whole image's: `h * w` and `oh * ow`; a pointwise layer's band of pixels inside
    /// larger planes, [`Self::forward_pointwise_planes`]).
    ///
    /// # Safety
    /// `x` must hold `g`'s input, planes `in_plane` apart; `out` be valid for writes of the
    /// output, planes `out_plane` apart; `in_plane` and `out_plane` at least a plane's pixels.
    pub(super) unsafe fn compute_direct(
        &self,
        (x, in_plane): (&[f32], usize),
        g: &Geometry,
        prologue: Option<Prologue>,
        (out, out_plane): (*mut f32, usize),
    ) {
        let (oh, ow) = (g.oh(), g.ow());
        let g = g.flattened();
        let (mr, nr) = kernel::tile(self.isa);
        let k = g.k();
        // Reduction blocks as even as the L1 budget allows (288 = 3 x 96, not 128 + 128 + 32):
        // a short last block would reload and store the output tile for little arithmetic.
        let kc_budget = (PANEL_BYTES / (4 * nr)).max(1);
        let kc_max = k.div_ceil(k.div_ceil(kc_budget));
        // bf16 pairs: every block but the last starts a pair (even), and the pairs kernel is
        // the AVX-512 tile's.
        let pairs = self.pairs_for_call();
        // A 1x1, stride-1 layer in bf16 pairs its pixels straight from the input rows: no f32
        // panel, so blocks twice as deep fill the same L1 budget.
        let pair_rows_in_place = pairs.is_some() && g.kh * g.kw == 1 && g.stride == 1 && g.pad == 0;
        let kc_max = match (pairs.is_some(), pair_rows_in_place) {
            (true, true) => k.div_ceil(k.div_ceil(2 * kc_budget)).next_multiple_of(2),
            (true, false) => kc_max.next_multiple_of(2),
            (false, _) => kc_max,
        };
        // On AMX every block but the last starts a tile step (16 pairs).
        let amx = pairs.and_then(|pw| self.amx_for_call(pw));
        let kc_max = amx.map_or(kc_max, |_| kc_max.next_multiple_of(2 * super::amx::STEP));
        let pixels = oh * ow;
        // Pixel blocks of at most PANELS_PER_BLOCK panels, balanced; then, for at least two
        // tasks a thread on small maps, groups of output channels (each group packs its
        // pixels again, but the weights, the larger stream there, are read once per block).
        let threads = rayon::current_num_threads();
        let want = 2 * threads;
        let panels = pixels.div_ceil(nr);
        // Few blocks (small maps): as many per thread, or one thread waits on the last.
        let mut n_blocks = panels.div_ceil(PANELS_PER_BLOCK);
        if n_blocks < 8 * threads {
            n_blocks = n_blocks.next_multiple_of(threads).min(panels);
        }
        let per_block = panels.div_ceil(n_blocks).max(1);
        let block = per_block * nr;
        let blocks = pixels.div_ceil(block);
        let co_panels = self.c_out.div_ceil(mr);
        let groups = want.div_ceil(blocks).clamp(1, co_panels);
        let per_group = co_panels.div_ceil(groups);
        // A 1x1, stride-1 convolution's pixel panels are rows of its input already: the
        // kernel can read full ones in place (a prologue still needs the packing pass). Those
        // rows lie a plane apart, often a multiple of 4 KiB, so they share a few L1 sets: that
        // pays only for a few weight panels per pixel panel (measured on yolov5s's layers: a
        // gain at 32 output channels, a loss at 128).
        let in_place = g.kh * g.kw == 1
            && g.stride == 1
            && g.pad == 0
            && prologue.is_none()
            && pairs.is_none()
            && per_group <= IN_PLACE_PANELS;
        let paired_len = kc_max / 2 * nr;
        // Block `blk`'s panels for the reduction block from `k0`, packed into `buf` (f32, each
        // `kc_max * nr`) and, in bf16, paired into `paired` (each `paired_len`); full panels
        // that the kernel reads in place are skipped.
        let pack_block = |blk: usize, k0: usize, buf: &mut [f32], paired: &mut [u32]| {
            let (p_start, p_end) = (blk * block, ((blk + 1) * block).min(pixels));
            let kc = kc_max.min(k - k0);
            if pair_rows_in_place {
                // The whole block at once: each channel's pixels read as one run.
                let ahead = next_block_ahead(&g, (k0, kc), in_plane, block);
                let (pixels, panels) = ((p_start, p_end - p_start), (nr, paired_len, ahead));
                super::pairs::pair_channels(
                    x,
                    in_plane,
                    pixels,
                    (k0, kc),
                    prologue,
                    panels,
                    paired,
                );
                return;
            }
            let ahead = next_block_ahead(&g, (k0, kc), in_plane, block);
            for j in 0..(p_end - p_start).div_ceil(nr) {
                let p0 = p_start + j * nr;
                if in_place && p_end - p0 >= nr {
                    continue;
                }
                let at = if pairs.is_some() { 0 } else { j * kc_max * nr };
                let panel = &mut buf[at..][..kc_max * nr];
                pack_pixels(
                    (x, in_plane),
                    &g,
                    p0,
                    nr.min(p_end - p0),
                    k0,
                    kc,
                    nr,
                    ahead,
                    self.isa,
                    prologue,
                    panel,
                );
                if pairs.is_some() {
                    let dst = &mut paired[j * paired_len..][..paired_len];
                    super::pairs::pair_rows(&panel[..kc * nr], kc, nr, dst);
                }
            }
        };
        // Where groups of output channels share pixel blocks, each block is packed once for
        // all of them, before the GEMMs (as Winograd's shared input transform).
        let k_blocks = k.div_ceil(kc_max);
        let (f32_unit, pairs_unit) = (per_block * kc_max * nr, per_block * paired_len);
        let unit_bytes = match pairs {
            Some(_) => pairs_unit * size_of::<u32>(),
            None => f32_unit * size_of::<f32>(),
        };
        let share = groups > 1 && !in_place && blocks * k_blocks * unit_bytes <= SHARED_PANELS;
        #[cfg(test)]
        let share = share && !tests::PER_TASK_PACKING.get();
        #[cfg(test)]
        tests::SHARED_PACKING.set(tests::SHARED_PACKING.get() + share as usize);
        with_held(&SHARED, |(all_f32, all_pairs)| {
            let units = blocks * k_blocks;
            let shared = share.then(|| {
                if pairs.is_some() {
                    all_pairs.resize(all_pairs.len().max(units * pairs_unit), 0);
                    all_pairs[..units * pairs_unit]
                        .par_chunks_mut(pairs_unit)
                        .enumerate()
                        .for_each(|(u, paired)| {
                            PANELS.with_borrow_mut(|buf| {
                                buf.resize(buf.len().max(kc_max * nr), 0.0);
                                pack_block(u / k_blocks, u % k_blocks * kc_max, buf, paired);
                            })
                        });
                } else {
                    all_f32.resize(all_f32.len().max(units * f32_unit), 0.0);
                    all_f32[..units * f32_unit]
                        .par_chunks_mut(f32_unit)
                        .enumerate()
                        .for_each(|(u, buf)| {
                            pack_block(u / k_blocks, u % k_blocks * kc_max, buf, &mut [])
                        });
                }
                (&all_f32[..], &all_pairs[..])
            });
            let out_ptr = OutPtr(out);
            (0..blocks * groups).into_par_iter().for_each(|task| {
                // Blocks vary fastest: each thread's half of the tasks holds every block, the
                // short last one included, once per group.
                let (blk, grp) = (task % blocks, task / blocks);
                let (i0, i1) = (grp * per_group, ((grp + 1) * per_group).min(co_panels));
                let (p_start, p_end) = (blk * block, ((blk + 1) * block).min(pixels));
                // SAFETY: the unit runs here (`amx_for_call`); this task's tiles are the
                // thread's until the guard drops, at its end.
                let _tiles = amx.map(|amx| unsafe { amx.unit.begun() });
                PANELS.with_borrow_mut(|buf| {
                    PAIRED.with_borrow_mut(|paired| {
                        let n_panels = (p_end - p_start).div_ceil(nr);
                        if shared.is_none() {
                            if !pair_rows_in_place {
                                let panels = if pairs.is_some() { 1 } else { n_panels };
                                buf.resize(buf.len().max(kc_max * nr * panels), 0.0);
                            }
                            if pairs.is_some() {
                                paired.resize(paired.len().max(paired_len * n_panels), 0);
                            }
                        }
                        let mut k0 = 0;
                        while k0 < k {
                            let kc = kc_max.min(k - k0);
                            let (panels, paired): (&[f32], &[u32]) = match shared {
                                Some((all_f32, all_pairs)) => {
                                    let unit = blk * k_blocks + k0 / kc_max;
                                    if pairs.is_some() {
                                        (&[], &all_pairs[unit * pairs_unit..][..pairs_unit])
                                    } else {
                                        (&all_f32[unit * f32_unit..][..f32_unit], &[])
                                    }
                                }
                                None => {
                                    pack_block(blk, k0, buf, paired);
                                    (&buf[..], &paired[..])
                                }
                            };
                            let last = k0 + kc == k;
                            for j in 0..n_panels {
                                let p0 = p_start + j * nr;
                                let cols = nr.min(p_end - p0);
                                for i in i0..i1 {
                                    let rows = mr.min(self.c_out - i * mr);
                                    let start = if k0 == 0 {
                                        kernel::Start::Bias(&self.bias[i * mr..][..mr])
                                    } else {
                                        kernel::Start::Accumulate
                                    };
                                    let act = if last {
                                        self.activation
                                    } else {
                                        Activation::Identity
                                    };
                                    // SAFETY: tile (i, p0) lies inside `out` when full; partial
                                    // tiles go through a local buffer. Tasks own disjoint tiles.
                                    // A bf16 form is made only for the AVX-512 tile on
                                    // AVX512_BF16.
                                    unsafe {
                                        let c = out_ptr.get().add(i * mr * out_plane + p0);
                                        if let Some(pw) = pairs {
                                            let (kp, kcp) = (k.div_ceil(2), kc.div_ceil(2));
                                            let at = |i: usize| (i * kp + k0 / 2) * mr;
                                            let a = &pw[at(i)..][..kcp * mr];
                                            let next =
                                                kernel::ahead(pw, (i + 1 < i1).then(|| at(i + 1)));
                                            let b = &paired[j * paired_len..][..kcp * nr];
                                            let tile = (c, out_plane);
                                            if let Some(amx) = amx {
                                                let reduction = (k0 / 2, kcp);
                                                let shape = (rows, cols);
                                                amx.tile(i, reduction, b, tile, shape, start, act);
                                                continue;
                                            }
                                            super::pairs::tile(
                                                kcp,
                                                (a, next),
                                                b,
                                                tile,
                                                (rows, cols),
                                                start,
                                                act,
                                            );
                                        } else {
                                            let b = if in_place && cols == nr {
                                                (&x[k0 * in_plane + p0..], in_plane)
                                            } else {
                                                (&panels[j * kc_max * nr..][..kc * nr], nr)
                                            };
                                            let at = |i: usize| i * k * mr + k0 * mr;
                                            let a = &self.weights[at(i)..][..kc * mr];
                                            // The next panel's weights, fetched as these run.
                                            let next = (i + 1 < i1).then(|| at(i + 1));
                                            let next = kernel::ahead(&self.weights, next);
                                            let a = (a, next);
                                            self.tile(
                                                kc, a, b, c, out_plane, rows, cols, start, act,
                                            );
                                        }
                                    }
                                }
                            }
                            k0 += kc;
                        }
                    });
                });
            });
        });
    }

    /// One tile of `rows x cols` outputs at `c` (rows `ldc` apart), through a local buffer
    /// when it is smaller than the kernel's tile; `a` the weights and the next call's (to
    /// prefetch, or null), as [`kernel::run`] takes them.
    ///
    /// # Safety
    /// `c` must address `rows` rows of `cols` floats, `ldc` apart.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile(
        &self,
        kc: usize,
        a: (&[f32], *const f32),
        b: (&[f32], usize),
        c: *mut f32,
        ldc: usize,
        rows: usize,
        cols: usize,
        start: kernel::Start,
        act: Activation,
    ) {
        let (mr, nr) = kernel::tile(self.isa);
        // SAFETY: the caller's contract; the ISA was checked at construction.
        unsafe {
            if rows == mr && cols == nr {
                kernel::run(self.isa, kc, a, b, (c, ldc), nr, start, act);
                return;
            }
            let mut local = [0f32; 8 * 48];
            if let kernel::Start::Accumulate = start {
                for r in 0..rows {
                    std::ptr::copy_nonoverlapping(
                        c.add(r * ldc),
                        local.as_mut_ptr().add(r * nr),
                        cols,
                    );
                }
            }
            kernel::run(
                self.isa,
                kc,
                a,
                b,
                (local.as_mut_ptr(), nr),
                cols,
                start,
                act,
            );
            for r in 0..rows {
                std::ptr::copy_nonoverlapping(local.as_ptr().add(r * nr), c.add(r * ldc), cols);
            }
        }
    }

    /// Convolves a batch `[n][c_in][h][w]`, returning `[n][c_out][oh][ow]` and `(oh, ow)`.
    pub fn forward(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
    ) -> Result<(Vec<f32>, usize, usize)> {
        self.forward_with(x, n, h, w, None)
    }

    pub(super) fn forward_with(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        prologue: Option<Prologue>,
    ) -> Result<(Vec<f32>, usize, usize)> {
        let g = self.checked(x, h, w, prologue, n)?;
        let (oh, ow) = (g.oh(), g.ow());
        let (in_len, out_len) = (self.c_in * h * w, self.c_out * oh * ow);
        // Not zeroed: `compute` writes every value, and zeroing would be a whole extra pass.
        let mut out = Vec::<f32>::with_capacity(n * out_len);
        for i in 0..n {
            // SAFETY: image i of the checked input, into its part of the capacity.
            unsafe {
                self.compute(
                    &x[i * in_len..][..in_len],
                    &g,
                    prologue,
                    out.as_mut_ptr().add(i * out_len),
                    false,
                )
            };
        }
        // SAFETY: every image's output values were written above.
        unsafe { out.set_len(n * out_len) };
        Ok((out, oh, ow))
    }
}

#[cfg(test)]
pub(super) mod tests {
    use std::cell::Cell;

    thread_local! {
        /// Makes this thread's calls pack their pixels in each task (the reference of the test
        /// in `conv::tests::packing`).
        pub(in crate::conv) static PER_TASK_PACKING: Cell<bool> = const { Cell::new(false) };
        /// This thread's calls that packed their pixels once for all their groups.
        pub(in crate::conv) static SHARED_PACKING: Cell<usize> = const { Cell::new(0) };
    }
}
