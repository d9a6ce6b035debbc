//! The core against a direct convolution in f64, on every kernel this CPU runs, over the
//! shapes that stress the packing: strides, padding, kernels wider than the image, channel
//! counts that leave partial tiles, reductions longer than one block.

use super::*;
use crate::rng::Rng;
use burn::tensor::{Device, Tensor, TensorData};

mod bf16;
mod blocked;
mod broadcast;
mod packing;
mod pair;
mod rows;
mod winograd;

/// `act(bias + conv(pre(x)))` computed the obvious way.
#[allow(clippy::too_many_arguments)]
fn direct(
    x: &[f32],
    [c_in, h, w]: [usize; 3],
    weight: &[f32],
    [c_out, kh, kw]: [usize; 3],
    bias: &[f32],
    stride: usize,
    pad: usize,
    act: Activation,
    pre: Option<(&[f32], &[f32])>,
) -> Vec<f32> {
    let oh = (h + 2 * pad - kh) / stride + 1;
    let ow = (w + 2 * pad - kw) / stride + 1;
    let mut out = vec![0f32; c_out * oh * ow];
    for co in 0..c_out {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = bias[co] as f64;
                for ci in 0..c_in {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let iy = (oy * stride + ky) as isize - pad as isize;
                            let ix = (ox * stride + kx) as isize - pad as isize;
                            if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                continue;
                            }
                            let mut v = x[(ci * h + iy as usize) * w + ix as usize];
                            if let Some((s, t)) = pre {
                                v = (v * s[ci] + t[ci]).max(0.0);
                            }
                            acc += v as f64 * weight[((co * c_in + ci) * kh + ky) * kw + kx] as f64;
                        }
                    }
                }
                let y = acc as f32;
                out[(co * oh + oy) * ow + ox] = match act {
                    Activation::Identity => y,
                    Activation::Relu => y.max(0.0),
                    Activation::Silu => y / (1.0 + (-y).exp()),
                };
            }
        }
    }
    out
}

/// Every value of `got` within 2e-5 of `want`'s, relative to the larger of 1 and `want`'s
/// largest magnitude (the core and the f64 reference differ only by f32 rounding).
fn assert_close(got: &[f32], want: &[f32], what: impl Fn() -> String) {
    assert_eq!(got.len(), want.len(), "{}", what());
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    for (i, (g, e)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - e).abs() <= 2e-5 * scale,
            "{} at {i}: {g} vs {e}",
            what()
        );
    }
}

/// The largest absolute difference between two tensors of the same shape.
fn max_abs_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
    (a - b).abs().max().into_data().try_to_vec::<f32>().unwrap()[0]
}

fn isas() -> Vec<Isa> {
    [Isa::Avx512, Isa::Avx2, Isa::Portable]
        .into_iter()
        .filter(|i| i.supported())
        .collect()
}

/// A test layer, `(c_in, h, w, c_out, k, stride, pad)`: a random input and a convolution of
/// random weights and bias for `isa`, all uniform in `[-1, 1)`.
pub(super) fn random_layer(
    rng: &mut Rng,
    (c_in, h, w, c_out, k, stride, pad): (usize, usize, usize, usize, usize, usize, usize),
    act: Activation,
    isa: Isa,
) -> (Vec<f32>, PackedConv) {
    let x = random(rng, c_in * h * w, 1.0);
    let wt = random(rng, c_out * c_in * k * k, 1.0);
    let b = random(rng, c_out, 1.0);
    let shape = [c_out, c_in, k, k];
    let conv = PackedConv::new(&wt, shape, Some(&b), stride, pad, act, isa).unwrap();
    (x, conv)
}

/// How many of `got`'s values differ from `want`'s in their bits (the bit-for-bit tests' count,
/// `-0.0` against `0.0` and every NaN's payload included).
pub(super) fn bits_differ(got: &[f32], want: &[f32]) -> usize {
    got.iter()
        .zip(want)
        .filter(|(a, b)| a.to_bits() != b.to_bits())
        .count()
}

