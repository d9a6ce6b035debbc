//! Winograd's weight transform `U = G g G^T`, made once at load time, or at use
//! ([`crate::conv::Winograd::Lazy`]: once a call, or a panel and a block of channels at a
//! time), and its inverse.

use rayon::prelude::*;

use super::{ALPHA, Lanes, POINTS};
use crate::conv::{PackedConv, kernel};

/// `G`: the weight transform's rows.
const G: [[f64; 3]; ALPHA] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Transforms `[c_out][c_in][3][3]` weights into `[panel][point][c_in][mr]`: for each panel of
/// `mr` output channels and each point, the `c_in x mr` operand the micro-kernel broadcasts
/// from (channels past `c_out` zero).
pub fn transform_weights(weight: &[f32], c_out: usize, c_in: usize, mr: usize) -> Vec<f32> {
    debug_assert_eq!(weight.len(), c_out * c_in * 9);
    let panels = c_out.div_ceil(mr);
    let mut u = crate::cpu::zeros(panels * POINTS * c_in * mr);
    for co in 0..c_out {
        let (p, r) = (co / mr, co % mr);
        for ci in 0..c_in {
            let g = &weight[(co * c_in + ci) * 9..][..9];
            // G g: 6 x 3, then (G g) G^T: 6 x 6.
            let mut gg = [[0f64; 3]; ALPHA];
            for (i, row) in gg.iter_mut().enumerate() {
                for (b, v) in row.iter_mut().enumerate() {
                    *v = (0..3).map(|a| G[i][a] * g[a * 3 + b] as f64).sum();
                }
            }
            for i in 0..ALPHA {
                for j in 0..ALPHA {
                    let v: f64 = (0..3).map(|b| gg[i][b] * G[j][b]).sum();
                    u[((p * POINTS + i * ALPHA + j) * c_in + ci) * mr + r] = v as f32;
                }
            }
        }
    }
    u
}

/// `H`, the least-squares left inverse of `G` (`(G^T G)^-1 G^T`, so `H G = I`): weights back
/// from their transform.
fn g_left_inverse() -> [[f64; ALPHA]; 3] {
    let mut gtg = [[0f64; 3]; 3];
    for (a, row) in gtg.iter_mut().enumerate() {
        for (b, v) in row.iter_mut().enumerate() {
            *v = G.iter().map(|g| g[a] * g[b]).sum();
        }
    }
    // The inverse of the symmetric 3x3 by its cofactors.
    let c = |i: usize, j: usize| {
        let (r0, r1) = ((i + 1) % 3, (i + 2) % 3);
        let (c0, c1) = ((j + 1) % 3, (j + 2) % 3);
        gtg[r0][c0] * gtg[r1][c1] - gtg[r0][c1] * gtg[r1][c0]
    };
    let det: f64 = (0..3).map(|j| gtg[0][j] * c(0, j)).sum();
    let mut h = [[0f64; ALPHA]; 3];
    for (a, row) in h.iter_mut().enumerate() {
        for (i, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|b| c(b, a) / det * G[i][b]).sum();
        }
    }
    h
}

/// [`transform_weights`] undone: `[c_out][c_in][3][3]` weights from `[panel][point][c_in][mr]`,
/// `g = H U H^T` in f64. `U` holds the transform rounded to f32, so these are the original
/// weights to float rounding, not bit for bit.
pub fn untransform_weights(u: &[f32], c_out: usize, c_in: usize, mr: usize) -> Vec<f32> {
    debug_assert!(u.len() >= c_out.div_ceil(mr) * POINTS * c_in * mr);
    let h = g_left_inverse();
    let mut weight = vec![0f32; c_out * c_in * 9];
    for co in 0..c_out {
        let (p, r) = (co / mr, co % mr);
        for ci in 0..c_in {
            let at = |i: usize, j: usize| u[((p * POINTS + i * ALPHA + j) * c_in + ci) * mr + r];
            // H U: 3 x 6, then (H U) H^T: 3 x 3.
            let mut hu = [[0f64; ALPHA]; 3];
            for (a, row) in hu.iter_mut().enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    *v = (0..ALPHA).map(|i| h[a][i] * at(i, j) as f64).sum();
                }
            }
            let g = &mut weight[(co * c_in + ci) * 9..][..9];
            for a in 0..3 {
                for b in 0..3 {
                    g[a * 3 + b] = (0..ALPHA).map(|j| hu[a][j] * h[b][j]).sum::<f64>() as f32;
                }
            }
        }
    }
    weight
}

