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
pub mod data;
pub mod detection;
pub mod perceptual;
pub mod seam;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::dehaze::discriminator::DiscriminatorNames;
use crate::dehaze::generator::{GeneratorNames, Tail};
use crate::dehaze::{
    Discriminator, DiscriminatorConfig, Generator, GeneratorConfig, to_unit_range,
};
use crate::dehaze::{MARGIN, reflect_pad};
use crate::error::{Error, Result};
use crate::resize::resize_bicubic_f32;
pub use crate::rng::Rng;
use crate::weights::{Family, META_MODEL, Prefixed, WeightsFile, state_dict, write_safetensors};
use adam::{Adam, AdamConfig};
use data::{Pair, PairedDataset};
use detection::DetectionLoss;
use perceptual::Perceptual;

/// What training does; the defaults are the paper's (text form of the loss).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Training frame size `(width, height)`, multiples of 32.
    pub size: (usize, usize),
    /// Frames per step.
    pub batch_size: usize,
    /// Weight of the L1 term.
    pub l1_weight: f32,
    /// Weight of the pixel MSE term.
    pub mse_weight: f32,
    /// Weight of the adversarial BCE term.
    pub adv_weight: f32,
    /// Weight of the VGG-16 relu3_1 perceptual term (needs feature weights).
    pub perceptual_weight: f32,
    /// Generator learning rate.
    pub lr_g: f64,
    /// Discriminator learning rate.
    pub lr_d: f64,
    /// Past fakes kept for the discriminator.
    pub pool_size: usize,
    /// Crop a random window of `size` instead of resizing the whole frame to it.
    pub crop: bool,
    /// With `crop`: draw the window among those that hold the vessel's box (or, for a box
    /// larger than the window, its centre) where the pair records one. A far vessel is a few
    /// hundred pixels of a frame, and a uniform window misses it most of the time, so the
    /// detector's terms would mostly score empty sea.
    #[serde(default)]
    pub crop_vessel: bool,
    /// Reflect-pad each input by [`MARGIN`] px on every side, as [`ResizeMode::Margin`] does
    /// when the generator runs, and score only the frame inside. Trained on bare frames, the
    /// generator learns behaviour keyed to its own zero-padded border (in whole frames, always
    /// the same sky and sea), which it then paints as a band along a real frame's edges; with
    /// the margin its border lies outside the frame in training as in use.
    ///
    /// [`ResizeMode::Margin`]: crate::dehaze::ResizeMode::Margin
    #[serde(default)]
    pub margin: bool,
    /// Joint random rotations by multiples of 90 degrees.
    pub rotate: bool,
    /// Seed of every random choice.
    pub seed: u64,
    /// Weight of the term through the frozen detector (needs [`Trainer::with_detection`]).
    #[serde(default)]
    pub detection_weight: f32,
    /// Fraction of the samples whose input is the clear frame itself (identity pairs).
    #[serde(default)]
    pub identity_fraction: f32,
    /// Weight of the detector's head term (objectness and boat class against the clear
    /// frame's; needs [`Trainer::with_detection`]).
    #[serde(default)]
    pub detection_head_weight: f32,
    /// Extra weight of the pixel terms (L1 and MSE) inside the vessel's box, where a pair
    /// records one ([`data::Pair::vessel`]): a pixel there counts `1 + vessel_weight` times. The
    /// vessel is a few hundred pixels of a frame, so the unweighted terms hardly notice it
    /// fading into the haze.
    #[serde(default)]
    pub vessel_weight: f32,
    /// Learning-rate multiplier of the generator's last two convolutions ([`REFINE_LAYERS`]),
    /// the only layers that see the input frame at full resolution: sharpening the faint detail
    /// of a far vessel means growing their input weights several times over, which Adam's
    /// steps of about `lr_g` each would take thousands of steps to do.
    #[serde(default = "one")]
    pub refine_lr_scale: f64,
    /// Train this tail of the generator alone, the rest frozen. The frozen trunk then runs in
    /// its inference form, outside autodiff, so a step costs a small fraction of a full one and
    /// the tail can take the thousands of steps that a new gain asks of it. The trunk's
    /// BatchNorms use their running statistics, as at inference. The discriminator is trained
    /// only while `adv_weight` is above 0.
    #[serde(default)]
    pub train_only: Option<Tail>,
    /// Weight of the seam term ([`seam::seam_loss`]): the mean step of the generator's change
    /// along the frame's outermost lines, in the generator's [-1, 1] (a level is 2 / 255).
    /// Frames need 64 px a side.
    #[serde(default)]
    pub seam_weight: f32,
}

