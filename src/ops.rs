//! Small tensor operations several models share.

use burn::nn::PaddingConfig2d;
use burn::nn::pool::{AvgPool2d, MaxPool2d};
use burn::tensor::{Tensor, TensorData};

use crate::error::{Error, Result};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

/// Nearest-neighbour upsampling by 2, as PyTorch's `'nearest'` (`nn.Upsample(None, 2)`).
/// On the CPU backend each row is doubled and written twice on the host buffer (burn-flex's
/// generic interpolation copies one element at a time).
pub fn upsample2(x: Tensor<4>) -> Tensor<4> {
    upsample2_host(&x, None).unwrap_or_else(|| upsample2_burn(x))
}

/// `cat([upsample2(x), skip], 1)`, YOLOv5's top-down step: on the CPU backend written once
/// into the concatenation (the upsampled map is never a tensor of its own), burn's operations
/// elsewhere or where the shapes do not fit.
pub fn upsample2_cat(x: Tensor<4>, skip: Tensor<4>) -> Tensor<4> {
    let [n, _, h, w] = x.dims();
    let [sn, _, sh, sw] = skip.dims();
    if (sn, sh, sw) == (n, 2 * h, 2 * w)
        && crate::conv::on_core(&skip)
        && let Some(out) = upsample2_host(&x, Some(&skip))
    {
        return out;
    }
    Tensor::cat(vec![upsample2(x), skip], 1)
}

fn upsample2_burn(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([2 * h, 2 * w]),
    )
}

/// [`upsample2`] on the host buffer, followed in each image by `skip`'s channels (the caller
/// checked its batch and size); `None` off the CPU backend or for a non-contiguous input.
fn upsample2_host(x: &Tensor<4>, skip: Option<&Tensor<4>>) -> Option<Tensor<4>> {
    use rayon::prelude::*;
    use std::mem::MaybeUninit;
    let [n, c, h, w] = x.dims();
    if !crate::conv::on_core(x) || h == 0 || w == 0 {
        return None;
    }
    let plane = 4 * h * w;
    let c_skip = skip.map_or(0, |s| s.dims()[1]);
    let per_image = (c + c_skip) * plane;
    let mut out = Vec::<f32>::with_capacity(n * per_image);
    let dst = &mut out.spare_capacity_mut()[..n * per_image];
    crate::conv::with_host_values(x, |v| {
        dst.par_chunks_mut(per_image)
            .zip(v.par_chunks(c * h * w))
            .for_each(|(image, src)| {
                image[..c * plane]
                    .par_chunks_mut(plane)
                    .zip(src.par_chunks(h * w))
                    .for_each(|(plane, src)| {
                        for (rows, row) in plane.chunks_exact_mut(4 * w).zip(src.chunks_exact(w)) {
                            let (top, bottom) = rows.split_at_mut(2 * w);
                            for (pair, &v) in top.chunks_exact_mut(2).zip(row) {
                                pair.fill(MaybeUninit::new(v));
                            }
                            bottom.copy_from_slice(top);
                        }
                    })
            })
    })?;
    if let Some(skip) = skip {
        crate::conv::with_host_values(skip, |v| {
            for (image, src) in dst
                .chunks_exact_mut(per_image)
                .zip(v.chunks_exact(c_skip * plane))
            {
                for (d, &s) in image[c * plane..].iter_mut().zip(src) {
                    d.write(s);
                }
            }
        })?;
    }
    // SAFETY: every value was written above: each image's `c` upsampled planes (each input
    // row twice, doubled) and its `c_skip` copied ones.
    unsafe { out.set_len(n * per_image) };
    Some(Tensor::from_data(
        TensorData::new(out, [n, c + c_skip, 2 * h, 2 * w]),
        &x.device(),
    ))
}

