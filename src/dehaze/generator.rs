//! The paper's dehazing generator: a DenseNet-121 encoder and a bottleneck / transition /
//! residual decoder with skips from the encoder and from the pooled input; tanh output.

use std::path::Path;

use burn::config::Config;
use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2dConfig;
use burn::nn::pool::{AvgPool2d, AvgPool2dConfig, MaxPool2d, MaxPool2dConfig};
use burn::tensor::{Device, Tensor};

use super::blocks::{BasicResBlock, BottleneckBlock, TransitionBlock};
use super::densenet::{DenseBlock, DenseBlockConfig, DenseTransition};
use crate::conv::{Activation, Winograd};
use crate::error::Result;
use crate::nn::{FusedConv, Prologue, bands, check_image_batch, leaky_relu_act};
use crate::ops::{avg_pool, max_pool, tanh_inference};
use crate::precision::{self, Precision};
use crate::weights::{Family, TorchNames, WeightsFile};
use serde::{Deserialize, Serialize};

/// The generator's last layers, from one of three points on: what a partly frozen fine-tune
/// trains ([`crate::train::TrainConfig::train_only`]). Each tail sees the input frame through
/// its pooled skips, at the coarsest scale it starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Tail {
    /// The decoder from its 1/4-resolution stage on (`res61` ... `refout`).
    Quarter,
    /// The decoder from its 1/2-resolution stage on (`res71` ... `refout`).
    Half,
    /// The two refinement layers alone (`conv_refin`, `refout`).
    Refinement,
}

named_values!(Tail, "tail", {
    Quarter => "quarter",
    Half => "half",
    Refinement => "refinement",
});

impl Tail {
    /// PyTorch name prefixes of the tail's parameters.
    pub const fn layers(self) -> &'static [&'static str] {
        const ALL: &[&str] = &[
            "res61.",
            "res62.",
            "dense_block7.",
            "trans_block7.",
            "res71.",
            "res72.",
            "dense_block8.",
            "trans_block8.",
            "conv_refin.",
            "refout.",
        ];
        match self {
            Tail::Quarter => ALL,
            Tail::Half => ALL.split_at(4).1,
            Tail::Refinement => ALL.split_at(8).1,
        }
    }
}

/// The layers the generator's f16 form computes in f16 ([`Generator::with_precision`]): its
/// coarse middle, from the encoder's second dense block (1/8 of the input's resolution) down
/// to 1/32 and back up to the decoder's transition to 1/8. They hold most of its weights, and
/// their f16 rounding shows least in the output. The rest stays f32, as in an autocast: the
/// stem, which sees the frame, and the decoder from 1/8 on, where f16's rounding of a single
/// stage can cost a non-saturating generator half an 8-bit level (BENCHMARKS.md).
pub const F16_LAYERS: &[&str] = &[
    "dense_block2.",
    "trans_block2.",
    "dense_block3.",
    "trans_block3.",
    "res31.",
    "res32.",
    "dense_block4.",
    "trans_block4.",
    "res41.",
    "res42.",
    "dense_block5.",
    "trans_block5.",
];

/// Whether the tensor at `path` (burn's path, or a PyTorch name: their layer names agree)
/// belongs to [`F16_LAYERS`].
fn in_f16_layers(path: &str) -> bool {
    F16_LAYERS.iter().any(|layer| path.starts_with(layer))
}

/// Config of the [`Generator`]; the architecture is fixed by the paper's code.
#[derive(Config, Debug)]
pub struct GeneratorConfig {
    /// Slope of the LeakyReLU after `conv_refin`.
    #[config(default = 0.2)]
    pub refine_slope: f64,
}

