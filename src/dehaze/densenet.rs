//! The DenseNet-121 parts the generator's encoder uses, with torchvision's names
//! (`denselayerN.{norm1,conv1,norm2,conv2}`, transitions `{norm,conv}`), BatchNorm eps 1e-5.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{AvgPool2d, AvgPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use crate::conv::{
    Activation, CoreConv, Cores, PackedConv, Winograd, batch_norm_affine, chain, pack_all,
    share_weight,
};
use crate::cpu::on_core;
use crate::ops::avg_pool;

/// DenseNet-121's growth rate: channels each dense layer adds.
pub const GROWTH: usize = 32;
/// Bottleneck width multiplier of a dense layer (`bn_size`).
pub const BN_SIZE: usize = 4;

/// One dense layer: BN-ReLU-Conv1x1 (to 128) then BN-ReLU-Conv3x3 (to 32).
#[derive(Module, Debug)]
pub struct DenseLayer {
    /// BatchNorm on the concatenated input.
    pub norm1: BatchNorm,
    /// 1x1 bottleneck conv.
    pub conv1: Conv2d,
    /// BatchNorm on the bottleneck.
    pub norm2: BatchNorm,
    /// 3x3 conv producing the new features.
    pub conv2: Conv2d,
    /// Inference form for the CPU core ([`DenseLayer::for_inference`]): norm1 + ReLU in
    /// front of conv1, norm2 + ReLU folded into it, then conv2.
    #[module(skip)]
    pub core: Cores<2>,
}

impl DenseLayer {
    fn new(c_in: usize, device: &Device) -> Self {
        let mid = BN_SIZE * GROWTH;
        DenseLayer {
            norm1: BatchNormConfig::new(c_in).init(device),
            conv1: Conv2dConfig::new([c_in, mid], [1, 1])
                .with_bias(false)
                .init(device),
            norm2: BatchNormConfig::new(mid).init(device),
            conv2: Conv2dConfig::new([mid, GROWTH], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(device),
            core: None,
        }
    }

    /// Packs the layer for the CPU core with both norms folded (inference only: the norms'
    /// running statistics are baked in), the 3x3 convolution in the `winograd` forms. A no-op
    /// off burn-flex.
    pub fn for_inference(mut self, winograd: Winograd) -> Self {
        self.core = (|| {
            let (s1, t1) = batch_norm_affine(&self.norm1)?;
            let (s2, t2) = batch_norm_affine(&self.norm2)?;
            let conv1 =
                PackedConv::from_conv2d_folded(&self.conv1, Some((&s2, &t2)), Activation::Relu)?;
            let conv2 = PackedConv::from_conv2d(&self.conv2, Activation::Identity)?;
            pack_all([
                CoreConv::new(conv1).with_prologue(s1, t1),
                Some(CoreConv::new(conv2.with_winograd(winograd))),
            ])
        })();
        // conv1 is packed with norm2 folded in: only conv2's weight is the packed one.
        share_weight(&mut self.conv2, self.core.as_ref(), 1);
        self
    }

    /// The layer's new features (not concatenated).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if let Some(core) = self.core.as_deref().filter(|_| on_core(&x)) {
            return chain(core, x);
        }
        let y = self.conv1.forward(relu(self.norm1.forward(x)));
        self.conv2.forward(relu(self.norm2.forward(y)))
    }
}

/// Config of a [`DenseBlock`].
#[derive(Config, Debug)]
pub struct DenseBlockConfig {
    /// Input channels.
    pub c_in: usize,
    /// Number of dense layers (6, 12, 24 in DenseNet-121's first three blocks).
    pub layers: usize,
}

impl DenseBlockConfig {
    /// Builds the block with freshly initialised weights.
    pub fn init(&self, device: &Device) -> DenseBlock {
        DenseBlock {
            layers: (0..self.layers)
                .map(|i| DenseLayer::new(self.c_in + i * GROWTH, device))
                .collect(),
        }
    }

    /// Channels the block outputs.
    pub fn c_out(&self) -> usize {
        self.c_in + self.layers * GROWTH
    }
}

/// A dense block: each layer sees every earlier output (`layers.{i}` is torchvision's
/// `denselayer{i+1}`).
#[derive(Module, Debug)]
pub struct DenseBlock {
    /// The dense layers.
    pub layers: Vec<DenseLayer>,
}

