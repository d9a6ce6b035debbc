//! The CPU convolution core for inference: weights packed once at load time, input pixels
//! packed per block straight from the image (no im2col matrix), an AVX-512 or AVX2 micro-kernel
//! chosen at run time (plain Rust elsewhere), bias and activation fused into the tile that
//! has just been computed, and the work split over threads by pixel blocks and channel groups.
//! 3x3 stride-1 layers can also run Winograd's F(4x4, 3x3) (`winograd`, [`Winograd`]) on the
//! same micro-kernels: 4x fewer multiply-adds, which pays on maps of 16 tiles and more
//! (BENCHMARKS.md), with its weights transformed at load time or, to hold no more memory, at each call.
//! 1x1 stride-1 layers with few output channels read their input in place, unpacked.
//!
//! The models call it through [`conv2d`] on the CPU backend (burn-flex, f32), where it replaces
//! burn's `conv2d` + bias + activation; on any other backend they keep burn's operations.

mod kernel;
mod pack;
mod winograd;

pub use pack::Geometry;
use pack::{Prologue, pack_pixels, pack_weights};

use crate::error::{Error, Result};
use burn::nn::PaddingConfig2d;
use burn::nn::pool::AvgPool2d;
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;
use std::cell::RefCell;

/// The instruction set a micro-kernel is written for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// x86-64 with AVX-512F: 8 x 48 tiles.
    Avx512,
    /// x86-64 with AVX2 and FMA: 4 x 24 tiles.
    Avx2,
    /// Any CPU: 4 x 16 tiles in plain Rust.
    Portable,
}

impl Isa {
    /// The best the running CPU supports.
    pub fn detect() -> Isa {
        [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .find(|isa| isa.supported())
            .unwrap_or(Isa::Portable)
    }

    /// Whether the running CPU can execute this kernel.
    pub fn supported(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            Isa::Portable => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }
}

/// The activation fused after the bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// No activation: the bias alone.
    Identity,
    /// `max(0, x)`.
    Relu,
    /// `x * sigmoid(x)` (YOLOv5's).
    Silu,
}

impl Activation {
    /// Applies it over a slice, in place.
    pub(crate) fn apply(self, row: &mut [f32]) {
        match self {
            Activation::Identity => {}
            Activation::Relu => row.iter_mut().for_each(|v| *v = v.max(0.0)),
            Activation::Silu => crate::ops::silu_in_place(row),
        }
    }
}

/// Which forms of a 3x3, stride-1, padding-1 convolution are kept ([`PackedConv::with_winograd`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Winograd {
    /// The direct convolution only: the least memory.
    Off,
    /// Both: each call takes the faster one for its map (Winograd from 16 tiles of 4x4 up,
    /// on AVX-512). The weights take 5x the memory of the direct form alone.
    Both,
    /// Winograd's F(4x4, 3x3) only, whatever the map: 4x the direct weights' memory, for
    /// layers that always run on maps large enough.
    Only,
    /// The direct weights only, transformed for Winograd at each use (Winograd from 16 tiles
    /// up, as [`Winograd::Both`]): most of its gain at no memory cost, for wide layers on
    /// small maps, whose weights each call reads about once anyway (measured: a quarter slower
    /// than the cached form on one panel of tiles, still 2.1x the direct convolution; half
    /// slower on four).
    Lazy,
}

/// The most weight panels per pixel panel for which a 1x1 convolution reads its input in
/// place instead of packing it (see [`PackedConv::compute`]).
const IN_PLACE_PANELS: usize = 4;
/// Output pixels a thread packs and computes at a time, in panels of the tile width.
const PANELS_PER_BLOCK: usize = 8;
/// Bytes of one packed pixel panel for one block of the reduction: it stays in the L1 cache
/// while every weight panel streams past it.
const PANEL_BYTES: usize = 24 * 1024;

/// A convolution ready for the CPU core: weights packed for one instruction set's kernel.
#[derive(Clone)]
pub struct PackedConv {
    isa: Isa,
    c_out: usize,
    c_in: usize,
    kernel: [usize; 2],
    stride: usize,
    pad: usize,
    activation: Activation,
    /// Packed for the direct convolution (`[panel][k][mr]`); empty when only the Winograd
    /// form is kept.
    weights: Vec<f32>,
    /// Winograd F(4x4, 3x3) weights (`[panel][point][c_in][mr]`), for 3x3 stride-1 padding-1
    /// convolutions that were given them ([`PackedConv::with_winograd`]).
    winograd: Option<Vec<f32>>,
    /// The Winograd forms kept ([`Winograd::Off`] where it does not apply).
    form: Winograd,
    bias: Vec<f32>,
}