/// The dehazing generator. Input `[B, 3, H, W]` in [-1, 1] with H and W multiples of 32;
/// output the same shape, in [-1, 1].
#[derive(Module, Debug)]
pub struct Generator {
    /// DenseNet `conv0`: 7x7, stride 2, no bias (no BatchNorm follows in this model).
    pub conv0: FusedConv,
    /// DenseNet `pool0`: 3x3 max, stride 2.
    pub pool0: MaxPool2d,
    /// DenseNet `denseblock1` (6 layers).
    pub dense_block1: DenseBlock,
    /// DenseNet `transition1`.
    pub trans_block1: DenseTransition,
    /// DenseNet `denseblock2` (12 layers).
    pub dense_block2: DenseBlock,
    /// DenseNet `transition2`.
    pub trans_block2: DenseTransition,
    /// DenseNet `denseblock3` (24 layers).
    pub dense_block3: DenseBlock,
    /// DenseNet `transition3`.
    pub trans_block3: DenseTransition,
    /// Residual blocks at 1/32.
    pub res31: BasicResBlock,
    /// See `res31`.
    pub res32: BasicResBlock,
    /// 512 -> 768.
    pub dense_block4: BottleneckBlock,
    /// 768 -> 128, to 1/16.
    pub trans_block4: TransitionBlock,
    /// Residual blocks at 1/16 (387 channels).
    pub res41: BasicResBlock,
    /// See `res41`.
    pub res42: BasicResBlock,
    /// 387 -> 643.
    pub dense_block5: BottleneckBlock,
    /// 643 -> 128, to 1/8.
    pub trans_block5: TransitionBlock,
    /// Residual blocks at 1/8 (259 channels).
    pub res51: BasicResBlock,
    /// See `res51`.
    pub res52: BasicResBlock,
    /// 259 -> 387.
    pub dense_block6: BottleneckBlock,
    /// 387 -> 64, to 1/4.
    pub trans_block6: TransitionBlock,
    /// Residual blocks at 1/4 (67 channels).
    pub res61: BasicResBlock,
    /// See `res61`.
    pub res62: BasicResBlock,
    /// 67 -> 131.
    pub dense_block7: BottleneckBlock,
    /// 131 -> 32, to 1/2.
    pub trans_block7: TransitionBlock,
    /// Residual blocks at 1/2 (35 channels).
    pub res71: BasicResBlock,
    /// See `res71`.
    pub res72: BasicResBlock,
    /// 35 -> 67.
    pub dense_block8: BottleneckBlock,
    /// 67 -> 16, to full size.
    pub trans_block8: TransitionBlock,
    /// 3x3, 19 -> 20, with bias.
    pub conv_refin: FusedConv,
    /// 3x3, 20 -> 3, with bias.
    pub refout: FusedConv,
    /// Input pools for the skips: 2, 4, 8, 16.
    pub input_pools: [AvgPool2d; 4],
    /// LeakyReLU slope after `conv_refin`.
    pub refine_slope: f64,
    /// The precision [`Generator::with_precision`] made it in: f16 is the mixed form,
    /// [`F16_LAYERS`] in f16 and the rest in f32; bf16 runs each forward pass with the
    /// convolutions' products in bf16 ([`Precision::run`]). Otherwise (f32) every layer computes
    /// in the input's float type.
    #[module(skip)]
    pub precision: Precision,
}

fn conv3x3_bias(c_in: usize, c_out: usize, device: &Device) -> FusedConv {
    let conv = Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(device);
    FusedConv::new(conv, Activation::Identity)
}

/// DenseNet's stem: `conv0` (7x7, stride 2, then the ReLU of the BatchNorm-free model) and
/// `pool0` (3x3 max, stride 2).
fn stem(device: &Device) -> (FusedConv, MaxPool2d) {
    let conv = Conv2dConfig::new([3, 64], [7, 7])
        .with_stride([2, 2])
        .with_padding(PaddingConfig2d::Explicit(3, 3, 3, 3))
        .with_bias(false)
        .init(device);
    let pool = MaxPool2dConfig::new([3, 3])
        .with_strides([2, 2])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init();
    (FusedConv::new(conv, Activation::Relu), pool)
}

