//! Training the dehazing GAN with burn's autodiff, as the paper's code does: generator loss
//! `w_l1 L1 + w_mse MSE + w_adv BCE(D(G(x)), 1)` (+ an optional VGG-16 perceptual term with
//! user-supplied weights), discriminator loss `BCE(D(y), 1) + BCE(D(pool(G(x))), 0)` with an
//! image pool of 10, Adam (G 1e-4, D 0.8e-4), joint random 90-degree rotations.
//!
//! Beyond the paper, three terms keep the vessel: a loss through the frozen detector
//! ([`detection::DetectionLoss`], weight `detection_weight`), identity pairs (a clear frame
//! given as its own input, a fraction `identity_fraction` of the samples), so that a clear
//! region stays as it is, and pixel terms weighted up inside the vessel's box where the data
//! records it (`vessel_weight`). A fine-tune may train the generator's last layers alone
//! (`train_only`), its frozen trunk run in inference form.
//!
//! A checkpoint is one safetensors file holding both nets (`generator.*`, `discriminator.*`,
//! PyTorch names), both optimisers' moments (`adam_g.*`, `adam_d.*`) and, in its metadata, the
//! config, the epoch and the loss history: training resumes exactly where it stopped.

pub mod adam;
mod config;
pub mod data;
pub mod detection;
mod history;
pub mod perceptual;
mod pool;
mod sample;
pub mod seam;
mod window;

pub use config::{REFINE_LAYERS, TrainConfig};
pub use pool::ImagePool;
use sample::{Sample, sample};

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::conv::with_products_in;
use crate::dehaze::discriminator::DiscriminatorNames;
use crate::dehaze::generator::GeneratorNames;
use crate::dehaze::{Discriminator, DiscriminatorConfig, Generator, GeneratorConfig};
use crate::dehaze::{MARGIN, crop, reflect_pad};
use crate::error::{Error, Result};
use crate::metrics::{Side, cut_window};
pub use crate::rng::Rng;
use crate::weights::{Family, META_MODEL, Prefixed, WeightsFile, state_dict, write_safetensors};
use adam::{Adam, AdamConfig};
use data::{Pair, PairedDataset};
use detection::DetectionLoss;
use perceptual::Perceptual;

/// Held while a trainer seeds the backend's (global) generator and draws its initial weights.
static SEEDED_INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
/// Losses of one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepLosses {
    /// Epoch (from 1).
    pub epoch: usize,
    /// Global step (from 1).
    pub step: u64,
    /// Total generator loss.
    pub g: f32,
    /// Discriminator loss.
    pub d: f32,
    /// L1 term.
    pub l1: f32,
    /// Pixel MSE term.
    pub mse: f32,
    /// Adversarial term.
    pub adv: f32,
    /// Feature term through the frozen detector (0 without it).
    #[serde(default)]
    pub det: f32,
    /// Head term through the frozen detector (0 without it).
    #[serde(default)]
    pub det_head: f32,
    /// Seam term (0 without it).
    #[serde(default)]
    pub seam: f32,
    /// Edge term (0 without it).
    #[serde(default)]
    pub edge: f32,
}

fn bce(p: Tensor<4>, target: f32) -> Tensor<1> {
    // PyTorch's BCELoss clamps the logs at -100; clamping p does the same job.
    let p = p.clamp(1e-7, 1.0 - 1e-7);
    let loss = if target >= 0.5 {
        p.log().neg()
    } else {
        p.neg().add_scalar(1.0).log().neg()
    };
    loss.mean()
}

fn scalar(t: &Tensor<1>) -> Result<f32> {
    t.clone()
        .inner()
        .try_into_vec_as::<f32>()
        .map_err(|e| Error::Readback(format!("{e:?}")))
        .map(|v| v[0])
}

/// The GAN being trained, its optimisers and its history.
pub struct Trainer {
    /// What this run trains and how (kept in its checkpoints).
    pub config: TrainConfig,
    /// The generator (on the autodiff device).
    pub generator: Generator,
    /// The discriminator (on the autodiff device).
    pub discriminator: Discriminator,
    adam_g: Adam,
    adam_d: Adam,
    pool: ImagePool,
    perceptual: Option<Perceptual>,
    detection: Option<DetectionLoss>,
    /// The frozen trunk's inference form, made at the first step of a `train_only` run.
    trunk: Option<Generator>,
    device: Device,
    /// Epochs completed.
    pub epoch: usize,
    /// Every step's losses so far.
    pub history: Vec<StepLosses>,
}

