//! The core's convolution as an operation of burn's autodiff, through burn's backend
//! extension: on burn-flex in training, the forward pass runs on the packed kernels (the
//! weights packed at each call, since each step changes them) and the backward pass on
//! [`backward`](super::backward). Every other backend, and any convolution the core does not
//! take (groups, dilation, unequal strides or paddings), keeps burn's `conv2d`. Inside
//! [`with_products_in`]`(Precision::Bf16, ..)` both passes multiply bf16-rounded operands
//! ([`bf16`](super::bf16)).

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, Flex, backend_extension};
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use burn::tensor::ops::ConvOptions;
use burn_flex::FlexTensor;

use super::backward::{bias_grad, input_grad, on_gemm, patch_forward, weight_grad};
use super::*;
use crate::cpu::host::{self, contiguous, flex, values};
use crate::cpu::trains_on_core;
use crate::precision::Precision;

/// Runs `f` with the core's convolutions on this thread (and on the pool's thread a training
/// step runs on, [`crate::cpu::on_pool`]) multiplying in `precision`: [`Precision::Bf16`]
/// rounds each convolution's operands (input, weights, output gradient) to bf16 and sums the
/// products in f32, as PyTorch's CPU autocast does; the tensors, the master weights, the bias
/// and every other operation stay f32. In training every convolution on the core does so; in
/// inference the packed direct convolutions where the CPU has AVX512_BF16
/// ([`PackedConv::with_operands`]). F32 and F16 leave them f32 (the trainer refuses f16 first,
/// [`Precision::check_training`]); a model made in f32 and called inside it multiplies in bf16
/// too ([`Precision::run`] leaves the caller's choice alone for f32).
pub fn with_products_in<R>(precision: Precision, f: impl FnOnce() -> R) -> R {
    crate::cpu::with_bf16_products(precision == Precision::Bf16, f)
}

/// What this thread's training convolutions multiply ([`with_products_in`]).
fn operands() -> Operands {
    if crate::cpu::bf16_products() {
        Operands::Bf16
    } else {
        Operands::F32
    }
}

/// An operand's values as the products take them: rounded to bf16 for [`Operands::Bf16`],
/// borrowed as they are otherwise.
fn operand(values: &[f32], operands: Operands) -> std::borrow::Cow<'_, [f32]> {
    match operands {
        Operands::Bf16 => std::borrow::Cow::Owned(super::bf16::rounded(values)),
        Operands::F32 => std::borrow::Cow::Borrowed(values),
    }
}

/// The convolution with the core's forward and backward passes, a backend extension of burn
/// (routed by burn's `Dispatch` to burn-flex and to autodiff over it).
#[backend_extension(Flex, Autodiff)]
pub trait CoreConvOps: Backend {
    /// `conv2d(x, weight) + bias`.
    fn core_conv2d_bias(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self>;
    /// `conv2d(x, weight)`.
    fn core_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self>;
}

/// The stride and padding of options the core takes: one stride and one padding for both axes,
/// no dilation, no groups.
fn core_options(options: &ConvOptions<2>) -> Option<(usize, usize)> {
    let [(t, b), (l, r)] = options.padding;
    let [sy, sx] = options.stride;
    let plain = options.dilation == [1, 1] && options.groups == 1;
    (plain && sy == sx && t == b && b == l && l == r).then_some((sy, t))
}

fn dims(t: &FlexTensor) -> [usize; 4] {
    t.layout().shape().dims::<4>()
}

/// The geometry of `x` under `weight` with the core's `(stride, pad)`.
fn geometry(x: &FlexTensor, weight: &FlexTensor, (stride, pad): (usize, usize)) -> Geometry {
    let [_, c_in, h, w] = dims(x);
    let [_, _, kh, kw] = dims(weight);
    Geometry {
        c_in,
        h,
        w,
        kh,
        kw,
        stride,
        pad,
    }
}

/// The core's forward pass on host tensors; `None` where the core does not take the shapes.
fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: Option<&FlexTensor>,
    core: (usize, usize),
) -> Option<FlexTensor> {
    let (x, weight) = (contiguous(x), contiguous(weight));
    let bias = bias.map(contiguous);
    let [n, c_in, h, w] = dims(&x);
    let shape = dims(&weight);
    if shape[1] != c_in {
        return None;
    }
    let g = geometry(&x, &weight, core);
    if !g.fits() {
        return None;
    }
    let operands = operands();
    let (x_values, w_values) = (
        operand(values(&x), operands),
        operand(values(&weight), operands),
    );
    if on_gemm(&g, shape[0]) {
        let bias = bias.as_ref().map(values);
        let y = patch_forward(&x_values, &w_values, bias, &g, n, shape[0], operands).ok()?;
        return Some(flex(y, [n, shape[0], g.oh(), g.ow()]));
    }
    let conv = PackedConv::new(
        &w_values,
        shape,
        bias.as_ref().map(values),
        core.0,
        core.1,
        Activation::Identity,
        Isa::detect(),
    )
    .ok()?
    // Winograd's form wherever it applies (3x3, stride 1, padding 1, from 16 tiles of 4x4 up),
    // whatever the width: measured faster on AVX-512 for every layer of the step (BENCHMARKS.md),
    // the weights transformed at each call as they change at each step.
    .with_winograd(Winograd::Lazy)
    .with_operands(operands);
    let (y, oh, ow) = conv.forward(&x_values, n, h, w).ok()?;
    Some(flex(y, [n, shape[0], oh, ow]))
}

