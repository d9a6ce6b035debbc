//! The tile kernel against sums in f64, on the emulated unit and, where the CPU has it, on AMX.

use super::*;

fn values(len: usize, seed: u32) -> Vec<f32> {
    let mut s = seed;
    (0..len)
        .map(|_| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            ((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 2.0
        })
        .collect()
}

/// Pairs, and the values bf16 keeps of them (low half first).
type Paired = (Vec<u32>, Vec<f32>);

/// `[kc][MR]` and `[kc][NR]` pairs of random values.
fn operands(kc: usize, seed: u32) -> (Paired, Paired) {
    let pairs = |v: &[f32]| -> Paired {
        let p: Vec<u32> = v
            .chunks_exact(2)
            .map(|c| super::super::pairs::pair(c[0], c[1]))
            .collect();
        let kept = p
            .iter()
            .flat_map(|&p| [f32::from_bits(p << 16), f32::from_bits(p & 0xffff_0000)])
            .collect();
        (p, kept)
    };
    // Pairs along the reduction: row t of a panel holds (value 2t, value 2t+1) per lane.
    let panel = |width: usize, seed: u32| {
        let v = values(2 * kc * width, seed);
        let mut along = vec![0f32; 2 * kc * width];
        for t in 0..kc {
            for l in 0..width {
                along[2 * (t * width + l)] = v[(2 * t) * width + l];
                along[2 * (t * width + l) + 1] = v[(2 * t + 1) * width + l];
            }
        }
        pairs(&along)
    };
    (panel(MR, seed), panel(NR, seed + 1))
}

/// The tile on the emulated unit against sums in f64 of the bf16 values: every shape of
/// partial tile and step, both starts, each activation.
#[test]
fn the_tile_kernel_sums_the_pairs_as_the_f64_reference() {
    run_against_reference(&mut Emulated::default(), "emulated");
    if available() {
        println!("AMX: the hardware tile unit ran too");
        #[cfg(target_arch = "x86_64")]
        run_against_reference(&mut Hardware, "hardware");
    } else {
        println!(
            "skipped on the hardware: no AMX-BF16 here; bf16 runs {}",
            bf16_kernel()
        );
    }
}

fn run_against_reference(unit: &mut impl Tiles, name: &str) {
    for kc in [1, 15, 16, 17, 40, 64] {
        let ((a, av), (b, bv)) = operands(kc, kc as u32);
        let tiles = pack_weights(&a, kc);
        for (rows, cols) in [(MR, NR), (5, 37), (1, 1), (MR, 17)] {
            for act in [Activation::Identity, Activation::Relu, Activation::Silu] {
                for accumulate in [false, true] {
                    let ldc = NR + 3;
                    let before = values(MR * ldc, 99);
                    let mut c = before.clone();
                    let bias = values(MR, 7);
                    let start = if accumulate {
                        Start::Accumulate
                    } else {
                        Start::Bias(&bias)
                    };
                    // SAFETY: the emulation, or AMX where `available` said so; `c` holds
                    // `MR` rows `ldc` apart.
                    unsafe {
                        with_tiles(unit, |u| {
                            tile(
                                u,
                                kc,
                                &tiles,
                                &b,
                                (c.as_mut_ptr(), ldc),
                                (rows, cols),
                                start,
                                act,
                            )
                        })
                    };
                    for r in 0..MR {
                        for col in 0..ldc {
                            let got = c[r * ldc + col];
                            if r >= rows || col >= cols {
                                assert_eq!(got, before[r * ldc + col], "{name}: outside the tile");
                                continue;
                            }
                            let mut sum = if accumulate {
                                before[r * ldc + col]
                            } else {
                                bias[r]
                            } as f64;
                            let mut size = sum.abs();
                            for t in 0..kc {
                                for h in 0..2 {
                                    let p = av[2 * (t * MR + r) + h] as f64
                                        * bv[2 * (t * NR + col) + h] as f64;
                                    sum += p;
                                    size += p.abs();
                                }
                            }
                            let want = match act {
                                Activation::Identity => sum,
                                Activation::Relu => sum.max(0.0),
                                Activation::Silu => sum / (1.0 + (-sum).exp()),
                            };
                            assert!(
                                (got as f64 - want).abs() <= 1e-5 * (1.0 + size),
                                "{name}: kc {kc} {rows}x{cols} {act:?} accumulate {accumulate} \
                                 ({r}, {col}): {got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn weight_tiles_hold_each_channels_consecutive_pairs() {
    let kp = 21;
    let pairs: Vec<u32> = (0..(2 * kp * MR) as u32).map(|i| i + 1).collect();
    let tiles = pack_weights(&pairs, kp);
    let steps = kp.div_ceil(STEP);
    assert_eq!(tiles.len(), 2 * steps * MR * STEP);
    for panel in 0..2 {
        for m in 0..MR {
            for t in 0..steps * STEP {
                let got = tiles[((panel * steps + t / STEP) * MR + m) * STEP + t % STEP];
                let want = if t < kp {
                    pairs[(panel * kp + t) * MR + m]
                } else {
                    0
                };
                assert_eq!(got, want, "panel {panel} channel {m} pair {t}");
            }
        }
    }
}

#[test]
fn the_configuration_is_what_ldtilecfg_takes() {
    let cfg = TileConfig::kernel();
    assert_eq!(size_of::<TileConfig>(), 64);
    // SAFETY: plain bytes of a repr(C) struct.
    let bytes: [u8; 64] = unsafe { std::mem::transmute(cfg) };
    assert_eq!(bytes[0], 1, "palette");
    assert_eq!(
        &bytes[16..18],
        &64u16.to_le_bytes(),
        "tile 0's bytes per row"
    );
    assert_eq!(bytes[48 + 4], STEP as u8, "tile 4's rows");
    assert_eq!(bytes[48 + 3], MR as u8, "tile 3's rows");
    let mut unit = Emulated::default();
    // SAFETY: the emulation.
    unsafe { unit.configure(&cfg) };
}

/// A task begun inside another on the same thread (a pool's stolen work) leaves the tiles
/// configured until the outer task ends, and a guard ends what it began as it drops.
#[test]
fn a_nested_begin_keeps_the_tiles_until_the_outer_end() {
    let configured = || EMULATED.with_borrow(|e| e.configured());
    // SAFETY: the emulation.
    unsafe {
        Unit::Emulated.begin();
        Unit::Emulated.begin();
        Unit::Emulated.end();
    }
    assert!(configured(), "the outer task's tiles stay");
    // SAFETY: as above.
    unsafe { Unit::Emulated.end() };
    assert!(!configured(), "released at the outer end");
    {
        // SAFETY: as above.
        let _outer = unsafe { Unit::Emulated.begun() };
        let inner = unsafe { Unit::Emulated.begun() };
        drop(inner);
        assert!(configured(), "the outer guard's tiles stay");
    }
    assert!(!configured(), "released as the outer guard drops");
}