/// `cat([x, p(x), p(p(x)), ...], 1)` with `p` a `kernel x kernel`, stride-1 max pool padded to
/// keep the size (YOLOv5's SPPF), `times` pools; on the CPU backend only (`None` elsewhere):
/// [`pool_row`]'s separable maxima written straight into the concatenation, where burn-flex's
/// pool compares one element at a time. NaN propagates, as in PyTorch.
pub fn pooled_concat(x: &Tensor<4>, kernel: usize, times: usize) -> Option<Tensor<4>> {
    use rayon::prelude::*;
    let [n, c, h, w] = x.dims();
    let hw = h * w;
    if !crate::conv::on_core(x) || hw == 0 || kernel.is_multiple_of(2) {
        return None;
    }
    let r = kernel / 2;
    let slots = times + 1;
    let mut out = vec![0f32; n * slots * c * hw];
    crate::conv::with_host_values(x, |v| {
        for (dst, src) in out
            .chunks_exact_mut(slots * c * hw)
            .zip(v.chunks_exact(c * hw))
        {
            dst[..c * hw].copy_from_slice(src);
        }
    })?;
    let win = Window {
        kernel: [kernel; 2],
        stride: [1, 1],
        pad: [r; 2],
    };
    for image in out.chunks_exact_mut(slots * c * hw) {
        for t in 1..slots {
            let (done, rest) = image.split_at_mut(t * c * hw);
            let src = &done[(t - 1) * c * hw..];
            rest[..c * hw]
                .par_chunks_mut(hw)
                .zip(src.par_chunks(hw))
                .for_each(|(dst, src)| {
                    let mut acc = vec![0f32; w];
                    for (oy, row) in dst.chunks_exact_mut(w).enumerate() {
                        pool_row(src, (h, w), win, Reduce::Max, None, oy, &mut acc, row);
                    }
                });
        }
    }
    let device = x.device();
    Some(Tensor::from_data(
        TensorData::new(out, [n, slots * c, h, w]),
        &device,
    ))
}

/// A pool's window over `[h, w]`: kernel, stride and (symmetric) padding per axis.
#[derive(Clone, Copy, Debug)]
struct Window {
    kernel: [usize; 2],
    stride: [usize; 2],
    pad: [usize; 2],
}

impl Window {
    /// From a burn pool's settings, where the host path implements them: dilation 1, floor
    /// mode, padding none or the same on both sides of each axis.
    fn of(kernel: [usize; 2], stride: [usize; 2], padding: &PaddingConfig2d) -> Option<Self> {
        let pad = match *padding {
            PaddingConfig2d::Valid => [0, 0],
            PaddingConfig2d::Explicit(top, left, bottom, right)
                if top == bottom && left == right =>
            {
                [top, left]
            }
            _ => return None,
        };
        (!kernel.contains(&0) && !stride.contains(&0)).then_some(Window {
            kernel,
            stride,
            pad,
        })
    }

    /// The output's size over an `h x w` input; `None` where the window does not fit.
    fn output(&self, h: usize, w: usize) -> Option<[usize; 2]> {
        let size = |axis: usize, n: usize| {
            (n + 2 * self.pad[axis])
                .checked_sub(self.kernel[axis])
                .map(|room| room / self.stride[axis] + 1)
        };
        Some([size(0, h)?, size(1, w)?])
    }

    /// The input indices `[lo, hi)` of output index `o`'s window on `axis`, clipped to `n`.
    fn span(&self, axis: usize, o: usize, n: usize) -> (usize, usize) {
        let start = o * self.stride[axis];
        let lo = start.saturating_sub(self.pad[axis]).min(n);
        let hi = (start + self.kernel[axis])
            .saturating_sub(self.pad[axis])
            .min(n);
        (lo, hi)
    }
}

/// How a pool combines its window.
#[derive(Clone, Copy, Debug)]
enum Reduce {
    /// The maximum (padding never wins; NaN propagates, as in PyTorch).
    Max,
    /// The mean, over the whole window (padding counted as zero) or, without
    /// `count_include_pad`, over its part inside the input.
    Mean { count_include_pad: bool },
}