impl std::fmt::Debug for PackedConv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PackedConv")
            .field("isa", &self.isa)
            .field("c_out", &self.c_out)
            .field("c_in", &self.c_in)
            .field("kernel", &self.kernel)
            .field("stride", &self.stride)
            .field("pad", &self.pad)
            .field("activation", &self.activation)
            .field("winograd", &self.form)
            .field("direct", &!self.weights.is_empty())
            .finish_non_exhaustive()
    }
}

/// Input channels of one block of a Winograd reduction: the block's transformed input, 36
/// points x 128 channels x one panel of tiles (884 KiB with 48 tiles), stays in the L2 cache.
const WINOGRAD_KC: usize = 128;
/// Output channels, in panels, of one Winograd task: its transformed outputs (as large as the
/// input block with 8-channel panels) share the L2 cache with that block.
const WINOGRAD_GROUP_PANELS: usize = 16;

thread_local! {
    /// Each thread's packed pixel panels, reused from call to call.
    static PANELS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// Each thread's Winograd buffers (transformed input, transformed output, one panel of
    /// weights transformed at use).
    static WINOGRAD: RefCell<[Vec<f32>; 3]> = const { RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
}

/// A raw pointer to the output that tasks writing disjoint tiles share.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: every task writes its own rows x columns of the output, never another's.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// Through a method, so closures capture the whole (Sync) wrapper, not its raw field.
    fn get(self) -> *mut f32 {
        self.0
    }
}

impl PackedConv {
    /// Packs `weight` (`[c_out][c_in][kh][kw]`, PyTorch's layout, as `shape`) and `bias`
    /// (`c_out` values, or none) for `isa`; `activation` follows the bias.
    pub fn new(
        weight: &[f32],
        shape: [usize; 4],
        bias: Option<&[f32]>,
        stride: usize,
        pad: usize,
        activation: Activation,
        isa: Isa,
    ) -> Result<Self> {
        let [c_out, c_in, kh, kw] = shape;
        if shape.contains(&0) || stride == 0 || weight.len() != shape.iter().product::<usize>() {
            return Err(Error::InvalidInput(format!(
                "convolution weights of shape {shape:?} (stride {stride}) hold {} values",
                weight.len()
            )));
        }
        if let Some(b) = bias.filter(|b| b.len() != c_out) {
            return Err(Error::InvalidInput(format!(
                "a bias of {} values for {c_out} output channels",
                b.len()
            )));
        }
        if !isa.supported() {
            return Err(Error::InvalidInput(format!(
                "this CPU cannot run the {isa:?} kernel"
            )));
        }
        let (mr, _) = kernel::tile(isa);
        let k = c_in * kh * kw;
        let mut padded_bias = vec![0f32; c_out.div_ceil(mr) * mr];
        if let Some(b) = bias {
            padded_bias[..c_out].copy_from_slice(b);
        }
        Ok(PackedConv {
            isa,
            c_out,
            c_in,
            kernel: [kh, kw],
            stride,
            pad,
            activation,
            weights: pack_weights(weight, c_out, k, mr),
            winograd: None,
            form: Winograd::Off,
            bias: padded_bias,
        })
    }

    /// Whether Winograd's F(4x4, 3x3) applies: a 3x3 kernel, stride 1, padding 1.
    pub fn winograd_applies(&self) -> bool {
        self.kernel == [3, 3] && self.stride == 1 && self.pad == 1
    }

    /// Adds the Winograd F(4x4, 3x3) form where it applies (unchanged elsewhere, and with
    /// [`Winograd::Off`]).
    pub fn with_winograd(mut self, form: Winograd) -> Self {
        if form == Winograd::Off || !self.winograd_applies() || self.weights.is_empty() {
            return self;
        }
        self.form = form;
        if form == Winograd::Lazy {
            self.winograd = None;
            return self;
        }
        let Some(weight) = self.direct_weights() else {
            return self;
        };
        let (mr, _) = kernel::tile(self.isa);
        self.winograd = Some(winograd::transform_weights(
            &weight, self.c_out, self.c_in, mr,
        ));
        if form == Winograd::Only {
            self.weights = Vec::new();
        }
        self
    }