impl DenseBlock {
    /// Every layer in its inference form (see [`DenseLayer::for_inference`]).
    pub fn for_inference(self, winograd: Winograd) -> Self {
        DenseBlock {
            layers: self
                .layers
                .into_iter()
                .map(|l| l.for_inference(winograd))
                .collect(),
        }
    }

    /// Input and every layer's features, concatenated.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if on_core(&x)
            && let Some(y) = self.forward_in_place(&x)
        {
            return y;
        }
        self.layers.iter().fold(x, |features, layer| {
            let new = layer.forward(features.clone());
            Tensor::cat(vec![features, new], 1)
        })
    }
}

impl DenseBlock {
    /// The block on the CPU core with its activations in one buffer: the output's channels
    /// are allocated once and each layer writes its 32 new channels in place after the ones it
    /// read (NCHW keeps an image's leading channels contiguous), so the growing concatenation
    /// is never copied. `None` when a layer is not packed or the input is not contiguous; a core
    /// error panics (a bug in the block, as in burn's own convolution).
    fn forward_in_place(&self, x: &Tensor<4>) -> Option<Tensor<4>> {
        let cores: Vec<&[CoreConv; 2]> = self
            .layers
            .iter()
            .map(|l| l.core.as_deref())
            .collect::<Option<_>>()?;
        let [n, c, h, w] = x.dims();
        let hw = h * w;
        let total = c + GROWTH * cores.len();
        let mid_channels = cores.first().map_or(0, |[c1, _]| c1.c_out());
        let mut out = vec![0f32; n * total * hw];
        crate::cpu::with_host_values(x, |v| {
            for (dst, src) in out.chunks_exact_mut(total * hw).zip(v.chunks_exact(c * hw)) {
                dst[..c * hw].copy_from_slice(src);
            }
        })?;
        let mut mid = vec![0f32; mid_channels * hw];
        let fits = crate::conv::PACKED_FITS;
        for image in out.chunks_exact_mut(total * hw) {
            for (i, [c1, c2]) in cores.iter().enumerate() {
                let seen = c + i * GROWTH;
                let (features, rest) = image.split_at_mut(seen * hw);
                c1.forward_image(features, h, w, &mut mid).expect(fits);
                c2.forward_image(&mid, h, w, &mut rest[..GROWTH * hw])
                    .expect(fits);
            }
        }
        let device = x.device();
        Some(Tensor::from_data(
            burn::tensor::TensorData::new(out, [n, total, h, w]),
            &device,
        ))
    }
}

/// A DenseNet transition: BN-ReLU-Conv1x1 then 2x2 average pooling.
#[derive(Module, Debug)]
pub struct DenseTransition {
    /// The BatchNorm before the ReLU and the 1x1 convolution (`norm`).
    pub norm: BatchNorm,
    /// 1x1 conv halving the channels.
    pub conv: Conv2d,
    /// 2x2, stride-2 average pool.
    pub pool: AvgPool2d,
    /// Inference form for the CPU core: the norm + ReLU in front of the conv.
    #[module(skip)]
    pub core: Cores<1>,
}

impl DenseTransition {
    /// A transition from `c_in` to `c_out` channels.
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        DenseTransition {
            norm: BatchNormConfig::new(c_in).init(device),
            conv: Conv2dConfig::new([c_in, c_out], [1, 1])
                .with_bias(false)
                .init(device),
            pool: AvgPool2dConfig::new([2, 2]).init(),
            core: None,
        }
    }

    /// Packs the transition for the CPU core with the norm folded (inference only).
    pub fn for_inference(mut self) -> Self {
        self.core = (|| {
            let (s, t) = batch_norm_affine(&self.norm)?;
            let conv = PackedConv::from_conv2d(&self.conv, Activation::Identity)?;
            pack_all([CoreConv::new(conv).with_prologue(s, t)])
        })();
        share_weight(&mut self.conv, self.core.as_ref(), 0);
        self
    }

    /// `pool(conv(relu(norm(x))))`; on the CPU core `conv(pool(relu(norm(x))))`, the same to
    /// rounding at a quarter of the convolution's arithmetic.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if let Some([core]) = self.core.as_deref().filter(|_| on_core(&x)) {
            return match core.forward_pooled_first(&self.pool, &x) {
                Some(y) => {
                    y.expect("the packed convolution fits the transition it was packed from")
                }
                None => avg_pool(&self.pool, chain(std::slice::from_ref(core), x)),
            };
        }
        self.pool
            .forward(self.conv.forward(relu(self.norm.forward(x))))
    }
}
