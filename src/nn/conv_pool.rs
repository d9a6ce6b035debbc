//! A convolution and the max pool after it, a band of rows at a time on the CPU core: the
//! convolution's output, the generator's widest map (its stem's), is pooled as each band of it
//! is made and never exists whole. The same values as the two operations, bit for bit (tested
//! in the generator's module, on its stem).

use std::ops::Range;

use burn::nn::pool::MaxPool2d;
use burn::tensor::{Tensor, TensorData};

use crate::conv::{CoreConv, PACKED_FITS};
use crate::cpu::{OutPtr, on_core, with_host_values};
use crate::ops::MaxPoolRows;

/// The most bytes of a convolution's output a band of [`conv_then_max_pool`] holds: a few
/// of a task's bands fit the L3 cache beside the rest (the rows a band shares with the next
/// are made twice, so smaller bands cost more of them).
const POOLED_BAND_BYTES: usize = 2 << 20;

/// `max_pool(pool, conv(x))`, the convolution's output made a band of rows at a time
/// ([`PackedConv::forward_bands`](crate::conv::PackedConv::forward_bands)) and pooled as it is
/// made, so that the whole of it (the generator's widest map) is never written out and read
/// back. The same values as the two calls, bit for bit. `None` off the CPU backend, with a
/// prologue, for a pool the host path does not run, or where the convolution's tiles do not
/// run in bands.
pub fn conv_then_max_pool(conv: &CoreConv, pool: &MaxPool2d, x: &Tensor<4>) -> Option<Tensor<4>> {
    conv_then_max_pool_in(conv, pool, x, POOLED_BAND_BYTES)
}

/// [`conv_then_max_pool`] with bands of about `band_bytes` of the convolution's output.
pub(crate) fn conv_then_max_pool_in(
    conv: &CoreConv,
    pool: &MaxPool2d,
    x: &Tensor<4>,
    band_bytes: usize,
) -> Option<Tensor<4>> {
    let [n, _, h, w] = x.dims();
    let packed = conv.packed();
    let pooled = MaxPoolRows::of(pool)?;
    if !on_core(x) || conv.has_prologue() || n * h * w == 0 {
        return None;
    }
    let g = packed.geometry(h, w).ok()?;
    let (ch, cw, c) = (g.oh(), g.ow(), packed.c_out());
    let [oh, ow] = pooled.output(ch, cw)?;
    // Bands of the pool's output rows, each with the convolution's rows it reads.
    let per_band = (band_bytes / (c * cw * size_of::<f32>()).max(1) / 2).clamp(1, oh.max(1));
    let bands: Vec<Range<usize>> = (0..oh)
        .step_by(per_band)
        .map(|r0| r0..(r0 + per_band).min(oh))
        .collect();
    let reads: Vec<Range<usize>> = bands.iter().map(|b| pooled.reads(b, ch)).collect();
    let (in_len, out_len) = (conv.c_in() * h * w, c * oh * ow);
    let mut out = crate::cpu::zeroed(n * out_len);
    let ptr = OutPtr(out.as_mut_ptr());
    with_host_values(x, |v| {
        for i in 0..n {
            let image = &v[i * in_len..][..in_len];
            let consume = |b: usize, made: &[f32]| {
                let (band, read) = (&bands[b], &reads[b]);
                let plane = read.len() * cw;
                let mut acc = Vec::new();
                for (ci, src) in made.chunks_exact(plane).enumerate() {
                    // SAFETY: band `b`'s rows of each channel of image `i` are this call's
                    // alone; `out` outlives the call.
                    let dst = unsafe {
                        let at = ptr.get().add(i * out_len + (ci * oh + band.start) * ow);
                        std::slice::from_raw_parts_mut(at, band.len() * ow)
                    };
                    pooled.rows((src, read.start), (ch, cw), band.clone(), dst, &mut acc);
                }
            };
            if !packed
                .forward_bands(image, (h, w), &reads, consume)
                .expect(PACKED_FITS)
            {
                return None;
            }
        }
        Some(())
    })??;
    Some(Tensor::from_data(
        TensorData::new(out, [n, c, oh, ow]),
        &x.device(),
    ))
}