    /// The weights in PyTorch's layout (`[c_out][c_in][kh][kw]`, any folded BatchNorm included),
    /// exactly as packed, from the direct form; `None` when only the Winograd form is kept.
    pub fn direct_weights(&self) -> Option<Vec<f32>> {
        if self.weights.is_empty() {
            return None;
        }
        let (mr, _) = kernel::tile(self.isa);
        let k = self.c_in * self.kernel[0] * self.kernel[1];
        // The packing is a permutation: undone exactly.
        let mut weight = vec![0f32; self.c_out * k];
        for (co, row) in weight.chunks_exact_mut(k).enumerate() {
            let panel = &self.weights[(co / mr) * k * mr..][..k * mr];
            for (kk, v) in row.iter_mut().enumerate() {
                *v = panel[kk * mr + co % mr];
            }
        }
        Some(weight)
    }

    /// The convolutions `parts` as one, their output channels one after the other: the same
    /// input, kernel, stride, padding, activation and kernel ISA, each with its direct weights.
    /// Convolutions that read the same input then read (and pack) it once. `None` when the
    /// parts do not agree.
    pub fn stacked(parts: &[&PackedConv]) -> Option<PackedConv> {
        let first = parts.first()?;
        let same = |p: &&PackedConv| {
            (p.isa, p.c_in, p.kernel, p.stride, p.pad, p.activation)
                == (
                    first.isa,
                    first.c_in,
                    first.kernel,
                    first.stride,
                    first.pad,
                    first.activation,
                )
        };
        if !parts.iter().all(same) {
            return None;
        }
        let mut weight = Vec::new();
        let mut bias = Vec::new();
        for p in parts {
            weight.extend(p.direct_weights()?);
            bias.extend_from_slice(&p.bias[..p.c_out]);
        }
        let [kh, kw] = first.kernel;
        let shape = [bias.len(), first.c_in, kh, kw];
        Self::new(
            &weight,
            shape,
            Some(&bias),
            first.stride,
            first.pad,
            first.activation,
            first.isa,
        )
        .ok()
    }

    /// Whether a call over an `h x w` map takes the Winograd form.
    fn takes_winograd(&self, h: usize, w: usize) -> bool {
        let (th, tw) = winograd::tiles(h, w);
        // Measured (BENCHMARKS.md): 1.8x the direct convolution's speed at 25 tiles, even at
        // 12, slower at 9 (a panel of tiles mostly empty).
        match self.form {
            Winograd::Off => false,
            Winograd::Only => true,
            Winograd::Both | Winograd::Lazy => th * tw >= kernel::tile(self.isa).1 / 3,
        }
    }

    /// The kernel the weights are packed for.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Output channels.
    pub fn c_out(&self) -> usize {
        self.c_out
    }