/// Output row `oy` of one `h x w` plane `src` into `dst`: the window's input rows combined into
/// `acc` (a scratch row of `w`), then each output's columns of it. `act` is a `max(0, s x + t)`
/// applied to the input first. The maximum propagates NaN, as PyTorch's does.
#[allow(clippy::too_many_arguments)]
fn pool_row(
    src: &[f32],
    (h, w): (usize, usize),
    win: Window,
    reduce: Reduce,
    act: Option<(f32, f32)>,
    oy: usize,
    acc: &mut [f32],
    dst: &mut [f32],
) {
    let nan_max = |a: f32, b: f32| if a.is_nan() || a > b { a } else { b };
    let load = |value: f32| act.map_or(value, |(s, t)| (value * s + t).max(0.0));
    let (y0, y1) = win.span(0, oy, h);
    for (a, &value) in acc.iter_mut().zip(&src[y0 * w..][..w]) {
        *a = load(value);
    }
    for y in y0 + 1..y1 {
        let line = &src[y * w..][..w];
        match reduce {
            Reduce::Max => acc
                .iter_mut()
                .zip(line)
                .for_each(|(a, &value)| *a = nan_max(load(value), *a)),
            Reduce::Mean { .. } => acc
                .iter_mut()
                .zip(line)
                .for_each(|(a, &value)| *a += load(value)),
        }
    }
    for (ox, o) in dst.iter_mut().enumerate() {
        let (x0, x1) = win.span(1, ox, w);
        let cells = &acc[x0..x1];
        *o = match reduce {
            Reduce::Max => cells.iter().fold(f32::NEG_INFINITY, |m, &a| nan_max(a, m)),
            Reduce::Mean { count_include_pad } => {
                let count = if count_include_pad {
                    win.kernel[0] * win.kernel[1]
                } else {
                    (y1 - y0) * (x1 - x0)
                };
                cells.iter().sum::<f32>() / count.max(1) as f32
            }
        };
    }
}

/// Pools every plane of a `[n, c, h, w]` tensor of the CPU backend on its host buffer: each
/// output row combines its window's input rows into one row, then that row's windows. Where
/// `prologue` is given, `max(0, scale * x + shift)` per channel is applied to the input first
/// (a BatchNorm and ReLU before the pool; a NaN there becomes 0, as in the convolution core's
/// prologue). `None` off the CPU backend or where the window does
/// not fit the input. burn-flex's pools visit one element of a window at a time, which made
/// the generator's max pool a visible part of its forward.
fn pool_host(
    x: &Tensor<4>,
    win: Window,
    reduce: Reduce,
    prologue: Option<(&[f32], &[f32])>,
) -> Option<Tensor<4>> {
    use rayon::prelude::*;
    let [n, c, h, w] = x.dims();
    let [oh, ow] = win.output(h, w)?;
    if !crate::conv::on_core(x)
        || h * w == 0
        || prologue.is_some_and(|(s, t)| s.len() != c || t.len() != c)
    {
        return None;
    }
    let mut out = vec![0f32; n * c * oh * ow];
    crate::conv::with_host_values(x, |v| {
        out.par_chunks_mut(ow)
            .enumerate()
            .with_min_len(8)
            .for_each_init(
                || vec![0f32; w],
                |acc, (row, dst)| {
                    let (plane, oy) = (row / oh, row % oh);
                    let src = &v[plane * h * w..][..h * w];
                    let act = prologue.map(|(s, t)| (s[plane % c], t[plane % c]));
                    pool_row(src, (h, w), win, reduce, act, oy, acc, dst);
                },
            );
    })?;
    let device = x.device();
    Some(Tensor::from_data(
        TensorData::new(out, [n, c, oh, ow]),
        &device,
    ))
}

/// `pool.forward(x)`, on the CPU backend's host buffer where the pool's settings allow (see
/// [`pool_host`]: dilation 1, floor mode, symmetric padding).
pub fn max_pool(pool: &MaxPool2d, x: Tensor<4>) -> Tensor<4> {
    Window::of(pool.kernel_size, pool.stride, &pool.padding)
        .filter(|_| pool.dilation == [1, 1] && !pool.ceil_mode)
        .and_then(|win| pool_host(&x, win, Reduce::Max, None))
        .unwrap_or_else(|| pool.forward(x))
}

