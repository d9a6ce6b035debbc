//! Winograd's form: against a direct convolution on every kernel, the layers and maps it takes;
//! its plan against the per-task transform (the input transformed once for all the groups of
//! output channels, the smaller reduction blocks of tasks with few outputs, and a lazy layer's
//! weights transformed once a call or in the weights-outer order, give the same output bit for
//! bit: the same products, summed in the same order); and a residual summed in its output
//! transform.

use super::*;
use crate::conv::winograd::{
    self,
    call::{Order, Plan, tests::PER_TASK},
};

#[test]
fn a_shared_input_transform_and_smaller_blocks_give_the_per_task_outputs_bit_for_bit() {
    // (c_in, h, w, c_out): one panel of tiles split into groups (yolov5s's 256->256 @20x20 in
    // small; reduction blocks of 32, 29 and 24 channels), a partial panel, and a map of
    // several panels and one group (smaller blocks, nothing shared).
    let cases = [
        (128, 16, 16, 64),
        (96, 20, 20, 40),
        (200, 13, 17, 17),
        (70, 16, 24, 136),
        (64, 80, 80, 8),
    ];
    let mut rng = Rng::new(23);
    for isa in isas() {
        println!("{isa:?}");
        for (c_in, h, w, c_out) in cases {
            let (mr, nr) = kernel::tile(isa);
            let (th, tw) = winograd::tiles(h, w);
            let plan = Plan::new(th * tw, c_in, c_out, (mr, nr), false);
            let reference = PER_TASK.with(|p| {
                p.set(true);
                let plan = Plan::new(th * tw, c_in, c_out, (mr, nr), false);
                p.set(false);
                plan
            });
            assert!(!reference.share && reference.kc_max == c_in.div_ceil(c_in.div_ceil(128)));
            let case = (c_in, h, w, c_out);
            assert_eq!(plan.share, plan.groups > 1, "{isa:?} {case:?}: {plan:?}");
            assert!(plan.kc_max < reference.kc_max, "{isa:?} {case:?}: {plan:?}");
            let x = random(&mut rng, 2 * c_in * h * w, 2.0);
            let wt = random(&mut rng, c_out * c_in * 9, 0.5);
            let b = random(&mut rng, c_out, 1.0);
            let pre = (random(&mut rng, c_in, 1.5), random(&mut rng, c_in, 1.0));
            let act = Activation::Silu;
            for form in [Winograd::Only, Winograd::Lazy] {
                let conv = PackedConv::new(&wt, [c_out, c_in, 3, 3], Some(&b), 1, 1, act, isa)
                    .unwrap()
                    .with_winograd(form);
                assert_eq!(
                    conv.path(&conv.geometry(h, w).unwrap(), false),
                    profile::Path::Winograd
                );
                let core = CoreConv::new(conv)
                    .with_prologue(pre.0.clone(), pre.1.clone())
                    .unwrap();
                let run = |per_task: bool| {
                    PER_TASK.set(per_task);
                    let out = core.conv.forward_with(&x, 2, h, w, core.prologue());
                    PER_TASK.set(false);
                    out.unwrap().0
                };
                let (got, want) = (run(false), run(true));
                assert_eq!(
                    bits_differ(&got, &want),
                    0,
                    "{isa:?} {form:?} {case:?}: outputs differ"
                );
                let exact = direct(
                    &x[..c_in * h * w],
                    [c_in, h, w],
                    &wt,
                    [c_out, 3, 3],
                    &b,
                    1,
                    1,
                    act,
                    Some((&pre.0[..], &pre.1[..])),
                );
                assert_close(&got[..c_out * h * w], &exact, || {
                    format!("{isa:?} {form:?} {case:?}")
                });
            }
        }
    }
}

