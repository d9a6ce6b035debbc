//! The training operations around the convolutions, as autodiff operations on burn-flex: a
//! BatchNorm on the batch's statistics with the activation after it, and a LeakyReLU alone.
//!
//! burn builds a training BatchNorm out of a dozen element-wise tensor operations forward and
//! as many backward, each a pass over the activation and an allocation, the ReLU after it two
//! more, and a LeakyReLU out of a mask, a product and a selection each way. Here the BatchNorm's
//! forward pass is three passes over the input (the mean, the variance, the output) and its
//! backward pass two (the two sums, the input gradient), and the LeakyReLU one pass each way, on
//! host slices split over threads. Elsewhere (GPU, inference, inside
//! [`with_burn_operations`](crate::cpu::with_burn_operations)) they are burn's operations, as
//! before.

use burn::backend::TensorMetadata;
use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, Flex, backend_extension};
use burn::nn::BatchNorm;
use burn::tensor::activation::{leaky_relu, relu};
use burn::tensor::{Tensor, TensorData};
use burn_flex::FlexTensor;
use rayon::prelude::*;

use crate::cpu::{CHUNK, host, multiversion, trains_on_core};
use crate::ops::leaky_relu_inference;

/// The core's training operations besides the convolution, a backend extension of burn
/// (routed by burn's `Dispatch` to burn-flex and to autodiff over it).
#[backend_extension(Flex, Autodiff)]
pub trait CoreTrainOps: Backend {
    /// `act(gamma * (x - mean) / sqrt(var + epsilon) + beta)` on the batch's own statistics,
    /// with `act(z) = z` for `z > 0` and `negative_slope * z` otherwise, and those statistics
    /// as a `[2, channels]` tensor: the mean, then the biased variance.
    fn core_batch_norm_act(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        negative_slope: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
    /// `x` for `x > 0`, `negative_slope * x` otherwise (`negative_slope >= 0`).
    fn core_leaky_relu(x: FloatTensor<Self>, negative_slope: f64) -> FloatTensor<Self>;
}

/// The derivative of `act(z)` (`z` for `z > 0`, `negative_slope * z` otherwise) where the
/// activation's input, or for `negative_slope >= 0` its output, is `z`.
#[inline(always)]
fn slope_at(z: f32, negative_slope: f32) -> f32 {
    if z > 0.0 { 1.0 } else { negative_slope }
}

/// `act(x)` elementwise, split over threads.
fn leaky_forward(x: &[f32], negative_slope: f32) -> Vec<f32> {
    let mut y = x.to_vec();
    y.par_chunks_mut(CHUNK).for_each(|y| {
        multiversion(
            #[inline(always)]
            || {
                for y in y {
                    *y *= slope_at(*y, negative_slope);
                }
            },
        )
    });
    y
}

/// The input gradient of `act` from its output `y` and the output's gradient `gy`.
fn leaky_backward(y: &[f32], gy: &[f32], negative_slope: f32) -> Vec<f32> {
    let mut dx = gy.to_vec();
    dx.par_chunks_mut(CHUNK)
        .zip(y.par_chunks(CHUNK))
        .for_each(|(dx, y)| {
            multiversion(
                #[inline(always)]
                || {
                    for (dx, &y) in dx.iter_mut().zip(y) {
                        *dx *= slope_at(y, negative_slope);
                    }
                },
            )
        });
    dx
}

/// A BatchNorm on one batch's statistics with its activation, on host slices `[n, c, plane]`.
#[derive(Debug, Clone)]
struct BatchNormAct {
    dims: [usize; 3],
    gamma: Vec<f32>,
    beta: Vec<f32>,
    mean: Vec<f32>,
    var: Vec<f32>,
    epsilon: f64,
    negative_slope: f32,
}

/// The planes of channel `ch` in `values` of dims `[n, c, plane]`.
fn planes(values: &[f32], [n, c, plane]: [usize; 3], ch: usize) -> impl Iterator<Item = &[f32]> {
    (0..n).map(move |i| &values[(i * c + ch) * plane..][..plane])
}

/// `sum f(a[i], b[i])` of each of the `K` components, in f32 lanes flushed into f64 every block
/// (the compiler vectorises the lanes; the f64 totals keep long planes exact enough).
#[inline(always)]
fn sums<const K: usize>(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> [f32; K]) -> [f64; K] {
    const LANES: usize = 16;
    let mut total = [0f64; K];
    for (a, b) in a.chunks(512).zip(b.chunks(512)) {
        let mut lanes = [[0f32; LANES]; K];
        let (blocks_a, blocks_b) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
        let tail = blocks_a.remainder().iter().zip(blocks_b.remainder());
        for (a, b) in blocks_a.zip(blocks_b) {
            for i in 0..LANES {
                let values = f(a[i], b[i]);
                for k in 0..K {
                    lanes[k][i] += values[k];
                }
            }
        }
        for k in 0..K {
            total[k] += lanes[k].iter().map(|&l| l as f64).sum::<f64>();
        }
        for (&a, &b) in tail {
            let values = f(a, b);
            for k in 0..K {
                total[k] += values[k] as f64;
            }
        }
    }
    total
}

/// `sum f(a[i])`, as [`sums`] adds.
#[inline(always)]
fn sum(a: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    sums(a, a, |v, _| [f(v)])[0]
}

impl BatchNormAct {
    /// The batch's statistics of `x` (two passes: the mean, then the variance about it).
    fn on_batch(
        x: &[f32],
        dims: [usize; 3],
        gamma: Vec<f32>,
        beta: Vec<f32>,
        epsilon: f64,
        negative_slope: f64,
    ) -> Self {
        let [n, c, plane] = dims;
        let count = (n * plane) as f64;
        let (mean, var) = (0..c)
            .into_par_iter()
            .map(|ch| {
                multiversion(
                    #[inline(always)]
                    || {
                        let total: f64 = planes(x, dims, ch).map(|p| sum(p, |v| v)).sum();
                        let mean = (total / count) as f32;
                        let squares: f64 = planes(x, dims, ch)
                            .map(|p| sum(p, |v| (v - mean) * (v - mean)))
                            .sum();
                        (mean, (squares / count) as f32)
                    },
                )
            })
            .unzip();
        BatchNormAct {
            dims,
            gamma,
            beta,
            mean,
            var,
            epsilon,
            negative_slope: negative_slope as f32,
        }
    }