/// `pool.forward(x)`, on the CPU backend's host buffer where the pool's settings allow (see
/// [`pool_host`]: floor mode, symmetric padding).
pub fn avg_pool(pool: &AvgPool2d, x: Tensor<4>) -> Tensor<4> {
    avg_pool_with_prologue(pool, &x, None).unwrap_or_else(|| pool.forward(x))
}

/// `pool.forward(relu(scale * x + shift))` per channel on the CPU backend's host buffer (a
/// BatchNorm and ReLU, then the pool, in one pass), `pool.forward(x)` without a `prologue`; `None`
/// off it or for settings [`avg_pool`] would hand to burn.
pub fn avg_pool_with_prologue(
    pool: &AvgPool2d,
    x: &Tensor<4>,
    prologue: Option<(&[f32], &[f32])>,
) -> Option<Tensor<4>> {
    let reduce = Reduce::Mean {
        count_include_pad: pool.count_include_pad,
    };
    let win =
        Window::of(pool.kernel_size, pool.stride, &pool.padding).filter(|_| !pool.ceil_mode)?;
    pool_host(x, win, reduce, prologue)
}

/// Checks a model input is `[B, 3, H, W]` with H and W positive multiples of 32, the
/// constraint of every model here that downsamples by 32.
pub fn check_image_batch(x: &Tensor<4>, model: &str) -> Result<()> {
    let [_, c, h, w] = x.dims();
    if c != 3 || h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 {
        return Err(Error::InvalidInput(format!(
            "{model} takes [B, 3, H, W] with H and W positive multiples of 32, got {:?}",
            x.dims()
        )));
    }
    Ok(())
}

/// `exp(x)` for f32 in straight-line arithmetic the compiler vectorises: `2^n * p(r)` with
/// `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and a degree-6 polynomial (relative error about 2e-7,
/// flushed to 0 / saturated outside [-87, 88]).
#[inline(always)]
fn exp_poly(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by adding and subtracting 1.5 * 2^23: plain float arithmetic, where
    // `f32::round` is a libm call on baseline x86-64 and stops the loop from vectorising. The
    // sum's low mantissa bits are then `n` itself, so `2^n` is built with integer arithmetic
    // on the bits, not with a (saturating, scalar) float-to-int cast.
    const SHIFT: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    // ln 2 split in two for an exact reduction.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_41 + r * (0.008_333_5 + r * 0.001_392_9)))));
    let n_bits = t.to_bits().wrapping_sub(SHIFT.to_bits());
    p * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

/// SiLU, `x * sigmoid(x)`, for inference. On the CPU backend (burn-flex) it runs in place on
/// the host buffer with a vectorised exponential, split over threads: flex's generic unary
/// path computes `exp` one scalar at a time and makes three passes, which made it a large part
/// of yolov5s's forward in a profile. Elsewhere (GPU, autodiff) it is burn's `silu`.
pub fn silu_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, silu_in_place, burn::tensor::activation::silu)
}

/// The logistic sigmoid for inference, as [`silu_inference`] does SiLU: in place with the
/// vectorised exponential on the CPU backend, burn's `sigmoid` elsewhere.
pub fn sigmoid_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, sigmoid_in_place, burn::tensor::activation::sigmoid)
}

/// `tanh` for inference, as [`silu_inference`] does SiLU: `1 - 2 / (1 + exp(2x))` in place
/// with the vectorised exponential on the CPU backend (absolute error about 3e-7), burn's
/// `tanh` elsewhere.
pub fn tanh_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, tanh_in_place, burn::tensor::activation::tanh)
}

/// `tanh` over a slice, in place (see [`tanh_inference`]).
pub fn tanh_in_place(values: &mut [f32]) {
    #[inline(always)]
    fn tanh(values: &mut [f32]) {
        for x in values {
            *x = 1.0 - 2.0 / (1.0 + exp_poly(2.0 * *x));
        }
    }
    multiversion(|| tanh(values))
}