/// Checkpoint metadata.
#[derive(Serialize, Deserialize)]
struct CheckpointMeta {
    config: TrainConfig,
    epoch: usize,
    step_g: u64,
    step_d: u64,
    history: Vec<StepLosses>,
}

const META_TRAIN: &str = "usv_vision.train";

impl Trainer {
    /// A fresh GAN on `device` (its autodiff form is used).
    pub fn new(
        config: TrainConfig,
        perceptual: Option<Perceptual>,
        device: &Device,
    ) -> Result<Self> {
        config.validate()?;
        config.precision.check_training(device)?;
        let device = device.clone().autodiff();
        // The backend's generator draws the initial weights: seeded, a run is reproducible. It
        // is global, so seeding and drawing are one step that other threads' trainers wait for.
        let (generator, discriminator) = {
            let _one_at_a_time = SEEDED_INIT.lock().unwrap_or_else(|e| e.into_inner());
            device.seed(config.seed);
            let nets = (
                GeneratorConfig::new().init(&device),
                DiscriminatorConfig::new().init(&device)?,
            );
            // burn draws a parameter's values when it is first read: read them all now.
            state_dict(&nets.0, &GeneratorNames)?;
            state_dict(&nets.1, &DiscriminatorNames)?;
            nets
        };
        Ok(Trainer {
            generator,
            discriminator,
            adam_g: Adam::new(config.adam_g()),
            adam_d: Adam::new(AdamConfig::new(config.lr_d)),
            pool: ImagePool::new(config.pool_size),
            perceptual,
            detection: None,
            trunk: None,
            device,
            epoch: 0,
            history: Vec::new(),
            config,
        })
    }

    /// Adds the term through the frozen detector, weighted by `detection_weight` (not held
    /// in checkpoints: give it again on resume).
    pub fn with_detection(mut self, loss: DetectionLoss) -> Self {
        self.detection = Some(loss);
        self
    }

    /// Starts the generator from trained weights (fine-tuning) instead of its random init.
    pub fn init_generator(&mut self, path: &Path) -> Result<()> {
        let file = WeightsFile::open(path)?;
        file.require(Family::Generator)?;
        // `train()` re-applies gradient tracking to the loaded tensors: without it the
        // generator would never move.
        self.generator = file
            .load_into(self.generator.clone(), &GeneratorNames, &self.device)?
            .train();
        Ok(())
    }

    /// Resumes from a checkpoint written by [`Trainer::save_checkpoint`].
    pub fn resume(path: &Path, perceptual: Option<Perceptual>, device: &Device) -> Result<Self> {
        let file = WeightsFile::open(path)?;
        file.require(Family::Checkpoint)?;
        let meta: CheckpointMeta = serde_json::from_str(file.metadata(META_TRAIN).unwrap_or(""))
            .map_err(|e| Error::WrongModel {
                path: path.to_path_buf(),
                reason: format!("checkpoint metadata: {e}"),
            })?;
        let mut t = Trainer::new(meta.config.clone(), perceptual, device)?;
        // `train()` re-applies gradient tracking to the freshly loaded tensors.
        t.generator = file
            .load_into(
                t.generator,
                &Prefixed("generator.", &GeneratorNames),
                &t.device,
            )?
            .train();
        t.discriminator = file
            .load_into(
                t.discriminator,
                &Prefixed("discriminator.", &DiscriminatorNames),
                &t.device,
            )?
            .train();
        t.adam_g = Adam::restore(meta.config.adam_g(), meta.step_g, &file, "adam_g.")?;
        t.adam_d = Adam::restore(
            AdamConfig::new(meta.config.lr_d),
            meta.step_d,
            &file,
            "adam_d.",
        )?;
        for i in 0.. {
            let Ok((values, shape)) = file.read_f32(&format!("pool.{i}")) else {
                break;
            };
            let dims: [usize; 4] = shape.try_into().map_err(|_| Error::WrongModel {
                path: path.to_path_buf(),
                reason: format!("pool.{i} is not a 4-d image batch"),
            })?;
            t.pool
                .images
                .push(Tensor::from_data(TensorData::new(values, dims), &t.device));
        }
        t.epoch = meta.epoch;
        t.history = meta.history;
        Ok(t)
    }

