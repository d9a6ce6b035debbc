//! The models' convolution: burn's `Conv2d` with the maps the CPU core fuses around it, and the
//! one place that chooses between the core and burn's operations.

use std::sync::Arc;

use burn::module::{
    Content, Devices, Module, ModuleDisplay, ModuleDisplayDefault, ModuleMapper, ModuleVisitor,
};
use burn::nn::BatchNorm;
use burn::nn::conv::Conv2d;
use burn::nn::pool::AvgPool2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use crate::conv::{
    Activation, CoreConv, PACKED_FITS, PackedConv, Winograd, batch_norm_affine, conv2d_trained,
    share_folded_weight, share_weight,
};
use crate::cpu::on_core;
use crate::nn::batch_norm_act;
use crate::ops::{avg_pool, silu_inference};

/// What a [`FusedConv`] applies to its input first: a prologue (the core applies it while it
/// packs the input, at no extra pass).
#[derive(Clone, Copy, Debug)]
pub enum Prologue<'a> {
    /// The input as it is.
    None,
    /// `max(0, x)`.
    Relu,
    /// `max(0, norm(x))`: an inference-mode BatchNorm, then a ReLU (DenseNet's pre-activation).
    NormRelu(&'a BatchNorm),
}

impl Prologue<'_> {
    pub(super) fn apply(self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Prologue::None => x,
            Prologue::Relu => relu(x),
            Prologue::NormRelu(norm) => batch_norm_act(norm, x, 0.0),
        }
    }
}

/// `activation(norm(conv(prologue(x))))`, the unit every convolution of the models is: burn's
/// `Conv2d` (its record is the `Conv2d`'s, under the same names) and, once packed
/// ([`FusedConv::pack`]), a copy for the CPU core skipped from the record. [`FusedConv::forward`]
/// runs the copy on tensors of the CPU backend outside autodiff; in training on the CPU backend,
/// the core's autodiff operation ([`conv2d_trained`]) with burn's maps around it; burn's
/// operations elsewhere (GPU).
///
/// The norms stay fields of the block that owns them, where their records keep PyTorch's names:
/// a block passes them to `pack` and to `forward_with` alike.
#[derive(Debug, Clone)]
pub struct FusedConv {
    /// The convolution.
    pub conv: Conv2d,
    /// The activation after the convolution (and its output norm).
    pub activation: Activation,
    packed: Option<Arc<CoreConv>>,
}

impl FusedConv {
    /// `conv` followed by `activation`, not packed.
    pub fn new(conv: Conv2d, activation: Activation) -> Self {
        FusedConv {
            conv,
            activation,
            packed: None,
        }
    }

    /// Packs the unit for the CPU core with `prologue` applied as the input is packed and
    /// `norm` folded into the weights, its 3x3 stride-1 form in `winograd`. The burn weight is
    /// then rebuilt from the copy when read, so the weights are held once (bit for bit from the
    /// direct form, to float rounding where a norm is folded in or only the Winograd form is
    /// kept: [`share_folded_weight`], [`PackedConv::weights`]). Left unpacked off burn-flex and
    /// where the core does not apply (groups, dilation, unequal strides or paddings).
    pub fn pack(
        mut self,
        prologue: Prologue,
        norm: Option<&BatchNorm>,
        winograd: Winograd,
    ) -> Self {
        // A norm that cannot be folded (off the CPU backend) leaves the unit unpacked.
        let folded = match norm.map(batch_norm_affine) {
            Some(None) => {
                self.packed = None;
                return self;
            }
            Some(Some(folded)) => Some(folded),
            None => None,
        };
        let folded_ref = folded.as_ref().map(|(s, t)| (s.as_slice(), t.as_slice()));
        self.packed =
            Self::packed_copy(&self.conv, prologue, folded_ref, self.activation, winograd)
                .map(Arc::new);
        match &folded {
            None => share_weight(&mut self.conv, self.packed.as_ref()),
            Some((scale, _)) => share_folded_weight(&mut self.conv, self.packed.as_ref(), scale),
        }
        self
    }

    fn packed_copy(
        conv: &Conv2d,
        prologue: Prologue,
        folded: Option<(&[f32], &[f32])>,
        activation: Activation,
        winograd: Winograd,
    ) -> Option<CoreConv> {
        let core = CoreConv::new(
            PackedConv::from_conv2d_folded(conv, folded, activation)?.with_winograd(winograd),
        );
        match prologue {
            Prologue::None => Some(core),
            Prologue::Relu => core.with_relu_prologue(),
            Prologue::NormRelu(norm) => {
                let (s, t) = batch_norm_affine(norm)?;
                core.with_prologue(s, t)
            }
        }
    }

    /// The packed copy, for the inference forms that keep a block's activations in one buffer
    /// ([`super::in_place`]).
    pub fn packed(&self) -> Option<&CoreConv> {
        self.packed.as_deref()
    }

