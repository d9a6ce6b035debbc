//! bf16 products for training ([`Precision::Bf16`](crate::precision::Precision::Bf16)): the
//! operands of a convolution rounded to bf16, to nearest with ties to even as the hardware's
//! conversions do, and kept in f32. The product of two bf16 values is exact in f32 (8 + 8
//! bits of mantissa), so every kernel that sums such products in f32 computes what a bf16
//! kernel with f32 accumulation computes, up to the order of the sums. No burn type appears here.

use rayon::prelude::*;

/// Values a parallel task rounds at a time.
const CHUNK: usize = 1 << 14;

/// `v` rounded to the nearest bf16 (ties to even), as an f32. NaNs stay NaN (quiet), infinities
/// and zeros as they are; finite values too large round to infinity, as the conversion does.
#[inline(always)]
pub fn round(v: f32) -> f32 {
    let bits = v.to_bits();
    if v.is_nan() {
        return f32::from_bits((bits | 0x0040_0000) & 0xffff_0000);
    }
    let lsb = (bits >> 16) & 1;
    f32::from_bits(bits.wrapping_add(0x7fff + lsb) & 0xffff_0000)
}

/// The bf16 bits of `v` rounded to nearest, ties to even (exact for a bf16 value: the top half
/// of its f32 bits).
#[inline(always)]
pub fn bits(v: f32) -> u32 {
    round(v).to_bits() >> 16
}

/// `values` rounded to bf16 ([`round`]), over threads, into a buffer written once (never
/// zeroed first: this pass runs over every operand of a bf16 step).
pub fn rounded(values: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(values.len());
    out.spare_capacity_mut()[..values.len()]
        .par_chunks_mut(CHUNK)
        .zip(values.par_chunks(CHUNK))
        .for_each(|(dst, src)| {
            crate::cpu::multiversion(
                #[inline(always)]
                || {
                    for (d, &s) in dst.iter_mut().zip(src) {
                        d.write(round(s));
                    }
                },
            )
        });
    // SAFETY: the chunks above cover the first `values.len()` elements, each written once.
    unsafe { out.set_len(values.len()) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_to_nearest_even_as_the_half_crate_rounds() {
        let mut values = vec![
            0.0,
            -0.0,
            1.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN_POSITIVE,
            1e-40,
            // Exactly between two bf16 values, the lower one even, then the upper one even.
            f32::from_bits(0x3f80_8000),
            f32::from_bits(0x3f81_8000),
            f32::from_bits(0x3f80_8001),
        ];
        let mut state = 0x1234_5678u32;
        for _ in 0..100_000 {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            values.push(f32::from_bits(state));
        }
        let got = rounded(&values);
        for (&v, &r) in values.iter().zip(&got) {
            let want = half::bf16::from_f32(v).to_f32();
            if v.is_nan() {
                assert!(r.is_nan(), "{v:e}");
            } else {
                assert_eq!(r.to_bits(), want.to_bits(), "{v:e} ({:#x})", v.to_bits());
            }
        }
        assert_eq!(round(f32::from_bits(0x3f80_8000)).to_bits(), 0x3f80_0000);
        assert_eq!(round(f32::from_bits(0x3f81_8000)).to_bits(), 0x3f82_0000);
    }
}
