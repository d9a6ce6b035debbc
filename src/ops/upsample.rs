//! Nearest-neighbour upsampling by 2 (YOLOv5's neck, the generator's decoder), on the CPU
//! backend's host buffer where it can.

use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Tensor, TensorData};

/// Nearest-neighbour upsampling by 2, as PyTorch's `'nearest'` (`nn.Upsample(None, 2)`).
/// On the CPU backend each row is doubled and written twice on the host buffer (burn-flex's
/// generic interpolation copies one element at a time).
pub fn upsample2(x: Tensor<4>) -> Tensor<4> {
    upsample2_host(&x, None).unwrap_or_else(|| upsample2_burn(x))
}

/// `cat([upsample2(x), skip], 1)`, YOLOv5's top-down step: on the CPU backend written once
/// into the concatenation (the upsampled map is never a tensor of its own), burn's operations
/// elsewhere or where the shapes do not fit.
pub fn upsample2_cat(x: Tensor<4>, skip: Tensor<4>) -> Tensor<4> {
    let [n, _, h, w] = x.dims();
    let [sn, _, sh, sw] = skip.dims();
    if (sn, sh, sw) == (n, 2 * h, 2 * w)
        && crate::cpu::on_core(&skip)
        && let Some(out) = upsample2_host(&x, Some(&skip))
    {
        return out;
    }
    Tensor::cat(vec![upsample2(x), skip], 1)
}

fn upsample2_burn(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([2 * h, 2 * w]),
    )
}

/// [`upsample2`] on the host buffer, followed in each image by `skip`'s channels (the caller
/// checked its batch and size); `None` off the CPU backend or for a non-contiguous input.
fn upsample2_host(x: &Tensor<4>, skip: Option<&Tensor<4>>) -> Option<Tensor<4>> {
    use rayon::prelude::*;
    use std::mem::MaybeUninit;
    let [n, c, h, w] = x.dims();
    if !crate::cpu::on_core(x) || h == 0 || w == 0 {
        return None;
    }
    let plane = 4 * h * w;
    let c_skip = skip.map_or(0, |s| s.dims()[1]);
    let per_image = (c + c_skip) * plane;
    let mut out = Vec::<f32>::with_capacity(n * per_image);
    let dst = &mut out.spare_capacity_mut()[..n * per_image];
    crate::cpu::with_host_values(x, |v| {
        dst.par_chunks_mut(per_image)
            .zip(v.par_chunks(c * h * w))
            .for_each(|(image, src)| {
                image[..c * plane]
                    .par_chunks_mut(plane)
                    .zip(src.par_chunks(h * w))
                    .for_each(|(plane, src)| {
                        for (rows, row) in plane.chunks_exact_mut(4 * w).zip(src.chunks_exact(w)) {
                            let (top, bottom) = rows.split_at_mut(2 * w);
                            for (pair, &v) in top.chunks_exact_mut(2).zip(row) {
                                pair.fill(MaybeUninit::new(v));
                            }
                            bottom.copy_from_slice(top);
                        }
                    })
            })
    })?;
    if let Some(skip) = skip {
        crate::cpu::with_host_values(skip, |v| {
            for (image, src) in dst
                .chunks_exact_mut(per_image)
                .zip(v.chunks_exact(c_skip * plane))
            {
                for (d, &s) in image[c * plane..].iter_mut().zip(src) {
                    d.write(s);
                }
            }
        })?;
    }
    // SAFETY: every value was written above: each image's `c` upsampled planes (each input
    // row twice, doubled) and its `c_skip` copied ones.
    unsafe { out.set_len(n * per_image) };
    Some(Tensor::from_data(
        TensorData::new(out, [n, c + c_skip, 2 * h, 2 * w]),
        &x.device(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::tests::assert_same;

    #[test]
    fn upsampling_on_the_host_equals_burns_nearest() {
        let device = burn::tensor::Device::flex();
        let random =
            |shape| Tensor::<4>::random(shape, burn::tensor::Distribution::Default, &device);
        let x = random([2, 3, 5, 7]);
        let burns = upsample2_burn(x.clone());
        assert_same(upsample2(x.clone()), burns.clone());
        // Straight into the concatenation with a skip map.
        let skip = random([2, 4, 10, 14]);
        assert_same(
            upsample2_cat(x, skip.clone()),
            Tensor::cat(vec![burns, skip], 1),
        );
    }
}
