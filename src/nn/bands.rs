//! The generator's bottleneck and refinement a band of rows at a time on the CPU core
//! ([`chain_in_bands`]): their widest maps (a bottleneck's 1x1 output, the refinement's
//! concatenation and first output, at the frame's full or half resolution) never exist whole.
//! Each gives what its block's burn operations give, to float rounding (tested in the blocks'
//! modules), and `None` off the CPU backend or where the shapes do not chain; a core error
//! here is a bug in the block: it panics.

use std::ops::Range;

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::conv::{CoreConv, PACKED_FITS};
use crate::cpu::{
    copy_over_threads, leaky_relu_in_place, on_core, tanh_in_place, with_host_values,
};

/// The most bytes of one stage's output over a band of rows ([`chain_in_bands`]).
const BAND_BYTES: usize = 8 << 20;

/// A stage of [`chain_in_bands`]: a convolution and what is applied to its output in place.
pub type Stage<'a> = (&'a CoreConv, Option<&'a (dyn Fn(&mut [f32]) + Sync)>);

/// The generator's bottleneck, `cat(x, conv2(conv1(x)))` with conv1 a 1x1 and conv2 a 3x3, in
/// one output buffer (`x` copied into its leading channels, conv2's output after them), over
/// bands of rows ([`chain_in_bands`]): conv1's wide output (four times conv2's channels) is
/// never made for the whole map. `None` off the CPU backend or where the shapes do not chain.
pub fn bottleneck(conv1: &CoreConv, conv2: &CoreConv, x: &Tensor<4>) -> Option<Tensor<4>> {
    bottleneck_in_bands(conv1, conv2, x, BAND_BYTES)
}

/// [`bottleneck`] with bands of at most `band_bytes` a stage.
pub(crate) fn bottleneck_in_bands(
    conv1: &CoreConv,
    conv2: &CoreConv,
    x: &Tensor<4>,
    band_bytes: usize,
) -> Option<Tensor<4>> {
    if !on_core(x) {
        return None;
    }
    let [n, c, h, w] = x.dims();
    let (hw, total) = (h * w, c + conv2.c_out());
    if hw * c == 0 {
        return None;
    }
    let mut out = crate::cpu::zeroed(n * total * hw);
    let stages: [Stage; 2] = [(conv1, None), (conv2, None)];
    with_host_values(x, |v| {
        for (dst, src) in out.chunks_exact_mut(total * hw).zip(v.chunks_exact(c * hw)) {
            let (copy, y) = dst.split_at_mut(c * hw);
            copy_over_threads(copy, src);
            chain_in_bands(&[src], (h, w), &stages, y, band_bytes)?;
        }
        Some(())
    })??;
    Some(Tensor::from_data(
        TensorData::new(out, [n, total, h, w]),
        &x.device(),
    ))
}

/// The generator's refinement, `tanh(refout(leaky(conv_refin(cat(features, x)))))`, over
/// bands of rows ([`chain_in_bands`]): neither the concatenation nor conv_refin's output is
/// made for the whole map, the two largest buffers of a full-resolution frame. `None` off the
/// CPU backend or where the shapes do not chain.
pub fn refinement(
    conv_refin: &CoreConv,
    refout: &CoreConv,
    slope: f32,
    features: &Tensor<4>,
    x: &Tensor<4>,
) -> Option<Tensor<4>> {
    refinement_in_bands(conv_refin, refout, slope, (features, x), BAND_BYTES)
}

/// [`refinement`] with bands of at most `band_bytes` a stage.
pub(crate) fn refinement_in_bands(
    conv_refin: &CoreConv,
    refout: &CoreConv,
    slope: f32,
    (features, x): (&Tensor<4>, &Tensor<4>),
    band_bytes: usize,
) -> Option<Tensor<4>> {
    let ([n, cf, h, w], [nx, cx, hx, wx]) = (features.dims(), x.dims());
    if !on_core(features) || !on_core(x) || (n, h, w) != (nx, hx, wx) || h * w * cf * cx == 0 {
        return None;
    }
    let hw = h * w;
    let leaky = move |v: &mut [f32]| leaky_relu_in_place(v, slope);
    let stages: [Stage; 2] = [(conv_refin, Some(&leaky)), (refout, Some(&tanh_in_place))];
    let c_out = refout.c_out();
    let mut out = crate::cpu::zeroed(n * c_out * hw);
    with_host_values(features, |f| {
        with_host_values(x, |xv| {
            let images = f.chunks_exact(cf * hw).zip(xv.chunks_exact(cx * hw));
            for (dst, (f, xv)) in out.chunks_exact_mut(c_out * hw).zip(images) {
                chain_in_bands(&[f, xv], (h, w), &stages, dst, band_bytes)?;
            }
            Some(())
        })
    })???;
    Some(Tensor::from_data(
        TensorData::new(out, [n, c_out, h, w]),
        &x.device(),
    ))
}