/// `G` applied to three values (a column, then a row, of a kernel), in f32: the transform of
/// [`transform_weight_panel`].
#[inline(always)]
fn g3<T: Lanes>(d: [T; 3]) -> [T; ALPHA] {
    let s = d[0].add(d[2]);
    let t = d[0].scale(1.0 / 24.0).add(d[2].scale(1.0 / 6.0));
    let u = d[1].scale(1.0 / 12.0);
    [
        d[0].scale(0.25),
        s.add(d[1]).scale(-1.0 / 6.0),
        s.sub(d[1]).scale(-1.0 / 6.0),
        t.add(u),
        t.sub(u),
        d[2],
    ]
}

/// `G g G^T` for input channels `k0 .. k0 + kc` of one panel of direct weights (`[c_in][3][3]
/// [mr]`, as the direct convolution packs them) into `out` as `[point][kc][mr]`: the operands
/// of the point GEMMs, made at use ([`super::Winograd::Lazy`]). In f32, so within a few units
/// of rounding of [`transform_weights`].
pub fn transform_weight_panel(panel: &[f32], mr: usize, (k0, kc): (usize, usize), out: &mut [f32]) {
    assert!(panel.len() >= (k0 + kc) * 9 * mr && out.len() >= POINTS * kc * mr);
    // Compiled for the widest vectors the CPU has: two channels' taps at once (16 or 8 lanes).
    crate::cpu::multiversion(
        #[inline(always)]
        || match mr {
            8 => weight_panel::<8, 16>(panel, k0, kc, out),
            4 => weight_panel::<4, 8>(panel, k0, kc, out),
            _ => unreachable!("the micro-kernels are 4 or 8 rows tall"),
        },
    )
}

/// [`transform_weight_panel`] a step of `L / MR` channels at a time, whose outputs lie side by
/// side (`[point][kc][mr]`), the last channels one at a time.
#[inline(always)]
fn weight_panel<const MR: usize, const L: usize>(
    panel: &[f32],
    k0: usize,
    kc: usize,
    out: &mut [f32],
) {
    let mut kk = 0;
    while kk < kc {
        if kk + L / MR <= kc {
            weight_channels::<MR, L>(panel, k0 + kk, (kk, kc), out);
            kk += L / MR;
        } else {
            weight_channels::<MR, MR>(panel, k0 + kk, (kk, kc), out);
            kk += 1;
        }
    }
}

/// `G g G^T` of the `L / MR` channels from `c` of a weight panel, into their slots `kk ..` of
/// `out`'s `kc` a point.
#[inline(always)]
fn weight_channels<const MR: usize, const L: usize>(
    panel: &[f32],
    c: usize,
    (kk, kc): (usize, usize),
    out: &mut [f32],
) {
    let tap = |t: usize| -> [f32; L] {
        let mut v = [0.0; L];
        for (i, lanes) in v.chunks_exact_mut(MR).enumerate() {
            lanes.copy_from_slice(&panel[((c + i) * 9 + t) * MR..][..MR]);
        }
        v
    };
    let mut cols = [[[0.0; L]; ALPHA]; 3];
    for (x, col) in cols.iter_mut().enumerate() {
        *col = g3([tap(x), tap(3 + x), tap(6 + x)]);
    }
    for i in 0..ALPHA {
        let row = g3([cols[0][i], cols[1][i], cols[2][i]]);
        for (j, v) in row.iter().enumerate() {
            out[((i * ALPHA + j) * kc + kk) * MR..][..L].copy_from_slice(v);
        }
    }
}

impl PackedConv {
    /// The lazy form's weight panel `i` (output channels `i * mr ..`), input channels
    /// `k0 .. k0 + kc`, transformed into `u` as `[point][kc][mr]` ([`transform_weight_panel`]).
    pub(in crate::conv) fn transform_lazy_panel(
        &self,
        i: usize,
        (k0, kc): (usize, usize),
        u: &mut [f32],
    ) {
        let mr = kernel::tile(self.isa).0;
        let k = 9 * self.c_in;
        transform_weight_panel(&self.weights[i * k * mr..][..k * mr], mr, (k0, kc), u);
    }

    /// The lazy form's weights transformed once for a call on several panels of tiles
    /// ([`super::call::Plan::at_call`]), as `[panel][point][c_in][mr]`: the same f32
    /// arithmetic as at use, so the same output.
    pub(in crate::conv) fn weights_at_call(&self) -> Vec<f32> {
        let mr = kernel::tile(self.isa).0;
        let per_panel = POINTS * self.c_in * mr;
        let mut u = vec![0.0; self.c_out.div_ceil(mr) * per_panel];
        u.par_chunks_mut(per_panel)
            .enumerate()
            .for_each(|(i, u)| self.transform_lazy_panel(i, (0, self.c_in), u));
        u
    }
}
