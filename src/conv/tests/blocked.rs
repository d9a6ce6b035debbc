//! Channel-blocked images: the conversion, and the broadcast path's tile from and into them
//! against the direct paths (the same sums, so the same outputs bit for bit once unblocked;
//! the packed and broadcast paths agree bit for bit, `conv::tests::broadcast`).

use super::*;
use crate::conv::{Layout, from_blocked, to_blocked};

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
fn every_pair_of_layouts_gives_the_direct_paths_output_bit_for_bit() {
    if !Isa::Avx512.supported() {
        println!("skipped: the blocked layouts are AVX-512's and this CPU has no AVX-512F");
        return;
    }
    println!("the AVX-512 broadcast tile from and into blocked images against the direct paths");
    // (c_in, h, w, c_out, k, stride, pad): yolov5s's stem (planes into blocked) and stride-2
    // layers, a stride-1 3x3, rows leaving last tiles of 4, 8 and 12, pointwise layers (tiles
    // across rows).
    let cases = [
        (3, 30, 130, 32, 6, 2, 2),
        (16, 17, 129, 64, 3, 2, 1),
        (32, 9, 70, 32, 3, 1, 1),
        (64, 40, 40, 32, 3, 2, 1),
        (48, 12, 50, 32, 3, 2, 1),
        (208, 7, 11, 64, 1, 1, 0),
        (32, 4, 20, 64, 1, 1, 0), // rows of 20: into a bordered image too
    ];
    let mut rng = Rng::new(13);
    for case in cases {
        let (c_in, h, w, c_out, k, stride, pad) = case;
        let (x, conv) = random_layer(&mut rng, case, Activation::Silu, Isa::Avx512);
        let (want, oh, ow) = conv.forward(&x, 1, h, w).unwrap();
        let xb = to_blocked(&x, c_in, (h, w), pad).unwrap();
        let blocked_in = c_in.is_multiple_of(16);
        let pairs = [
            (Layout::Planes, Layout::Blocked { pad: 1 }),
            (Layout::Blocked { pad }, Layout::Planes),
            (Layout::Blocked { pad }, Layout::Blocked { pad: 0 }),
        ];
        for (from, into) in pairs {
            let case = format!("{c_in} {h}x{w} -> {c_out} k{k} s{stride} {from:?} -> {into:?}");
            let input = if from == Layout::Planes { &x } else { &xb };
            let bordered = into == Layout::Blocked { pad: 1 };
            let applies = (from == Layout::Planes || blocked_in) && (!bordered || ow >= 16);
            assert_eq!(conv.takes_layouts(h, w, from, into), applies, "{case}");
            if !applies {
                continue;
            }
            let mut out = vec![f32::NAN; into.len(c_out, (oh, ow))];
            conv.forward_layouts((input, from), h, w, (&mut out, into))
                .unwrap();
            let got = match into {
                Layout::Planes => out,
                Layout::Blocked { pad } => from_blocked(&out, c_out, (oh, ow), pad).unwrap(),
            };
            assert_eq!(bits_differ(&got, &want), 0, "{case}: outputs differ");
            if let Layout::Blocked { pad: 1 } = into {
                let mut out = vec![f32::NAN; into.len(c_out, (oh, ow))];
                conv.forward_layouts((input, from), h, w, (&mut out, into))
                    .unwrap();
                let border = out.iter().filter(|v| **v == 0.0).count();
                assert!(
                    border >= 2 * (oh + ow + 2) * c_out,
                    "{case}: border not written"
                );
                assert!(
                    out.iter().all(|v| v.is_finite()),
                    "{case}: values left unwritten"
                );
            }
        }
    }
    // Refused, with what it needs: input channels out of whole blocks, a blocked input's
    // border other than the layer's padding, a wrong length.
    let blocked = Layout::Blocked { pad: 1 };
    let relu = Activation::Relu;
    let conv = PackedConv::new(
        &[0.0; 32 * 8 * 9],
        [32, 8, 3, 3],
        None,
        1,
        1,
        relu,
        Isa::Avx512,
    )
    .unwrap();
    assert!(!conv.takes_layouts(20, 20, blocked, Layout::Planes));
    let mut out = vec![0.0; 32 * 400];
    let err = conv.forward_layouts(
        (&[0.0; 16 * 22 * 22], blocked),
        20,
        20,
        (&mut out, Layout::Planes),
    );
    assert!(err.unwrap_err().to_string().contains("blocks of 16"));
    let conv = PackedConv::new(
        &[0.0; 32 * 16 * 9],
        [32, 16, 3, 3],
        None,
        1,
        1,
        relu,
        Isa::Avx512,
    )
    .unwrap();
    let unpadded = Layout::Blocked { pad: 0 };
    assert!(!conv.takes_layouts(20, 20, unpadded, Layout::Planes));
    let err = conv.forward_layouts(
        (&[0.0; 16 * 20 * 21], blocked),
        20,
        20,
        (&mut out, Layout::Planes),
    );
    assert!(
        err.unwrap_err().to_string().contains("expected"),
        "a short input accepted"
    );
}
