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
        (16, 20, 40, 32, 3, 2, 1), // few input channels: the f32 broadcast path, no pairs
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
                let (got, _, _) = conv.forward(&x, 1, h, w).unwrap();
                let g = conv.geometry(h, w).unwrap();
                assert_eq!(
                    conv.pairs.get().is_some(),
                    paired
                        && isa == Isa::Avx512
                        && !conv.takes_winograd(h, w)
                        && !conv.takes_broadcast(&g, false, true),
                    "the pairs ran where they can, and were made nowhere else"
                );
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
                let broadcast = conv.takes_broadcast(&g, false, true);
                let (xr, wr) = if paired && isa == Isa::Avx512 && !broadcast {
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