/// The generator's refinement layers (PyTorch name prefixes), see
/// [`TrainConfig::refine_lr_scale`].
pub const REFINE_LAYERS: &[&str] = Tail::Refinement.layers();

/// Held while a trainer seeds the backend's (global) generator and draws its initial weights.
static SEEDED_INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one() -> f64 {
    1.0
}

/// A box `[x1, y1, x2, y2]` of a `size` frame after `image`'s clockwise rotation by `k`
/// quarter turns.
fn rotate_box([x1, y1, x2, y2]: [f32; 4], k: usize, (w, h): (f32, f32)) -> [f32; 4] {
    match k % 4 {
        1 => [h - y2, x1, h - y1, x2],
        2 => [w - x2, h - y2, w - x1, h - y1],
        3 => [y1, w - x2, y2, w - x1],
        _ => [x1, y1, x2, y2],
    }
}

/// The first pixel of a random `window` of a `frame` along one axis: uniform over the frame, or,
/// given a span `(lo, hi)`, uniform over the starts whose window holds the span (its centre, if
/// the span is wider than the window). One draw either way, so a run's stream is the same.
fn window_start(rng: &mut Rng, frame: usize, window: usize, span: Option<(f32, f32)>) -> usize {
    let last = frame - window;
    let (first, last) = match span {
        Some((lo, hi)) => {
            let (lo, hi) = if hi - lo > window as f32 {
                let c = 0.5 * (lo + hi);
                (c, c)
            } else {
                (lo, hi)
            };
            let first = (hi - window as f32).ceil().clamp(0.0, last as f32) as usize;
            (
                first,
                (lo.floor().clamp(0.0, last as f32) as usize).max(first),
            )
        }
        None => (0, last),
    };
    first + rng.below(last - first + 1)
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            size: (256, 192),
            batch_size: 1,
            l1_weight: 1.0,
            mse_weight: 1.0,
            adv_weight: 1.0,
            perceptual_weight: 0.0,
            lr_g: 1e-4,
            lr_d: 0.8e-4,
            pool_size: 10,
            crop: false,
            crop_vessel: false,
            margin: false,
            rotate: true,
            seed: 0,
            detection_weight: 0.0,
            identity_fraction: 0.0,
            detection_head_weight: 0.0,
            vessel_weight: 0.0,
            refine_lr_scale: 1.0,
            train_only: None,
            seam_weight: 0.0,
        }
    }
}

impl TrainConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<()> {
        let (w, h) = self.size;
        if w < 96 || h < 96 || w % 32 != 0 || h % 32 != 0 {
            return Err(Error::InvalidConfig(format!(
                "training size {w}x{h} must be multiples of 32, at least 96 (the PatchGAN's minimum)"
            )));
        }
        if self.batch_size == 0
            || !(self.lr_g > 0.0 && self.lr_d > 0.0)
            || !(self.refine_lr_scale > 0.0 && self.refine_lr_scale.is_finite())
        {
            return Err(Error::InvalidConfig(format!(
                "batch size {}, learning rates {} and {} and the refinement layers' scale {} \
                 must be positive",
                self.batch_size, self.lr_g, self.lr_d, self.refine_lr_scale
            )));
        }
        let weight = |w: f32| w >= 0.0 && w.is_finite();
        if !((0.0..=1.0).contains(&self.identity_fraction)
            && weight(self.detection_weight)
            && weight(self.detection_head_weight)
            && weight(self.vessel_weight)
            && weight(self.seam_weight))
        {
            return Err(Error::InvalidConfig(format!(
                "identity fraction {} must lie in [0, 1] and detection weights {} and {}, \
                 vessel weight {} and seam weight {} be finite and not negative",
                self.identity_fraction,
                self.detection_weight,
                self.detection_head_weight,
                self.vessel_weight,
                self.seam_weight
            )));
        }
        let span = crate::metrics::SEAM_LINES + crate::metrics::SEAM_FIT;
        if self.seam_weight > 0.0 && (w < span || h < span) {
            return Err(Error::InvalidConfig(format!(
                "the seam term reads {span} px from each edge: training size {w}x{h} is too small"
            )));
        }
        Ok(())
    }

    /// The generator's optimiser settings.
    fn adam_g(&self) -> AdamConfig {
        AdamConfig {
            scaled: REFINE_LAYERS,
            scale: self.refine_lr_scale,
            ..AdamConfig::new(self.lr_g)
        }
    }

    /// Whether a term through the frozen detector is on (its feature or its head term).
    pub fn uses_detector(&self) -> bool {
        self.detection_weight > 0.0 || self.detection_head_weight > 0.0
    }
}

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
}

/// pix2pix's image pool: once full, half the time the discriminator sees an older fake.
#[derive(Debug)]
pub struct ImagePool {
    capacity: usize,
    images: Vec<Tensor<4>>,
}