/// Stride-1 convolutions that keep the map's size (odd kernels, padding half the kernel), one
/// after the other, each with its map, over one image whose channels are those of `inputs`
/// one after the other (`[c][h][w]` each), into `out` (`[c_out][h][w]` of the last): a band
/// of rows at a time, each band read with the rows the stages' kernels reach beyond it, so no
/// stage's output is made for the whole map (a band of each at most `band_bytes`, 8 rows at
/// least): a single input's band read where it lies where the first stage is pointwise and
/// runs on a direct path, copied out otherwise. The same values as the stages over the whole
/// map to float rounding (a band's Winograd tiles start at its first row). `None` where the
/// stages do not chain or the map is empty.
pub fn chain_in_bands(
    inputs: &[&[f32]],
    (h, w): (usize, usize),
    stages: &[Stage],
    out: &mut [f32],
    band_bytes: usize,
) -> Option<()> {
    let hw = h * w;
    if hw == 0 || inputs.iter().any(|v| v.len() % hw != 0) {
        return None;
    }
    let mut c = inputs.iter().map(|v| v.len() / hw).sum::<usize>();
    let mut halo = 0;
    let mut widest = 0;
    for (conv, _) in stages {
        let g = conv.packed().geometry(h, w).ok()?;
        let same = g.stride == 1 && g.kh == g.kw && g.kh % 2 == 1 && g.pad == g.kh / 2;
        if !same || conv.c_in() != c {
            return None;
        }
        halo += g.pad;
        c = conv.c_out();
        widest = widest.max(c);
    }
    if out.len() != c * hw {
        return None;
    }
    // Rows of a band with its halos: a multiple of Winograd's 4-row tiles.
    let rows = (band_bytes / (4 * widest * w).max(1)).max(8 + 2 * halo) / 4 * 4;
    // Bands of about equal height (no sliver of a last band), each with its halos a whole
    // number of tiles where that stays within `rows`.
    let step = if rows >= h {
        h
    } else {
        let most = rows - 2 * halo;
        let even = h.div_ceil(h.div_ceil(most));
        (even + 2 * halo).next_multiple_of(4).min(rows) - 2 * halo
    };
    let mut band = Vec::new();
    for r0 in (0..h).step_by(step.max(1)) {
        let r1 = (r0 + step).min(h);
        let (a0, a1) = (r0.saturating_sub(halo), (r1 + halo).min(h));
        // One band over the whole map: a single input is read where it lies, and the last
        // stage writes into `out` itself.
        let whole = (a0, a1) == (0, h);
        // A single input's band is read where it lies by a pointwise first stage (no copy
        // of the band), and copied out for any other.
        let mut y = match (inputs, stages.first()) {
            ([input], Some((conv, map))) if !whole => {
                pointwise_band(conv, input, (a0..a1, w)).map(|mut made| {
                    if let Some(map) = map {
                        map(&mut made);
                    }
                    made
                })
            }
            _ => None,
        };
        let done = usize::from(y.is_some());
        let first = match inputs {
            _ if done > 0 => &[][..],
            [input] if whole => input,
            _ => {
                // Each plane's band copied by its own task: a frame's bands are tens of MB.
                let planes: Vec<&[f32]> = inputs.iter().flat_map(|v| v.chunks_exact(hw)).collect();
                let len = (a1 - a0) * w;
                band.clear();
                band.reserve(planes.len() * len);
                band.spare_capacity_mut()[..planes.len() * len]
                    .par_chunks_mut(len)
                    .zip(&planes)
                    .for_each(|(dst, plane)| {
                        for (d, s) in dst.iter_mut().zip(&plane[a0 * w..a1 * w]) {
                            d.write(*s);
                        }
                    });
                // SAFETY: the tasks wrote every plane's band above.
                unsafe { band.set_len(planes.len() * len) };
                &band[..]
            }
        };
        for (i, (conv, map)) in stages.iter().enumerate().skip(done) {
            let input = y.as_deref().unwrap_or(first);
            if whole && i + 1 == stages.len() {
                conv.forward_image(input, h, w, out).expect(PACKED_FITS);
                if let Some(map) = map {
                    map(out);
                }
                return Some(());
            }
            let (mut next, _, _) = conv.forward_host(input, 1, a1 - a0, w).expect(PACKED_FITS);
            if let Some(map) = map {
                map(&mut next);
            }
            y = Some(next);
        }
        let y = y?;
        let (skip, len) = ((r0 - a0) * w, (r1 - r0) * w);
        for (plane, rows) in out.chunks_exact_mut(hw).zip(y.chunks_exact((a1 - a0) * w)) {
            plane[r0 * w..r1 * w].copy_from_slice(&rows[skip..skip + len]);
        }
    }
    Some(())
}

/// A pointwise layer over the rows `rows` of an image `x` (`[c][h][w]`, rows `w` long), read
/// where they lie: its output band `[c_out][rows][w]`, the same values as the layer on a copy
/// of the band; `None` where the layer is not pointwise or takes a path that reads whole
/// planes only.
pub(crate) fn pointwise_band(
    conv: &CoreConv,
    x: &[f32],
    (rows, w): (Range<usize>, usize),
) -> Option<Vec<f32>> {
    let plane = x.len() / conv.c_in().max(1);
    let pointwise = conv
        .packed()
        .geometry(1, plane)
        .is_ok_and(|g| g.is_pointwise());
    let pixels = rows.len() * w;
    if !pointwise || pixels == 0 || rows.end * w > plane {
        return None;
    }
    let mut made = Vec::with_capacity(conv.c_out() * pixels);
    // SAFETY: `made`'s capacity holds the layer's planes of the band, which the call writes
    // whole where it returns true.
    let wrote = unsafe {
        conv.forward_pointwise_planes(
            (&x[rows.start * w..], plane),
            pixels,
            (made.as_mut_ptr(), pixels),
        )
    };
    if !wrote.expect(PACKED_FITS) {
        return None;
    }
    // SAFETY: written whole above.
    unsafe { made.set_len(conv.c_out() * pixels) };
    Some(made)
}
