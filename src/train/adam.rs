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
        let read = |t: Tensor<D>| {
            t.try_into_vec_as::<f32>()
                .map_err(|e| Error::Readback(format!("{name}: {e:?}")))
        };
        let (g, mut p) = match (read(grad), read(value)) {
            (Ok(g), Ok(p)) => (g, p),
            (Err(e), _) | (_, Err(e)) => {
                self.error = Some(e);
                return param;
            }
        };
        let c = self.adam.config;
        let t = self.adam.step as i32;
        let lr = if c.scaled.iter().any(|p| name.starts_with(p)) {
            c.lr * c.scale
        } else {
            c.lr
        };
        let (m, v) = self
            .adam
            .moments
            .entry(name)
            .or_insert_with(|| (vec![0.0; g.len()], vec![0.0; g.len()]));
        if m.len() != g.len() || v.len() != g.len() || p.len() != g.len() {
            self.error = Some(Error::InvalidInput(format!(
                "Adam's moments of {} hold {} and {} values, the parameter {} and its gradient {}",
                crate::weights::torch_name_of(&self.path, self.names),
                m.len(),
                v.len(),
                p.len(),
                g.len()
            )));
            return param;
        }
        let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
        let step = (lr * (1.0 - c.beta2.powi(t)).sqrt() / (1.0 - c.beta1.powi(t))) as f32;
        let eps_hat = (c.eps * (1.0 - c.beta2.powi(t)).sqrt()) as f32;
        // Over threads in chunks, each compiled for the CPU's widest vectors: every value's
        // arithmetic is the same as in one plain loop (no fused multiply-adds), so a run's
        // numbers do not depend on the threads.
        let chunk = crate::cpu::CHUNK;
        m.par_chunks_mut(chunk)
            .zip(v.par_chunks_mut(chunk))
            .zip(p.par_chunks_mut(chunk))
            .zip(g.par_chunks(chunk))
            .for_each(|(((m, v), p), g)| {
                crate::cpu::multiversion(|| {
                    for i in 0..g.len() {
                        m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                        v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                        p[i] -= step * m[i] / (v[i].sqrt() + eps_hat);
                    }
                })
            });
        let updated =
            Tensor::<D>::from_data(TensorData::new(p, shape), &device.autodiff()).require_grad();
        param.map(|_| updated)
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
