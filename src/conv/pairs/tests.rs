//! The pairs kernel against the direct sums of the rounded values.

use super::*;

/// Seeded values rounded to bf16.
fn values(len: usize, seed: u32) -> Vec<f32> {
    let mut state = seed.wrapping_mul(0x9e37_79b9) | 1;
    let v: Vec<f32> = (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
        })
        .collect();
    super::super::bf16::rounded(&v)
}

#[test]
fn pairs_match_the_direct_sums_across_blocks_edges_and_strides() {
    if !available() {
        eprintln!("skipped: no AVX512_BF16 here");
        return;
    }
    // Several reduction blocks with an odd depth, partial row and column panels, a
    // transposed left operand (the input gradient's weights) and a strided right one.
    for (m, n, depth, transposed, accumulate) in [
        (19, 101, 2 * KC * 2 + 37, false, false),
        (8, 48, 2, true, true),
        (3, 7, 1, false, true),
        (64, 200, 513, true, false),
    ] {
        let a = values(m * depth, 1);
        let b = values(depth * n * 2, 2);
        let lhs = if transposed {
            View {
                data: &a,
                row_stride: 1,
                col_stride: m,
            }
        } else {
            View {
                data: &a,
                row_stride: depth,
                col_stride: 1,
            }
        };
        // Every other column of a 2n-wide matrix.
        let rhs = View {
            data: &b,
            row_stride: 2 * n,
            col_stride: 2,
        };
        let start = values(m * n, 3);
        let mut got = start.clone();
        matmul(&mut got, m, n, depth, lhs, rhs, accumulate);
        for i in 0..m {
            for j in 0..n {
                let mut want = if accumulate {
                    start[i * n + j] as f64
                } else {
                    0.0
                };
                for d in 0..depth {
                    let l = a[i * lhs.row_stride + d * lhs.col_stride] as f64;
                    want += l * b[d * rhs.row_stride + j * rhs.col_stride] as f64;
                }
                let e = (got[i * n + j] as f64 - want).abs();
                assert!(
                    e < 1e-4,
                    "{m}x{n}x{depth}: ({i}, {j}) {} against {want}",
                    got[i * n + j]
                );
            }
        }
    }
}