    /// The geometry over an `h x w` input, or an error when the kernel does not fit it.
    pub fn geometry(&self, h: usize, w: usize) -> Result<Geometry> {
        let [kh, kw] = self.kernel;
        if h + 2 * self.pad < kh || w + 2 * self.pad < kw {
            return Err(Error::InvalidInput(format!(
                "a {kh}x{kw} convolution (padding {}) over a {h}x{w} input",
                self.pad
            )));
        }
        Ok(Geometry {
            c_in: self.c_in,
            h,
            w,
            kh,
            kw,
            stride: self.stride,
            pad: self.pad,
        })
    }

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
        unsafe { self.compute(x, &g, prologue, out.as_mut_ptr()) };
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
    /// values (it never reads one it has not written, so `out` may be uninitialised).
    ///
    /// # Safety
    /// `x` must hold `c_in * h * w` values of `g` and `out` be valid for writes of the output.
    unsafe fn compute(&self, x: &[f32], g: &Geometry, prologue: Option<Prologue>, out: *mut f32) {
        if self.takes_winograd(g.h, g.w) {
            // SAFETY: the caller's contract, forwarded.
            unsafe { self.compute_winograd(x, g, prologue, out, self.winograd.as_deref()) };
            return;
        }
        let (oh, ow) = (g.oh(), g.ow());
        let g = g.flattened();
        let (mr, nr) = kernel::tile(self.isa);
        let k = g.k();
        // Reduction blocks as even as the L1 budget allows (288 = 3 x 96, not 128 + 128 + 32):
        // a short last block would reload and store the output tile for little arithmetic.
        let kc_budget = (PANEL_BYTES / (4 * nr)).max(1);
        let kc_max = k.div_ceil(k.div_ceil(kc_budget));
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
            && per_group <= IN_PLACE_PANELS;
        let out_ptr = OutPtr(out);
        (0..blocks * groups).into_par_iter().for_each(|task| {
            // Blocks vary fastest: each thread's half of the tasks holds every block, the
            // short last one included, once per group.
            let (blk, grp) = (task % blocks, task / blocks);
            let (i0, i1) = (grp * per_group, ((grp + 1) * per_group).min(co_panels));
            let (p_start, p_end) = (blk * block, ((blk + 1) * block).min(pixels));
            PANELS.with_borrow_mut(|buf| {
                let n_panels = (p_end - p_start).div_ceil(nr);
                buf.resize(kc_max * nr * n_panels, 0.0);
                let mut k0 = 0;
                while k0 < k {
                    let kc = kc_max.min(k - k0);
                    for (j, panel) in buf.chunks_exact_mut(kc_max * nr).take(n_panels).enumerate() {
                        let p0 = p_start + j * nr;
                        if in_place && p_end - p0 >= nr {
                            continue;
                        }
                        pack_pixels(
                            x,
                            &g,
                            p0,
                            nr.min(p_end - p0),
                            k0,
                            kc,
                            nr,
                            block,
                            self.isa,
                            prologue,
                            panel,
                        );
                    }
                    let last = k0 + kc == k;
                    for (j, panel) in buf.chunks_exact(kc_max * nr).take(n_panels).enumerate() {
                        let p0 = p_start + j * nr;
                        let cols = nr.min(p_end - p0);
                        let b = if in_place && cols == nr {
                            (&x[k0 * pixels + p0..], pixels)
                        } else {
                            (&panel[..kc * nr], nr)
                        };
                        for i in i0..i1 {
                            let a = &self.weights[i * k * mr + k0 * mr..][..kc * mr];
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
                            // SAFETY: tile (i, p0) lies inside `out` when full; partial tiles
                            // go through a local buffer. Tasks own disjoint tiles.
                            unsafe {
                                let c = out_ptr.get().add(i * mr * pixels + p0);
                                self.tile(kc, a, b, c, pixels, rows, cols, start, act);
                            }
                        }
                    }
                    k0 += kc;
                }
            });
        });
    }