    fn inv_std(&self, ch: usize) -> f32 {
        (1.0 / (self.var[ch] as f64 + self.epsilon).sqrt()) as f32
    }

    /// Channel `ch` as `z = x * scale + shift`.
    fn affine(&self, ch: usize) -> (f32, f32) {
        let scale = self.gamma[ch] * self.inv_std(ch);
        (scale, self.beta[ch] - self.mean[ch] * scale)
    }

    #[inline(always)]
    fn slope_at(&self, z: f32) -> f32 {
        slope_at(z, self.negative_slope)
    }

    /// The output for `x`, split over threads by plane.
    fn forward(&self, x: &[f32]) -> Vec<f32> {
        let [_, c, plane] = self.dims;
        let mut y = crate::cpu::zeros(x.len());
        y.par_chunks_mut(plane)
            .zip(x.par_chunks(plane))
            .enumerate()
            .for_each(|(i, (y, x))| {
                let (scale, shift) = self.affine(i % c);
                multiversion(
                    #[inline(always)]
                    || {
                        for (y, &x) in y.iter_mut().zip(x) {
                            let z = x * scale + shift;
                            *y = z * self.slope_at(z);
                        }
                    },
                )
            });
        y
    }

    /// The gradients `[x, gamma, beta]` from the output's gradient `gy`: the per-channel sums
    /// of the activation's gradient and of its product with `x - mean`, then the input gradient.
    fn backward(&self, x: &[f32], gy: &[f32]) -> [Vec<f32>; 3] {
        let [n, c, plane] = self.dims;
        let count = (n * plane) as f64;
        let (d_gamma, d_beta): (Vec<f32>, Vec<f32>) = (0..c)
            .into_par_iter()
            .map(|ch| {
                let (scale, shift) = self.affine(ch);
                let mean = self.mean[ch];
                let [centred, plain] = multiversion(
                    #[inline(always)]
                    || {
                        planes(x, self.dims, ch)
                            .zip(planes(gy, self.dims, ch))
                            .fold([0f64; 2], |acc, (x, gy)| {
                                let [p, q] = sums(x, gy, |x, gy| {
                                    let g = gy * self.slope_at(x * scale + shift);
                                    [g * (x - mean), g]
                                });
                                [acc[0] + p, acc[1] + q]
                            })
                    },
                );
                ((centred * self.inv_std(ch) as f64) as f32, plain as f32)
            })
            .unzip();
        let mut dx = crate::cpu::zeros(x.len());
        dx.par_chunks_mut(plane)
            .zip(x.par_chunks(plane).zip(gy.par_chunks(plane)))
            .enumerate()
            .for_each(|(i, (dx, (x, gy)))| {
                let ch = i % c;
                let (scale, shift) = self.affine(ch);
                let mean = self.mean[ch];
                let inv_std = self.inv_std(ch);
                // dx = scale * (g - mean(g) - xhat * mean(g * xhat)).
                let k0 = (scale as f64 * d_beta[ch] as f64 / count) as f32;
                let k1 = (scale as f64 * inv_std as f64 * d_gamma[ch] as f64 / count) as f32;
                multiversion(
                    #[inline(always)]
                    || {
                        for ((dx, &x), &gy) in dx.iter_mut().zip(x).zip(gy) {
                            let g = gy * self.slope_at(x * scale + shift);
                            *dx = scale * g - k0 - (x - mean) * k1;
                        }
                    },
                )
            });
        [dx, d_gamma, d_beta]
    }

