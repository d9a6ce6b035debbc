//! The burn side of the core: packed convolutions made from burn's `Conv2d` and `BatchNorm`,
//! run on burn-flex tensors, and burn weights rebuilt from packed ones (held once).

use burn::nn::PaddingConfig2d;
use burn::nn::pool::AvgPool2d;
use burn::tensor::{Device, Tensor, TensorData};

use super::pack::Prologue;
use super::*;
use crate::cpu::{host_values, on_core, with_host_values};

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
        let weight = conv.weight.val();
        let (stride, pad) = core_geometry(conv)?;
        if !on_core(&weight) {
            return None;
        }
        let shape = weight.dims();
        let weight = host_values(weight)?;
        let bias = match &conv.bias {
            Some(b) => Some(host_values(b.val())?),
            None => None,
        };
        Self::new_folded(
            &weight,
            shape,
            bias.as_deref(),
            folded,
            stride,
            pad,
            activation,
        )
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

/// The one `(stride, padding)` of a burn `Conv2d` the core takes: equal strides, equal paddings on
/// every side, no dilation, no groups; `None` for any other layer (it stays on burn's path).
pub(super) fn core_geometry(conv: &burn::nn::conv::Conv2d) -> Option<(usize, usize)> {
    let pad = match conv.padding {
        PaddingConfig2d::Valid => 0,
        PaddingConfig2d::Explicit(t, l, b, r) if t == l && l == b && b == r => t,
        _ => return None,
    };
    let [sy, sx] = conv.stride;
    (conv.groups == 1 && conv.dilation == [1, 1] && sy == sx).then_some((sy, pad))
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
    pub(super) conv: PackedConv,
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

    /// Whether it applies a prologue to its input.
    pub fn has_prologue(&self) -> bool {
        self.prologue.is_some()
    }

    /// The packed convolution itself (without the prologue).
    pub fn packed(&self) -> &PackedConv {
        &self.conv
    }

    /// Convolves `n` images `[c_in][h][w]` on the host: the output values and their size.
    pub fn forward_host(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
    ) -> Result<(Vec<f32>, usize, usize)> {
        self.conv.forward_with(x, n, h, w, self.prologue())
    }

    pub(super) fn prologue(&self) -> Option<Prologue<'_>> {
        self.prologue
            .as_ref()
            .map(|(scale, shift)| Prologue { scale, shift })
    }

    /// Convolves one image `[c_in][h][w]` into `out` (`[c_out][oh][ow]`), both on the host:
    /// for blocks that keep their activations in one buffer.
    pub fn forward_image(&self, x: &[f32], h: usize, w: usize, out: &mut [f32]) -> Result<()> {
        self.conv.forward_image_with(x, h, w, self.prologue(), out)
    }

    /// Adds the convolution of one image `[c_in][h][w]` to `out` (`[c_out][oh][ow]`), after
    /// the activation ([`PackedConv::forward_image_adding`]): a residual block's sum.
    pub fn forward_image_adding(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
    ) -> Result<()> {
        self.conv
            .convolve_image(x, h, w, self.prologue(), out, true)
    }

    /// Output rows `rows` of one `h x w` image from a buffer of its input rows into a buffer
    /// of its output rows, with the prologue ([`PackedConv::forward_rows`]).
    pub fn forward_rows(
        &self,
        x: (&[f32], usize),
        (h, w): (usize, usize),
        rows: std::ops::Range<usize>,
        out: (&mut [f32], usize),
        adding: bool,
    ) -> Result<()> {
        self.conv
            .forward_rows_with(x, (h, w), rows, out, self.prologue(), adding)
    }

    /// A pointwise layer on planes lying inside larger ones, with the prologue
    /// ([`PackedConv::forward_pointwise_planes`]).
    ///
    /// # Safety
    /// As for [`PackedConv::forward_pointwise_planes`].
    pub(crate) unsafe fn forward_pointwise_planes(
        &self,
        x: (&[f32], usize),
        pixels: usize,
        out: (*mut f32, usize),
    ) -> Result<bool> {
        // SAFETY: the caller's contract, forwarded.
        unsafe {
            self.conv
                .forward_pointwise_planes(x, pixels, self.prologue(), out)
        }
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

/// What a core error inside a block's inference form means: its shapes were checked when the
/// block was built, so it is a bug in the block (as it would be in burn's own convolution),
/// never a reason to take burn's path instead.
pub(crate) const PACKED_FITS: &str = "a packed convolution fits the block it was packed from";

/// What holds a packed convolution a burn weight can be rebuilt from ([`share_weight`]).
pub trait PackedSource: Send + Sync + 'static {
    /// The packed convolution.
    fn packed(&self) -> &PackedConv;
}