/// LeakyReLU for inference: in place on the CPU backend's host buffer, burn's `leaky_relu`
/// elsewhere (burn-flex's makes a mask, a product and a selection: three passes).
pub fn leaky_relu_inference<const D: usize>(x: Tensor<D>, slope: f64) -> Tensor<D> {
    let slope32 = slope as f32;
    map_in_place(
        x,
        move |values: &mut [f32]| {
            values
                .iter_mut()
                .for_each(|v| *v = if *v >= 0.0 { *v } else { *v * slope32 })
        },
        move |x| burn::tensor::activation::leaky_relu(x, slope),
    )
}

/// `relu(x + y)` for inference (a residual block's end): in place in `y`'s buffer on the CPU
/// backend, with burn's operations elsewhere or where `y` is shared.
pub fn add_relu_inference<const D: usize>(x: &Tensor<D>, y: Tensor<D>) -> Tensor<D> {
    if x.dims() != y.dims() || !crate::conv::on_core(&y) || !crate::conv::on_core(x) {
        return burn::tensor::activation::relu(x.clone() + y);
    }
    let (device, shape) = (y.device(), y.shape());
    let mut sum = y
        .into_data()
        .try_into_vec::<f32>()
        .expect("an f32 tensor reads back as f32");
    let added =
        crate::conv::with_host_values(x, |xs| zip_in_place(&mut sum, xs, |s, x| (s + x).max(0.0)));
    let out = Tensor::from_data(TensorData::new(sum, shape), &device);
    match added {
        Some(()) => out,
        // `x` not contiguous: burn's operations.
        None => burn::tensor::activation::relu(x.clone() + out),
    }
}

/// Values an elementwise task takes at a time (64 KiB): enough that handing tasks to threads
/// costs little beside the work.
const CHUNK: usize = 16 * 1024;

/// `a += b` elementwise, split over threads: a residual added on the host.
pub fn add_in_place(a: &mut [f32], b: &[f32]) {
    zip_in_place(a, b, |a, b| a + b)
}