impl ImagePool {
    /// A pool of `capacity` fakes (0 disables it).
    pub fn new(capacity: usize) -> Self {
        ImagePool {
            capacity,
            images: Vec::new(),
        }
    }

    /// Stores `fake` (detached) and returns it or, with probability 0.5 once full, an older
    /// one it replaces.
    pub fn query(&mut self, fake: Tensor<4>, rng: &mut Rng) -> Tensor<4> {
        let fake = fake.detach();
        if self.capacity == 0 {
            return fake;
        }
        if self.images.len() < self.capacity {
            self.images.push(fake.clone());
            return fake;
        }
        if rng.unit() > 0.5 {
            let i = rng.below(self.capacity);
            std::mem::replace(&mut self.images[i], fake)
        } else {
            fake
        }
    }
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

    /// The clear target, the input and (with a vessel weight) the vessel's mask, each rotated,
    /// cropped or resized alike to the training size, as HWC values: the frames in [-1, 1],
    /// the mask in [0, 1].
    fn sample(&self, pair: &Pair, rng: &mut Rng) -> [Vec<f32>; 3] {
        let (w, h) = self.config.size;
        let (fw, fh) = pair.clear.dimensions();
        let mut hazy = &pair.hazy;
        // Drawn only when asked for, so that runs without identity pairs keep their stream.
        if self.config.identity_fraction > 0.0 && rng.unit() < self.config.identity_fraction as f64
        {
            hazy = &pair.clear;
        }
        let mask = (self.config.vessel_weight > 0.0).then(|| {
            let inside = |x: u32, y: u32| {
                pair.vessel.is_some_and(|[x1, y1, x2, y2]| {
                    let (cx, cy) = (x as f32 + 0.5, y as f32 + 0.5);
                    (x1..=x2).contains(&cx) && (y1..=y2).contains(&cy)
                })
            };
            RgbImage::from_fn(fw, fh, |x, y| image::Rgb([255 * inside(x, y) as u8; 3]))
        });
        let mut images = [pair.clear.clone(), hazy.clone()]
            .into_iter()
            .chain(mask)
            .collect::<Vec<_>>();
        let mut vessel = pair.vessel;
        if self.config.rotate {
            let k = rng.below(4);
            vessel = vessel.map(|b| rotate_box(b, k, (fw as f32, fh as f32)));
            for img in &mut images {
                *img = match k {
                    1 => image::imageops::rotate90(img),
                    2 => image::imageops::rotate180(img),
                    3 => image::imageops::rotate270(img),
                    _ => continue,
                };
            }
        }
        let (fw, fh) = (images[0].width() as usize, images[0].height() as usize);
        let mut out: Vec<Vec<f32>> = if self.config.crop && fw >= w && fh >= h {
            let held = vessel.filter(|_| self.config.crop_vessel);
            let x0 = window_start(rng, fw, w, held.map(|b| (b[0], b[2])));
            let y0 = window_start(rng, fh, h, held.map(|b| (b[1], b[3])));
            let (x0, y0) = (x0 as u32, y0 as u32);
            images
                .iter()
                .map(|img| {
                    to_unit_range(
                        &image::imageops::crop_imm(img, x0, y0, w as u32, h as u32).to_image(),
                    )
                })
                .collect()
        } else {
            images
                .iter()
                .map(|img| resize_bicubic_f32(&to_unit_range(img), (fw, fh), 3, (w, h)))
                .collect()
        };
        // No vessel weight: an empty mask. Bicubic overshoot at the box's edges stays a weight
        // in [0, 1].
        out.resize_with(3, Vec::new);
        out[2].iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
        out.try_into().expect("clear, hazy and mask")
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

    /// One optimisation step of D then G on a batch of pairs.
    pub fn step(&mut self, pairs: &[&Pair], rng: &mut Rng) -> Result<StepLosses> {
        let (mut clear, mut hazy, mut masks) = (Vec::new(), Vec::new(), Vec::new());
        for p in pairs {
            let [c, h, m] = self.sample(p, rng);
            clear.push(c);
            hazy.push(h);
            masks.push(m);
        }
        let size = self.config.size;
        let y = self.batch(&clear, size);
        let frame = self.batch(&hazy, size);
        let x = if self.config.margin {
            let padded = (size.0 + 2 * MARGIN, size.1 + 2 * MARGIN);
            let hazy: Vec<_> = hazy
                .iter()
                .map(|f| reflect_pad(f, size, padded, (MARGIN, MARGIN)))
                .collect();
            self.batch(&hazy, padded)
        } else {
            frame.clone()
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
        let fake = if self.config.margin {
            let [b, ch, _, _] = fake.dims();
            fake.slice([
                0..b,
                0..ch,
                MARGIN..MARGIN + size.1,
                MARGIN..MARGIN + size.0,
            ])
        } else {
            fake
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
            let seam = seam::seam_loss(fake.clone(), frame);
            g_loss = g_loss + seam.clone().mul_scalar(c.seam_weight);
            scalar(&seam)?
        } else {
            0.0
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
        for chunk in order.chunks(self.config.batch_size) {
            let pairs: Vec<_> = chunk.iter().map(|&i| &data.pairs[i]).collect();
            let losses = self.step(&pairs, &mut rng)?;
            on_step(&losses);
        }
        self.epoch += 1;
        Ok(())
    }

    /// The losses as CSV (`epoch,step,g_loss,d_loss,l1,mse,adv,det,det_head,seam`).
    pub fn history_csv(&self) -> String {
        let mut s = String::from("epoch,step,g_loss,d_loss,l1,mse,adv,det,det_head,seam\n");
        for h in &self.history {
            s.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{}\n",
                h.epoch, h.step, h.g, h.d, h.l1, h.mse, h.adv, h.det, h.det_head, h.seam
            ));
        }
        s
    }

    /// The paper's loss figure: generator and discriminator loss per step (smoothed).
    pub fn loss_figure(&self) -> crate::plot::Figure<'static> {
        use crate::plot::{Chart, Figure, Series};
        let smooth = |f: fn(&StepLosses) -> f32| -> Vec<(f64, f64)> {
            let k = (self.history.len() / 100).max(1);
            self.history
                .chunks(k)
                .map(|c| {
                    (
                        c[c.len() - 1].step as f64,
                        c.iter().map(|h| f(h) as f64).sum::<f64>() / c.len() as f64,
                    )
                })
                .collect()
        };
        let chart = Chart {
            title: "GAN training losses",
            x_label: "step",
            y_label: "loss (smoothed)",
            series: vec![
                Series {
                    label: "generator",
                    color: image::Rgb([220, 50, 47]),
                    points: smooth(|h| h.g),
                },
                Series {
                    label: "discriminator",
                    color: image::Rgb([38, 139, 210]),
                    points: smooth(|h| h.d),
                },
            ],
            equal_axes: false,
        };
        Figure::single(chart, (900, 420))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_turns_with_its_frame() {
        // A 40x30 frame: turning it by a quarter four times brings a box back; each turn keeps
        // it inside the turned frame's bounds.
        let b = [2.0, 5.0, 12.0, 9.0];
        let mut turned = b;
        let mut size = (40.0, 30.0);
        for _ in 0..4 {
            turned = rotate_box(turned, 1, size);
            size = (size.1, size.0);
            assert!(
                turned[0] >= 0.0 && turned[2] <= size.0 && turned[1] >= 0.0 && turned[3] <= size.1
            );
        }
        assert_eq!(turned, b);
        // Clockwise: the top-left corner goes to the top-right.
        assert_eq!(
            rotate_box([0.0, 0.0, 1.0, 1.0], 1, (40.0, 30.0)),
            [29.0, 0.0, 30.0, 1.0]
        );
        assert_eq!(rotate_box(b, 2, (40.0, 30.0)), [28.0, 21.0, 38.0, 25.0]);
        assert_eq!(rotate_box(b, 3, (40.0, 30.0)), [5.0, 28.0, 9.0, 38.0]);
    }

    #[test]
    fn a_vessel_window_always_holds_the_vessel() {
        let mut rng = Rng::new(3);
        for _ in 0..500 {
            let x0 = window_start(&mut rng, 640, 256, Some((500.0, 530.0)));
            assert!(x0 as f32 <= 500.0 && x0 as f32 + 256.0 >= 530.0, "{x0}");
            // Wider than the window: its centre is held.
            let x0 = window_start(&mut rng, 640, 256, Some((10.0, 600.0)));
            assert!(x0 as f32 <= 305.0 && x0 as f32 + 256.0 >= 305.0, "{x0}");
            // At the frame's edge the window stays inside the frame.
            let x0 = window_start(&mut rng, 640, 256, Some((630.0, 640.0)));
            assert_eq!(x0, 384);
        }
        // Without a span: every start is drawn, as a uniform crop draws it.
        let (mut a, mut b) = (Rng::new(9), Rng::new(9));
        let starts: std::collections::BTreeSet<_> = (0..2000)
            .map(|_| window_start(&mut a, 40, 32, None))
            .collect();
        assert_eq!(starts, (0..=8).collect());
        for _ in 0..2000 {
            b.below(9);
        }
        assert_eq!(a.next_u64(), b.next_u64());
    }
}