impl CoreConvOps for Flex {
    fn core_conv2d_bias(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self> {
        core_options(&options)
            .and_then(|core| forward(&x, &weight, Some(&bias), core))
            .unwrap_or_else(|| Self::conv2d(x, weight, Some(bias), options))
    }

    fn core_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self> {
        core_options(&options)
            .and_then(|core| forward(&x, &weight, None, core))
            .unwrap_or_else(|| Self::conv2d(x, weight, None, options))
    }
}

/// What the backward pass keeps of the forward one: its input, its weights and the core's
/// `(stride, pad)` (the bias gradient needs only the output gradient).
type Saved = (FlexTensor, FlexTensor, (usize, usize));

/// The gradients `[x, weight, bias]` that `want` asks for (a convolution without a bias never
/// asks for the third).
fn gradients((x, weight, core): Saved, gy: FlexTensor, want: [bool; 3]) -> [Option<FlexTensor>; 3] {
    let [want_x, want_weight, want_bias] = want;
    let (x, weight, gy) = (contiguous(&x), contiguous(&weight), contiguous(&gy));
    let g = geometry(&x, &weight, core);
    let [n, c_out, _, _] = dims(&gy);
    let (x_dims, w_dims) = (dims(&x), dims(&weight));
    let operands = operands();
    let gy_products = (want_x || want_weight).then(|| operand(values(&gy), operands));
    let gy_products = gy_products.as_deref().unwrap_or(&[]);
    // The shapes are the forward pass's own, checked when it ran.
    let dx = want_x.then(|| {
        let w = operand(values(&weight), operands);
        let dx = input_grad(&w, gy_products, &g, n, c_out, Isa::detect(), operands);
        flex(dx.expect("the forward pass's shapes"), x_dims)
    });
    let dw = want_weight.then(|| {
        let x = operand(values(&x), operands);
        let dw = weight_grad(&x, gy_products, &g, n, c_out, Isa::detect(), operands);
        flex(dw.expect("the forward pass's shapes"), w_dims)
    });
    // The bias gradient sums the output gradient as it is, in f32.
    let db = want_bias.then(|| flex(bias_grad(values(&gy), n, c_out), [c_out]));
    [dx, dw, db]
}

/// A convolution's backward step, whose parents are `[x, weight]` or `[x, weight, bias]`:
/// each parent that needs a gradient gets it.
fn backward<const N: usize>(ops: Ops<Saved, N>, grads: &mut Gradients) {
    let gy = grads.consume::<Flex>(&ops.node);
    let parents: [_; 3] = std::array::from_fn(|i| ops.parents.get(i).cloned().flatten());
    let want = parents.each_ref().map(Option::is_some);
    for (node, grad) in parents.into_iter().zip(gradients(ops.state, gy, want)) {
        if let (Some(node), Some(grad)) = (node, grad) {
            grads.register::<Flex>(node.id, grad);
        }
    }
}

/// The backward step of the convolution with a bias.
#[derive(Debug)]
struct WithBias;

impl Backward<Flex, 3> for WithBias {
    type State = Saved;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        backward(ops, grads)
    }
}

