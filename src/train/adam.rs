//! Adam (Kingma and Ba) over a burn module's parameters, with its moments keyed by PyTorch
//! parameter name so a checkpoint resumes exactly, whatever ids a reloaded module gets.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Gradients, Tensor, TensorData};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::weights::{TorchNames, WeightsFile};

/// Adam's hyper-parameters (PyTorch's defaults but the learning rate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator term.
    pub eps: f64,
    /// Parameters whose PyTorch name starts with one of these step at `lr * scale`.
    pub scaled: &'static [&'static str],
    /// Learning-rate multiplier of the `scaled` parameters.
    pub scale: f64,
}

impl AdamConfig {
    /// Default betas (0.9, 0.999), eps 1e-8, no weight decay, one learning rate for all.
    pub fn new(lr: f64) -> Self {
        AdamConfig {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            scaled: &[],
            scale: 1.0,
        }
    }
}

/// Adam's state: step count and per-parameter moments (host-side f32).
#[derive(Debug, Clone)]
pub struct Adam {
    /// Learning rate, betas, epsilon, and the layers stepped at a scaled rate.
    pub config: AdamConfig,
    /// Steps taken.
    pub step: u64,
    moments: BTreeMap<String, (Vec<f32>, Vec<f32>)>,
}

struct Update<'a, N: TorchNames> {
    adam: &'a mut Adam,
    names: &'a N,
    grads: &'a Gradients,
    path: Vec<String>,
    error: Option<Error>,
}

impl<N: TorchNames> ModuleMapper for Update<'_, N> {
    crate::weights::track_path!();

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if self.error.is_some() {
            return param;
        }
        let Some(grad) = param.val().grad(self.grads) else {
            return param; // running statistics and frozen tensors
        };
        let name = crate::weights::torch_name_of(&self.path, self.names);
        let value = param.val().inner();
        let device = value.device();
        let shape = value.shape();
        let c = self.adam.config;
        let t = self.adam.step as i32;
        let lr = if c.scaled.iter().any(|p| name.starts_with(p)) {
            c.lr * c.scale
        } else {
            c.lr
        };
        let rule = Rule {
            b1: c.beta1 as f32,
            b2: c.beta2 as f32,
            step: (lr * (1.0 - c.beta2.powi(t)).sqrt() / (1.0 - c.beta1.powi(t))) as f32,
            eps_hat: (c.eps * (1.0 - c.beta2.powi(t)).sqrt()) as f32,
        };
        let len = shape.num_elements();
        let (m, v) = self
            .adam
            .moments
            .entry(name.clone())
            .or_insert_with(|| (vec![0.0; len], vec![0.0; len]));
        // On burn-flex the gradient and the parameter are read in place (a copy of each, at
        // every step, costs more than the update itself); elsewhere read back.
        let in_place = crate::cpu::with_host_values(&grad, |g| {
            crate::cpu::with_host_values(&value, |p| rule.apply(m, v, g, p))
        })
        .flatten();
        let p = match in_place {
            Some(p) => p,
            None => {
                let read = |t: Tensor<D>| {
                    t.try_into_vec_as::<f32>()
                        .map_err(|e| Error::Readback(format!("{name}: {e:?}")))
                };
                match (read(grad), read(value)) {
                    (Ok(g), Ok(p)) => rule.apply(m, v, &g, &p),
                    (Err(e), _) | (_, Err(e)) => Err(e),
                }
            }
        };
        let p = match p {
            Ok(p) => p,
            Err(Error::InvalidInput(what)) => {
                self.error = Some(Error::InvalidInput(format!(
                    "Adam's moments of {name}: {what}"
                )));
                return param;
            }
            Err(e) => {
                self.error = Some(e);
                return param;
            }
        };
        let updated =
            Tensor::<D>::from_data(TensorData::new(p, shape), &device.autodiff()).require_grad();
        param.map(|_| updated)
    }
}

