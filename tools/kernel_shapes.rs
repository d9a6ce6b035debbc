//! The f32 micro-kernel's inner loop in each tile shape, on data in L1, against the FMA peak:
//! whether a kernel's shape (rows broadcast x vectors loaded per reduction step) limits it, or
//! the memory side does. A standalone program, one thread, AVX-512F:
//!
//! ```text
//! rustc -O -C target-cpu=native tools/kernel_shapes.rs -o /tmp/kernel_shapes && /tmp/kernel_shapes
//! ```
//!
//! Prints, for five rounds, the peak (24 independent FMA chains) and each shape's GFLOP/s and
//! fraction of it: 8x48 (the packed path's tile), 12x32 (the broadcast path's), 6x64, 4x96 and
//! 14x32.

use std::arch::x86_64::*;
use std::time::Instant;

#[target_feature(enable = "avx512f")]
unsafe fn v_rows_cols<const R: usize, const V: usize>(
    a: *const f32,
    b: *const f32,
    k: usize,
    c: *mut f32,
) {
    // acc[r][v] += a[k*R + r] (broadcast) * b[k*16V + 16v]
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        let (mut ap, mut bp) = (a, b);
        for _ in 0..k {
            let bv: [__m512; V] = std::array::from_fn(|v| _mm512_loadu_ps(bp.add(16 * v)));
            for r in 0..R {
                let s = _mm512_set1_ps(*ap.add(r));
                for v in 0..V {
                    acc[r][v] = _mm512_fmadd_ps(s, bv[v], acc[r][v]);
                }
            }
            ap = ap.add(R);
            bp = bp.add(16 * V);
        }
        for r in 0..R {
            for v in 0..V {
                _mm512_storeu_ps(c.add((r * V + v) * 16), acc[r][v]);
            }
        }
    }
}

#[target_feature(enable = "avx512f")]
fn peak(n: usize) -> f32 {
    {
        let mut acc = [_mm512_set1_ps(1.0); 24];
        let m = _mm512_set1_ps(0.999999);
        let a = _mm512_set1_ps(1e-7);
        for _ in 0..n {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_ps(*x, m, a);
            }
        }
        let mut s = _mm512_setzero_ps();
        for x in acc {
            s = _mm512_add_ps(s, x);
        }
        _mm512_reduce_add_ps(s)
    }
}

fn main() {
    let k = 256;
    let a = vec![1.0001f32; k * 16];
    let b = vec![0.9999f32; k * 64];
    let mut c = vec![0f32; 32 * 16];
    let reps = 20000;
    for round in 0..5 {
        let t = Instant::now();
        // SAFETY: the CPU has AVX-512F (the program is built for it).
        let s = unsafe { peak(reps * k) };
        let dt = t.elapsed().as_secs_f64();
        let p = 24.0 * 32.0 * (reps * k) as f64 / dt / 1e9;
        let mut line = format!("round {round} peak {p:.0} GF/s ({s:.1})");
        macro_rules! go {
            ($r:expr, $v:expr, $name:expr) => {{
                let t = Instant::now();
                for _ in 0..reps {
                    unsafe { v_rows_cols::<$r, $v>(a.as_ptr(), b.as_ptr(), k, c.as_mut_ptr()) };
                    std::hint::black_box(&mut c);
                }
                let dt = t.elapsed().as_secs_f64();
                let g = 2.0 * 16.0 * ($r * $v) as f64 * (reps * k) as f64 / dt / 1e9;
                line += &format!(" | {} {:.0} ({:.0}%)", $name, g, 100.0 * g / p);
            }};
        }
        go!(8, 3, "8x48");
        go!(12, 2, "12x32");
        go!(6, 4, "6x64");
        go!(4, 6, "4x96");
        go!(14, 2, "14x32");
        println!("{line}");
    }
}
