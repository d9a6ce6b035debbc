//! Max and average pooling (and SPPF's chained pools) on the CPU backend's host buffer where
//! the pool's settings allow, burn's pools elsewhere.

use burn::nn::PaddingConfig2d;
use burn::nn::pool::{AvgPool2d, MaxPool2d};
use burn::tensor::{Tensor, TensorData};

/// `cat([x, p(x), p(p(x)), ...], 1)` with `p` a `kernel x kernel`, stride-1 max pool padded to
/// keep the size (YOLOv5's SPPF), `times` pools; on the CPU backend only (`None` elsewhere):
/// `pool_row`'s separable maxima written straight into the concatenation, where burn-flex's
/// pool compares one element at a time. NaN propagates, as in PyTorch.
pub fn pooled_concat(x: &Tensor<4>, kernel: usize, times: usize) -> Option<Tensor<4>> {
    use rayon::prelude::*;
    let [n, c, h, w] = x.dims();
    let hw = h * w;
    if !crate::cpu::on_core(x) || hw == 0 || kernel.is_multiple_of(2) {
        return None;
    }
    let r = kernel / 2;
    let slots = times + 1;
    let mut out = vec![0f32; n * slots * c * hw];
    crate::cpu::with_host_values(x, |v| {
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
                        pool_row((src, 0), (h, w), win, Reduce::Max, None, oy, &mut acc, row);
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

/// Output row `oy` of one `h x w` plane into `dst`, from `src` holding the plane's rows from
/// `first` on: the window's input rows combined into `acc` (a scratch row of `w`), then each
/// output's columns of it. `act` is a `max(0, s x + t)` applied to the input first. The
/// maximum propagates NaN, as PyTorch's does.
#[allow(clippy::too_many_arguments)]
fn pool_row(
    (src, first): (&[f32], usize),
    (h, w): (usize, usize),
    win: Window,
    reduce: Reduce,
    act: Option<(f32, f32)>,
    oy: usize,
    acc: &mut [f32],
    dst: &mut [f32],
) {
    let (y0, y1) = win.span(0, oy, h);
    let line = |y: usize| &src[(y - first) * w..][..w];
    // The prologue's branch taken once a row, not once a value.
    match act {
        None => acc.copy_from_slice(line(y0)),
        Some((s, t)) => {
            for (a, &value) in acc.iter_mut().zip(line(y0)) {
                *a = (value * s + t).max(0.0);
            }
        }
    }
    for y in y0 + 1..y1 {
        let line = line(y);
        match (reduce, act) {
            (Reduce::Max, None) => combine(acc, line, |v| v, nan_max),
            (Reduce::Max, Some((s, t))) => combine(acc, line, |v| (v * s + t).max(0.0), nan_max),
            (Reduce::Mean { .. }, None) => combine(acc, line, |v| v, |v, a| a + v),
            (Reduce::Mean { .. }, Some((s, t))) => {
                combine(acc, line, |v| (v * s + t).max(0.0), |v, a| a + v)
            }
        }
    }
    let cell = |ox: usize| {
        let (x0, x1) = win.span(1, ox, w);
        (x0, x1 - x0)
    };
    let rows = y1 - y0;
    let value = |cells: &[f32]| match reduce {
        Reduce::Max => cells.iter().fold(f32::NEG_INFINITY, |m, &a| nan_max(a, m)),
        Reduce::Mean { count_include_pad } => {
            let count = if count_include_pad {
                win.kernel[0] * win.kernel[1]
            } else {
                rows * cells.len()
            };
            cells.iter().sum::<f32>() / count.max(1) as f32
        }
    };
    // The columns whose windows lie whole inside the row take a fixed span: the common
    // kernels' made with their width known, the same sums in the same order.
    let (k, s, p) = (win.kernel[1], win.stride[1], win.pad[1]);
    let inner_from = p.div_ceil(s).min(dst.len());
    let inner_to = (w + p).checked_sub(k).map_or(inner_from, |room| {
        (room / s + 1).clamp(inner_from, dst.len())
    });
    for ox in (0..inner_from).chain(inner_to..dst.len()) {
        let (x0, n) = cell(ox);
        dst[ox] = value(&acc[x0..x0 + n]);
    }
    // Where no column is inside (`inner_from` clamped to the row's end), any start serves.
    let at = (inner_from * s).saturating_sub(p);
    let inner = &mut dst[inner_from..inner_to];
    match k {
        2 => fixed::<2>(acc, (at, s), inner, value),
        3 => fixed::<3>(acc, (at, s), inner, value),
        _ => fixed_any(acc, (at, s, k), inner, value),
    }
}

/// The maximum of two values, `a` if it is NaN (the propagation PyTorch's pools have).
#[inline(always)]
fn nan_max(a: f32, b: f32) -> f32 {
    if a.is_nan() || a > b { a } else { b }
}

/// One more input row into the pool's row of partial results: `acc[x] = op(load(line[x]),
/// acc[x])`, a loop the compiler vectorizes.
#[inline(always)]
fn combine(acc: &mut [f32], line: &[f32], load: impl Fn(f32) -> f32, op: impl Fn(f32, f32) -> f32) {
    for (a, &v) in acc.iter_mut().zip(line) {
        *a = op(load(v), *a);
    }
}

/// Output `i` of `dst` from the `K` cells of `acc` at `at + i * stride`.
#[inline(always)]
fn fixed<const K: usize>(
    acc: &[f32],
    (at, stride): (usize, usize),
    dst: &mut [f32],
    value: impl Fn(&[f32]) -> f32,
) {
    for (i, o) in dst.iter_mut().enumerate() {
        let cells: &[f32; K] = acc[at + i * stride..][..K].try_into().expect("K cells");
        *o = value(cells);
    }
}

/// [`fixed`] for a width known only at run time.
fn fixed_any(
    acc: &[f32],
    (at, stride, k): (usize, usize, usize),
    dst: &mut [f32],
    value: impl Fn(&[f32]) -> f32,
) {
    for (i, o) in dst.iter_mut().enumerate() {
        *o = value(&acc[at + i * stride..][..k]);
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
    if !crate::cpu::on_core(x)
        || h * w == 0
        || prologue.is_some_and(|(s, t)| s.len() != c || t.len() != c)
    {
        return None;
    }
    let mut out = vec![0f32; n * c * oh * ow];
    crate::cpu::with_host_values(x, |v| {
        out.par_chunks_mut(ow)
            .enumerate()
            .with_min_len(8)
            .for_each_init(
                || vec![0f32; w],
                |acc, (row, dst)| {
                    let (plane, oy) = (row / oh, row % oh);
                    let src = &v[plane * h * w..][..h * w];
                    let act = prologue.map(|(s, t)| (s[plane % c], t[plane % c]));
                    pool_row((src, 0), (h, w), win, reduce, act, oy, acc, dst);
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
/// `pool_host`: dilation 1, floor mode, symmetric padding).
pub fn max_pool(pool: &MaxPool2d, x: Tensor<4>) -> Tensor<4> {
    MaxPoolRows::of(pool)
        .and_then(|rows| pool_host(&x, rows.win, Reduce::Max, None))
        .unwrap_or_else(|| pool.forward(x))
}

/// A max pool run on bands of its input's rows (host slices): for a producer that makes
/// its input a band of rows at a time, so that the whole input never exists
/// ([`crate::nn::conv_pool::conv_then_max_pool`]). The same values as [`max_pool`].
#[derive(Clone, Copy, Debug)]
pub struct MaxPoolRows {
    win: Window,
}

impl MaxPoolRows {
    /// `pool`'s window, where the host path runs it (as [`max_pool`]: dilation 1, floor
    /// mode, symmetric padding).
    pub fn of(pool: &MaxPool2d) -> Option<Self> {
        let win = Window::of(pool.kernel_size, pool.stride, &pool.padding)
            .filter(|_| pool.dilation == [1, 1] && !pool.ceil_mode)?;
        Some(MaxPoolRows { win })
    }

    /// The output's size over an `h x w` input; `None` where the window does not fit.
    pub fn output(&self, h: usize, w: usize) -> Option<[usize; 2]> {
        self.win.output(h, w)
    }

    /// The input rows that output rows `rows` read, of an input `h` rows high.
    pub fn reads(&self, rows: &std::ops::Range<usize>, h: usize) -> std::ops::Range<usize> {
        let (lo, _) = self.win.span(0, rows.start, h);
        let (_, hi) = self.win.span(0, rows.end - 1, h);
        lo..hi
    }

    /// Output rows `rows` of one `h x w` plane into `dst` (`rows.len()` rows of the output's
    /// width), from `src` holding the plane's rows `first ..` (at least those of
    /// [`Self::reads`]); `acc` is scratch.
    pub fn rows(
        &self,
        (src, first): (&[f32], usize),
        (h, w): (usize, usize),
        rows: std::ops::Range<usize>,
        dst: &mut [f32],
        acc: &mut Vec<f32>,
    ) {
        let ow = dst.len() / rows.len().max(1);
        acc.resize(w, 0.0);
        for (oy, row) in rows.zip(dst.chunks_exact_mut(ow)) {
            pool_row(
                (src, first),
                (h, w),
                self.win,
                Reduce::Max,
                None,
                oy,
                acc,
                row,
            );
        }
    }
}

/// `pool.forward(x)`, on the CPU backend's host buffer where the pool's settings allow (see
/// `pool_host`: floor mode, symmetric padding).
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::tests::assert_same;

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
        // Maps narrower than some windows, whose columns are all at their borders (one
        // column: SPPF's 5x5 window on a 32-pixel-wide frame's last map).
        let narrow = Tensor::<4>::random([1, 2, 3, 2], Distribution::Default, &device);
        let column = Tensor::<4>::random([1, 2, 5, 1], Distribution::Default, &device);
        let cases = [(3, 2, 1), (2, 2, 0), (3, 1, 1), (4, 3, 2), (5, 1, 2)];
        for (x, (k, s, p)) in [x.clone(), narrow, column]
            .iter()
            .flat_map(|x| cases.map(|c| (x, c)))
        {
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
}
