//! The packed convolution in bf16 ([`Operands::Bf16`], and calls inside
//! [`with_products_in`]`(Precision::Bf16, ..)`) against the direct sums of the rounded values.
//!
//! [`Precision::Bf16`]: crate::precision::Precision::Bf16

use super::*;

#[test]
fn bf16_pairs_match_a_direct_convolution_of_the_rounded_values() {
    let paired = Isa::Avx512.supported() && super::pairs::available();
    eprintln!(
        "bf16 operands: {}",
        if paired {
            "bf16 pairs (AVX512_BF16)"
        } else {
            "f32 kernels (no AVX512_BF16 here)"
        }
    );
    // (c_in, h, w, c_out, k, stride, pad): the f32 test's shapes, and reduction blocks of odd
    // length (k = 261: 88, 88 and 85).
    let cases = [
        (3, 20, 24, 32, 6, 2, 2),
        (16, 17, 13, 24, 3, 2, 1),
        (300, 6, 7, 19, 1, 1, 0),
        (70, 5, 5, 8, 3, 1, 1),
        (5, 3, 4, 3, 7, 2, 3),
        (200, 8, 13, 20, 1, 1, 0),
        (29, 10, 9, 13, 3, 1, 1),
        (40, 30, 50, 20, 3, 1, 1), // planes: tiles across rows, a partial channel panel
        (37, 9, 11, 8, 5, 1, 2),   // an odd channel count: the last paired with zeros
        (16, 20, 40, 32, 3, 2, 1), // few input channels: the f32 broadcast path, no pairs
        (41, 15, 14, 10, 5, 2, 2),
    ];
    let mut rng = Rng::new(8);
    let bf16 = crate::conv::bf16::rounded;
    for isa in isas() {
        for &(c_in, h, w, c_out, k, stride, pad) in &cases {
            for act in [Activation::Identity, Activation::Silu] {
                let x = bf16(&random(&mut rng, c_in * h * w, 2.0));
                let wt = bf16(&random(&mut rng, c_out * c_in * k * k, 0.5));
                let b = random(&mut rng, c_out, 1.0);
                let conv =
                    PackedConv::new(&wt, [c_out, c_in, k, k], Some(&b), stride, pad, act, isa)
                        .unwrap()
                        .with_operands(Operands::Bf16);
                let g = conv.geometry(h, w).unwrap();
                let path = conv.path(&g, false);
                let (got, _, _) = conv.forward(&x, 1, h, w).unwrap();
                let pairs_can = paired && isa == Isa::Avx512;
                let planes = pairs_can && stride == 1 && k > 1 && c_in > 32;
                assert_eq!(
                    path == profile::Path::Planes,
                    planes,
                    "stride-1 layers larger than 1x1 run on planes in bf16"
                );
                assert_eq!(
                    conv.pairs.get().is_some(),
                    pairs_can
                        && !planes
                        && !conv.takes_winograd(h, w)
                        && !conv.takes_broadcast(&g, false, true),
                    "the pairs ran where they can, and were made nowhere else"
                );
                assert_eq!(conv.plane_pairs.get().is_some(), planes);
                let want = direct(
                    &x,
                    [c_in, h, w],
                    &wt,
                    [c_out, k, k],
                    &b,
                    stride,
                    pad,
                    act,
                    None,
                );
                let case = (c_in, h, w, c_out, k, stride, pad);
                assert_close(&got, &want, || {
                    format!("bf16 {isa:?} {act:?} case {case:?}")
                });
                // Inference in bf16 (`with_products_in`): f32 values, rounded as they are
                // packed into pairs, give the same sums; elsewhere f32 on them as they are.
                let (xf, wf) = (
                    random(&mut rng, c_in * h * w, 2.0),
                    random(&mut rng, c_out * c_in * k * k, 0.5),
                );
                let plain =
                    PackedConv::new(&wf, [c_out, c_in, k, k], Some(&b), stride, pad, act, isa)
                        .unwrap();
                let got = with_products_in(crate::precision::Precision::Bf16, || {
                    plain.forward(&xf, 1, h, w).unwrap().0
                });
                // Layers on the f32 broadcast path take the values as they are.
                let broadcast = !planes && conv.takes_broadcast(&g, false, true);
                let (xr, wr) = if pairs_can && !broadcast {
                    (bf16(&xf), bf16(&wf))
                } else {
                    (xf.clone(), wf.clone())
                };
                let want = direct(
                    &xr,
                    [c_in, h, w],
                    &wr,
                    [c_out, k, k],
                    &b,
                    stride,
                    pad,
                    act,
                    None,
                );
                assert_close(&got, &want, || {
                    format!("bf16 in call {isa:?} {act:?} case {case:?}")
                });
            }
        }
    }
}