    /// The statistics as `[2, c]`: the mean, then the biased variance.
    fn stats(&self) -> TensorData {
        let c = self.mean.len();
        TensorData::new([self.mean.as_slice(), &self.var].concat(), [2, c])
    }
}

/// `x`'s values as `[n, c, plane]` with the norm's parameters, run on the host.
fn forward(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    epsilon: f64,
    negative_slope: f64,
) -> (FlexTensor, BatchNormAct, FlexTensor) {
    let x = host::contiguous(x);
    let shape = host::shape(&x);
    let plane = shape[2..].iter().product();
    let dims = [shape[0], shape[1], plane];
    let norm = BatchNormAct::on_batch(
        host::values(&x),
        dims,
        host::values(&host::contiguous(gamma)).to_vec(),
        host::values(&host::contiguous(beta)).to_vec(),
        epsilon,
        negative_slope,
    );
    let y = host::flex(norm.forward(host::values(&x)), shape);
    (y, norm, x)
}

impl CoreTrainOps for Flex {
    fn core_batch_norm_act(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        negative_slope: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (y, norm, _) = forward(&x, &gamma, &beta, epsilon, negative_slope);
        (y, FlexTensor::from_data(norm.stats()))
    }

    fn core_leaky_relu(x: FloatTensor<Self>, negative_slope: f64) -> FloatTensor<Self> {
        let x = host::contiguous(&x);
        let y = leaky_forward(host::values(&x), negative_slope as f32);
        host::flex(y, host::shape(&x))
    }
}

/// The LeakyReLU's backward step; it keeps the output (whose sign is the input's).
#[derive(Debug)]
struct LeakyStep;

impl Backward<Flex, 1> for LeakyStep {
    type State = (FlexTensor, f32);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let gy = host::contiguous(&grads.consume::<Flex>(&ops.node));
        let (y, negative_slope) = ops.state;
        if let [Some(node)] = ops.parents {
            let dx = leaky_backward(host::values(&y), host::values(&gy), negative_slope);
            grads.register::<Flex>(node.id, host::flex(dx, host::shape(&y)));
        }
    }
}

