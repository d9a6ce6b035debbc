//! The building blocks of YOLOv5: `Conv` (conv + BN + SiLU), `Bottleneck`, `C3` and `SPPF`,
//! with the field names of the ultralytics modules so weights load under their PyTorch names.

use crate::conv::{Activation, CoreConv, Winograd, batch_norm_scale_shift};
use crate::nn::{FusedConv, Prologue, in_place, stack};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::Conv2dConfig;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor};
use std::sync::Arc;

/// ultralytics' BatchNorm epsilon (PyTorch's default is 1e-5).
pub const BN_EPS: f64 = 1e-3;

/// Config of a [`Conv`] block.
#[derive(Config, Debug)]
pub struct ConvConfig {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Square kernel size.
    #[config(default = 1)]
    pub kernel: usize,
    /// Stride.
    #[config(default = 1)]
    pub stride: usize,
    /// Padding on every side; `None` means `kernel / 2` (ultralytics' `autopad`).
    #[config(default = "None")]
    pub padding: Option<usize>,
}

impl ConvConfig {
    /// Builds the block with freshly initialised weights.
    pub fn init(&self, device: &Device) -> Conv {
        let p = self.padding.unwrap_or(self.kernel / 2);
        Conv {
            conv: FusedConv::new(
                Conv2dConfig::new([self.c_in, self.c_out], [self.kernel, self.kernel])
                    .with_stride([self.stride, self.stride])
                    .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                    .with_bias(false)
                    .init(device),
                Activation::Silu,
            ),
            bn: BatchNormConfig::new(self.c_out)
                .with_epsilon(BN_EPS)
                .init(device),
            fused: false,
        }
    }
}

/// ultralytics `Conv`: Conv2d without bias, BatchNorm (eps 1e-3), SiLU.
#[derive(Module, Debug)]
pub struct Conv {
    /// The convolution (`*.conv.weight`) and its SiLU, packed for the CPU core by
    /// [`Conv::fuse`].
    pub conv: FusedConv,
    /// The batch norm (`*.bn.*`).
    pub bn: BatchNorm,
    /// The norm is folded into `conv` (see [`Conv::fuse`]): `bn` is skipped.
    pub fused: bool,
}

impl Conv {
    /// `silu(bn(conv(x)))`, or `silu(conv(x))` once fused.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let norm = (!self.fused).then_some(&self.bn);
        self.conv.forward_with(Prologue::None, norm, x)
    }

    /// Folds the (inference-mode) batch norm into the convolution, as ultralytics'
    /// `fuse_conv_and_bn` does: `w' = w * s`, `b' = beta - mean * s` with
    /// `s = gamma / sqrt(var + eps)`. One pass over the activations fewer per layer; for
    /// inference only (the weights no longer match the checkpoint's names).
    pub fn fuse(mut self) -> Self {
        if self.fused {
            return self;
        }
        let (scale, mut bias) = batch_norm_scale_shift(&self.bn);
        let c = scale.dims()[0];
        let conv = &mut self.conv.conv;
        let weight = conv.weight.val() * scale.reshape([c, 1, 1, 1]);
        if let Some(b) = &conv.bias {
            bias = bias + b.val();
        }
        conv.weight = Param::from_tensor(weight);
        conv.bias = Some(Param::from_tensor(bias));
        self.fused = true;
        // Both forms of the 3x3 stride-1 layers: yolov5s's maps range from 160x160 down to 10x10
        // (at 320) and Winograd only pays from about 16x16 up; the weights are small.
        self.conv = self.conv.pack(Prologue::None, None, Winograd::Both);
        self
    }
}

/// Config of a [`Bottleneck`].
#[derive(Config, Debug)]
pub struct BottleneckConfig {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Adds the input to the output (only when `c_in == c_out`).
    #[config(default = true)]
    pub shortcut: bool,
    /// Hidden-channel ratio; C3 uses 1.0.
    #[config(default = 1.0)]
    pub expansion: f64,
}

impl BottleneckConfig {
    /// Builds the block with freshly initialised weights.
    pub fn init(&self, device: &Device) -> Bottleneck {
        let hidden = (self.c_out as f64 * self.expansion) as usize;
        Bottleneck {
            cv1: ConvConfig::new(self.c_in, hidden).init(device),
            cv2: ConvConfig::new(hidden, self.c_out)
                .with_kernel(3)
                .init(device),
            add: self.shortcut && self.c_in == self.c_out,
        }
    }
}

/// ultralytics `Bottleneck`: 1x1 then 3x3 conv, with an optional residual.
#[derive(Module, Debug)]
pub struct Bottleneck {
    /// 1x1 reduction.
    pub cv1: Conv,
    /// 3x3 conv.
    pub cv2: Conv,
    /// Whether the input is added back.
    pub add: bool,
}

impl Bottleneck {
    /// Folds the norms of both convolutions.
    pub fn fuse(self) -> Self {
        Bottleneck {
            cv1: self.cv1.fuse(),
            cv2: self.cv2.fuse(),
            add: self.add,
        }
    }

