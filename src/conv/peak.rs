//! The arithmetic peak of the instructions the core's kernels are built on, measured: threads
//! that each run independent chains of them, nothing loaded or stored. Benchmarks quote a
//! kernel's rate as a fraction of it (a BLAS's sgemm rate is a weaker yardstick: a library
//! that does not know the CPU may run narrower vectors than it has).

use std::hint::black_box;
use std::time::Instant;

/// Multiply-add instructions of one chain step: twelve independent accumulators hide the
/// instruction's latency on two pipes.
const CHAINS: usize = 12;
/// Chain steps per thread and try.
const STEPS: usize = 20_000_000;

/// Which multiply-add a peak is measured for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unit {
    /// f32 fused multiply-adds, `VFMADD231PS` on the widest vectors the f32 kernel uses
    /// (zmm with AVX-512F, ymm with AVX2 and FMA).
    F32,
    /// bf16 pair dot products into f32, `VDPBF16PS` zmm (AVX512_BF16).
    Bf16,
    /// AMX's tile products, `TDPBF16PS` on the pairs kernel's tiles (8 x 16 sums of 16 pairs),
    /// three independent accumulators.
    Amx,
}

impl Unit {
    /// Its name in benchmark logs.
    pub fn name(self) -> &'static str {
        match self {
            Unit::F32 => "f32",
            Unit::Bf16 => "bf16",
            Unit::Amx => "amx",
        }
    }
}

/// GFLOP/s (multiply-adds times two) of `threads` threads each running `unit`'s chains, the
/// best of three tries; `None` where the CPU lacks the instruction.
pub fn gflops(unit: Unit, threads: usize) -> Option<f64> {
    let flop_per_step = match unit {
        Unit::F32 if super::Isa::Avx512.supported() => 2 * 16 * CHAINS,
        Unit::F32 if super::Isa::Avx2.supported() => 2 * 8 * CHAINS,
        Unit::Bf16 if super::pairs::available() => 2 * 32 * CHAINS,
        Unit::Amx if super::amx::available() => super::amx::PEAK_FLOP_PER_STEP,
        _ => return None,
    };
    let threads = threads.max(1);
    let best = (0..3)
        .map(|_| {
            let t = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..threads {
                    s.spawn(|| run(unit));
                }
            });
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    Some((threads * STEPS * flop_per_step) as f64 / best / 1e9)
}

/// One thread's chains.
fn run(unit: Unit) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `gflops` checked the instructions before any thread was started.
    unsafe {
        match unit {
            Unit::F32 if super::Isa::Avx512.supported() => black_box(fma512()),
            Unit::F32 => black_box(fma256()),
            Unit::Bf16 => black_box(dpbf16()),
            Unit::Amx => {
                super::amx::peak_chains(STEPS);
                0.0
            }
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = unit;
}

/// Chains of one instruction on `CHAINS` registers, reduced to one value at the end.
macro_rules! chains {
    ($(#[$attr:meta])* $name:ident, $zero:expr, $step:expr, $sum:expr) => {
        $(#[$attr])*
        unsafe fn $name() -> f32 {
            use std::arch::x86_64::*;
            // SAFETY: register arithmetic and stores to locals only; the instructions were
            // checked by `gflops`.
            #[allow(unused_unsafe)]
            unsafe {
                // Distinct, opaque starting values: chains the compiler cannot merge or fold.
                let mut acc: [_; CHAINS] = std::array::from_fn(|i| $zero(black_box(i as f32)));
                for _ in 0..STEPS {
                    for x in acc.iter_mut() {
                        *x = $step(*x);
                    }
                }
                acc.iter().map(|&x| $sum(x)).sum()
            }
        }
    };
}

chains!(
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fma512,
    _mm512_set1_ps,
    |x| _mm512_fmadd_ps(x, _mm512_set1_ps(0.999_9), _mm512_set1_ps(1e-4)),
    _mm512_reduce_add_ps
);

chains!(
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fma256,
    _mm256_set1_ps,
    |x| _mm256_fmadd_ps(x, _mm256_set1_ps(0.999_9), _mm256_set1_ps(1e-4)),
    |x: __m256| {
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), x);
        lanes.iter().sum::<f32>()
    }
);

chains!(
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bf16")]
    dpbf16,
    _mm512_set1_ps,
    |x| {
        // 0x3f80 is 1.0 in bf16: every product 1, so the sums stay finite.
        let one = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi16(0x3f80));
        _mm512_dpbf16_ps(x, one, one)
    },
    _mm512_reduce_add_ps
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_peak_is_measured_where_the_instruction_exists() {
        let f32_peak = gflops(Unit::F32, 1);
        assert_eq!(
            f32_peak.is_some(),
            super::super::Isa::Avx2.supported() || super::super::Isa::Avx512.supported()
        );
        let bf16_peak = gflops(Unit::Bf16, 1);
        assert_eq!(bf16_peak.is_some(), super::super::pairs::available());
        for p in [f32_peak, bf16_peak].into_iter().flatten() {
            // One core: more than a scalar unit's rate, less than any CPU's.
            assert!(p > 1.0 && p < 10_000.0, "{p} GFLOP/s");
        }
        println!("peak on one thread: f32 {f32_peak:?}, bf16 {bf16_peak:?} GFLOP/s");
    }
}