/// One step's update rule, with the bias corrections folded into `step` and `eps_hat`.
#[derive(Clone, Copy)]
struct Rule {
    b1: f32,
    b2: f32,
    step: f32,
    eps_hat: f32,
}

impl Rule {
    /// Updates the moments `m`, `v` with the gradient `g` in place and returns the stepped
    /// parameter `p`; an error where the lengths differ.
    fn apply(self, m: &mut [f32], v: &mut [f32], g: &[f32], p: &[f32]) -> Result<Vec<f32>> {
        if m.len() != g.len() || v.len() != g.len() || p.len() != g.len() {
            return Err(Error::InvalidInput(format!(
                "{} and {} values, the parameter {} and its gradient {}",
                m.len(),
                v.len(),
                p.len(),
                g.len()
            )));
        }
        let Rule {
            b1,
            b2,
            step,
            eps_hat,
        } = self;
        let mut out = Vec::with_capacity(p.len());
        // Over threads in chunks, each compiled for the CPU's widest vectors: every value's
        // arithmetic is the same as in one plain loop (no fused multiply-adds), so a run's
        // numbers do not depend on the threads. The output is written once, never zeroed.
        let chunk = crate::cpu::CHUNK;
        m.par_chunks_mut(chunk)
            .zip(v.par_chunks_mut(chunk))
            .zip(out.spare_capacity_mut()[..p.len()].par_chunks_mut(chunk))
            .zip(p.par_chunks(chunk).zip(g.par_chunks(chunk)))
            .for_each(|(((m, v), out), (p, g))| {
                crate::cpu::multiversion(
                    #[inline(always)]
                    || {
                        for i in 0..g.len() {
                            m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                            v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                            out[i].write(p[i] - step * m[i] / (v[i].sqrt() + eps_hat));
                        }
                    },
                )
            });
        // SAFETY: the chunks cover `p.len()` elements, each written just above.
        unsafe { out.set_len(p.len()) };
        Ok(out)
    }
}

impl Adam {
    /// A fresh optimiser.
    pub fn new(config: AdamConfig) -> Self {
        Adam {
            config,
            step: 0,
            moments: BTreeMap::new(),
        }
    }

    /// One step on every parameter of `module` that has a gradient in `grads`.
    pub fn step<M: Module>(
        &mut self,
        module: M,
        grads: &Gradients,
        names: &impl TorchNames,
    ) -> Result<M> {
        self.step += 1;
        let mut u = Update {
            adam: self,
            names,
            grads,
            path: Vec::new(),
            error: None,
        };
        let module = module.map(&mut u);
        match u.error {
            Some(e) => Err(e),
            None => Ok(module),
        }
    }

    /// The moments as checkpoint tensors: `{prefix}m.{name}`, `{prefix}v.{name}`.
    pub fn tensors(
        &self,
        prefix: &str,
        shapes: &BTreeMap<String, Vec<usize>>,
    ) -> Vec<crate::weights::NamedTensor> {
        let mut out = Vec::new();
        for (name, (m, v)) in &self.moments {
            let shape = shapes.get(name).cloned().unwrap_or_else(|| vec![m.len()]);
            out.push((format!("{prefix}m.{name}"), shape.clone(), m.clone()));
            out.push((format!("{prefix}v.{name}"), shape, v.clone()));
        }
        out
    }

    /// Restores the moments a checkpoint holds under `prefix`.
    pub fn restore(
        config: AdamConfig,
        step: u64,
        file: &WeightsFile,
        prefix: &str,
    ) -> Result<Self> {
        let mut moments = BTreeMap::new();
        for name in file.names() {
            if let Some(param) = name.strip_prefix(&format!("{prefix}m.")) {
                let (m, _) = file.read_f32(&name)?;
                let (v, _) = file.read_f32(&format!("{prefix}v.{param}"))?;
                moments.insert(param.to_string(), (m, v));
            }
        }
        Ok(Adam {
            config,
            step,
            moments,
        })
    }
}