/// The backward step of the convolution without a bias.
#[derive(Debug)]
struct NoBias;

impl Backward<Flex, 2> for NoBias {
    type State = Saved;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        backward(ops, grads)
    }
}

/// The forward output `y` of the core, recorded with `step` where a parent (`[x, weight]` and
/// any bias) needs a gradient.
fn record<S, C, const N: usize>(
    step: S,
    parents: [&FloatTensor<Autodiff<Flex, C>>; N],
    core: (usize, usize),
    y: FlexTensor,
) -> FloatTensor<Autodiff<Flex, C>>
where
    S: Backward<Flex, N, State = Saved>,
    C: CheckpointStrategy,
{
    let saved = || {
        (
            parents[0].primitive().clone(),
            parents[1].primitive().clone(),
            core,
        )
    };
    let (y, _tracked) = host::record::<_, C, N>(step, parents, saved, y);
    #[cfg(test)]
    if _tracked {
        tests::TRACKED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
    y
}

impl<C: CheckpointStrategy> CoreConvOps for Autodiff<Flex, C> {
    fn core_conv2d_bias(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self> {
        let on_core = core_options(&options).and_then(|core| {
            let y = forward(
                x.primitive(),
                weight.primitive(),
                Some(bias.primitive()),
                core,
            )?;
            Some((core, y))
        });
        match on_core {
            Some((core, y)) => record::<_, C, 3>(WithBias, [&x, &weight, &bias], core, y),
            None => Self::conv2d(x, weight, Some(bias), options),
        }
    }

    fn core_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<2>,
    ) -> FloatTensor<Self> {
        let on_core = core_options(&options).and_then(|core| {
            Some((
                core,
                forward(x.primitive(), weight.primitive(), None, core)?,
            ))
        });
        match on_core {
            Some((core, y)) => record::<_, C, 2>(NoBias, [&x, &weight], core, y),
            None => Self::conv2d(x, weight, None, options),
        }
    }
}

/// `conv(x)` with burn's `Conv2d`'s weights: on the core, forward and backward, where `x` is
/// an f32 tensor of burn-flex in autodiff and the core takes the layer; burn's
/// `Conv2d::forward` otherwise (outside autodiff a packed [`FusedConv`](crate::nn::FusedConv)
/// is the core's form), and inside [`with_burn_operations`](crate::cpu::with_burn_operations).
pub fn conv2d_trained(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let (Some((stride, pad)), true) = (adapter::core_geometry(conv), trains_on_core(&x)) else {
        return conv.forward(x);
    };
    let bias = conv.bias.as_ref().map(|b| b.val());
    conv2d_weights_trained(x, conv.weight.val(), bias, stride, pad)
}

/// `conv2d(x, weight) + bias` with one `stride` and one `pad` on both axes, as the core's
/// autodiff operation where [`trains_on_core`] holds for `x` (burn's `conv2d` where the core does
/// not take the shapes): for layers whose weights are not a `Conv2d`'s, such as a 1x1
/// transposed convolution's, swapped.
pub(crate) fn conv2d_weights_trained(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: usize,
    pad: usize,
) -> Tensor<4> {
    let options = ConvOptions::new([stride, stride], [pad, pad], [1, 1], 1);
    let (x, weight) = (x.into_dispatch(), weight.into_dispatch());
    let y = match bias {
        Some(bias) => {
            <Dispatch as CoreConvOps>::core_conv2d_bias(x, weight, bias.into_dispatch(), options)
        }
        None => <Dispatch as CoreConvOps>::core_conv2d(x, weight, options),
    };
    Tensor::from_dispatch(y)
}

#[cfg(test)]
pub(crate) mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    use super::*;

    /// Convolutions recorded on the core's autodiff operation (the tests' proof that it ran).
    pub static TRACKED: AtomicUsize = AtomicUsize::new(0);

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().unwrap()
    }

    /// The largest difference relative to the reference's largest magnitude.
    fn relative(got: Tensor<4>, want: Tensor<4>) -> f32 {
        let (got, want) = (host(got), host(want));
        let scale = want.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        got.iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs() / scale)
            .fold(0.0, f32::max)
    }

    #[test]
    fn the_core_operation_gives_burns_outputs_and_gradients() {
        let device = Device::flex().autodiff();
        // (c_in, c_out, kernel, stride, pad, bias, h, w): the generator's and discriminator's
        // kinds; the 3x3 and 4x4 stride-1 ones on 21x18 take the packed kernels, the 1x1, the
        // strided ones and the wide one on a map under 256 pixels the GEMMs.
        let cases = [
            (4, 6, 3, 1, 1, true, 21, 18),
            (5, 3, 1, 1, 0, false, 21, 18),
            (3, 4, 7, 2, 3, false, 21, 18),
            (3, 5, 4, 2, 1, false, 21, 18),
            (6, 7, 3, 2, 1, false, 21, 18),
            (6, 6, 4, 1, 1, true, 21, 18),
            // Winograd's forward form (64 output channels).
            (8, 64, 3, 1, 1, true, 21, 18),
            (16, 64, 3, 1, 1, true, 9, 10),
            // A narrow layer on a small map: the packed kernels.
            (16, 32, 3, 1, 1, true, 9, 10),
        ];
        for (c_in, c_out, k, stride, pad, bias, h, w) in cases {
            let conv = Conv2dConfig::new([c_in, c_out], [k, k])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
                .with_bias(bias)
                .init(&device);
            let normal = Distribution::Normal(0.0, 1.0);
            let x = Tensor::<4>::random([2, c_in, h, w], normal, &device).require_grad();
            let before = TRACKED.load(Ordering::Relaxed);
            let core = conv2d_trained(&conv, x.clone());
            assert!(
                TRACKED.load(Ordering::Relaxed) > before,
                "the core's operation ran"
            );
            let burn = conv.forward(x.clone());
            // A weighted sum, so that each output's gradient differs.
            let r = Tensor::<4>::random(burn.dims(), normal, &device);
            let case = (c_in, c_out, k, stride, pad, bias);
            assert!(
                relative(core.clone(), burn.clone()) < 1e-5,
                "{case:?}: output"
            );
            let core = (core * r.clone()).sum().backward();
            let burn = (burn * r).sum().backward();
            let grad = |grads| x.grad(grads).unwrap();
            assert!(
                relative(grad(&core), grad(&burn)) < 1e-5,
                "{case:?}: input gradient"
            );
            let weight = conv.weight.val();
            let (wc, wb) = (weight.grad(&core).unwrap(), weight.grad(&burn).unwrap());
            assert!(relative(wc, wb) < 1e-5, "{case:?}: weight gradient");
            if let Some(b) = &conv.bias {
                let (bc, bb) = (b.val().grad(&core).unwrap(), b.val().grad(&burn).unwrap());
                let (bc, bb) = (bc.reshape([1, c_out, 1, 1]), bb.reshape([1, c_out, 1, 1]));
                assert!(relative(bc, bb) < 1e-5, "{case:?}: bias gradient");
            }
        }
    }

    #[test]
    fn other_layers_and_devices_keep_burns_convolution() {
        // Dilation is not the core's: burn's operation, with burn's gradients.
        let device = Device::flex().autodiff();
        let conv = Conv2dConfig::new([2, 3], [3, 3])
            .with_dilation([2, 2])
            .init(&device);
        let x = Tensor::<4>::random([1, 2, 9, 9], Distribution::Default, &device);
        let y = conv2d_trained(&conv, x.clone());
        assert_eq!(host(y), host(conv.forward(x)));
    }
}