impl GeneratorConfig {
    /// Builds the generator with freshly initialised weights.
    pub fn init(&self, device: &Device) -> Generator {
        let block = |c_in, layers| DenseBlockConfig::new(c_in, layers).init(device);
        let res = |c| BasicResBlock::new(c, device);
        let pool = |k: usize| AvgPool2dConfig::new([k, k]).init();
        let (conv0, pool0) = stem(device);
        Generator {
            conv0,
            pool0,
            dense_block1: block(64, 6),
            trans_block1: DenseTransition::new(256, 128, device),
            dense_block2: block(128, 12),
            trans_block2: DenseTransition::new(512, 256, device),
            dense_block3: block(256, 24),
            trans_block3: DenseTransition::new(1024, 512, device),
            res31: res(512),
            res32: res(512),
            dense_block4: BottleneckBlock::new(512, 256, device),
            trans_block4: TransitionBlock::new(768, 128, device),
            res41: res(387),
            res42: res(387),
            dense_block5: BottleneckBlock::new(387, 256, device),
            trans_block5: TransitionBlock::new(643, 128, device),
            res51: res(259),
            res52: res(259),
            dense_block6: BottleneckBlock::new(259, 128, device),
            trans_block6: TransitionBlock::new(387, 64, device),
            res61: res(67),
            res62: res(67),
            dense_block7: BottleneckBlock::new(67, 64, device),
            trans_block7: TransitionBlock::new(131, 32, device),
            res71: res(35),
            res72: res(35),
            dense_block8: BottleneckBlock::new(35, 32, device),
            trans_block8: TransitionBlock::new(67, 16, device),
            conv_refin: conv3x3_bias(19, 20, device),
            refout: conv3x3_bias(20, 3, device),
            input_pools: [pool(2), pool(4), pool(8), pool(16)],
            refine_slope: self.refine_slope,
            precision: Precision::F32,
        }
    }
}

/// Name mapping: burn's `dense_blockK.layers.{i}` is torchvision's `denselayer{i+1}`.
pub struct GeneratorNames;

impl TorchNames for GeneratorNames {
    fn torch_name(&self, burn_path: &str) -> String {
        let mut out = Vec::new();
        let mut parts = burn_path.split('.').peekable();
        while let Some(p) = parts.next() {
            if p == "layers"
                && let Some(i) = parts.peek().and_then(|i| i.parse::<usize>().ok())
            {
                parts.next();
                out.push(format!("denselayer{}", i + 1));
                continue;
            }
            out.push(p.to_string());
        }
        out.join(".")
    }
}

impl Generator {
    /// Dehazes a `[B, 3, H, W]` batch in [-1, 1] (H, W multiples of 32), on the CPU pool's
    /// first thread where the process has one malloc arena ([`crate::cpu::malloc_for_the_pool`]),
    /// on the caller's otherwise. The f16 form takes it in any float type and returns f32.
    pub fn forward(&self, x: Tensor<4>) -> Result<Tensor<4>> {
        crate::cpu::forward_on_pool(|| {
            self.precision.run(|| {
                let features = self.trunk(x.clone(), Tail::Refinement)?;
                self.forward_tail(Tail::Refinement, features, x)
            })
        })
    }

    /// Everything before `tail`: the features it starts from, of a `[B, 3, H, W]` batch in
    /// [-1, 1] (H, W multiples of 32). The tail needs only these and the input.
    pub(crate) fn trunk(&self, x: Tensor<4>, tail: Tail) -> Result<Tensor<4>> {
        check_image_batch(&x, "the generator")?;
        let x = self.entering(Precision::F32, x);
        // The stem reads the frame's levels, which bf16 would round by up to a quarter of one:
        // in f32 whatever the caller's products (as YOLOv5's stem).
        let x0 = crate::conv::with_products_in(Precision::F32, || {
            // The stem's output pooled a band of rows at a time on the core (the widest map
            // never made whole), or the two operations in turn.
            self.conv0
                .packed()
                .and_then(|conv| crate::nn::conv_pool::conv_then_max_pool(conv, &self.pool0, &x))
                .unwrap_or_else(|| max_pool(&self.pool0, self.conv0.forward(x.clone())))
        });
        let x1 = self.trans_block1.forward(self.dense_block1.forward(x0));
        let x2 = self.trans_block2.forward(
            self.dense_block2
                .forward(self.entering(Precision::F16, x1.clone())),
        );
        let x3 = self
            .trans_block3
            .forward(self.dense_block3.forward(x2.clone()));
        let x3 = self.res32.forward(self.res31.forward(x3));
        let [p8, p16] =
            [&self.input_pools[2], &self.input_pools[3]].map(|p| avg_pool(p, x.clone()));

        let x4 = self.trans_block4.forward(self.dense_block4.forward(x3));
        let x42 = self.res42.forward(self.res41.forward(Tensor::cat(
            vec![x4, x2, self.entering(Precision::F16, p16)],
            1,
        )));
        let x5 = self.entering(
            Precision::F32,
            self.trans_block5.forward(self.dense_block5.forward(x42)),
        );
        let x52 = self
            .res52
            .forward(self.res51.forward(Tensor::cat(vec![x5, x1, p8], 1)));
        let x6 = self.trans_block6.forward(self.dense_block6.forward(x52));
        Ok(self.decoder_stages(Tail::Quarter, tail, x6, &x))
    }