    /// `x + cv2(cv1(x))`, or without the `x` when there is no shortcut.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.cv2.forward(self.cv1.forward(x.clone()));
        if self.add { x + y } else { y }
    }
}

/// Config of a [`C3`] block.
#[derive(Config, Debug)]
pub struct C3Config {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Number of bottlenecks (already scaled by the depth multiple).
    #[config(default = 1)]
    pub repeats: usize,
    /// Whether the bottlenecks are residual (backbone: yes, head: no).
    #[config(default = true)]
    pub shortcut: bool,
}

impl C3Config {
    /// Builds the block with freshly initialised weights.
    pub fn init(&self, device: &Device) -> C3 {
        let hidden = self.c_out / 2;
        C3 {
            cv1: ConvConfig::new(self.c_in, hidden).init(device),
            cv2: ConvConfig::new(self.c_in, hidden).init(device),
            cv3: ConvConfig::new(2 * hidden, self.c_out).init(device),
            pair: None,
            m: (0..self.repeats)
                .map(|_| {
                    BottleneckConfig::new(hidden, hidden)
                        .with_shortcut(self.shortcut)
                        .init(device)
                })
                .collect(),
        }
    }
}

/// ultralytics `C3`: CSP bottleneck with three convolutions.
#[derive(Module, Debug)]
pub struct C3 {
    /// Branch into the bottlenecks.
    pub cv1: Conv,
    /// The bypass branch.
    pub cv2: Conv,
    /// Fuses the two branches.
    pub cv3: Conv,
    /// The bottlenecks.
    pub m: Vec<Bottleneck>,
    /// `cv1` and `cv2` packed as one convolution for the CPU core (their output channels in
    /// that order: what `cv3` reads), made by [`C3::fuse`] ([`stack`]).
    #[module(skip)]
    pair: Option<Arc<CoreConv>>,
}

impl C3 {
    /// Folds every norm of the block (a no-op on a block already fused).
    pub fn fuse(self) -> Self {
        if self.pair.is_some() {
            // cv1's and cv2's own packed copies were given up for the pair.
            return self;
        }
        let (mut cv1, mut cv2) = (self.cv1.fuse(), self.cv2.fuse());
        // The in-place form splits the pair's output in halves.
        let halves = cv1.conv.conv.weight.lazy_shape().dims::<4>()[0]
            == cv2.conv.conv.weight.lazy_shape().dims::<4>()[0];
        let pair = halves
            .then(|| stack(&mut [&mut cv1.conv, &mut cv2.conv]))
            .flatten();
        C3 {
            cv1,
            cv2,
            cv3: self.cv3.fuse(),
            m: self.m.into_iter().map(Bottleneck::fuse).collect(),
            pair,
        }
    }

    /// `cv3(cat(m(cv1(x)), cv2(x)))`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if let Some(y) = self.in_place(&x) {
            return y;
        }
        let bypass = self.cv2.forward(x.clone());
        let main = self.m.iter().fold(self.cv1.forward(x), |y, b| b.forward(y));
        self.cv3.forward(Tensor::cat(vec![main, bypass], 1))
    }
}

impl C3 {
    /// The block in one buffer on the CPU core ([`in_place::csp`]), where it is packed.
    fn in_place(&self, x: &Tensor<4>) -> Option<Tensor<4>> {
        let m: Vec<_> = self
            .m
            .iter()
            .map(|b| Some((b.cv1.conv.packed()?, b.cv2.conv.packed()?, b.add)))
            .collect();
        in_place::csp(self.pair.as_deref()?, &m, self.cv3.conv.packed()?, x)
    }
}

/// Config of an [`Sppf`] block.
#[derive(Config, Debug)]
pub struct SppfConfig {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Max-pool kernel (5 in YOLOv5).
    #[config(default = 5)]
    pub kernel: usize,
}

impl SppfConfig {
    /// Builds the block with freshly initialised weights.
    pub fn init(&self, device: &Device) -> Sppf {
        let hidden = self.c_in / 2;
        let p = self.kernel / 2;
        Sppf {
            cv1: ConvConfig::new(self.c_in, hidden).init(device),
            cv2: ConvConfig::new(hidden * 4, self.c_out).init(device),
            pool: MaxPool2dConfig::new([self.kernel, self.kernel])
                .with_strides([1, 1])
                .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                .init(),
        }
    }
}

/// ultralytics `SPPF`: three chained stride-1 max-pools, concatenated.
#[derive(Module, Debug)]
pub struct Sppf {
    /// 1x1 reduction.
    pub cv1: Conv,
    /// 1x1 fusion of the four maps.
    pub cv2: Conv,
    /// The shared max-pool.
    pub pool: MaxPool2d,
}

impl Sppf {
    /// Folds the norms of both convolutions.
    pub fn fuse(self) -> Self {
        Sppf {
            cv1: self.cv1.fuse(),
            cv2: self.cv2.fuse(),
            pool: self.pool,
        }
    }