/// `n` values uniform in `[-scale, scale)`.
pub(super) fn random(rng: &mut Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|_| rng.uniform(-1.0, 1.0) as f32 * scale)
        .collect()
}

#[test]
fn matches_a_direct_convolution_on_every_kernel() {
    // (c_in, h, w, c_out, k, stride, pad)
    let cases = [
        (3, 20, 24, 32, 6, 2, 2),  // yolov5's stem
        (16, 17, 13, 24, 3, 2, 1), // odd sizes, stride 2
        (32, 9, 9, 40, 3, 1, 1),   // c_out not a multiple of 8 x whole tiles
        (300, 6, 7, 19, 1, 1, 0),  // long reduction, 1x1, partial channel panel
        (70, 5, 5, 8, 3, 1, 1),    // k = 630: several reduction blocks
        (5, 3, 4, 3, 7, 2, 3),     // kernel wider than the image
        (4, 1, 1, 5, 3, 1, 1),     // one pixel
        (8, 12, 60, 16, 1, 2, 0),  // 1x1 with stride
        (200, 8, 13, 20, 1, 1, 0), // 1x1 read in place: full panels, two reduction blocks
        (40, 7, 16, 200, 1, 1, 0), // 1x1 with too many weight panels to read in place
        (6, 11, 11, 10, 5, 3, 0),  // stride 3, no padding
    ];
    let mut rng = Rng::new(7);
    for isa in isas() {
        for &(c_in, h, w, c_out, k, stride, pad) in &cases {
            for act in [Activation::Identity, Activation::Relu, Activation::Silu] {
                let x = random(&mut rng, 2 * c_in * h * w, 2.0);
                let wt = random(&mut rng, c_out * c_in * k * k, 0.5);
                let b = random(&mut rng, c_out, 1.0);
                let conv =
                    PackedConv::new(&wt, [c_out, c_in, k, k], Some(&b), stride, pad, act, isa)
                        .unwrap();
                let (got, oh, ow) = conv.forward(&x, 2, h, w).unwrap();
                for img in 0..2 {
                    let want = direct(
                        &x[img * c_in * h * w..][..c_in * h * w],
                        [c_in, h, w],
                        &wt,
                        [c_out, k, k],
                        &b,
                        stride,
                        pad,
                        act,
                        None,
                    );
                    let got = &got[img * c_out * oh * ow..][..c_out * oh * ow];
                    let case = (c_in, h, w, c_out, k, stride, pad);
                    assert_close(got, &want, || format!("{isa:?} {act:?} case {case:?}"));
                }
            }
        }
    }
}

#[test]
fn an_input_prologue_is_batch_norm_then_relu_before_the_padding() {
    let mut rng = Rng::new(3);
    let (c_in, h, w, c_out) = (12, 9, 10, 20);
    for (k, stride, pad) in [(3, 1, 1), (3, 2, 1), (1, 1, 0), (7, 2, 3)] {
        let x = random(&mut rng, c_in * h * w, 2.0);
        let wt = random(&mut rng, c_out * c_in * k * k, 0.5);
        let b = vec![0f32; c_out];
        let scale = random(&mut rng, c_in, 1.5);
        let shift = random(&mut rng, c_in, 1.0);
        let want = direct(
            &x,
            [c_in, h, w],
            &wt,
            [c_out, k, k],
            &b,
            stride,
            pad,
            Activation::Identity,
            Some((&scale, &shift)),
        );
        for isa in isas() {
            let conv = PackedConv::new(
                &wt,
                [c_out, c_in, k, k],
                None,
                stride,
                pad,
                Activation::Identity,
                isa,
            )
            .unwrap();
            let core = CoreConv::new(conv)
                .with_prologue(scale.clone(), shift.clone())
                .unwrap();
            let xt = Tensor::<4>::from_data(
                TensorData::new(x.clone(), [1, c_in, h, w]),
                &Device::flex(),
            );
            let got = core
                .forward(xt)
                .unwrap()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            assert_eq!(got.len(), want.len());
            for (g, e) in got.iter().zip(&want) {
                assert!((g - e).abs() <= 1e-4, "{isa:?} k{k} s{stride}: {g} vs {e}");
            }
        }
    }
}