impl PackedSource for PackedConv {
    fn packed(&self) -> &PackedConv {
        self
    }
}

impl PackedSource for CoreConv {
    fn packed(&self) -> &PackedConv {
        &self.conv
    }
}

/// Makes `conv`'s weight a lazy parameter rebuilt from the packed copy `owner.packed()`
/// when it is read (by a forward off the CPU core, or a record): an inference form then holds
/// its weights once, not twice. From the direct form the rebuilt weight is the original bit
/// for bit; from the Winograd-only form, to float rounding ([`PackedConv::weights`]). Left as
/// it is without a packed copy, or where the copy does not hold the same shape. Only for
/// convolutions whose weight is what was packed (see [`share_folded_weight`] for the others).
pub fn share_weight<S: PackedSource>(
    conv: &mut burn::nn::conv::Conv2d,
    owner: Option<&std::sync::Arc<S>>,
) {
    share_weight_rows(conv, owner, 0);
}

/// [`share_weight`] for a convolution packed with an output BatchNorm folded in, whose
/// per-output-channel `scale` multiplied the packed weights: the rebuilt weight divides it
/// out again, to float rounding. Left as it is where a scale is zero or not finite.
pub fn share_folded_weight<S: PackedSource>(
    conv: &mut burn::nn::conv::Conv2d,
    owner: Option<&std::sync::Arc<S>>,
    scale: &[f32],
) {
    if scale.iter().all(|s| s.is_finite() && *s != 0.0) {
        share_rows(conv, owner, 0, Some(scale.to_vec()));
    }
}

/// [`share_weight`] from the output channels `first..` of the packed copy: for a convolution
/// packed together with others ([`PackedConv::stacked`]).
pub fn share_weight_rows<S: PackedSource>(
    conv: &mut burn::nn::conv::Conv2d,
    owner: Option<&std::sync::Arc<S>>,
    first: usize,
) {
    share_rows(conv, owner, first, None);
}

fn share_rows<S: PackedSource>(
    conv: &mut burn::nn::conv::Conv2d,
    owner: Option<&std::sync::Arc<S>>,
    first: usize,
    folded_scale: Option<Vec<f32>>,
) {
    let Some(owner) = owner else {
        return;
    };
    let packed = owner.packed();
    let dims = conv.weight.lazy_shape().dims::<4>();
    let fits = dims[1..] == [packed.c_in, packed.kernel[0], packed.kernel[1]]
        && first + dims[0] <= packed.c_out
        && folded_scale.as_ref().is_none_or(|s| s.len() == dims[0]);
    if !fits {
        return;
    }
    let owner = std::sync::Arc::clone(owner);
    let rebuild = move |device: &Device, require_grad: bool| {
        let mut weight = owner.packed().weights();
        let k = dims[1] * dims[2] * dims[3];
        weight.truncate((first + dims[0]) * k);
        weight.drain(..first * k);
        if let Some(scale) = &folded_scale {
            for (row, &s) in weight.chunks_exact_mut(k).zip(scale) {
                row.iter_mut()
                    .for_each(|v| *v = (*v as f64 / s as f64) as f32);
            }
        }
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
