//! What a training run does: the losses' weights, the optimisers' rates, the sampling of
//! frames, and what is trained. A checkpoint records it, so a resumed run goes on as it was.

use serde::{Deserialize, Serialize};

use super::adam::AdamConfig;
use crate::dehaze::generator::Tail;
use crate::error::{Error, Result};
use crate::precision::Precision;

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
    /// Reflect-pad each input by [`MARGIN`](crate::dehaze::MARGIN) px on every side, as [`ResizeMode::Margin`] does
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
    /// Weight of the term through the frozen detector (needs [`Trainer::with_detection`](super::Trainer::with_detection)).
    #[serde(default)]
    pub detection_weight: f32,
    /// Fraction of the samples whose input is the clear frame itself (identity pairs).
    #[serde(default)]
    pub identity_fraction: f32,
    /// Weight of the detector's head term (objectness and boat class against the clear
    /// frame's; needs [`Trainer::with_detection`](super::Trainer::with_detection)).
    #[serde(default)]
    pub detection_head_weight: f32,
    /// Extra weight of the pixel terms (L1 and MSE) inside the vessel's box, where a pair
    /// records one ([`data::Pair::vessel`](super::data::Pair::vessel)): a pixel there counts `1 + vessel_weight` times. The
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
    /// Weight of the seam term ([`seam::seam_loss`](super::seam::seam_loss)): the mean step of the generator's change
    /// along the frame's outermost lines, in the generator's [-1, 1] (a level is 2 / 255).
    /// Frames need 64 px a side.
    #[serde(default)]
    pub seam_weight: f32,
    /// Weight of the edge term ([`seam::edge_loss`](super::seam::edge_loss)): the mean shift
    /// along the lines nearest a cut between the output of the frame cut short on a side drawn
    /// each step and the output of the whole frame there, in the generator's [-1, 1]. It costs
    /// a second generator pass per step. Frames need 128 px a side. Training the whole
    /// generator, its encoder's BatchNorms normalise each of the two frames by its own
    /// statistics, which shifts the outputs too; with `train_only` the trunk runs on its
    /// running statistics and the shift is the edge's alone.
    #[serde(default)]
    pub edge_weight: f32,
    /// What the convolutions multiply in: f32, or bf16 on the CPU core
    /// ([`crate::conv::with_products_in`]); the master weights, the optimisers and every other
    /// operation stay f32. A checkpoint keeps it, so a resumed run goes on in it.
    #[serde(default)]
    pub precision: Precision,
}

/// The generator's refinement layers (PyTorch name prefixes), see
/// [`TrainConfig::refine_lr_scale`].
pub const REFINE_LAYERS: &[&str] = Tail::Refinement.layers();

fn one() -> f64 {
    1.0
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
            edge_weight: 0.0,
            precision: Precision::F32,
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
            && weight(self.seam_weight)
            && weight(self.edge_weight))
        {
            return Err(Error::InvalidConfig(format!(
                "identity fraction {} must lie in [0, 1] and detection weights {} and {}, \
                 vessel weight {}, seam weight {} and edge weight {} be finite and not negative",
                self.identity_fraction,
                self.detection_weight,
                self.detection_head_weight,
                self.vessel_weight,
                self.seam_weight,
                self.edge_weight
            )));
        }
        let span = crate::metrics::SEAM_SPAN;
        if self.seam_weight > 0.0 && (w < span || h < span) {
            return Err(Error::InvalidConfig(format!(
                "the seam term reads {span} px from each edge: training size {w}x{h} is too small"
            )));
        }
        // The cut frame keeps the lines the term reads and stays a multiple of 32.
        let edge = super::seam::EDGE_CUT + crate::metrics::SEAM_LINES;
        let edge = edge.div_ceil(32) * 32;
        if self.edge_weight > 0.0 && (w < edge || h < edge) {
            return Err(Error::InvalidConfig(format!(
                "the edge term cuts a frame short by {} px and reads {} lines: training size \
                 {w}x{h} is too small ({edge} px a side)",
                super::seam::EDGE_CUT,
                crate::metrics::SEAM_LINES
            )));
        }
        Ok(())
    }

    /// The generator's optimiser settings.
    pub(super) fn adam_g(&self) -> AdamConfig {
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