    /// The layers of `tail`, given the [`Generator::trunk`]'s features for it and the input.
    pub(crate) fn forward_tail(
        &self,
        tail: Tail,
        features: Tensor<4>,
        x: Tensor<4>,
    ) -> Result<Tensor<4>> {
        let x = self.entering(Precision::F32, x);
        let refin = self.decoder_stages(tail, Tail::Refinement, features, &x);
        if let Some(y) = self.banded_refinement(&refin, &x) {
            return Ok(y);
        }
        let refin = self.conv_refin.forward(Tensor::cat(vec![refin, x], 1));
        let refin = leaky_relu_act(refin, self.refine_slope);
        Ok(tanh_inference(self.refout.forward(refin)))
    }

    /// The refinement on the CPU core, in bands of rows ([`bands::refinement`]), where it
    /// is packed.
    fn banded_refinement(&self, features: &Tensor<4>, x: &Tensor<4>) -> Option<Tensor<4>> {
        let slope = self.refine_slope as f32;
        let (refin, refout) = (self.conv_refin.packed()?, self.refout.packed()?);
        bands::refinement(refin, refout, slope, features, x)
    }

    /// The decoder's stages at 1/4 and 1/2 of the input's resolution that lie between the
    /// starts of `from` and `to`, from the features before the first.
    fn decoder_stages(&self, from: Tail, to: Tail, mut f: Tensor<4>, x: &Tensor<4>) -> Tensor<4> {
        let input = |f: Tensor<4>, pool: usize| {
            Tensor::cat(vec![f, avg_pool(&self.input_pools[pool], x.clone())], 1)
        };
        if from <= Tail::Quarter && to > Tail::Quarter {
            let x62 = self.res62.forward(self.res61.forward(input(f, 1)));
            f = self.trans_block7.forward(self.dense_block7.forward(x62));
        }
        if from <= Tail::Half && to > Tail::Half {
            let x72 = self.res72.forward(self.res71.forward(input(f, 0)));
            f = self.trans_block8.forward(self.dense_block8.forward(x72));
        }
        f
    }

    /// `t` in the f16 form's `precision` for the layers it enters: f16 for [`F16_LAYERS`],
    /// f32 for the rest (a no-op in one precision).
    fn entering(&self, precision: Precision, t: Tensor<4>) -> Tensor<4> {
        if self.precision == Precision::F16 {
            precision.apply(t)
        } else {
            t
        }
    }

    /// The precision [`Generator::with_precision`] made it in: f16 for the mixed form.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The generator in `precision`: in f16 (wgpu), the mixed form, [`F16_LAYERS`] in f16
    /// and the rest in f32 as in an autocast, each part's inputs cast on the way in; in bf16
    /// (the CPU core), f32 tensors with the convolutions multiplying in bf16 at each forward
    /// pass. `cast`'s checks and its care for clones hold ([`precision::cast_except`]).
    pub fn with_precision(self, precision: Precision, device: &Device) -> Result<Generator> {
        let generator =
            precision::cast_except(self, precision, device, |path| !in_f16_layers(path))?;
        Ok(Generator {
            precision,
            ..generator
        })
    }