/// A lazy layer on two and three panels of tiles (its weights transformed a block at a time
/// in the weights-outer order, then once for the whole call), its reduction in uneven blocks:
/// bit for bit the per-task transform's output, on a pool of two threads (the plan depends on
/// the threads).
#[test]
fn a_lazy_layer_on_several_panels_gives_the_per_task_outputs_bit_for_bit() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let mut rng = Rng::new(29);
    let (c_in, c_out) = (70, 128);
    for isa in isas() {
        let (mr, nr) = kernel::tile(isa);
        // Two and three rows of tiles, `nr - 2` tiles a row: 2 and 3 panels.
        for (h, order, at_call) in [
            (8, Order::WeightsOuter, false),
            (12, Order::TilesOuter, true),
        ] {
            let w = 4 * (nr - 2);
            let case = format!("{isa:?} {c_in}->{c_out} @{h}x{w}");
            let plan = pool.install(|| Plan::new((h / 4) * (w / 4), c_in, c_out, (mr, nr), true));
            assert_eq!(plan.panels, h / 4, "{case}");
            // The byte counts weigh the same on both vector ISAs (48 / 8 = 24 / 4 lanes).
            if isa != Isa::Portable {
                assert_eq!(
                    (plan.order, plan.at_call),
                    (order, at_call),
                    "{case}: {plan:?}"
                );
            }
            let (x, conv) = random_layer(
                &mut rng,
                (c_in, h, w, c_out, 3, 1, 1),
                Activation::Silu,
                isa,
            );
            let conv = conv.with_winograd(Winograd::Lazy);
            let run = |per_task: bool| {
                pool.install(|| {
                    PER_TASK.set(per_task);
                    let mut out = vec![0.0; c_out * h * w];
                    conv.forward_image(&x, h, w, &mut out).unwrap();
                    PER_TASK.set(false);
                    out
                })
            };
            let (got, want) = (run(false), run(true));
            println!("{case}: {plan:?}");
            assert_eq!(bits_differ(&got, &want), 0, "{case}: outputs differ");
            let exact = direct(
                &x,
                [c_in, h, w],
                &conv.direct_weights().unwrap(),
                [c_out, 3, 3],
                &conv.bias,
                1,
                1,
                Activation::Silu,
                None,
            );
            assert_close(&got, &exact, || case.clone());
        }
    }
}

/// `forward_image_adding` is `out + act(conv(x))` bit for bit, the sum made in Winograd's
/// output transform and, on the other paths, after them: on a map Winograd takes (both forms,
/// a partial panel of tiles), one it does not, a 1x1 layer and a direct 3x3 one (broadcast on
/// AVX-512).
#[test]
fn adding_the_output_to_a_residual_is_writing_it_then_adding() {
    let mut rng = Rng::new(41);
    for isa in isas() {
        for (c_in, c_out, k, h, w, form) in [
            (32, 24, 3, 20, 28, Winograd::Only),
            (32, 24, 3, 20, 28, Winograd::Lazy),
            (16, 40, 3, 6, 7, Winograd::Both),
            (48, 32, 1, 9, 30, Winograd::Off),
            (24, 32, 3, 10, 40, Winograd::Off),
        ] {
            let layer = (c_in, h, w, c_out, k, 1, k / 2);
            let (x, conv) = random_layer(&mut rng, layer, Activation::Silu, isa);
            let conv = conv.with_winograd(form);
            let path = conv.path(&conv.geometry(h, w).unwrap(), false);
            let case = format!("{isa:?} {c_in}->{c_out} k{k} @{h}x{w} {form:?} {path:?}");
            println!("{case}");
            let residual = random(&mut rng, c_out * h * w, 3.0);
            let mut want = vec![0.0; c_out * h * w];
            conv.forward_image(&x, h, w, &mut want).unwrap();
            want.iter_mut().zip(&residual).for_each(|(y, r)| *y += r);
            let mut got = residual.clone();
            conv.forward_image_adding(&x, h, w, &mut got).unwrap();
            assert_eq!(bits_differ(&got, &want), 0, "{case}");
            let mut short = vec![0.0; c_out * h * w - 1];
            assert!(
                conv.forward_image_adding(&x, h, w, &mut short).is_err(),
                "{case}"
            );
        }
    }
}

#[test]
fn winograd_matches_a_direct_convolution_on_every_kernel() {
    // (c_in, h, w, c_out): partial tiles, rows of more than 16 tiles, several reduction
    // blocks, several output-channel groups, several panels of tiles, a single pixel.
    let cases = [
        (5, 1, 1, 3),
        (7, 4, 4, 9),
        (16, 13, 70, 24),
        (130, 9, 11, 17),
        (3, 25, 30, 200),
        (20, 40, 41, 8),
        (9, 6, 5, 16),
    ];
    let mut rng = Rng::new(17);
    for isa in isas() {
        for &(c_in, h, w, c_out) in &cases {
            let forms = [Activation::Identity, Activation::Relu, Activation::Silu]
                .into_iter()
                .flat_map(|act| [(act, Winograd::Only), (act, Winograd::Lazy)]);
            for (act, form) in forms {
                let x = random(&mut rng, 2 * c_in * h * w, 2.0);
                let wt = random(&mut rng, c_out * c_in * 9, 0.5);
                let b = random(&mut rng, c_out, 1.0);
                let pre = (random(&mut rng, c_in, 1.5), random(&mut rng, c_in, 1.0));
                let conv = PackedConv::new(&wt, [c_out, c_in, 3, 3], Some(&b), 1, 1, act, isa)
                    .unwrap()
                    .with_winograd(form);
                // The lazy form transforms the direct weights at each use.
                let lazy = form == Winograd::Lazy;
                assert!(conv.winograd.is_some() != lazy && conv.weights.is_empty() != lazy);
                if lazy && !conv.takes_winograd(h, w) {
                    continue;
                }
                let with_pre = act == Activation::Relu;
                let core = CoreConv::new(conv.clone());
                let core = if with_pre {
                    core.with_prologue(pre.0.clone(), pre.1.clone()).unwrap()
                } else {
                    core
                };
                let (got, oh, ow) = core
                    .conv
                    .forward_with(&x, 2, h, w, core.prologue())
                    .unwrap();
                assert_eq!((oh, ow), (h, w));
                for img in 0..2 {
                    let want = direct(
                        &x[img * c_in * h * w..][..c_in * h * w],
                        [c_in, h, w],
                        &wt,
                        [c_out, 3, 3],
                        &b,
                        1,
                        1,
                        act,
                        with_pre.then_some((&pre.0[..], &pre.1[..])),
                    );
                    let got = &got[img * c_out * h * w..][..c_out * h * w];
                    let case = (c_in, h, w, c_out);
                    assert_close(got, &want, || {
                        format!("{isa:?} {act:?} {form:?} case {case:?}")
                    });
                }
            }
        }
    }
}