    /// [`Self::compute`] by Winograd's F(4x4, 3x3) with the transformed weights `u` (`None`:
    /// transformed here from the direct ones, a panel at a time): tasks of one panel of tiles x
    /// a group of output channels; per block of input channels, the block's tiles are
    /// transformed, then the 36 point GEMMs accumulate into the group's transformed outputs,
    /// which the last step transforms into the image with bias and activation.
    ///
    /// # Safety
    /// As for [`Self::compute`].
    unsafe fn compute_winograd(
        &self,
        x: &[f32],
        g: &Geometry,
        prologue: Option<Prologue>,
        out: *mut f32,
        u: Option<&[f32]>,
    ) {
        use winograd::POINTS;
        const ZERO: [f32; 8] = [0.0; 8];
        let (h, w) = (g.h, g.w);
        let (mr, nr) = kernel::tile(self.isa);
        let (th, tw) = winograd::tiles(h, w);
        let n_tiles = th * tw;
        let c_in = self.c_in;
        let kc_max = c_in.div_ceil(c_in.div_ceil(WINOGRAD_KC));
        let panels = n_tiles.div_ceil(nr);
        let co_panels = self.c_out.div_ceil(mr);
        let want = 2 * rayon::current_num_threads();
        let groups = want
            .div_ceil(panels)
            .max(co_panels.div_ceil(WINOGRAD_GROUP_PANELS))
            .clamp(1, co_panels);
        let per_group = co_panels.div_ceil(groups);
        let groups = co_panels.div_ceil(per_group);
        let out_ptr = OutPtr(out);
        (0..panels * groups).into_par_iter().for_each(|task| {
            let (pn, grp) = (task / groups, task % groups);
            let (i0, i1) = (grp * per_group, ((grp + 1) * per_group).min(co_panels));
            let t0 = pn * nr;
            // A last, partial panel's GEMMs run only the vectors its tiles fill.
            let tiles = nr.min(n_tiles - t0);
            let mut runs = [winograd::Run::default(); 64];
            let mut n_runs = 0;
            for run in winograd::runs(tw, t0, tiles) {
                runs[n_runs] = run;
                n_runs += 1;
            }
            let runs = &runs[..n_runs];
            let m_rows = (i1 - i0) * mr;
            WINOGRAD.with_borrow_mut(|[v, m, panel_u]| {
                // Lanes of no tile (a last, partial panel) hold whatever an earlier call left:
                // finite, lane-independent in the GEMMs, and never transformed back.
                v.resize(v.len().max(POINTS * kc_max * nr), 0.0);
                m.resize(m.len().max(POINTS * m_rows * nr + 16), 0.0);
                let mut k0 = 0;
                while k0 < c_in {
                    let kc = kc_max.min(c_in - k0);
                    winograd::transform_input(
                        x,
                        (h, w),
                        runs,
                        (k0, kc, kc_max),
                        nr,
                        self.isa,
                        prologue,
                        v,
                    );
                    let start = if k0 == 0 {
                        kernel::Start::Bias(&ZERO[..mr])
                    } else {
                        kernel::Start::Accumulate
                    };
                    let mut gemm = |point: usize, i: usize, a: &[f32]| {
                        let b = &v[point * kc_max * nr..][..kc * nr];
                        let at = (point * m_rows + (i - i0) * mr) * nr;
                        // SAFETY: the tile lies inside `m` (sized above); the ISA was checked
                        // when the weights were packed.
                        unsafe {
                            let c = m.as_mut_ptr().add(at);
                            kernel::run(
                                self.isa,
                                kc,
                                a,
                                (b, nr),
                                (c, nr),
                                tiles,
                                start,
                                Activation::Identity,
                            );
                        }
                    };
                    match u {
                        // Each point's block of inputs stays in L1 while the weights stream.
                        Some(u) => {
                            for point in 0..POINTS {
                                for i in i0..i1 {
                                    let a = &u[((i * POINTS + point) * c_in + k0) * mr..];
                                    gemm(point, i, &a[..kc * mr]);
                                }
                            }
                        }
                        // A panel's weights, transformed, stay in L2 for its 36 GEMMs.
                        None => {
                            let k = 9 * c_in;
                            panel_u.resize(POINTS * kc_max * mr, 0.0);
                            for i in i0..i1 {
                                winograd::transform_weight_panel(
                                    &self.weights[i * k * mr..][..k * mr],
                                    mr,
                                    (k0, kc),
                                    panel_u,
                                );
                                for point in 0..POINTS {
                                    gemm(point, i, &panel_u[point * kc * mr..][..kc * mr]);
                                }
                            }
                        }
                    }
                    k0 += kc;
                }
                let co0 = i0 * mr;
                let rows = (i1 * mr).min(self.c_out) - co0;
                let image = winograd::OutImage {
                    ptr: out_ptr.get(),
                    h,
                    w,
                };
                // SAFETY: `out` holds the whole output (the caller's contract); this task owns
                // its tiles of channels co0 .. co0 + rows.
                unsafe {
                    winograd::transform_output(
                        m,
                        m_rows,
                        nr,
                        runs,
                        (co0, rows),
                        &self.bias[co0..],
                        self.activation,
                        self.isa,
                        image,
                    )
                };
            });
        });
    }

    /// One tile of `rows x cols` outputs at `c` (rows `ldc` apart), through a local buffer
    /// when it is smaller than the kernel's tile.
    ///
    /// # Safety
    /// `c` must address `rows` rows of `cols` floats, `ldc` apart.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile(
        &self,
        kc: usize,
        a: &[f32],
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

    fn forward_with(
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
                )
            };
        }
        // SAFETY: every image's output values were written above.
        unsafe { out.set_len(n * out_len) };
        Ok((out, oh, ow))
    }
}

impl PackedConv {
    /// The packed form of a burn `Conv2d` followed by `activation`, for the best kernel this CPU
    /// runs; `None` where the core does not apply: weights not f32 on burn-flex, groups,
    /// dilation, or unequal strides or paddings (those stay on burn's path).
    pub fn from_conv2d(conv: &burn::nn::conv::Conv2d, activation: Activation) -> Option<Self> {
        Self::from_conv2d_folded(conv, None, activation)
    }

