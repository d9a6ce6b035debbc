//! A Winograd layer on bands of rows against the whole map's call: the same tiles read the
//! same rows and sum in the same order, so the same outputs bit for bit, written and added;
//! and what a band cannot be is an error that says why.

use super::*;

/// Rows `rows` of every plane of a `[c][h][w]` image.
fn band_of(x: &[f32], (c, h, w): (usize, usize, usize), rows: std::ops::Range<usize>) -> Vec<f32> {
    let mut band = Vec::with_capacity(c * rows.len() * w);
    for plane in x.chunks_exact(h * w).take(c) {
        band.extend_from_slice(&plane[rows.start * w..rows.end * w]);
    }
    band
}

#[test]
fn bands_of_winograd_rows_give_the_whole_maps_output_bit_for_bit() {
    // (c_in, h, w, c_out): a last band shorter than the rest (37 rows), several reduction
    // blocks and output panels, a map a few tiles wide.
    let cases = [(8, 37, 23, 16), (140, 24, 20, 24), (16, 20, 64, 8)];
    let mut rng = Rng::new(31);
    for isa in isas() {
        for (c_in, h, w, c_out) in cases {
            let layer = (c_in, h, w, c_out, 3, 1, 1);
            let (x, conv) = random_layer(&mut rng, layer, Activation::Silu, isa);
            let conv = conv.with_winograd(Winograd::Both);
            assert!(conv.runs_rows(h, w), "{isa:?} {layer:?}");
            let (whole, ..) = conv.forward(&x, 1, h, w).unwrap();
            let base = random(&mut rng, c_out * h * w, 1.0);
            let mut added = base.clone();
            conv.forward_image_adding(&x, h, w, &mut added).unwrap();
            // Each split's bands run from one boundary to the next (those inside the map).
            let splits = [vec![0, 12, 24, h], vec![0, 4, h], vec![0, h]];
            for bounds in splits {
                let mut bounds: Vec<usize> = bounds.into_iter().filter(|&b| b <= h).collect();
                bounds.dedup();
                for band in bounds.windows(2).map(|b| b[0]..b[1]) {
                    // The input rows the band reads, and an output buffer of a row more each
                    // side than the band (those rows left as they were).
                    let held = band.start.saturating_sub(1)..(band.end + 1).min(h);
                    let input = band_of(&x, (c_in, h, w), held.clone());
                    for (adding, want) in [(false, &whole), (true, &added)] {
                        let mut out = band_of(&base, (c_out, h, w), held.clone());
                        let rows = band.clone();
                        conv.forward_rows(
                            (&input, held.start),
                            (h, w),
                            rows,
                            (&mut out, held.start),
                            adding,
                        )
                        .unwrap();
                        let got = band_of(
                            &out,
                            (c_out, held.len(), w),
                            band.start - held.start..band.end - held.start,
                        );
                        let want = band_of(want, (c_out, h, w), band.clone());
                        let what = format!("{isa:?} {layer:?} rows {band:?} adding {adding}");
                        assert_eq!(bits_differ(&got, &want), 0, "{what}");
                        // Rows outside the band are as they were.
                        let outside: Vec<usize> =
                            held.clone().filter(|r| !band.contains(r)).collect();
                        for r in outside {
                            let row = |v: &[f32], first: usize, count: usize| {
                                band_of(v, (c_out, count, w), r - first..r - first + 1)
                            };
                            assert_eq!(
                                row(&out, held.start, held.len()),
                                row(&base, 0, h),
                                "{what}: row {r}"
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn what_a_band_of_rows_cannot_be_is_an_error() {
    let mut rng = Rng::new(32);
    let (c, h, w) = (8, 24, 20);
    let (x, conv) = random_layer(
        &mut rng,
        (c, h, w, 16, 3, 1, 1),
        Activation::Silu,
        Isa::detect(),
    );
    let conv = conv.with_winograd(Winograd::Both);
    let mut out = vec![0.0; 16 * h * w];
    let err = |r: Result<()>| r.unwrap_err().to_string();
    // Off the 4-row tiles.
    let e = err(conv.forward_rows((&x, 0), (h, w), 2..12, (&mut out, 0), false));
    assert!(e.contains("4-row tiles"), "{e}");
    // An input buffer without the row above the band.
    let input = band_of(&x, (c, h, w), 4..13);
    let e = err(conv.forward_rows((&input, 4), (h, w), 4..12, (&mut out, 0), false));
    assert!(
        e.contains("input buffer holds rows 4..13") && e.contains("3..13"),
        "{e}"
    );
    // An output buffer without the band's last row.
    let mut short = vec![0.0; 16 * 7 * w];
    let e = err(conv.forward_rows((&x, 0), (h, w), 4..12, (&mut short, 4), false));
    assert!(e.contains("output buffer holds rows 4..11"), "{e}");
    // Not whole rows, rows past the map, an empty band.
    let e = err(conv.forward_rows((&x[1..], 0), (h, w), 4..12, (&mut out, 0), false));
    assert!(e.contains("not whole rows"), "{e}");
    let e = err(conv.forward_rows((&x, 0), (h, w), 20..28, (&mut out, 0), false));
    assert!(e.contains("20..28"), "{e}");
    let e = err(conv.forward_rows((&x, 0), (h, w), 4..4, (&mut out, 0), false));
    assert!(e.contains("4..4"), "{e}");
    // A layer off Winograd's form.
    let (_, pointwise) = random_layer(
        &mut rng,
        (c, h, w, 16, 1, 1, 0),
        Activation::Silu,
        Isa::detect(),
    );
    assert!(!pointwise.runs_rows(h, w));
    let e = err(pointwise.forward_rows((&x, 0), (h, w), 0..4, (&mut out, 0), false));
    assert!(e.contains("Winograd's form"), "{e}");
}

#[test]
fn a_pointwise_layer_on_planes_inside_larger_ones_gives_the_whole_calls_rows() {
    let mut rng = Rng::new(33);
    let (h, w) = (20, 24);
    for isa in isas() {
        for (c_in, c_out) in [(16, 40), (64, 32)] {
            let layer = (c_in, h, w, c_out, 1, 1, 0);
            let (x, conv) = random_layer(&mut rng, layer, Activation::Silu, isa);
            let (whole, ..) = conv.forward(&x, 1, h, w).unwrap();
            // Rows 5 .. 13 read where they lie in the input, written where they lie in an
            // output of the whole map's size (the rest left as it was).
            let (rows, pixels) = (5..13, 8 * w);
            let mut out = vec![7.0; c_out * h * w];
            // SAFETY: `out` holds the output's planes, `h * w` apart, from the band's row 5.
            let wrote = unsafe {
                let at = out.as_mut_ptr().add(rows.start * w);
                conv.forward_pointwise_planes(
                    (&x[rows.start * w..], h * w),
                    pixels,
                    None,
                    (at, h * w),
                )
            };
            let what = format!("{isa:?} {layer:?}");
            if !wrote.unwrap() {
                // A path that reads whole planes only (the broadcast tile): nothing written.
                assert!(out.iter().all(|&v| v == 7.0), "{what}");
                continue;
            }
            let got = band_of(&out, (c_out, h, w), rows.clone());
            assert_eq!(
                bits_differ(&got, &band_of(&whole, (c_out, h, w), rows.clone())),
                0,
                "{what}"
            );
            let outside = band_of(&out, (c_out, h, w), 0..rows.start);
            assert!(outside.iter().all(|&v| v == 7.0), "{what}");
        }
    }
    // Not pointwise, and a short input: errors.
    let (x, conv3) = random_layer(
        &mut rng,
        (8, h, w, 16, 3, 1, 1),
        Activation::Silu,
        Isa::detect(),
    );
    let mut out = vec![0.0; 16 * h * w];
    let e =
        unsafe { conv3.forward_pointwise_planes((&x, h * w), w, None, (out.as_mut_ptr(), h * w)) };
    assert!(e.unwrap_err().to_string().contains("pointwise"));
    let (x, conv1) = random_layer(
        &mut rng,
        (8, h, w, 16, 1, 1, 0),
        Activation::Silu,
        Isa::detect(),
    );
    let e = unsafe {
        conv1.forward_pointwise_planes((&x[..h * w], h * w), w, None, (out.as_mut_ptr(), h * w))
    };
    assert!(e.unwrap_err().to_string().contains("input values"));
}