#[test]
fn bf16_pairs_apply_the_prologue_then_round_and_keep_the_padding_zero() {
    if !pairs_run_here() {
        return;
    }
    let mut rng = Rng::new(81);
    let bf16 = crate::conv::bf16::rounded;
    // An odd channel count (the last paired with zeros) and a map several tiles wide: a 3x3
    // layer on planes, a 1x1 one pairing its input rows in place (reduction blocks of 128 pairs,
    // the last short; blocks of several panels, the last partial), and a 1x1 one on a small map
    // with enough output channels that its blocks are paired once for two groups of them.
    for (c_in, k, path, (h, w, c_out)) in [
        (35, 3, profile::Path::Planes, (21, 37, 17)),
        (301, 1, profile::Path::DirectBf16, (21, 37, 17)),
        (301, 1, profile::Path::DirectBf16, (5, 37, 64)),
    ] {
        let pad = k / 2;
        let x = random(&mut rng, c_in * h * w, 2.0);
        let wt = bf16(&random(&mut rng, c_out * c_in * k * k, 0.5));
        let b = random(&mut rng, c_out, 1.0);
        let scale = random(&mut rng, c_in, 1.5);
        let shift = random(&mut rng, c_in, 1.0);
        let conv = PackedConv::new(
            &wt,
            [c_out, c_in, k, k],
            Some(&b),
            1,
            pad,
            Activation::Silu,
            Isa::Avx512,
        )
        .unwrap()
        .with_operands(Operands::Bf16);
        let g = conv.geometry(h, w).unwrap();
        assert_eq!(conv.path(&g, true), path);
        let prologue = super::pack::Prologue {
            scale: &scale,
            shift: &shift,
        };
        let packed_before = crate::conv::run::tests::SHARED_PACKING.get();
        let (got, _, _) = conv.forward_with(&x, 1, h, w, Some(prologue)).unwrap();
        let shared = crate::conv::run::tests::SHARED_PACKING.get() > packed_before;
        assert_eq!(
            shared,
            c_out == 64,
            "{c_in}->{c_out} @{h}x{w}: paired once for its groups"
        );
        // The prologue in f32 (a fused multiply-add, as the kernels), then bf16's rounding.
        let pre: Vec<f32> = x
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let c = i / (h * w);
                v.mul_add(scale[c], shift[c]).max(0.0)
            })
            .collect();
        let want = direct(
            &bf16(&pre),
            [c_in, h, w],
            &wt,
            [c_out, k, k],
            &b,
            1,
            pad,
            Activation::Silu,
            None,
        );
        assert_close(&got, &want, || format!("{path:?} with a prologue"));
    }
}

#[test]
fn winograds_form_stays_f32_in_bf16_and_smaller_maps_run_on_planes() {
    if !pairs_run_here() {
        return;
    }
    let mut rng = Rng::new(82);
    let wt = random(&mut rng, 40 * 40 * 9, 0.5);
    let conv = PackedConv::new(
        &wt,
        [40, 40, 3, 3],
        None,
        1,
        1,
        Activation::Relu,
        Isa::Avx512,
    )
    .unwrap()
    .with_winograd(Winograd::Lazy)
    .with_operands(Operands::Bf16);
    let (large, small) = (conv.geometry(32, 32).unwrap(), conv.geometry(8, 8).unwrap());
    assert!(conv.takes_winograd(32, 32) && !conv.takes_winograd(8, 8));
    assert_eq!(conv.path(&large, false), profile::Path::Winograd);
    assert_eq!(conv.path(&small, false), profile::Path::Planes);
}

/// Whether this CPU runs the bf16 pairs (AVX-512 with AVX512_BF16); says so where it does not.
fn pairs_run_here() -> bool {
    let here = Isa::Avx512.supported() && super::pairs::available();
    if !here {
        eprintln!("skipped: no AVX512_BF16 here (bf16 calls run the f32 paths)");
    }
    here
}

/// The packed pairs path with its tiles on AMX (the emulated unit here, whatever the CPU):
/// 1x1 layers pairing their rows in place and stride-2 ones pairing their patches, reductions
/// of whole and partial tile steps over several blocks, partial channel and pixel panels, both
/// starts, each activation; the same sums as the `VDPBF16PS` kernel's, within the f32 order of
/// their additions.
#[test]
fn amx_tiles_match_a_direct_convolution_of_the_rounded_values() {
    if !pairs_run_here() {
        return;
    }
    eprintln!("bf16 kernel of this CPU: {}", crate::conv::bf16_kernel());
    let mut rng = Rng::new(18);
    let bf16 = crate::conv::bf16::rounded;
    // (c_in, h, w, c_out, k, stride, pad)
    for &(c_in, h, w, c_out, k, stride, pad) in &[
        (300, 6, 7, 19, 1, 1, 0),  // blocks of 160 pairs and a short last one
        (64, 12, 10, 16, 1, 1, 0), // two whole steps
        (37, 9, 11, 8, 1, 1, 0),   // an odd channel count: a partial last step
        (40, 17, 13, 24, 3, 2, 1), // patches, 180 pairs
        (301, 5, 37, 64, 1, 1, 0), // blocks paired once for two groups of channels
    ] {
        for act in [Activation::Identity, Activation::Relu, Activation::Silu] {
            let x = bf16(&random(&mut rng, c_in * h * w, 2.0));
            let wt = bf16(&random(&mut rng, c_out * c_in * k * k, 0.5));
            let b = random(&mut rng, c_out, 1.0);
            let conv = PackedConv::new(
                &wt,
                [c_out, c_in, k, k],
                Some(&b),
                stride,
                pad,
                act,
                Isa::Avx512,
            )
            .unwrap()
            .with_operands(Operands::Bf16)
            .with_emulated_amx();
            let g = conv.geometry(h, w).unwrap();
            assert_eq!(conv.path(&g, false), profile::Path::DirectBf16);
            let (got, _, _) = conv.forward(&x, 1, h, w).unwrap();
            assert!(conv.amx.get().is_some(), "the AMX tiles ran");
            let want = direct(
                &x,
                [c_in, h, w],
                &wt,
                [c_out, k, k],
                &b,
                stride,
                pad,
                act,
                None,
            );
            let case = (c_in, h, w, c_out, k, stride, pad);
            assert_close(&got, &want, || format!("AMX {act:?} case {case:?}"));
        }
    }
}