    /// [`Self::from_conv2d`] with a per-output-channel `(scale, shift)` between the convolution
    /// and the activation folded into the weights and bias: an inference-mode BatchNorm after
    /// the convolution (an input one is a [`CoreConv`]'s prologue).
    pub fn from_conv2d_folded(
        conv: &burn::nn::conv::Conv2d,
        folded: Option<(&[f32], &[f32])>,
        activation: Activation,
    ) -> Option<Self> {
        use burn::nn::PaddingConfig2d;
        let weight = conv.weight.val();
        let pad = match conv.padding {
            PaddingConfig2d::Valid => 0,
            PaddingConfig2d::Explicit(t, l, b, r) if t == l && l == b && b == r => t,
            _ => return None,
        };
        let [sy, sx] = conv.stride;
        if !on_core(&weight) || conv.groups != 1 || conv.dilation != [1, 1] || sy != sx {
            return None;
        }
        let shape = weight.dims();
        let weight = host_values(weight)?;
        let bias = match &conv.bias {
            Some(b) => Some(host_values(b.val())?),
            None => None,
        };
        Self::new_folded(&weight, shape, bias.as_deref(), folded, sy, pad, activation)
    }

    /// [`Self::new`] for the best kernel of this CPU, with an output BatchNorm folded in (see
    /// [`Self::from_conv2d_folded`]); `None` when the shapes do not agree.
    pub fn new_folded(
        weight: &[f32],
        shape: [usize; 4],
        bias: Option<&[f32]>,
        folded: Option<(&[f32], &[f32])>,
        stride: usize,
        pad: usize,
        activation: Activation,
    ) -> Option<Self> {
        let c_out = shape[0];
        let Some((scale, shift)) = folded else {
            return Self::new(weight, shape, bias, stride, pad, activation, Isa::detect()).ok();
        };
        if scale.len() != c_out
            || shift.len() != c_out
            || !weight.len().is_multiple_of(c_out.max(1))
        {
            return None;
        }
        let k = weight.len() / c_out;
        let mut w = weight.to_vec();
        for (row, s) in w.chunks_exact_mut(k).zip(scale) {
            row.iter_mut().for_each(|v| *v *= s);
        }
        let b: Vec<f32> = (0..c_out)
            .map(|c| bias.map_or(0.0, |b| b[c]) * scale[c] + shift[c])
            .collect();
        Self::new(&w, shape, Some(&b), stride, pad, activation, Isa::detect()).ok()
    }
}

/// The values of a tensor as f32 on the host.
fn host_values<const D: usize>(t: Tensor<D>) -> Option<Vec<f32>> {
    t.into_data().try_into_vec::<f32>().ok()
}

/// The per-channel `(scale, shift)` an inference-mode BatchNorm applies, `gamma / sqrt(var +
/// eps)` and `beta - mean * scale`, on its own device: what folding it into a neighbouring
/// convolution multiplies and adds.
pub fn batch_norm_scale_shift(bn: &burn::nn::BatchNorm) -> (Tensor<1>, Tensor<1>) {
    let scale = bn.gamma.val() / (bn.running_var.value() + bn.epsilon).sqrt();
    let shift = bn.beta.val() - bn.running_mean.value() * scale.clone();
    (scale, shift)
}

/// [`batch_norm_scale_shift`] on the host, for the packed convolutions.
pub fn batch_norm_affine(bn: &burn::nn::BatchNorm) -> Option<(Vec<f32>, Vec<f32>)> {
    let (scale, shift) = batch_norm_scale_shift(bn);
    Some((host_values(scale)?, host_values(shift)?))
}

/// A packed convolution with an optional prologue, a per-input-channel `max(0, scale * x +
/// shift)` in front (an input BatchNorm and ReLU): the unit
/// the inference forms of the models are made of.
#[derive(Clone, Debug)]
pub struct CoreConv {
    conv: PackedConv,
    prologue: Option<(Vec<f32>, Vec<f32>)>,
}

impl CoreConv {
    /// The convolution alone.
    pub fn new(conv: PackedConv) -> Self {
        CoreConv {
            conv,
            prologue: None,
        }
    }

