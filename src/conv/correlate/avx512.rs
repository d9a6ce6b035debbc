//! The weight gradient's AVX-512 kernels (`conv::correlate`): the 16 x 16 transpose of the
//! output gradient and the outer-product blocks, in f32 and on bf16 pairs.

use std::arch::x86_64::*;

use super::{Band, LANES};

/// Sixteen rows of sixteen floats from `src` (rows `lds` apart) written transposed to
/// `dst` (rows `ldd` apart): four rounds of shuffles within registers.
///
/// # Safety
/// AVX-512F must be there; `src` valid for 16 reads of 16 floats `lds` apart, `dst` for 16
/// writes of 16 floats `ldd` apart.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn transpose16(src: *const f32, lds: usize, dst: *mut f32, ldd: usize) {
    // SAFETY: the caller's contract bounds every pointer below.
    unsafe {
        let r: [__m512; 16] = std::array::from_fn(|i| _mm512_loadu_ps(src.add(i * lds)));
        // Pairs of rows interleaved by single floats, then by pairs of floats (as f64).
        let t: [__m512; 16] = std::array::from_fn(|i| {
            let (a, b) = (r[i & !1], r[i | 1]);
            if i % 2 == 0 {
                _mm512_unpacklo_ps(a, b)
            } else {
                _mm512_unpackhi_ps(a, b)
            }
        });
        let r: [__m512; 16] = std::array::from_fn(|i| {
            let base = i & !3;
            let (a, b) = (
                _mm512_castps_pd(t[base + ((i >> 1) & 1)]),
                _mm512_castps_pd(t[base + 2 + ((i >> 1) & 1)]),
            );
            _mm512_castpd_ps(if i % 2 == 0 {
                _mm512_unpacklo_pd(a, b)
            } else {
                _mm512_unpackhi_pd(a, b)
            })
        });
        // Then by 128-bit lanes: even lanes of two registers (0x88), odd ones (0xdd).
        let t: [__m512; 16] = std::array::from_fn(|i| {
            let j = (i & 8) | (i & 3);
            if i & 4 == 0 {
                _mm512_shuffle_f32x4::<0x88>(r[j], r[j + 4])
            } else {
                _mm512_shuffle_f32x4::<0xdd>(r[j], r[j + 4])
            }
        });
        let r: [__m512; 16] = std::array::from_fn(|i| {
            let j = i & 7;
            if i & 8 == 0 {
                _mm512_shuffle_f32x4::<0x88>(t[j], t[j + 8])
            } else {
                _mm512_shuffle_f32x4::<0xdd>(t[j], t[j + 8])
            }
        });
        for (i, v) in r.iter().enumerate() {
            _mm512_storeu_ps(dst.add(i * ldd), *v);
        }
    }
}

/// A block's sums: zero, or (`started`) the `NC` rows of `NV` vectors at `acc`, `ld` apart.
///
/// # Safety
/// AVX-512F must be there; with `started`, `acc` valid for those reads.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn start_sums<const NV: usize, const NC: usize>(
    (acc, ld): (*mut f32, usize),
    started: bool,
) -> [[__m512; NV]; NC] {
    // SAFETY: the caller's contract.
    unsafe {
        let mut sums = [[_mm512_setzero_ps(); NV]; NC];
        if started {
            for (c, row) in sums.iter_mut().enumerate() {
                for (v, s) in row.iter_mut().enumerate() {
                    *s = _mm512_loadu_ps(acc.add(c * ld + v * LANES));
                }
            }
        }
        sums
    }
}

/// Writes a block's sums back to `acc` (rows `ld` apart).
///
/// # Safety
/// AVX-512F must be there; `acc` valid for `NC` rows of `NV` vectors, `ld` apart.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store_sums<const NV: usize, const NC: usize>(
    (acc, ld): (*mut f32, usize),
    sums: &[[__m512; NV]; NC],
) {
    // SAFETY: the caller's contract.
    unsafe {
        for (c, row) in sums.iter().enumerate() {
            for (v, s) in row.iter().enumerate() {
                _mm512_storeu_ps(acc.add(c * ld + v * LANES), *s);
            }
        }
    }
}

/// `acc[c][v] (+)= sum over the band's pixels of gyt[p][v] * x[c][p]`: `NV` vectors of
/// output channels by `NC` columns, in registers.
///
/// # Safety
/// AVX-512F must be there; `band.gyt` valid for `rows * ow` pixels of `cv` floats (the
/// first `NV * 16` of each read), each of the first `NC` column rows for `(rows - 1) * wq +
/// ow` reads, and `acc` for `NC` rows of `NV * 16` floats, `ld` apart.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn block<const NV: usize, const NC: usize>(
    band: &Band,
    (acc, ld): (*mut f32, usize),
    started: bool,
) {
    // SAFETY: the caller's contract bounds every pointer below.
    unsafe {
        let mut sums = start_sums::<NV, NC>((acc, ld), started);
        for oy in 0..band.rows {
            let (g, xo) = (band.gyt.add(oy * band.row_len * band.cv), oy * band.wq);
            for ox in 0..band.row_len {
                let gp = g.add(ox * band.cv);
                let gv: [__m512; NV] = std::array::from_fn(|v| _mm512_load_ps(gp.add(v * LANES)));
                for (row, p) in sums.iter_mut().zip(&band.x) {
                    let b = _mm512_set1_ps(*(*p as *const f32).add(xo + ox));
                    for (s, &gv) in row.iter_mut().zip(&gv) {
                        *s = _mm512_fmadd_ps(gv, b, *s);
                    }
                }
            }
        }
        store_sums((acc, ld), &sums);
    }
}

/// [`block`] in bf16: `acc[c][v] (+)= sum over the band's pixel pairs of gyt[q][v] .
/// x[c][2q, 2q + 1]`, the gradient's lanes pairs of bf16, the column rows bf16 values, two
/// products per lane and instruction (`VDPBF16PS`), the sums in f32.
///
/// # Safety
/// AVX-512F and AVX512_BF16 must be there; `band.gyt` valid for `rows * row_len` pairs of
/// `cv` lanes (the first `NV * 16` of each read, 64-byte aligned), each of the first `NC`
/// column rows for `(rows - 1) * wq + 2 * row_len` bf16 reads, and `acc` for `NC` rows of
/// `NV * 16` floats, `ld` apart.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn block_bf16<const NV: usize, const NC: usize>(
    band: &Band,
    (acc, ld): (*mut f32, usize),
    started: bool,
) {
    // SAFETY: the caller's contract bounds every pointer below; __m512i and __m512bh are
    // the same 64 bytes.
    unsafe {
        let mut sums = start_sums::<NV, NC>((acc, ld), started);
        for oy in 0..band.rows {
            let (g, xo) = (band.gyt.add(oy * band.row_len * band.cv), oy * band.wq);
            for q in 0..band.row_len {
                let gp = g.add(q * band.cv);
                let gv: [__m512bh; NV] = std::array::from_fn(|v| {
                    std::mem::transmute::<__m512, __m512bh>(_mm512_load_ps(gp.add(v * LANES)))
                });
                for (row, p) in sums.iter_mut().zip(&band.x) {
                    let pair = (*p as *const u16).add(xo + 2 * q) as *const i32;
                    let b = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(
                        pair.read_unaligned(),
                    ));
                    for (s, &gv) in row.iter_mut().zip(&gv) {
                        *s = _mm512_dpbf16_ps(*s, gv, b);
                    }
                }
            }
        }
        store_sums((acc, ld), &sums);
    }
}
