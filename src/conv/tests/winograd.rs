//! Winograd's plan against the per-task transform: the input transformed once for all the
//! groups of output channels, and the smaller reduction blocks of tasks with few outputs,
//! give the same output bit for bit (the same products, summed in the same order).

use super::*;
use crate::conv::winograd::{
    self,
    call::{Plan, tests::PER_TASK},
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
            let plan = Plan::new(th * tw, c_in, c_out, (mr, nr));
            let reference = PER_TASK.with(|p| {
                p.set(true);
                let plan = Plan::new(th * tw, c_in, c_out, (mr, nr));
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
                let differ = got
                    .iter()
                    .zip(&want)
                    .filter(|(a, b)| a.to_bits() != b.to_bits());
                assert_eq!(
                    differ.count(),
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
            let differ = got
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() != b.to_bits());
            assert_eq!(differ.count(), 0, "{case}");
            let mut short = vec![0.0; c_out * h * w - 1];
            assert!(
                conv.forward_image_adding(&x, h, w, &mut short).is_err(),
                "{case}"
            );
        }
    }
}