    /// The inference form: every convolution packed for the CPU core, with the encoder's
    /// BatchNorms folded in (their running statistics baked in: not for training). Outputs
    /// equal [`Generator::forward`]'s to float rounding; off burn-flex it changes nothing.
    /// [`super::GanDehazer`] uses it.
    ///
    /// Every 3x3 convolution keeps its direct weights only and runs Winograd's F(4x4, 3x3) on
    /// maps of 16 tiles and more, its weights transformed at each call ([`Winograd::Lazy`]:
    /// once per call on maps of several panels of tiles, a panel at a time in L2 on smaller
    /// ones). Transformed weights held for good would be four times the 3x3 weights, a fifth
    /// of the form's peak memory, for a few percent of its time (BENCHMARKS.md). Each burn
    /// weight is rebuilt from the packed copy when read, so the form holds its weights once.
    pub fn for_inference(self) -> Self {
        let lazy = Winograd::Lazy;
        Generator {
            conv0: self.conv0.pack(Prologue::None, None, Winograd::Off),
            conv_refin: self.conv_refin.pack(Prologue::None, None, lazy),
            refout: self.refout.pack(Prologue::None, None, lazy),
            dense_block1: self.dense_block1.for_inference(lazy),
            trans_block1: self.trans_block1.for_inference(),
            dense_block2: self.dense_block2.for_inference(lazy),
            trans_block2: self.trans_block2.for_inference(),
            dense_block3: self.dense_block3.for_inference(lazy),
            trans_block3: self.trans_block3.for_inference(),
            res31: self.res31.for_inference(lazy),
            res32: self.res32.for_inference(lazy),
            dense_block4: self.dense_block4.for_inference(lazy),
            trans_block4: self.trans_block4.for_inference(),
            res41: self.res41.for_inference(lazy),
            res42: self.res42.for_inference(lazy),
            dense_block5: self.dense_block5.for_inference(lazy),
            trans_block5: self.trans_block5.for_inference(),
            res51: self.res51.for_inference(lazy),
            res52: self.res52.for_inference(lazy),
            dense_block6: self.dense_block6.for_inference(lazy),
            trans_block6: self.trans_block6.for_inference(),
            res61: self.res61.for_inference(lazy),
            res62: self.res62.for_inference(lazy),
            dense_block7: self.dense_block7.for_inference(lazy),
            trans_block7: self.trans_block7.for_inference(),
            res71: self.res71.for_inference(lazy),
            res72: self.res72.for_inference(lazy),
            dense_block8: self.dense_block8.for_inference(lazy),
            trans_block8: self.trans_block8.for_inference(),
            ..self
        }
    }