/// `a[i] = f(a[i], b[i])`, split over threads in chunks, each compiled for the CPU's widest
/// vectors ([`multiversion`]).
fn zip_in_place(a: &mut [f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Copy + Sync) {
    use rayon::prelude::*;
    a.par_chunks_mut(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .for_each(|(a, b)| multiversion(|| a.iter_mut().zip(b).for_each(|(a, &b)| *a = f(*a, b))));
}

/// `f` over the host buffer of an f32 burn-flex tensor, split over threads; `fallback`
/// (burn's op) elsewhere.
fn map_in_place<const D: usize>(
    x: Tensor<D>,
    f: impl Fn(&mut [f32]) + Sync + Send,
    fallback: impl FnOnce(Tensor<D>) -> Tensor<D>,
) -> Tensor<D> {
    use rayon::prelude::*;
    if !crate::conv::on_core(&x) {
        return fallback(x);
    }
    let device = x.device();
    let shape = x.shape();
    let mut v = x
        .into_data()
        .try_into_vec::<f32>()
        .expect("an f32 tensor reads back as f32");
    v.par_chunks_mut(CHUNK).for_each(&f);
    Tensor::from_data(burn::tensor::TensorData::new(v, shape), &device)
}

/// SiLU over a slice, in place, with the vectorised exponential (see [`silu_inference`]).
pub fn silu_in_place(values: &mut [f32]) {
    #[inline(always)]
    fn silu(values: &mut [f32]) {
        for x in values {
            *x /= 1.0 + exp_poly(-*x);
        }
    }
    multiversion(|| silu(values))
}

/// The logistic sigmoid over a slice, in place (see [`sigmoid_inference`]).
pub fn sigmoid_in_place(values: &mut [f32]) {
    #[inline(always)]
    fn sigmoid(values: &mut [f32]) {
        for x in values {
            *x = 1.0 / (1.0 + exp_poly(-*x));
        }
    }
    multiversion(|| sigmoid(values))
}

/// Runs `body` compiled for AVX-512 or AVX2 where the CPU has them: the crate itself targets
/// baseline x86-64, whose SSE2 code runs a loop at a quarter of the width. `body` is a closure
/// (inlined, with the generic code it calls), not a pointer, so each copy compiles it for its
/// own instruction set.
#[inline(always)]
pub(crate) fn multiversion<R>(body: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx2,fma")]
        fn avx512<R>(body: impl FnOnce() -> R) -> R {
            body()
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2<R>(body: impl FnOnce() -> R) -> R {
            body()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the feature, just checked.
            return unsafe { avx512(body) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { avx2(body) };
        }
    }
    body()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Asserts two tensors hold the same shape and exactly the same values.
    fn assert_same(ours: Tensor<4>, burns: Tensor<4>) {
        let (ours, burns) = (ours.into_data(), burns.into_data());
        assert_eq!(ours.shape(), burns.shape());
        assert_eq!(
            ours.as_slice::<f32>().unwrap(),
            burns.as_slice::<f32>().unwrap()
        );
    }

    #[test]
    fn pooled_concatenation_equals_burns_pools_and_cat() {
        use burn::nn::PaddingConfig2d;
        use burn::nn::pool::MaxPool2dConfig;
        let device = burn::tensor::Device::flex();
        let x = Tensor::<4>::random([2, 3, 9, 7], burn::tensor::Distribution::Default, &device);
        let pool = MaxPool2dConfig::new([5, 5])
            .with_strides([1, 1])
            .with_padding(PaddingConfig2d::Explicit(2, 2, 2, 2))
            .init();
        let y1 = pool.forward(x.clone());
        let y2 = pool.forward(y1.clone());
        let y3 = pool.forward(y2.clone());
        let burns = Tensor::cat(vec![x.clone(), y1, y2, y3], 1);
        assert_same(pooled_concat(&x, 5, 3).unwrap(), burns);
    }

    #[test]
    fn host_pools_equal_burns() {
        use burn::nn::pool::{AvgPool2dConfig, MaxPool2dConfig};
        use burn::tensor::{Distribution, activation::relu};
        let device = burn::tensor::Device::flex();
        let mut x =
            Tensor::<4>::random([2, 3, 11, 9], burn::tensor::Distribution::Default, &device)
                .into_data()
                .try_into_vec::<f32>()
                .unwrap();
        x[5] = f32::NAN;
        let x = Tensor::<4>::from_data(TensorData::new(x, [2, 3, 11, 9]), &device);
        let close = |ours: Tensor<4>, burns: Tensor<4>, what: &str| {
            assert_eq!(ours.dims(), burns.dims(), "{what}");
            let (a, b) = (
                ours.into_data().try_into_vec::<f32>().unwrap(),
                burns.into_data().try_into_vec::<f32>().unwrap(),
            );
            for (i, (a, b)) in a.iter().zip(&b).enumerate() {
                assert!(
                    (a.is_nan() && b.is_nan()) || (a - b).abs() <= 1e-6,
                    "{what}: value {i}: {a} vs {b}"
                );
            }
        };
        for (k, s, p) in [(3, 2, 1), (2, 2, 0), (3, 1, 1), (4, 3, 2)] {
            let padding = PaddingConfig2d::Explicit(p, p, p, p);
            let pool = MaxPool2dConfig::new([k, k])
                .with_strides([s, s])
                .with_padding(padding.clone())
                .init();
            close(
                max_pool(&pool, x.clone()),
                pool.forward(x.clone()),
                &format!("max {k} {s} {p}"),
            );
            for include in [true, false] {
                let pool = AvgPool2dConfig::new([k, k])
                    .with_strides([s, s])
                    .with_padding(padding.clone())
                    .with_count_include_pad(include)
                    .init();
                close(
                    avg_pool(&pool, x.clone()),
                    pool.forward(x.clone()),
                    &format!("avg {k} {s} {p} {include}"),
                );
            }
        }
        // The pool after a per-channel affine and ReLU.
        let pool = AvgPool2dConfig::new([2, 2]).init();
        let (scale, shift) = ([0.5f32, -2.0, 1.5], [0.1f32, 0.3, -0.2]);
        let affine = Tensor::<1>::from_floats(scale.as_slice(), &device).reshape([1, 3, 1, 1]);
        let offset = Tensor::<1>::from_floats(shift.as_slice(), &device).reshape([1, 3, 1, 1]);
        let finite = Tensor::<4>::random([2, 3, 11, 9], Distribution::Default, &device);
        let expected = pool.forward(relu(finite.clone() * affine + offset));
        let ours = avg_pool_with_prologue(&pool, &finite, Some((&scale, &shift))).unwrap();
        close(ours, expected, "avg after affine");
        // Off the host path's settings, burn's pool itself.
        let dilated = MaxPool2dConfig::new([3, 3]).with_dilation([2, 2]).init();
        close(
            max_pool(&dilated, x.clone()),
            dilated.forward(x.clone()),
            "dilated",
        );
    }

    #[test]
    fn the_residual_end_equals_burns() {
        use burn::tensor::Distribution;
        let device = burn::tensor::Device::flex();
        let x = Tensor::<4>::random([2, 3, 5, 7], Distribution::Normal(0.0, 1.0), &device);
        let y = Tensor::<4>::random([2, 3, 5, 7], Distribution::Normal(0.0, 1.0), &device);
        let burns = burn::tensor::activation::relu(x.clone() + y.clone());
        // `y` shared (its clone alive) and not: the same values either way.
        assert_same(add_relu_inference(&x, y.clone()), burns.clone());
        assert_same(add_relu_inference(&x, y), burns);
    }

    #[test]
    fn upsampling_on_the_host_equals_burns_nearest() {
        let device = burn::tensor::Device::flex();
        let random =
            |shape| Tensor::<4>::random(shape, burn::tensor::Distribution::Default, &device);
        let x = random([2, 3, 5, 7]);
        let burns = upsample2_burn(x.clone());
        assert_same(upsample2(x.clone()), burns.clone());
        // Straight into the concatenation with a skip map.
        let skip = random([2, 4, 10, 14]);
        assert_same(
            upsample2_cat(x, skip.clone()),
            Tensor::cat(vec![burns, skip], 1),
        );
    }

    #[test]
    fn polynomial_exp_and_the_activations_match_the_library_ones() {
        let mut worst = 0f32;
        for i in -20000..=20000 {
            let x = i as f32 / 500.0;
            let (a, b) = (exp_poly(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
        }
        assert!(worst < 5e-7, "exp relative error {worst}");
        // Saturated, never NaN or infinite, outside the range.
        let (lo, hi) = (exp_poly(-200.0), exp_poly(200.0));
        assert!(
            (0.0..1e-37).contains(&lo) && hi.is_finite() && hi > 1e38,
            "{lo} {hi}"
        );
        let device = burn::tensor::Device::flex();
        let xs: Vec<f32> = (-400..400).map(|i| i as f32 / 20.0).collect();
        let t = Tensor::<1>::from_floats(xs.as_slice(), &device);
        let values = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().unwrap();
        type Op = fn(Tensor<1>) -> Tensor<1>;
        use burn::tensor::activation as act;
        // (name, ours, burn's, absolute and relative tolerance)
        let pairs: [(&str, Op, Op, f32, f32); 4] = [
            ("silu", silu_inference, act::silu, 1e-6, 1e-6),
            ("sigmoid", sigmoid_inference, act::sigmoid, 1e-6, 0.0),
            ("tanh", tanh_inference, act::tanh, 1e-6, 0.0),
            (
                "leaky relu",
                |t| leaky_relu_inference(t, 0.2),
                |t| act::leaky_relu(t, 0.2),
                0.0,
                0.0,
            ),
        ];
        for (name, ours, burns, abs, rel) in pairs {
            let (fast, reference) = (values(ours(t.clone())), values(burns(t.clone())));
            for ((x, a), b) in xs.iter().zip(&fast).zip(&reference) {
                assert!(
                    (a - b).abs() <= abs + rel * b.abs(),
                    "{name}({x}): {a} vs {b}"
                );
            }
        }
    }
}
