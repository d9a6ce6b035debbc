//! The blocked path against the direct paths: the broadcast path's tile and sums on
//! channel-blocked images, so the same outputs bit for bit once unblocked (the packed and
//! broadcast paths agree bit for bit, `broadcast::tests`).

use super::*;
use crate::conv::{from_blocked, to_blocked};

#[test]
fn blocking_round_trips_and_pads_with_zeros() {
    let mut rng = Rng::new(5);
    let (c, h, w, pad) = (21, 5, 7, 2);
    let x = random(&mut rng, c * h * w, 1.0);
    let xb = to_blocked(&x, c, (h, w), pad).unwrap();
    assert_eq!(xb.len(), 2 * (h + 4) * (w + 4) * 16);
    assert_eq!(from_blocked(&xb, c, (h, w), pad).unwrap(), x);
    // Channel 17, pixel (3, 4): block 1, lane 1; the border and the last block's spare lanes
    // are zero.
    let at = |b: usize, y: usize, xx: usize, lane: usize| xb[((b * 9 + y) * 11 + xx) * 16 + lane];
    assert_eq!(at(1, 3 + pad, 4 + pad, 1), x[(17 * h + 3) * w + 4]);
    let nonzero = (0..2 * 9 * 11 * 16).filter(|&i| xb[i] != 0.0).count();
    assert_eq!(nonzero, x.iter().filter(|v| **v != 0.0).count());
    // Every value against the layout's formula, on each kernel's conversion.
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    let want: Vec<f32> = (0..xb.len())
        .map(|i| {
            let (lane, px) = (i % 16, i / 16);
            let (b, y, xx) = (px / (hp * wp), px / wp % hp, px % wp);
            let (ci, inside) = (
                b * 16 + lane,
                (pad..h + pad).contains(&y) && (pad..w + pad).contains(&xx),
            );
            if ci < c && inside {
                x[(ci * h + y - pad) * w + xx - pad]
            } else {
                0.0
            }
        })
        .collect();
    for isa in isas() {
        let mut got = vec![f32::NAN; 3];
        crate::conv::blocked::block_into(&x, c, (h, w), pad, isa, &mut got);
        assert_eq!(got, want, "{isa:?}");
    }
    let err = to_blocked(&x[1..], c, (h, w), pad).unwrap_err().to_string();
    assert!(err.contains(&format!("expected {}", c * h * w)), "{err}");
    assert!(from_blocked(&xb[1..], c, (h, w), pad).is_err());
}

#[test]
fn the_blocked_path_gives_the_direct_paths_output_bit_for_bit() {
    if !Isa::Avx512.supported() {
        println!("skipped: the blocked path is AVX-512's and this CPU has no AVX-512F");
        return;
    }
    println!("the AVX-512 blocked path against the direct paths");
    // (c_in, h, w, c_out, k, stride, pad): yolov5s's stride-2 layers, a stride-1 3x3, rows
    // leaving last tiles of 4, 8 and 12, and pointwise layers (tiles across rows).
    let cases = [
        (16, 17, 129, 64, 3, 2, 1),
        (32, 9, 70, 32, 3, 1, 1),
        (64, 40, 40, 32, 3, 2, 1),
        (48, 12, 50, 32, 3, 2, 1),
        (208, 7, 11, 64, 1, 1, 0),
        (32, 20, 20, 96, 1, 1, 0),
    ];
    let mut rng = Rng::new(13);
    for (c_in, h, w, c_out, k, stride, pad) in cases {
        for act in [Activation::Identity, Activation::Silu] {
            let case = format!("{c_in} {h}x{w} -> {c_out} k{k} s{stride} {act:?}");
            let x = random(&mut rng, c_in * h * w, 1.0);
            let wt = random(&mut rng, c_out * c_in * k * k, 1.0);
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
            .unwrap();
            assert!(conv.takes_blocked(h, w), "{case}");
            let (want, oh, ow) = conv.forward(&x, 1, h, w).unwrap();
            let xb = to_blocked(&x, c_in, (h, w), pad).unwrap();
            let mut out = vec![f32::NAN; c_out * oh * ow];
            conv.forward_blocked(&xb, h, w, &mut out).unwrap();
            let got = from_blocked(&out, c_out, (oh, ow), 0).unwrap();
            let differ = got
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() != b.to_bits());
            assert_eq!(differ.count(), 0, "{case}: outputs differ");
        }
    }
    // Refused, with what it needs: input channels out of whole blocks, a wrong length.
    let conv = PackedConv::new(
        &[0.0; 32 * 8 * 9],
        [32, 8, 3, 3],
        None,
        1,
        1,
        Activation::Relu,
        Isa::Avx512,
    )
    .unwrap();
    assert!(!conv.takes_blocked(20, 20));
    let err = conv.forward_blocked(&[0.0; 8 * 22 * 22], 20, 20, &mut [0.0; 32 * 400]);
    assert!(err.unwrap_err().to_string().contains("blocks of 16"));
    let conv = PackedConv::new(
        &[0.0; 32 * 16 * 9],
        [32, 16, 3, 3],
        None,
        1,
        1,
        Activation::Relu,
        Isa::Avx512,
    )
    .unwrap();
    let err = conv.forward_blocked(&[0.0; 16 * 20 * 20], 20, 20, &mut [0.0; 32 * 400]);
    assert!(
        err.unwrap_err().to_string().contains("expected"),
        "unpadded input accepted"
    );
}
