//! The CPU convolution core: for inference, weights packed once at load time, input pixels
//! packed per block straight from the image (no im2col matrix), an AVX-512 or AVX2 micro-kernel
//! chosen at run time (plain Rust elsewhere), bias and activation fused into the tile that
//! has just been computed, and the work split over threads by pixel blocks and channel groups.
//! 3x3 stride-1 layers can also run Winograd's F(4x4, 3x3) (`winograd`, [`Winograd`]) on the
//! same micro-kernels: 4x fewer multiply-adds, which pays on maps of 16 tiles and more
//! (BENCHMARKS.md), with its weights transformed at load time or, to hold no more memory, at each call.
//! 1x1 stride-1 layers with few output channels read their input in place, unpacked.
//! In bf16 on AVX512_BF16 the kernels multiply pairs of bf16 values (`pairs`): 1x1 layers pair
//! their input rows as they pack them, stride-1 layers larger than 1x1 read their input
//! converted once into zero-padded planes of channel pairs, with no patch panels (`planes`);
//! Winograd's form stays f32. On CPUs with AMX-BF16 the packed pairs' tiles run on the tile
//! unit instead (`amx`).
//! For training, [`conv2d_trained`] makes it an operation of burn's autodiff with its own
//! backward pass ([`input_grad`], [`weight_grad`], [`bias_grad`]).
//!
//! The models reach it through [`crate::nn::FusedConv`], which runs it on the CPU backend
//! (burn-flex, f32) in place of burn's `conv2d` + bias + activation and keeps burn's operations
//! on any other backend.

//!
//! The files, bottom up: `kernel` (micro-kernels; `pairs` and `amx` in bf16), `pack` (weight
//! and pixel panels), `winograd`, `packed` (construction), `run` (the forward paths) and
//! `backward` (the gradients, for training) work on host slices and name no burn type;
//! `adapter` is the burn side for inference (from `Conv2d` and `BatchNorm`, tensors in and out,
//! weights shared with burn's modules) and `autodiff` for training (the core as an operation of
//! burn's autodiff).
//! For benchmarks, [`profile`] records each call's wall time by layer shape and path, and
//! [`peak`] measures the peak rate of the multiply-adds the kernels are built on.

mod adapter;
mod amx;
mod autodiff;
mod backward;
mod bf16;
mod blocked;
mod broadcast;
mod correlate;
mod kernel;
mod pack;
mod packed;
mod pair;
mod pairs;
mod patches;
pub mod peak;
mod planes;
pub mod profile;
mod rows;
mod run;
mod tiles;
mod winograd;

pub(crate) use adapter::PACKED_FITS;
pub use adapter::{
    CoreConv, PackedSource, batch_norm_affine, batch_norm_scale_shift, conv2d, share_folded_weight,
    share_weight, share_weight_rows,
};
pub use amx::bf16_kernel;
pub(crate) use autodiff::conv2d_weights_trained;
/// Convolutions recorded on the core's autodiff operation (tests' proof that it ran).
#[cfg(test)]
pub(crate) use autodiff::tests::TRACKED;
pub use autodiff::{CoreConvOps, conv2d_trained, with_products_in};
pub use backward::{bias_grad, input_grad, patch_forward, weight_grad};
pub use blocked::{BLOCK, Layout, from_blocked, to_blocked};
pub use pack::Geometry;

use crate::error::{Error, Result};

/// Output rows of one of Winograd's tiles: a band of rows ([`PackedConv::forward_rows`])
/// starts and ends on them.
pub const WINOGRAD_TILE: usize = winograd::TILE;

/// The input rows a band of Winograd's output rows reads inside an `h`-row map (the row
/// above it and the row below it with it): what [`PackedConv::forward_rows`]'s input holds.
pub fn winograd_rows_read(rows: std::ops::Range<usize>, h: usize) -> std::ops::Range<usize> {
    winograd::rows_read(rows, h)
}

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

/// What a convolution's operands are multiplied as: f32 values, or bf16 values (f32s rounded to
/// bf16, as [`with_products_in`]`(Precision::Bf16, ..)` rounds them), which the kernels may
/// then multiply as bf16 pairs (AVX512_BF16), exactly.
///
/// [`Precision::Bf16`]: crate::precision::Precision::Bf16
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Operands {
    /// Any f32 values.
    F32,
    /// bf16 values: where the kernels pair them, other values are rounded to bf16 (to nearest,
    /// ties to even); the f32 kernels take them as they are, so the caller rounds them first.
    Bf16,
}

use crate::cpu::OutPtr;

/// An error naming `what` unless it holds `want` values.
fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(Error::InvalidInput(format!(
            "{what}: expected {want} values, got {got}"
        )))
    }
}

/// Runs `f` on the calling thread's buffer in `key`: a call's work shared by its tasks, kept
/// from call to call; on a fresh one where an outer call on this thread holds it (a task of
/// that call run by this thread while it waits on its own tasks).
fn with_held<T: Default + 'static, R>(
    key: &'static std::thread::LocalKey<std::cell::RefCell<T>>,
    f: impl FnOnce(&mut T) -> R,
) -> R {
    key.with(|cell| match cell.try_borrow_mut() {
        Ok(mut held) => f(&mut held),
        Err(_) => f(&mut T::default()),
    })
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
            Activation::Silu => crate::cpu::silu_in_place(row),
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

named_values!(Winograd, "Winograd form", {
    Off => "off",
    Both => "both",
    Only => "only",
    Lazy => "lazy",
});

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
    /// Whether every call multiplies in bf16 ([`PackedConv::with_operands`]); calls inside
    /// [`with_products_in`]`(Precision::Bf16, ..)` do too.
    ///
    /// [`Precision::Bf16`]: crate::precision::Precision::Bf16
    bf16: bool,
    /// The direct weights as bf16 pairs along the reduction (`[panel][pairs][mr]`), made at the
    /// first call in bf16 on AVX512_BF16.
    pairs: std::sync::OnceLock<Vec<u32>>,
    /// The direct weights as bf16 pairs of neighbouring input channels at each tap
    /// (`[panel][c_in / 2][taps][mr]`, `conv::planes`), made at the first call on that path.
    plane_pairs: std::sync::OnceLock<Vec<u32>>,
    /// The bf16 pairs as AMX weight tiles (`[panel][steps][mr][16]`, `conv::amx`), made at the
    /// first call on AMX.
    amx: std::sync::OnceLock<Vec<u32>>,
    /// Tests: run the AMX tiles on the emulated unit, whatever the CPU.
    #[cfg(test)]
    amx_emulated: bool,
    /// The direct weights with output channels along the vector (`[c_out / 32][k][32]`), made
    /// at the first call that takes that path (`conv::broadcast`).
    channel_major: std::sync::OnceLock<Vec<f32>>,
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
            .field("bf16", &self.bf16)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests;
