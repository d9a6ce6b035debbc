//! The packed path's pixel panels packed once for all of a call's groups of output channels
//! against packing them in each task: the same panels, so the same output bit for bit.

use super::*;
use crate::conv::broadcast::tests::PACKED_ONLY;
use crate::conv::run::tests::{PER_TASK_PACKING, SHARED_PACKING};

#[test]
fn pixels_packed_once_for_all_groups_give_the_per_task_outputs_bit_for_bit() {
    // (c_in, h, w, c_out, k, stride, pad, bf16, prologue): small maps (several groups of
    // output channels per pixel block): stride 2 with a partial pixel panel, a reduction of
    // several blocks and a partial channel panel, a 1x1 layer with a prologue (so not read in
    // place), and in bf16 a stride-2 layer (f32 panels paired) and a 1x1 layer (rows paired
    // in place).
    let cases = [
        (64, 20, 20, 64, 3, 2, 1, false, false),
        (256, 12, 12, 40, 3, 2, 1, false, false),
        (130, 9, 9, 24, 1, 1, 0, false, true),
        (96, 20, 20, 48, 3, 2, 1, true, false),
        (200, 8, 8, 64, 1, 1, 0, true, false),
    ];
    let mut rng = Rng::new(29);
    let bf16 = crate::conv::bf16::rounded;
    for isa in isas() {
        println!("{isa:?}");
        for (c_in, h, w, c_out, k, stride, pad, in_bf16, with_pre) in cases {
            let case = (c_in, h, w, c_out, k, stride, in_bf16, with_pre);
            let x = bf16(&random(&mut rng, 2 * c_in * h * w, 2.0));
            let wt = bf16(&random(&mut rng, c_out * c_in * k * k, 0.5));
            let b = random(&mut rng, c_out, 1.0);
            let pre = (random(&mut rng, c_in, 1.5), random(&mut rng, c_in, 1.0));
            let act = Activation::Silu;
            let operands = if in_bf16 {
                Operands::Bf16
            } else {
                Operands::F32
            };
            let conv = PackedConv::new(&wt, [c_out, c_in, k, k], Some(&b), stride, pad, act, isa)
                .unwrap()
                .with_operands(operands);
            let core = CoreConv::new(conv);
            let core = if with_pre {
                core.with_prologue(pre.0.clone(), pre.1.clone()).unwrap()
            } else {
                core
            };
            let run = |per_task: bool| {
                PACKED_ONLY.set(true);
                PER_TASK_PACKING.set(per_task);
                let before = SHARED_PACKING.get();
                let out = core.conv.forward_with(&x, 2, h, w, core.prologue());
                PER_TASK_PACKING.set(false);
                PACKED_ONLY.set(false);
                (out.unwrap().0, SHARED_PACKING.get() - before)
            };
            let ((got, shared), (want, _)) = (run(false), run(true));
            if isa == Isa::Avx512 {
                assert_eq!(shared, 2, "{case:?}: both images pack once for all groups");
            }
            let differ = got
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() != b.to_bits());
            assert_eq!(differ.count(), 0, "{isa:?} {case:?}: outputs differ");
        }
    }
}
