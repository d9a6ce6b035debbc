//! The broadcast path against the packed path: the same sums in the same order, so the same
//! outputs bit for bit; and its in-register transpose.

use super::*;
use crate::conv::broadcast::pointwise_rows;
use crate::conv::broadcast::tests::PACKED_ONLY;
use crate::conv::tiles::transpose16;

#[test]
fn the_transpose_moves_lane_j_of_vector_i_to_lane_i_of_vector_j() {
    if !Isa::Avx512.supported() {
        println!("skipped: the transpose is AVX-512's and this CPU has no AVX-512F");
        return;
    }
    use std::arch::x86_64::*;
    let values: Vec<f32> = (0..256).map(|v| v as f32).collect();
    let mut out = [0f32; 256];
    // SAFETY: AVX-512F is present (checked above); loads and stores of 256 floats.
    unsafe {
        let mut m: [__m512; 16] =
            std::array::from_fn(|i| _mm512_loadu_ps(values[16 * i..].as_ptr()));
        transpose16(&mut m);
        for (i, v) in m.iter().enumerate() {
            _mm512_storeu_ps(out[16 * i..].as_mut_ptr(), *v);
        }
    }
    for i in 0..16 {
        for j in 0..16 {
            assert_eq!(
                out[16 * j + i],
                values[16 * i + j],
                "lane {j} of vector {i}"
            );
        }
    }
}

#[test]
fn a_pointwise_layers_pixels_split_into_rows_of_several_of_the_maps() {
    let g = |c_in, h, w, k| Geometry {
        c_in,
        h,
        w,
        kh: k,
        kw: k,
        stride: 1,
        pad: k / 2,
    };
    let rows = |g: Geometry| (g.h, g.w);
    assert_eq!(rows(pointwise_rows(&g(256, 40, 40, 1))), (10, 160));
    assert_eq!(rows(pointwise_rows(&g(128, 80, 80, 1))), (40, 160));
    assert_eq!(rows(pointwise_rows(&g(64, 160, 160, 1))), (160, 160));
    assert_eq!(rows(pointwise_rows(&g(256, 37, 41, 1))), (1, 37 * 41));
    // Small maps: one long row; other kernels as they are.
    assert_eq!(rows(pointwise_rows(&g(512, 20, 20, 1))), (1, 400));
    assert_eq!(rows(pointwise_rows(&g(64, 40, 40, 3))), (40, 40));
}

#[test]
fn it_gives_the_packed_paths_output_bit_for_bit() {
    if !Isa::Avx512.supported() {
        println!("skipped: the broadcast path is AVX-512's and this CPU has no AVX-512F");
        return;
    }
    println!("the AVX-512 broadcast kernel against the packed AVX-512 path");
    // (c_in, h, w, c_out, k, stride, pad): yolov5s's stem and stride-2 layers, stride-1
    // layers, rows that leave last tiles of 4, 8 and 12 (overlapping), borders on every
    // side.
    let cases = [
        (3, 30, 130, 32, 6, 2, 2),
        (16, 17, 129, 64, 3, 2, 1),
        (5, 9, 70, 32, 3, 1, 1),
        (3, 21, 140, 64, 7, 2, 3),
        (9, 8, 68, 32, 5, 1, 0),
        (24, 10, 130, 96, 3, 2, 1),
        (128, 40, 40, 32, 3, 2, 1), // rows of 20: a last tile of 8
        (4, 12, 50, 32, 3, 2, 1),   // rows of 25: a last tile of 4 over 3 columns again
        (200, 7, 11, 64, 1, 1, 0),  // pointwise: tiles across rows
        (192, 36, 50, 64, 1, 1, 0), // pointwise, in rows of two (a last tile of 4)
        (256, 40, 40, 96, 1, 1, 0), // pointwise, in rows of four (yolov5s's 40x40)
        // Read channel-blocked: a partial last block of channels' worth of rows, and a
        // window wider than L1 on NCHW planes.
        (48, 11, 70, 256, 3, 2, 1),
        (256, 9, 40, 256, 3, 2, 1),
    ];
    let mut read_blocked = 0;
    let mut rng = crate::rng::Rng::new(11);
    for &(c_in, h, w, c_out, k, stride, pad) in &cases {
        for act in [Activation::Identity, Activation::Silu] {
            let case = (c_in, h, w, c_out, k, stride, pad);
            let (x, conv) = random_layer(&mut rng, case, act, Isa::Avx512);
            let g = conv.geometry(h, w).unwrap();
            assert!(
                conv.takes_broadcast(&g, false, false),
                "case {c_in} {h}x{w} k{k}"
            );
            read_blocked += conv.reads_blocked(&g) as usize;
            let (ours, ..) = conv.forward(&x, 1, h, w).unwrap();
            PACKED_ONLY.set(true);
            let (packed, ..) = conv.forward(&x, 1, h, w).unwrap();
            PACKED_ONLY.set(false);
            assert!(
                bits_differ(&ours, &packed) == 0,
                "case {c_in} {h}x{w} -> {c_out} k{k} s{stride} {act:?}: outputs differ"
            );
        }
    }
    assert_eq!(
        read_blocked, 4,
        "the last two cases read their input channel-blocked"
    );
}