    /// `max(0, scale * x + shift)` per input channel before the convolution (BatchNorm then
    /// ReLU, or a plain ReLU with scale 1 and shift 0); `None` when the lengths are wrong.
    pub fn with_prologue(self, scale: Vec<f32>, shift: Vec<f32>) -> Option<Self> {
        (scale.len() == self.conv.c_in && shift.len() == self.conv.c_in).then_some(CoreConv {
            prologue: Some((scale, shift)),
            ..self
        })
    }

    /// A ReLU on the input before the convolution.
    pub fn with_relu_prologue(self) -> Option<Self> {
        let c = self.conv.c_in;
        self.with_prologue(vec![1.0; c], vec![0.0; c])
    }

    /// Input channels.
    pub fn c_in(&self) -> usize {
        self.conv.c_in
    }

    /// Output channels.
    pub fn c_out(&self) -> usize {
        self.conv.c_out
    }

    fn prologue(&self) -> Option<Prologue<'_>> {
        self.prologue
            .as_ref()
            .map(|(scale, shift)| Prologue { scale, shift })
    }

    /// Convolves one image `[c_in][h][w]` into `out` (`[c_out][oh][ow]`), both on the host:
    /// for blocks that keep their activations in one buffer.
    pub fn forward_image(&self, x: &[f32], h: usize, w: usize, out: &mut [f32]) -> Result<()> {
        self.conv.forward_image_with(x, h, w, self.prologue(), out)
    }

    /// Runs it on a tensor of the CPU backend (see [`on_core`]).
    pub fn forward(&self, x: Tensor<4>) -> Result<Tensor<4>> {
        conv2d_with(x, &self.conv, self.prologue())
    }

    /// `pool.forward(self.forward(x))` with the pool moved in front of the convolution, where
    /// that changes nothing but rounding: a 1x1, stride-1 convolution without activation is a
    /// linear map per pixel (plus its bias), which an unpadded average pool commutes with. A 2x2
    /// pool then leaves the convolution a quarter of its arithmetic. `None` where this does not
    /// hold or `x` is not on the CPU backend.
    pub fn forward_pooled_first(
        &self,
        pool: &AvgPool2d,
        x: &Tensor<4>,
    ) -> Option<Result<Tensor<4>>> {
        let c = &self.conv;
        let commutes = c.kernel == [1, 1]
            && c.stride == 1
            && c.pad == 0
            && c.activation == Activation::Identity
            && matches!(
                pool.padding,
                PaddingConfig2d::Valid | PaddingConfig2d::Explicit(0, 0, 0, 0)
            );
        if !commutes || x.dims()[1] != c.c_in {
            return None;
        }
        let prologue = self
            .prologue
            .as_ref()
            .map(|(s, t)| (s.as_slice(), t.as_slice()));
        let pooled = crate::ops::avg_pool_with_prologue(pool, x, prologue)?;
        Some(conv2d_with(pooled, c, None))
    }
}

/// Runs packed convolutions one after the other, for a block's inference form. The block's
/// shapes were checked when its model was built and its input at the model's entry, so a
/// mismatch here is a bug in the block, as it would be in burn's own convolution.
pub fn chain(convs: &[CoreConv], x: Tensor<4>) -> Tensor<4> {
    convs.iter().fold(x, |x, c| {
        c.forward(x)
            .expect("a packed convolution fits the block it was packed from")
    })
}

/// The packed forms of a block's convolutions, all or none (see [`pack_all`]).
pub type Cores<const N: usize> = Option<std::sync::Arc<[CoreConv; N]>>;

/// Every convolution of a block packed, or `None` if any cannot be.
pub fn pack_all<const N: usize>(parts: [Option<CoreConv>; N]) -> Cores<N> {
    if parts.iter().any(Option::is_none) {
        return None;
    }
    Some(std::sync::Arc::new(
        parts.map(|p| p.expect("checked above")),
    ))
}

/// What holds packed convolutions a burn weight can be rebuilt from ([`share_weight`]): one
/// [`PackedConv`], or a block's [`CoreConv`]s by position.
pub trait PackedSource: Send + Sync + 'static {
    /// The packed convolution at `index`.
    fn packed(&self, index: usize) -> &PackedConv;
}

impl PackedSource for PackedConv {
    fn packed(&self, _index: usize) -> &PackedConv {
        self
    }
}

impl<const N: usize> PackedSource for [CoreConv; N] {
    fn packed(&self, index: usize) -> &PackedConv {
        &self[index].conv
    }
}

