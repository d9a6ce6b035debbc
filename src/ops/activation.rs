//! Activations for inference: in place with the vectorised exponential on the CPU backend's host
//! buffer, burn's activations elsewhere (GPU, autodiff).

use burn::tensor::{Tensor, TensorData};

use crate::cpu::{CHUNK, sigmoid_in_place, silu_in_place, tanh_in_place, zip_in_place};

/// SiLU, `x * sigmoid(x)`, for inference. On the CPU backend (burn-flex) it runs in place on
/// the host buffer with a vectorised exponential, split over threads: flex's generic unary
/// path computes `exp` one scalar at a time and makes three passes, which made it a large part
/// of yolov5s's forward in a profile. Elsewhere (GPU, autodiff) it is burn's `silu`.
pub fn silu_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, silu_in_place, burn::tensor::activation::silu)
}

/// The logistic sigmoid for inference, as [`silu_inference`] does SiLU: in place with the
/// vectorised exponential on the CPU backend, burn's `sigmoid` elsewhere.
pub fn sigmoid_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, sigmoid_in_place, burn::tensor::activation::sigmoid)
}

/// `tanh` for inference, as [`silu_inference`] does SiLU: `1 - 2 / (1 + exp(2x))` in place
/// with the vectorised exponential on the CPU backend (absolute error about 3e-7), burn's
/// `tanh` elsewhere.
pub fn tanh_inference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    map_in_place(x, tanh_in_place, burn::tensor::activation::tanh)
}

/// LeakyReLU for inference: in place on the CPU backend's host buffer, burn's `leaky_relu`
/// elsewhere (burn-flex's makes a mask, a product and a selection: three passes).
pub fn leaky_relu_inference<const D: usize>(x: Tensor<D>, slope: f64) -> Tensor<D> {
    let slope32 = slope as f32;
    map_in_place(
        x,
        move |values: &mut [f32]| crate::cpu::leaky_relu_in_place(values, slope32),
        move |x| burn::tensor::activation::leaky_relu(x, slope),
    )
}

/// `relu(x + y)` for inference (a residual block's end): in place in `y`'s buffer on the CPU
/// backend, with burn's operations elsewhere or where `y` is shared.
pub fn add_relu_inference<const D: usize>(x: &Tensor<D>, y: Tensor<D>) -> Tensor<D> {
    if x.dims() != y.dims() || !crate::cpu::on_core(&y) || !crate::cpu::on_core(x) {
        return burn::tensor::activation::relu(x.clone() + y);
    }
    let (device, shape) = (y.device(), y.shape());
    let mut sum = y
        .into_data()
        .try_into_vec::<f32>()
        .expect("an f32 tensor reads back as f32");
    let added =
        crate::cpu::with_host_values(x, |xs| zip_in_place(&mut sum, xs, |s, x| (s + x).max(0.0)));
    let out = Tensor::from_data(TensorData::new(sum, shape), &device);
    match added {
        Some(()) => out,
        // `x` not contiguous: burn's operations.
        None => burn::tensor::activation::relu(x.clone() + out),
    }
}

/// `f` over the host buffer of an f32 burn-flex tensor, split over threads; `fallback`
/// (burn's op) elsewhere.
fn map_in_place<const D: usize>(
    x: Tensor<D>,
    f: impl Fn(&mut [f32]) + Sync + Send,
    fallback: impl FnOnce(Tensor<D>) -> Tensor<D>,
) -> Tensor<D> {
    use rayon::prelude::*;
    if !crate::cpu::on_core(&x) {
        return fallback(x);
    }
    let device = x.device();
    let shape = x.shape();
    let mut v = x
        .into_data()
        .try_into_vec::<f32>()
        .expect("an f32 tensor reads back as f32");
    v.par_chunks_mut(CHUNK).for_each(&f);
    Tensor::from_data(burn::tensor::TensorData::new(v, shape), &device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::exp_poly;
    use crate::ops::tests::assert_same;

    #[test]
    fn the_residual_end_equals_burns() {
        use burn::tensor::Distribution;
        let device = burn::tensor::Device::flex();
        let x = Tensor::<4>::random([2, 3, 5, 7], Distribution::Normal(0.0, 1.0), &device);
        let y = Tensor::<4>::random([2, 3, 5, 7], Distribution::Normal(0.0, 1.0), &device);
        let burns = burn::tensor::activation::relu(x.clone() + y.clone());
        // `y` shared (its clone alive) and not: the same values either way.
        assert_same(add_relu_inference(&x, y.clone()), burns.clone());
        assert_same(add_relu_inference(&x, y), burns);
    }

    #[test]
    fn polynomial_exp_and_the_activations_match_the_library_ones() {
        let mut worst = 0f32;
        for i in -20000..=20000 {
            let x = i as f32 / 500.0;
            let (a, b) = (exp_poly(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
        }
        assert!(worst < 5e-7, "exp relative error {worst}");
        // Saturated, never NaN or infinite, outside the range.
        let (lo, hi) = (exp_poly(-200.0), exp_poly(200.0));
        assert!(
            (0.0..1e-37).contains(&lo) && hi.is_finite() && hi > 1e38,
            "{lo} {hi}"
        );
        let device = burn::tensor::Device::flex();
        let xs: Vec<f32> = (-400..400).map(|i| i as f32 / 20.0).collect();
        let t = Tensor::<1>::from_floats(xs.as_slice(), &device);
        let values = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().unwrap();
        type Op = fn(Tensor<1>) -> Tensor<1>;
        use burn::tensor::activation as act;
        // (name, ours, burn's, absolute and relative tolerance)
        let pairs: [(&str, Op, Op, f32, f32); 4] = [
            ("silu", silu_inference, act::silu, 1e-6, 1e-6),
            ("sigmoid", sigmoid_inference, act::sigmoid, 1e-6, 0.0),
            ("tanh", tanh_inference, act::tanh, 1e-6, 0.0),
            (
                "leaky relu",
                |t| leaky_relu_inference(t, 0.2),
                |t| act::leaky_relu(t, 0.2),
                0.0,
                0.0,
            ),
        ];
        for (name, ours, burns, abs, rel) in pairs {
            let (fast, reference) = (values(ours(t.clone())), values(burns(t.clone())));
            for ((x, a), b) in xs.iter().zip(&fast).zip(&reference) {
                assert!(
                    (a - b).abs() <= abs + rel * b.abs(),
                    "{name}({x}): {a} vs {b}"
                );
            }
        }
    }
}
