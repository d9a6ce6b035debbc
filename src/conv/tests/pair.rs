//! Two layers a band of rows at a time against the two calls in turn: the same tiles' sums,
//! so the same outputs bit for bit, whatever the bands.

use super::*;

#[test]
fn a_pair_in_bands_gives_the_two_calls_output_bit_for_bit() {
    if !Isa::Avx512.supported() {
        println!("skipped: the pair runs on the broadcast path's tiles, AVX-512's");
        return;
    }
    // (c_in, h, w, c_mid, k, stride, pad) of the first layer, then (c_out, k, stride, pad) of
    // the second: yolov5s's stem and first stride-2 layer; a stride-1 second layer; a 5x5
    // second layer of padding 2.
    let cases = [
        ((3, 70, 90, 32, 6, 2, 2), (64, 3, 2, 1)),
        ((8, 20, 40, 32, 3, 1, 1), (32, 3, 1, 1)),
        ((16, 33, 70, 32, 3, 2, 1), (64, 5, 2, 2)),
    ];
    let mut rng = crate::rng::Rng::new(5);
    for (first, (c_out, k, stride, pad)) in cases {
        let (c_in, h, w, c_mid, ..) = first;
        let (x, a) = random_layer(&mut rng, first, Activation::Silu, Isa::Avx512);
        let g = a.geometry(h, w).unwrap();
        let second = (c_mid, g.oh(), g.ow(), c_out, k, stride, pad);
        let (_, b) = random_layer(&mut rng, second, Activation::Silu, Isa::Avx512);
        assert!(a.pairs_with(&b, h, w), "case {first:?}");
        let (mid, h1, w1) = a.forward(&x, 1, h, w).unwrap();
        let want = b.forward(&mid, 1, h1, w1).unwrap();
        // Bands of one output row (a band's rows made again by the next), of a few, and of
        // the default's size.
        for band_bytes in [1, 3 * c_mid * g.ow() * 4, usize::MAX / 2] {
            let got = a.forward_pair_in(&b, &x, 1, (h, w), band_bytes).unwrap();
            assert_eq!((got.1, got.2), (want.1, want.2));
            assert!(
                bits_differ(&got.0, &want.0) == 0,
                "case {first:?} in bands of {band_bytes} bytes ({c_in} channels in)"
            );
        }
    }
}

#[test]
fn a_pair_off_the_tiles_runs_the_two_calls_and_bad_inputs_are_errors() {
    let mut rng = crate::rng::Rng::new(6);
    let (h, w) = (20, 40);
    let (x, a) = random_layer(
        &mut rng,
        (3, h, w, 32, 3, 1, 1),
        Activation::Silu,
        Isa::detect(),
    );
    // A pointwise second layer: not banded.
    let (_, b) = random_layer(
        &mut rng,
        (32, h, w, 16, 1, 1, 0),
        Activation::Silu,
        Isa::detect(),
    );
    assert!(!a.pairs_with(&b, h, w));
    let (mid, ..) = a.forward(&x, 1, h, w).unwrap();
    let want = b.forward(&mid, 1, h, w).unwrap();
    assert_eq!(a.forward_pair(&b, &x, 1, (h, w)).unwrap(), want);
    // The second layer reading other channels than the first makes, and a short input.
    let err = b.forward_pair(&a, &mid, 1, (h, w)).unwrap_err();
    assert!(
        err.to_string()
            .contains("the second reads 3 channels, the first makes 16"),
        "{err}"
    );
    let err = a.forward_pair(&b, &x[1..], 1, (h, w)).unwrap_err();
    assert!(err.to_string().contains("the input"), "{err}");
}