#[test]
fn bad_shapes_are_errors_not_panics() {
    let isa = Isa::Portable;
    let a = Activation::Identity;
    assert!(PackedConv::new(&[0.0; 5], [1, 1, 2, 2], None, 1, 0, a, isa).is_err());
    assert!(PackedConv::new(&[0.0; 4], [1, 1, 2, 2], Some(&[0.0; 2]), 1, 0, a, isa).is_err());
    assert!(PackedConv::new(&[0.0; 4], [1, 1, 2, 2], None, 0, 0, a, isa).is_err());
    let conv = PackedConv::new(&[0.0; 9], [1, 1, 3, 3], None, 1, 0, a, isa).unwrap();
    assert!(
        conv.forward(&[0.0; 4], 1, 2, 2).is_err(),
        "kernel larger than input"
    );
    assert!(
        conv.forward(&[0.0; 10], 1, 3, 3).is_err(),
        "wrong input length"
    );
    let device = Device::flex();
    let x = Tensor::<4>::zeros([1, 2, 4, 4], &device);
    assert!(conv2d(x, &conv).is_err(), "wrong channel count");
}

#[test]
fn the_tensor_entry_point_agrees_with_burn() {
    let device = Device::flex();
    let mut rng = Rng::new(11);
    let (c_in, c_out) = (24, 36);
    let wt = random(&mut rng, c_out * c_in * 9, 0.3);
    let b = random(&mut rng, c_out, 0.3);
    let x = random(&mut rng, c_in * 21 * 22, 1.0);
    let conv = PackedConv::new(
        &wt,
        [c_out, c_in, 3, 3],
        Some(&b),
        2,
        1,
        Activation::Identity,
        Isa::detect(),
    )
    .unwrap();
    let xt = Tensor::<4>::from_data(TensorData::new(x, [1, c_in, 21, 22]), &device);
    let wt = Tensor::<4>::from_data(TensorData::new(wt, [c_out, c_in, 3, 3]), &device);
    let bt = Tensor::<1>::from_data(TensorData::new(b, [c_out]), &device);
    let reference = burn::tensor::module::conv2d(
        xt.clone(),
        wt,
        Some(bt),
        burn::tensor::ops::ConvOptions::new([2, 2], [1, 1], [1, 1], 1),
    );
    let ours = conv2d(xt, &conv).unwrap();
    assert_eq!(ours.dims(), reference.dims());
    let diff = max_abs_diff(ours, reference);
    assert!(diff < 1e-4, "max abs diff {diff}");
}

#[test]
fn a_shared_weight_is_rebuilt_from_the_packed_copy() {
    use burn::nn::conv::Conv2dConfig;
    let device = Device::flex();
    let conv3x3 = || {
        Conv2dConfig::new([5, 11], [3, 3])
            .with_padding(burn::nn::PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device)
    };
    let values =
        |conv: &burn::nn::conv::Conv2d| conv.weight.val().into_data().try_to_vec::<f32>().unwrap();
    // Bit for bit from the direct form; to float rounding from the Winograd form alone.
    for (winograd, exact) in [
        (Winograd::Off, true),
        (Winograd::Both, true),
        (Winograd::Only, false),
        (Winograd::Lazy, true),
    ] {
        let mut conv = conv3x3();
        let original = values(&conv);
        let packed = PackedConv::from_conv2d(&conv, Activation::Identity)
            .unwrap()
            .with_winograd(winograd);
        share_weight(&mut conv, Some(&std::sync::Arc::new(CoreConv::new(packed))));
        assert!(!conv.weight.is_initialized(), "{winograd:?}");
        assert_eq!(conv.weight.lazy_shape().dims::<4>(), [11, 5, 3, 3]);
        let rebuilt = values(&conv);
        if exact {
            assert_eq!(rebuilt, original, "{winograd:?}");
        } else {
            assert_within(&rebuilt, &original, 1e-6);
            assert_ne!(rebuilt, vec![0.0; rebuilt.len()]);
        }
    }
    // With an output norm folded in, its scale divided out again; a zero scale keeps the weight.
    let scale: Vec<f32> = (0..11).map(|c| 0.3 + 0.17 * c as f32).collect();
    let shift = vec![0.5f32; 11];
    for (scale, shared) in [
        (scale.clone(), true),
        ([vec![0.0], scale[1..].to_vec()].concat(), false),
    ] {
        let mut conv = conv3x3();
        let original = values(&conv);
        let weight = conv.weight.val().into_data().try_to_vec::<f32>().unwrap();
        let packed = PackedConv::new_folded(
            &weight,
            [11, 5, 3, 3],
            None,
            Some((&scale, &shift)),
            1,
            1,
            Activation::Identity,
        )
        .unwrap()
        .with_winograd(Winograd::Only);
        share_folded_weight(&mut conv, Some(&std::sync::Arc::new(packed)), &scale);
        assert_eq!(!conv.weight.is_initialized(), shared);
        assert_within(&values(&conv), &original, 1e-6);
    }
}