    /// Writes both nets, both optimisers and the history, atomically. (`valid()` first folds
    /// burn's per-thread BatchNorm running-statistic updates in: a plain visit would read them
    /// one step stale.)
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let mut tensors = Vec::new();
        let mut shapes = BTreeMap::new();
        for (prefix, sd) in [
            (
                "generator.",
                state_dict(&self.generator.valid(), &GeneratorNames)?,
            ),
            (
                "discriminator.",
                state_dict(&self.discriminator.valid(), &DiscriminatorNames)?,
            ),
        ] {
            for (name, shape, values) in sd {
                shapes.insert(name.clone(), shape.clone());
                tensors.push((format!("{prefix}{name}"), shape, values));
            }
        }
        for (i, img) in self.pool.images.iter().enumerate() {
            let values = img
                .clone()
                .inner()
                .try_into_vec_as::<f32>()
                .map_err(|e| Error::Readback(format!("{e:?}")))?;
            tensors.push((format!("pool.{i}"), img.dims().to_vec(), values));
        }
        tensors.extend(self.adam_g.tensors("adam_g.", &shapes));
        tensors.extend(self.adam_d.tensors("adam_d.", &shapes));
        let meta = CheckpointMeta {
            config: self.config.clone(),
            epoch: self.epoch,
            step_g: self.adam_g.step,
            step_d: self.adam_d.step,
            history: self.history.clone(),
        };
        let mut metadata = HashMap::new();
        metadata.insert(META_MODEL.to_string(), Family::Checkpoint.tag().to_string());
        metadata.insert(
            META_TRAIN.to_string(),
            serde_json::to_string(&meta).expect("serialisable"),
        );
        write_safetensors(path, &tensors, metadata, false)
    }

    /// Writes the generator alone, under its PyTorch names (loads into PyTorch and into
    /// [`Generator::load`]); fp16 halves the size.
    pub fn save_generator(&self, path: &Path, fp16: bool) -> Result<()> {
        let mut tensors = state_dict(&self.generator.valid(), &GeneratorNames)?;
        // PyTorch's strict `load_state_dict` also wants each BatchNorm's step counter.
        let counters: Vec<_> = tensors
            .iter()
            .filter_map(|(n, _, _)| n.strip_suffix(".running_mean"))
            .map(|bn| {
                (
                    format!("{bn}.num_batches_tracked"),
                    Vec::new(),
                    vec![self.adam_g.step as f32],
                )
            })
            .collect();
        tensors.extend(counters);
        let mut metadata = HashMap::new();
        metadata.insert(META_MODEL.to_string(), Family::Generator.tag().to_string());
        metadata.insert(
            "usv_vision.train".to_string(),
            serde_json::json!({"epochs": self.epoch, "config": self.config}).to_string(),
        );
        write_safetensors(path, &tensors, metadata, fp16)
    }

    /// Also the discriminator, for completeness.
    pub fn save_discriminator(&self, path: &Path) -> Result<()> {
        let tensors = state_dict(&self.discriminator.valid(), &DiscriminatorNames)?;
        let metadata = [(
            META_MODEL.to_string(),
            Family::Discriminator.tag().to_string(),
        )]
        .into();
        write_safetensors(path, &tensors, metadata, false)
    }

    /// HWC frames of `(w, h)` as an NCHW batch.
    fn batch(&self, frames: &[Vec<f32>], (w, h): (usize, usize)) -> Tensor<4> {
        let mut chw: Vec<f32> = Vec::with_capacity(frames.len() * 3 * w * h);
        for f in frames {
            for c in 0..3 {
                chw.extend(f.iter().skip(c).step_by(3).copied());
            }
        }
        Tensor::from_data(TensorData::new(chw, [frames.len(), 3, h, w]), &self.device)
    }

    /// The generator's output on HWC `frames` of `size`, as the run trains it: reflect-padded
    /// by [`MARGIN`] and cut back to the frame with `margin`, on the frozen trunk's features
    /// with `train_only`.
    fn generate(&mut self, frames: &[Vec<f32>], size: (usize, usize)) -> Result<Tensor<4>> {
        let x = if self.config.margin {
            let padded = (size.0 + 2 * MARGIN, size.1 + 2 * MARGIN);
            let frames: Vec<_> = frames
                .iter()
                .map(|f| reflect_pad(f, size, padded, (MARGIN, MARGIN)))
                .collect();
            self.batch(&frames, padded)
        } else {
            self.batch(frames, size)
        };
        let fake = match self.config.train_only {
            Some(tail) => {
                // The weights it is made from never change in this mode, a resumed run's included.
                let trunk = self
                    .trunk
                    .get_or_insert_with(|| self.generator.valid().for_inference());
                let features = trunk.trunk(x.clone().inner(), tail)?;
                self.generator
                    .forward_tail(tail, Tensor::from_inner(features), x)?
            }
            None => self.generator.forward(x)?,
        };
        Ok(if self.config.margin {
            let [b, ch, _, _] = fake.dims();
            fake.slice([
                0..b,
                0..ch,
                MARGIN..MARGIN + size.1,
                MARGIN..MARGIN + size.0,
            ])
        } else {
            fake
        })
    }

    /// One optimisation step of D then G on a batch of pairs.
    pub fn step(&mut self, pairs: &[&Pair], rng: &mut Rng) -> Result<StepLosses> {
        let samples = pairs.iter().map(|p| sample(&self.config, p, rng)).collect();
        self.step_on_pool(samples, rng)
    }

    /// [`Trainer::step_on`] on the pool's first thread ([`crate::cpu::on_pool`]), its
    /// convolutions multiplying in the run's precision.
    fn step_on_pool(&mut self, samples: Vec<Sample>, rng: &mut Rng) -> Result<StepLosses> {
        let precision = self.config.precision;
        with_products_in(precision, || {
            crate::cpu::on_pool(|| self.step_on(samples, rng))
        })
    }

    /// [`Trainer::step`] on pairs already sampled.
    fn step_on(&mut self, samples: Vec<Sample>, rng: &mut Rng) -> Result<StepLosses> {
        let (mut clear, mut hazy, mut masks) = (Vec::new(), Vec::new(), Vec::new());
        for [c, h, m] in samples {
            clear.push(c);
            hazy.push(h);
            masks.push(m);
        }
        let size = self.config.size;
        let y = self.batch(&clear, size);
        let fake = self.generate(&hazy, size)?;
        // The edge term's cut frames: drawn only when asked for, so that other runs keep their
        // stream.
        let edge = if self.config.edge_weight > 0.0 {
            let side = Side::ALL[rng.below(Side::ALL.len())];
            let [x, y0, cw, ch] = cut_window([size.0, size.1], side, seam::EDGE_CUT);
            let cut: Vec<Vec<f32>> = hazy
                .iter()
                .map(|f| crop(f, size.0, (cw, ch), (x, y0)))
                .collect();
            let cut_fake = self.generate(&cut, (cw, ch))?;
            Some(seam::edge_loss(cut_fake, fake.clone().detach(), side))
        } else {
            None
        };
        let c = &self.config;

        // Discriminator: real against (pooled) fake.
        let adversarial = c.train_only.is_none() || c.adv_weight > 0.0;
        let zero = || Tensor::<1>::zeros([1], &self.device);
        let d_loss = if adversarial {
            let pooled = self.pool.query(fake.clone(), rng);
            let d_loss = bce(self.discriminator.forward(y.clone())?, 1.0)
                + bce(self.discriminator.forward(pooled)?, 0.0);
            let d_grads = d_loss.backward();
            self.discriminator =
                self.adam_d
                    .step(self.discriminator.clone(), &d_grads, &DiscriminatorNames)?;
            d_loss
        } else {
            zero()
        };

        // Generator: reconstruction against the clear frame, and fooling the updated D.
        let diff = fake.clone() - y.clone();
        let (l1, mse) = (diff.clone().abs(), diff.powi_scalar(2));
        let (l1, mse) = if c.vessel_weight > 0.0 {
            let weight = self
                .batch(&masks, size)
                .mul_scalar(c.vessel_weight)
                .add_scalar(1.0);
            ((l1 * weight.clone()).mean(), (mse * weight).mean())
        } else {
            (l1.mean(), mse.mean())
        };
        let adv = if adversarial {
            bce(self.discriminator.forward(fake.clone())?, 1.0)
        } else {
            zero()
        };
        let mut g_loss = l1.clone().mul_scalar(c.l1_weight)
            + mse.clone().mul_scalar(c.mse_weight)
            + adv.clone().mul_scalar(c.adv_weight);
        if let (Some(p), true) = (&self.perceptual, c.perceptual_weight > 0.0) {
            g_loss = g_loss
                + p.loss(fake.clone(), y.clone())
                    .mul_scalar(c.perceptual_weight);
        }
        let seam = if c.seam_weight > 0.0 {
            let seam = seam::seam_loss(fake.clone(), self.batch(&hazy, size));
            g_loss = g_loss + seam.clone().mul_scalar(c.seam_weight);
            scalar(&seam)?
        } else {
            0.0
        };
        let edge = match edge {
            Some(edge) => {
                g_loss = g_loss + edge.clone().mul_scalar(c.edge_weight);
                scalar(&edge)?
            }
            None => 0.0,
        };
        let (mut det, mut det_head) = (0.0, 0.0);
        if let (Some(d), true) = (&self.detection, c.uses_detector()) {
            let terms = d.terms(fake, y, c.detection_head_weight > 0.0)?;
            det = scalar(&terms.features)?;
            det_head = scalar(&terms.head)?;
            g_loss = g_loss
                + terms.features.mul_scalar(c.detection_weight)
                + terms.head.mul_scalar(c.detection_head_weight);
        }
        let g_grads = g_loss.backward();
        self.generator = self
            .adam_g
            .step(self.generator.clone(), &g_grads, &GeneratorNames)?;

        let losses = StepLosses {
            epoch: self.epoch + 1,
            step: self.adam_g.step,
            g: scalar(&g_loss)?,
            d: scalar(&d_loss)?,
            l1: scalar(&l1)?,
            mse: scalar(&mse)?,
            adv: scalar(&adv)?,
            det,
            det_head,
            seam,
            edge,
        };
        if !(losses.g.is_finite() && losses.d.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "training diverged at step {}: {losses:?}",
                losses.step
            )));
        }
        self.history.push(losses);
        Ok(losses)
    }

    /// One pass over the data in a seeded random order; `on_step` sees each step's losses.
    /// A thread samples the pairs (rotation, crop or resize) a step ahead of the step that
    /// takes them, on a stream of its own, so that the epoch's numbers do not depend on how
    /// far ahead it runs.
    pub fn epoch(
        &mut self,
        data: &PairedDataset,
        mut on_step: impl FnMut(&StepLosses),
    ) -> Result<()> {
        let mut rng = Rng::new(self.config.seed.wrapping_add(self.epoch as u64 * 1_000_003));
        let mut order: Vec<usize> = (0..data.pairs.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.below(i + 1));
        }
        let mut sampling = Rng::new(rng.next_u64());
        let config = self.config.clone();
        std::thread::scope(|scope| {
            // At most one sampled batch waits for the step.
            let (ready, batches) = std::sync::mpsc::sync_channel::<Vec<Sample>>(1);
            let order = &order;
            scope.spawn(move || {
                for chunk in order.chunks(config.batch_size) {
                    let batch = chunk
                        .iter()
                        .map(|&i| sample(&config, &data.pairs[i], &mut sampling))
                        .collect();
                    // The step has stopped (an error): nothing more to sample.
                    if ready.send(batch).is_err() {
                        return;
                    }
                }
            });
            for batch in batches {
                let losses = self.step_on_pool(batch, &mut rng)?;
                on_step(&losses);
            }
            Ok(())
        })?;
        self.epoch += 1;
        Ok(())
    }
}