/// The backward step; it keeps the (contiguous) input and the batch's norm.
#[derive(Debug)]
struct NormStep;

impl Backward<Flex, 3> for NormStep {
    type State = (FlexTensor, BatchNormAct);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let gy = host::contiguous(&grads.consume::<Flex>(&ops.node));
        let (x, norm) = ops.state;
        let [dx, d_gamma, d_beta] = norm.backward(host::values(&x), host::values(&gy));
        let c = d_gamma.len();
        let grads_of = [
            host::flex(dx, host::shape(&x)),
            host::flex(d_gamma, [c]),
            host::flex(d_beta, [c]),
        ];
        for (node, grad) in ops.parents.into_iter().zip(grads_of) {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

impl<C: CheckpointStrategy> CoreTrainOps for Autodiff<Flex, C> {
    fn core_batch_norm_act(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        negative_slope: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (y, norm, x_host) = forward(
            x.primitive(),
            gamma.primitive(),
            beta.primitive(),
            epsilon,
            negative_slope,
        );
        let stats = Self::float_from_data(norm.stats(), &x.device());
        let parents = [&x, &gamma, &beta];
        let (y, _tracked) = host::record::<_, C, 3>(NormStep, parents, || (x_host, norm), y);
        #[cfg(test)]
        count_tracked(_tracked);
        (y, stats)
    }

    fn core_leaky_relu(x: FloatTensor<Self>, negative_slope: f64) -> FloatTensor<Self> {
        let y = <Flex as CoreTrainOps>::core_leaky_relu(x.primitive().clone(), negative_slope);
        // The state shares the output's buffer.
        let state = (y.clone(), negative_slope as f32);
        let (y, _tracked) = host::record::<_, C, 1>(LeakyStep, [&x], || state, y);
        #[cfg(test)]
        count_tracked(_tracked);
        y
    }
}

#[cfg(test)]
fn count_tracked(tracked: bool) {
    tests::TRACKED.set(tests::TRACKED.get() + tracked as usize);
}

/// `act(norm(x))` for a BatchNorm, `act(z)` being `z` for `z > 0` and `negative_slope * z`
/// otherwise (0 for a ReLU, 1 for none). In training on burn-flex, the core's operation, which
/// updates the running statistics as burn's `BatchNorm` does (with the biased variance);
/// elsewhere burn's `BatchNorm::forward` and activation.
pub fn batch_norm_act(norm: &BatchNorm, x: Tensor<4>, negative_slope: f64) -> Tensor<4> {
    if !(trains_on_core(&x) && norm.training.is_enabled()) {
        let y = norm.forward(x);
        return match negative_slope {
            1.0 => y,
            0.0 => relu(y),
            slope => leaky_relu(y, slope),
        };
    }
    let device = x.device();
    let (y, stats) = <Dispatch as CoreTrainOps>::core_batch_norm_act(
        x.into_dispatch(),
        norm.gamma.val().into_dispatch(),
        norm.beta.val().into_dispatch(),
        norm.epsilon,
        negative_slope,
    );
    let stats: Tensor<2> = Tensor::from_dispatch(stats);
    let [_, c] = stats.dims();
    let momentum = norm.momentum;
    let mix = |running: Tensor<1>, batch: Tensor<2>| {
        running
            .to_device(&device)
            .mul_scalar(1.0 - momentum)
            .add(batch.reshape([c]).mul_scalar(momentum))
            .detach()
    };
    norm.running_mean.update(mix(
        norm.running_mean.value_sync(),
        stats.clone().narrow(0, 0, 1),
    ));
    norm.running_var
        .update(mix(norm.running_var.value_sync(), stats.narrow(0, 1, 1)));
    Tensor::from_dispatch(y)
}

/// LeakyReLU, `x` for `x > 0` and `negative_slope * x` otherwise (`negative_slope >= 0`): in
/// training on burn-flex the core's operation, for inference on the CPU in place
/// ([`leaky_relu_inference`]), burn's `leaky_relu` elsewhere.
pub fn leaky_relu_act(x: Tensor<4>, negative_slope: f64) -> Tensor<4> {
    if !(trains_on_core(&x) && negative_slope >= 0.0) {
        return leaky_relu_inference(x, negative_slope);
    }
    let y = <Dispatch as CoreTrainOps>::core_leaky_relu(x.into_dispatch(), negative_slope);
    Tensor::from_dispatch(y)
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::nn::BatchNormConfig;
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::cpu::with_burn_operations;

    thread_local! {
        /// Norms recorded on the core's operation on this thread (the test's proof that it ran).
        pub static TRACKED: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
    }

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().unwrap()
    }

    /// The output, the input and parameter gradients and the running statistics of
    /// `act(norm(x))` after one training forward and backward pass.
    fn run(x: &Tensor<4>, negative_slope: f64, weights: &Tensor<4>) -> Vec<Vec<f32>> {
        let device = Device::flex().autodiff();
        let [_, c, _, _] = x.dims();
        let mut norm: BatchNorm = BatchNormConfig::new(c).init(&device);
        let ramp = |from: f32| {
            let values: Vec<f32> = (0..c).map(|i| from + 0.1 * i as f32).collect();
            Param::from_tensor(Tensor::<1>::from_data(
                TensorData::new(values, [c]),
                &device,
            ))
        };
        norm.gamma = ramp(0.5);
        norm.beta = ramp(-0.2);
        let x = x.clone().require_grad();
        let y = batch_norm_act(&norm, x.clone(), negative_slope);
        let grads = (y.clone() * weights.clone()).sum().backward();
        vec![
            host(y),
            host(x.grad(&grads).unwrap()),
            host(norm.gamma.val().grad(&grads).unwrap()),
            host(norm.beta.val().grad(&grads).unwrap()),
            host(norm.running_mean.value()),
            host(norm.running_var.value()),
        ]
    }

    #[test]
    fn the_core_operation_gives_burns_outputs_gradients_and_running_statistics() {
        let device = Device::flex().autodiff();
        // Two images, planes that leave a partial lane block, a mean far from zero.
        for (dims, slope) in [
            ([2, 5, 7, 9], 0.0),
            ([1, 3, 16, 20], 0.2),
            ([1, 4, 6, 5], 1.0),
        ] {
            let x = Tensor::<4>::random(dims, Distribution::Uniform(-1.0, 3.0), &device);
            let weights = Tensor::<4>::random(dims, Distribution::Uniform(-1.0, 1.0), &device);
            let before = TRACKED.get();
            let ours = run(&x, slope, &weights);
            let burns = with_burn_operations(|| run(&x, slope, &weights));
            assert_eq!(TRACKED.get(), before + 1, "the core's operation ran once");
            for (k, (a, b)) in ours.iter().zip(&burns).enumerate() {
                assert_eq!(a.len(), b.len());
                let worst = a
                    .iter()
                    .zip(b)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(
                    worst < 2e-5,
                    "{dims:?} slope {slope}: part {k} differs by {worst}"
                );
            }
        }
    }

    #[test]
    fn the_core_leaky_relu_gives_burns_outputs_and_gradients() {
        let device = Device::flex().autodiff();
        let dims = [2, 3, 7, 9];
        let x = Tensor::<4>::random(dims, Distribution::Uniform(-1.0, 1.0), &device);
        let weights = Tensor::<4>::random(dims, Distribution::Uniform(-1.0, 1.0), &device);
        for slope in [0.0, 0.2] {
            let run = || {
                let x = x.clone().require_grad();
                let y = leaky_relu_act(x.clone(), slope);
                let grads = (y.clone() * weights.clone()).sum().backward();
                (host(y), host(x.grad(&grads).unwrap()))
            };
            let before = TRACKED.get();
            let ours = run();
            assert_eq!(TRACKED.get(), before + 1, "the core's operation ran once");
            assert_eq!(ours, with_burn_operations(run), "slope {slope}");
        }
    }
}