    /// Gives up the packed copy (for one that holds it with others: [`stack`]).
    pub(crate) fn unpack(&mut self) {
        self.packed = None;
    }

    /// `activation(conv(x))`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_with(Prologue::None, None, x)
    }

    /// `activation(norm(conv(prologue(x))))`: on the core, the packed copy, which holds the
    /// prologue and norm it was packed with.
    pub fn forward_with(
        &self,
        prologue: Prologue,
        norm: Option<&BatchNorm>,
        x: Tensor<4>,
    ) -> Tensor<4> {
        if let Some(core) = self.core_for(&x) {
            // The shapes were checked when the model was built and its input at its entry.
            return core.forward(x).expect(PACKED_FITS);
        }
        let y = conv2d_trained(&self.conv, prologue.apply(x));
        match (norm, self.activation) {
            (Some(norm), Activation::Identity) => batch_norm_act(norm, y, 1.0),
            (Some(norm), Activation::Relu) => batch_norm_act(norm, y, 0.0),
            (Some(norm), Activation::Silu) => silu_inference(batch_norm_act(norm, y, 1.0)),
            (None, Activation::Identity) => y,
            (None, Activation::Relu) => relu(y),
            (None, Activation::Silu) => silu_inference(y),
        }
    }

    /// `pool(forward_with(prologue, None, x))`; on the core, with the pool moved in front of the
    /// convolution where that changes nothing but rounding (see
    /// [`CoreConv::forward_pooled_first`]).
    pub fn forward_pooled(&self, prologue: Prologue, pool: &AvgPool2d, x: Tensor<4>) -> Tensor<4> {
        if let Some(y) = self
            .core_for(&x)
            .and_then(|core| core.forward_pooled_first(pool, &x))
        {
            return y.expect(PACKED_FITS);
        }
        avg_pool(pool, self.forward_with(prologue, None, x))
    }

    fn core_for(&self, x: &Tensor<4>) -> Option<&CoreConv> {
        self.packed.as_deref().filter(|_| on_core(x))
    }
}

/// The packed copies of `parts` (convolutions of the same input, packed alike and without a
/// prologue) as one convolution, their output channels one after the other: the input is then
/// read and packed once, and the output is already their concatenation. Each part gives up its
/// own copy and its burn weight is rebuilt from its rows of the stack. `None`, with the parts
/// left as they were, where they do not stack.
pub fn stack(parts: &mut [&mut FusedConv]) -> Option<Arc<CoreConv>> {
    let convs: Vec<&PackedConv> = parts
        .iter()
        .map(|p| {
            p.packed()
                .filter(|c| !c.has_prologue())
                .map(CoreConv::packed)
        })
        .collect::<Option<_>>()?;
    let stacked = Arc::new(CoreConv::new(PackedConv::stacked(&convs)?));
    let mut first = 0;
    for part in parts {
        let rows = part.packed().map_or(0, CoreConv::c_out);
        crate::conv::share_weight_rows(&mut part.conv, Some(&stacked), first);
        part.unpack();
        first += rows;
    }
    Some(stacked)
}

// The record of a `FusedConv` is its `Conv2d`'s, under the same names: a model's parameters keep
// their PyTorch paths (`conv1.weight`, not `conv1.conv.weight`) and the packed copy stays out.
impl Module for FusedConv {
    fn collect_devices(&self, devices: Devices) -> Devices {
        self.conv.collect_devices(devices)
    }

    fn fork(self, device: &Device) -> Self {
        FusedConv {
            conv: self.conv.fork(device),
            ..self
        }
    }

    fn to_device(self, device: &Device) -> Self {
        FusedConv {
            conv: self.conv.to_device(device),
            ..self
        }
    }

    fn train(self) -> Self {
        FusedConv {
            conv: self.conv.train(),
            ..self
        }
    }

    fn valid(&self) -> Self {
        FusedConv {
            conv: self.conv.valid(),
            ..self.clone()
        }
    }

    fn materialize(self) -> Self {
        FusedConv {
            conv: self.conv.materialize(),
            ..self
        }
    }

    fn num_params(&self) -> usize {
        Module::num_params(&self.conv)
    }

    fn visit<V: ModuleVisitor>(&self, visitor: &mut V) {
        self.conv.visit(visitor);
    }

    fn map<M: ModuleMapper>(self, mapper: &mut M) -> Self {
        FusedConv {
            conv: self.conv.map(mapper),
            ..self
        }
    }
}

impl ModuleDisplayDefault for FusedConv {
    fn content(&self, content: Content) -> Option<Content> {
        self.conv.content(content)
    }

    fn num_params(&self) -> usize {
        Module::num_params(self)
    }
}

impl ModuleDisplay for FusedConv {}

impl std::fmt::Display for FusedConv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.format(Default::default()))
    }
}