/// `got` within `tol` of `want`, relative to `want`'s largest magnitude (weights are far
/// below 1, where [`assert_close`] measures against 1).
fn assert_within(got: &[f32], want: &[f32], tol: f32) {
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = got
        .iter()
        .zip(want)
        .fold(0f32, |m, (g, w)| m.max((g - w).abs()));
    assert!(worst <= tol * scale, "off by {worst} at a scale of {scale}");
}

#[test]
fn a_narrow_tile_computes_its_vectors_and_leaves_the_rest() {
    let mut rng = Rng::new(5);
    for isa in isas() {
        let (mr, nr) = kernel::tile(isa);
        let kc = 13;
        let a = random(&mut rng, kc * mr, 1.0);
        let b = random(&mut rng, kc * nr, 1.0);
        let bias = random(&mut rng, mr, 1.0);
        // The tile's first `cols` columns over a buffer of NaN (what the kernel leaves shows).
        let tile = |cols: usize| {
            let mut c = vec![f32::NAN; mr * nr];
            // SAFETY: c holds the whole tile; the ISA is supported (filtered above).
            unsafe {
                kernel::run(
                    isa,
                    kc,
                    (&a, std::ptr::null()),
                    (&b, nr),
                    (c.as_mut_ptr(), nr),
                    cols,
                    kernel::Start::Bias(&bias),
                    Activation::Silu,
                )
            };
            c
        };
        let full = tile(nr);
        for cols in [1, 5, 16, 17, 33, nr].into_iter().filter(|&c| c <= nr) {
            let c = tile(cols);
            for (r, (got, want)) in c.chunks_exact(nr).zip(full.chunks_exact(nr)).enumerate() {
                assert_eq!(&got[..cols], &want[..cols], "{isa:?} cols {cols} row {r}");
                // Whole vectors are computed; past the last one nothing is touched.
                let vector = if isa == Isa::Avx512 {
                    16
                } else if isa == Isa::Avx2 {
                    8
                } else {
                    nr
                };
                let end = cols.div_ceil(vector) * vector;
                assert!(
                    got[end.min(nr)..].iter().all(|v| v.is_nan()),
                    "{isa:?} cols {cols}"
                );
            }
        }
    }
}