    /// `cv2(cat(x, p(x), p(p(x)), p(p(p(x)))))` with `x = cv1(input)`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = self.cv1.forward(x);
        let [k, kw] = self.pool.kernel_size;
        // The pool is built (`SppfConfig`) stride 1 with `k / 2` padding: what the host path does.
        if self.pool.stride == [1, 1]
            && k == kw
            && let Some(cat) = crate::ops::pooled_concat(&x, k, 3)
        {
            return self.cv2.forward(cat);
        }
        let y1 = self.pool.forward(x.clone());
        let y2 = self.pool.forward(y1.clone());
        let y3 = self.pool.forward(y2.clone());
        self.cv2.forward(Tensor::cat(vec![x, y1, y2, y3], 1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// C3's in-place form on the CPU core against the checkpoint form on burn's operations,
    /// with and without the residuals, on a map Winograd takes and one it does not.
    #[test]
    fn c3_in_place_matches_burn_operations() {
        let device = Device::flex();
        for (shortcut, [h, w]) in [(true, [13, 11]), (false, [13, 11]), (true, [24, 20])] {
            let block = C3Config::new(24, 40)
                .with_repeats(2)
                .with_shortcut(shortcut)
                .init(&device);
            let x = Tensor::<4>::random([2, 24, h, w], Distribution::Uniform(-2.0, 2.0), &device);
            let want = block.forward(x.clone());
            let reference_cv2 = block.cv2.clone().fuse().conv.conv.weight.val();
            // Fusing twice keeps the pair.
            let fused = block.fuse().fuse();
            assert!(fused.pair.is_some());
            assert!(fused.cv1.conv.packed().is_none() && fused.cv2.conv.packed().is_none());
            let got = fused.forward(x);
            let diff: f32 = (got - want).abs().max().into_scalar();
            assert!(diff < 1e-4, "shortcut {shortcut}, {h}x{w}: off by {diff}");
            // cv2's burn weight is rebuilt, exactly, from its rows of the pair.
            assert!(!fused.cv2.conv.conv.weight.is_initialized());
            let rebuilt = fused.cv2.conv.conv.weight.val();
            assert_eq!(rebuilt.into_data(), reference_cv2.into_data());
        }
    }

    /// C3 a band of rows at a time against the whole map's block: bit for bit, with one and two
    /// bottlenecks, with and without the residuals, over a batch, in f32 and in bf16 products
    /// (the bands' threads take the caller's); and not in bands where the rows made again
    /// would be too many or the map too small.
    #[test]
    fn c3_in_bands_is_the_whole_maps_block_bit_for_bit() {
        use crate::precision::Precision::{Bf16, F32};
        let device = Device::flex();
        // (bottlenecks, shortcut, h, w, rows a band, products): bands of 8 rows with one
        // bottleneck; of 40 with two, whose first 3x3 layer makes whole tiles around the
        // second's rows.
        let cases = [
            (1, true, 48, 20, 8, F32),
            (1, false, 44, 24, 8, F32),
            (2, true, 120, 16, 40, F32),
            (1, true, 48, 20, 8, Bf16),
            (2, false, 120, 16, 40, Bf16),
        ];
        for case in cases {
            let (repeats, shortcut, h, w, rows, products) = case;
            let block = C3Config::new(16, 32)
                .with_repeats(repeats)
                .with_shortcut(shortcut)
                .init(&device)
                .fuse();
            let x = Tensor::<4>::random([2, 16, h, w], Distribution::Uniform(-2.0, 2.0), &device);
            let pair = block.pair.as_deref().unwrap();
            let cv3 = block.cv3.conv.packed().unwrap();
            let m: Vec<in_place::Bottleneck> = block
                .m
                .iter()
                .map(|b| {
                    (
                        b.cv1.conv.packed().unwrap(),
                        b.cv2.conv.packed().unwrap(),
                        b.add,
                    )
                })
                .collect();
            let xv = x.clone().into_data().try_into_vec::<f32>().unwrap();
            let row_bytes = pair.c_out() * w * size_of::<f32>();
            let banded = |rows: usize| {
                crate::conv::with_products_in(products, || {
                    in_place::csp_in_bands(pair, &m, cv3, &xv, (2, h, w), rows * row_bytes)
                })
            };
            // The whole map's form: one band's worth of the default budget.
            let want = crate::conv::with_products_in(products, || block.forward(x.clone()))
                .into_data()
                .try_into_vec::<f32>()
                .unwrap();
            let got = banded(rows).unwrap_or_else(|| panic!("{case:?}: not in bands"));
            let differ = got
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            assert_eq!((got.len(), differ), (want.len(), 0), "{case:?}");
            // Two bottlenecks in bands of 8 rows remake more than a quarter of the map; a map
            // of two bands (of a tile less than the map) or one is left whole.
            assert_eq!(banded(8).is_none(), repeats == 2, "{case:?}");
            assert!(banded(h - 4).is_none() && banded(h).is_none(), "{case:?}");
        }
    }
}