/// Makes `conv`'s weight a lazy parameter rebuilt from the packed copy `owner.packed(index)`
/// when it is read (by a forward off the CPU core, or a record): an inference form then holds
/// its weights once, not twice. Left as it is without a packed copy, where the copy cannot give
/// the weight back exactly (the Winograd-only form), or does not hold the same shape. Only for
/// convolutions whose weight is what was packed (no BatchNorm folded in at packing).
pub fn share_weight<S: PackedSource>(
    conv: &mut burn::nn::conv::Conv2d,
    owner: Option<&std::sync::Arc<S>>,
    index: usize,
) {
    share_weight_rows(conv, owner, index, 0);
}

/// [`share_weight`] from the output channels `first..` of the packed copy: for a convolution
/// packed together with others ([`PackedConv::stacked`]).
pub fn share_weight_rows<S: PackedSource>(
    conv: &mut burn::nn::conv::Conv2d,
    owner: Option<&std::sync::Arc<S>>,
    index: usize,
    first: usize,
) {
    let Some(owner) = owner else {
        return;
    };
    let packed = owner.packed(index);
    let dims = conv.weight.lazy_shape().dims::<4>();
    let fits = dims[1..] == [packed.c_in, packed.kernel[0], packed.kernel[1]]
        && first + dims[0] <= packed.c_out;
    if packed.weights.is_empty() || !fits {
        return;
    }
    let owner = std::sync::Arc::clone(owner);
    let rebuild = move |device: &Device, require_grad: bool| {
        let mut weight = owner
            .packed(index)
            .direct_weights()
            .expect("the direct form is kept (checked when shared)");
        let k = dims[1] * dims[2] * dims[3];
        weight.truncate((first + dims[0]) * k);
        weight.drain(..first * k);
        let t = Tensor::<4>::from_data(TensorData::new(weight, dims), device);
        if require_grad { t.require_grad() } else { t }
    };
    let device = conv.weight.lazy_device();
    let require_grad = conv.weight.is_require_grad();
    conv.weight = burn::module::Param::uninitialized(
        conv.weight.id,
        rebuild,
        device,
        require_grad,
        dims.into(),
    );
}

/// Whether a tensor can take the CPU core: f32 on burn-flex, outside autodiff (burn's device
/// equality ignores autodiff, and the core's host buffers would cut the graph: a tensor that
/// needs gradients takes burn's operations).
pub fn on_core<const D: usize>(x: &Tensor<D>) -> bool {
    let device = x.device();
    device == Device::flex() && !device.is_autodiff() && x.dtype() == DType::F32
}

/// Calls `f` with the values of a contiguous f32 tensor of burn-flex, borrowed: a tensor
/// whose buffer is shared (a residual branch keeps it) would otherwise be copied whole.
pub(crate) fn with_host_values<const D: usize, R>(
    x: &Tensor<D>,
    f: impl FnOnce(&[f32]) -> R,
) -> Option<R> {
    let t = x.clone().try_into_primitive::<burn_flex::Flex>().ok()?;
    t.as_slice::<f32>().map(f)
}

/// Runs `conv` on a `[n, c_in, h, w]` tensor of the CPU backend (see [`on_core`]).
pub fn conv2d(x: Tensor<4>, conv: &PackedConv) -> Result<Tensor<4>> {
    conv2d_with(x, conv, None)
}

fn conv2d_with(x: Tensor<4>, conv: &PackedConv, prologue: Option<Prologue>) -> Result<Tensor<4>> {
    let device = x.device();
    let [n, c, h, w] = x.dims();
    if c != conv.c_in {
        return Err(Error::InvalidInput(format!(
            "a convolution of {} input channels got {c}",
            conv.c_in
        )));
    }
    let run = |values: &[f32]| conv.forward_with(values, n, h, w, prologue);
    let (out, oh, ow) = match with_host_values(&x, run) {
        Some(result) => result?,
        None => {
            let data = x.into_data();
            let values = data
                .as_slice::<f32>()
                .map_err(|e| Error::InvalidInput(format!("convolution input: {e:?}")))?;
            run(values)?
        }
    };
    Ok(Tensor::from_data(
        TensorData::new(out, [n, conv.c_out, oh, ow]),
        &device,
    ))
}

#[cfg(test)]
mod tests;