#[test]
fn stacked_convolutions_are_their_outputs_one_after_the_other() {
    let mut rng = Rng::new(11);
    let (c_in, h, w) = (7, 9, 10);
    let x = random(&mut rng, 2 * c_in * h * w, 1.0);
    for isa in isas() {
        // 5 and 13 output channels: the first part's last weight panel is partial.
        let parts: Vec<PackedConv> = [5, 13]
            .iter()
            .map(|&c_out| {
                let wt = random(&mut rng, c_out * c_in * 9, 0.5);
                let b = random(&mut rng, c_out, 1.0);
                PackedConv::new(
                    &wt,
                    [c_out, c_in, 3, 3],
                    Some(&b),
                    2,
                    1,
                    Activation::Silu,
                    isa,
                )
                .unwrap()
            })
            .collect();
        let stacked = PackedConv::stacked(&[&parts[0], &parts[1]]).unwrap();
        assert_eq!(stacked.c_out(), 18);
        let (got, oh, ow) = stacked.forward(&x, 2, h, w).unwrap();
        let (a, _, _) = parts[0].forward(&x, 2, h, w).unwrap();
        let (b, _, _) = parts[1].forward(&x, 2, h, w).unwrap();
        let plane = oh * ow;
        let want: Vec<f32> = (0..2)
            .flat_map(|i| {
                let a = &a[i * 5 * plane..][..5 * plane];
                let b = &b[i * 13 * plane..][..13 * plane];
                a.iter().chain(b).copied()
            })
            .collect();
        // The same arithmetic in the same order: equal, not close.
        assert_eq!(got, want, "{isa:?}");
        // The rows of the stack give each part's weights back.
        let mut conv = burn::nn::conv::Conv2dConfig::new([c_in, 13], [3, 3]).init(&Device::flex());
        share_weight_rows(&mut conv, Some(&std::sync::Arc::new(stacked)), 5);
        assert!(!conv.weight.is_initialized());
        let rebuilt = conv.weight.val().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(Some(rebuilt), parts[1].direct_weights(), "{isa:?}");
    }
    // Parts that do not read the same way are refused.
    let one = |k: usize, stride: usize| {
        PackedConv::new(
            &vec![0.5; 4 * 3 * k * k],
            [4, 3, k, k],
            None,
            stride,
            k / 2,
            Activation::Silu,
            Isa::Portable,
        )
        .unwrap()
    };
    assert!(PackedConv::stacked(&[&one(3, 1), &one(1, 1)]).is_none());
    assert!(PackedConv::stacked(&[&one(3, 1), &one(3, 2)]).is_none());
    assert!(PackedConv::stacked(&[]).is_none());
}

#[test]
fn pooling_first_equals_pooling_the_output() {
    use burn::nn::pool::AvgPool2dConfig;
    let device = Device::flex();
    let mut rng = Rng::new(23);
    let (c_in, c_out, h, w) = (10, 13, 12, 18);
    let wt = random(&mut rng, c_out * c_in, 0.5);
    let b = random(&mut rng, c_out, 0.5);
    let (scale, shift) = (random(&mut rng, c_in, 1.5), random(&mut rng, c_in, 1.0));
    let x = random(&mut rng, 2 * c_in * h * w, 2.0);
    let x = Tensor::<4>::from_data(TensorData::new(x, [2, c_in, h, w]), &device);
    let pool = AvgPool2dConfig::new([2, 2]).init();
    for act in [Activation::Identity, Activation::Relu] {
        let conv = PackedConv::new(&wt, [c_out, c_in, 1, 1], Some(&b), 1, 0, act, Isa::detect());
        let core = CoreConv::new(conv.unwrap())
            .with_prologue(scale.clone(), shift.clone())
            .unwrap();
        let first = core.forward_pooled_first(&pool, &x);
        if act != Activation::Identity {
            assert!(
                first.is_none(),
                "a ReLU after the convolution does not commute"
            );
            continue;
        }
        let first = first.unwrap().unwrap();
        let after = pool.forward(core.forward(x.clone()).unwrap());
        assert_eq!(first.dims(), [2, c_out, h / 2, w / 2]);
        let diff = max_abs_diff(first, after);
        assert!(diff < 1e-5, "max abs diff {diff}");
    }
    // A 3x3 convolution does not commute with the pool.
    let wt = random(&mut rng, c_out * c_in * 9, 0.5);
    let conv = PackedConv::new(
        &wt,
        [c_out, c_in, 3, 3],
        None,
        1,
        1,
        Activation::Identity,
        Isa::detect(),
    );
    assert!(
        CoreConv::new(conv.unwrap())
            .forward_pooled_first(&pool, &x)
            .is_none()
    );
}