    /// Loads a generator state_dict saved as safetensors under its PyTorch names.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Generator> {
        let file = WeightsFile::open(path)?;
        Self::load_file(&file, device)
    }

    /// Fills a new generator from an opened file.
    pub fn load_file(file: &WeightsFile, device: &Device) -> Result<Generator> {
        file.require(Family::Generator)?;
        file.load_into(GeneratorConfig::new().init(device), &GeneratorNames, device)
    }

    /// Trainable parameters (29,025,263; BatchNorm running statistics excluded).
    pub fn trainable_param_count(&self) -> usize {
        crate::weights::trainable_param_count(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// The stem's output pooled a band of rows at a time (one pooled row a band, a few, the
    /// whole map in one) against the convolution and the pool in turn: the same values, bit
    /// for bit, on a batch of two images of an odd size. Where the core's tiles do not run
    /// (no AVX-512) it declines, and the trunk takes the two operations.
    #[test]
    fn the_stem_pooled_in_bands_is_the_convolution_then_the_pool() {
        let device = Device::flex();
        device.seed(17);
        let (conv0, pool0) = stem(&device);
        let conv0 = conv0.pack(Prologue::None, None, Winograd::Off);
        let x = Tensor::<4>::random([2, 3, 45, 67], Distribution::Normal(0.0, 1.0), &device);
        let want = max_pool(&pool0, conv0.forward(x.clone()));
        let row = 64 * 34 * size_of::<f32>();
        for band_bytes in [1, 2 * row, 5 * row, usize::MAX / 2] {
            let core = conv0.packed().unwrap();
            let got = crate::nn::conv_pool::conv_then_max_pool_in(core, &pool0, &x, band_bytes);
            let Some(got) = got else {
                assert!(
                    !std::arch::is_x86_feature_detected!("avx512f"),
                    "declined on AVX-512"
                );
                return;
            };
            assert_eq!(got.dims(), want.dims());
            let (got, want) = (got.into_data(), want.clone().into_data());
            assert_eq!(
                got.as_slice::<f32>().unwrap(),
                want.as_slice::<f32>().unwrap(),
                "{band_bytes} bytes a band"
            );
        }
    }

    /// The refinement in bands of 12 rows (8 output rows and the two layers' halos, the last
    /// band short) and over the whole frame, against burn's operations: the same values to
    /// float rounding.
    #[test]
    fn the_refinement_in_bands_is_the_two_layers() {
        let device = Device::flex();
        device.seed(5);
        let (refin, refout) = (conv3x3_bias(19, 20, &device), conv3x3_bias(20, 3, &device));
        let features =
            Tensor::<4>::random([2, 16, 19, 11], Distribution::Normal(0.0, 1.0), &device);
        let x = Tensor::<4>::random([2, 3, 19, 11], Distribution::Default, &device);
        let slope = 0.2;
        let y = refin.forward(Tensor::cat(vec![features.clone(), x.clone()], 1));
        let want = tanh_inference(refout.forward(leaky_relu_act(y, slope)));
        let (refin, refout) = (
            refin.pack(Prologue::None, None, Winograd::Lazy),
            refout.pack(Prologue::None, None, Winograd::Lazy),
        );
        let (c1, c2) = (refin.packed().unwrap(), refout.packed().unwrap());
        let few_rows = 8 * 4 * 20 * 11;
        for band_bytes in [few_rows, usize::MAX / 2] {
            let got = bands::refinement_in_bands(c1, c2, slope as f32, (&features, &x), band_bytes)
                .unwrap();
            assert_eq!(got.dims(), [2, 3, 19, 11]);
            let diff: f32 = (got - want.clone()).abs().max().into_scalar();
            assert!(diff < 1e-5, "{band_bytes} bytes a band: off by {diff}");
        }
    }

    #[test]
    fn every_tail_on_its_trunk_is_the_whole_generator() {
        let device = crate::device::select_device("cpu").unwrap();
        device.seed(3);
        let g = GeneratorConfig::new().init(&device);
        let x = Tensor::<4>::random([1, 3, 64, 96], Distribution::Uniform(-1.0, 1.0), &device);
        let values = |t: Tensor<4>| t.try_into_vec_as::<f32>().unwrap();
        let whole = values(g.forward(x.clone()).unwrap());
        for tail in [Tail::Quarter, Tail::Half, Tail::Refinement] {
            let features = g.trunk(x.clone(), tail).unwrap();
            let split = values(g.forward_tail(tail, features, x.clone()).unwrap());
            assert_eq!(split, whole, "{tail:?}");
        }
        assert_eq!(Tail::Quarter.layers().len(), 10);
        assert_eq!(Tail::Half.layers()[0], "res71.");
        assert_eq!(Tail::Refinement.layers(), ["conv_refin.", "refout."]);
    }

    /// A forward pass runs on the CPU pool's first thread where the process has one malloc
    /// arena, on the caller's otherwise.
    #[test]
    fn a_forward_pass_goes_through_the_pool_with_one_malloc_arena() {
        let device = crate::device::select_device("cpu").unwrap();
        let g = GeneratorConfig::new().init(&device);
        let x = Tensor::<4>::random([1, 3, 32, 32], Distribution::Uniform(-1.0, 1.0), &device);
        use crate::cpu::{FORWARD_ON_POOL, ON_POOL_CALLS};
        for one_arena in [true, false] {
            FORWARD_ON_POOL.set(Some(one_arena));
            let before = ON_POOL_CALLS.get();
            g.forward(x.clone()).unwrap();
            FORWARD_ON_POOL.set(None);
            assert_eq!(ON_POOL_CALLS.get(), before + one_arena as usize);
        }
    }

    /// Each of `F16_LAYERS` names a layer, and together they hold most of the weights: what
    /// the f16 form is for.
    #[test]
    fn the_f16_layers_are_layers_and_hold_most_weights() {
        use burn::module::{ModuleVisitor, Param};
        #[derive(Default)]
        struct Count {
            path: Vec<String>,
            layers: std::collections::BTreeSet<&'static str>,
            in_f16: usize,
            all: usize,
        }
        impl ModuleVisitor for Count {
            crate::weights::track_path!();

            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let path = self.path.join(".");
                let n = param.lazy_shape().num_elements();
                self.all += n;
                if let Some(layer) = F16_LAYERS.iter().find(|l| path.starts_with(*l)) {
                    self.in_f16 += n;
                    self.layers.insert(layer);
                }
            }
        }
        let device = crate::device::select_device("cpu").unwrap();
        let mut count = Count::default();
        GeneratorConfig::new().init(&device).visit(&mut count);
        assert_eq!(count.layers.len(), F16_LAYERS.len(), "{:?}", count.layers);
        let share = count.in_f16 as f64 / count.all as f64;
        assert!(share > 0.8, "{share}");
        assert!(!in_f16_layers("conv0.weight") && !in_f16_layers("res51.conv1.weight"));
    }
}