#[test]
fn winograd_applies_to_3x3_stride_1_padding_1_only() {
    let a = Activation::Identity;
    let isa = Isa::Portable;
    let w = [0.5f32; 2 * 9];
    for (k, stride, pad, applies) in [(3, 1, 1, true), (3, 2, 1, false), (3, 1, 0, false)] {
        let wt = &w[..2 * k * k];
        let conv = PackedConv::new(wt, [1, 2, k, k], None, stride, pad, a, isa).unwrap();
        assert_eq!(conv.winograd_applies(), applies);
        let conv = conv.with_winograd(Winograd::Only);
        assert_eq!(conv.winograd.is_some(), applies);
        assert_eq!(
            conv.weights.is_empty(),
            applies,
            "direct weights kept where it does not apply"
        );
    }
}

#[test]
fn both_forms_take_winograd_on_large_maps_only() {
    let w = vec![0.25f32; 4 * 3 * 9];
    let conv = PackedConv::new(
        &w,
        [4, 3, 3, 3],
        None,
        1,
        1,
        Activation::Identity,
        Isa::detect(),
    )
    .unwrap();
    assert_eq!(conv.direct_weights().as_deref(), Some(&w[..]));
    let both = conv.clone().with_winograd(Winograd::Both);
    assert!(!both.takes_winograd(8, 8), "4 tiles: direct");
    assert!(both.takes_winograd(40, 40), "100 tiles: Winograd");
    let only = conv.clone().with_winograd(Winograd::Only);
    assert!(only.takes_winograd(1, 1) && only.direct_weights().is_none());
    let lazy = conv.clone().with_winograd(Winograd::Lazy);
    assert!(!lazy.takes_winograd(8, 8) && lazy.takes_winograd(40, 40));
    assert!(lazy.winograd.is_none() && lazy.direct_weights().as_deref() == Some(&w[..]));
    assert!(!conv.with_winograd(Winograd::Off).takes_winograd(40, 40));
}

/// The lazy form's weight transform, a block of input channels at a time (two channels a
/// step, an odd one last), against the whole transform made at load time: each panel's
/// points for channels `k0 .. k0 + kc`, within float rounding (f32 against f64).
#[test]
fn a_weight_panel_transformed_at_use_is_the_load_time_transform() {
    let mut rng = Rng::new(44);
    let (c_out, c_in) = (13, 7);
    let weight = random(&mut rng, c_out * c_in * 9, 1.0);
    for mr in [8, 4] {
        let packed = crate::conv::pack::pack_weights(&weight, c_out, 9 * c_in, mr);
        let whole = winograd::transform_weights(&weight, c_out, c_in, mr);
        for (k0, kc) in [(0, c_in), (2, 5), (3, 3), (6, 1)] {
            for p in 0..c_out.div_ceil(mr) {
                let mut u = vec![f32::NAN; winograd::POINTS * kc * mr];
                winograd::transform_weight_panel(
                    &packed[p * 9 * c_in * mr..],
                    mr,
                    (k0, kc),
                    &mut u,
                );
                for point in 0..winograd::POINTS {
                    for kk in 0..kc {
                        for r in 0..mr {
                            let got = u[(point * kc + kk) * mr + r];
                            let want =
                                whole[((p * winograd::POINTS + point) * c_in + k0 + kk) * mr + r];
                            assert!(
                                (got - want).abs() <= 1e-6 * (1.0 + want.abs()),
                                "mr {mr} block {k0}+{kc} panel {p} point {point} channel {kk} row {r}: {got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}
