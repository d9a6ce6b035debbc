//! YOLOv5 weights: ultralytics state_dict names (`model.{i}.*`) onto the burn module's fields,
//! and the config and class names a converted checkpoint carries in its metadata.

use std::path::Path;

use burn::tensor::Device;

use super::config::{CheckpointConfig, Yolov5Config};
use super::model::Yolov5;
use crate::error::{Error, Result};
use crate::weights::{Family, META_CONFIG, META_NAMES, TorchNames, WeightsFile};

/// Burn field path of each yaml layer that has weights.
const LAYERS: [(&str, usize); 19] = [
    ("backbone.stem", 0),
    ("backbone.down1", 1),
    ("backbone.stage1", 2),
    ("backbone.down2", 3),
    ("backbone.stage2", 4),
    ("backbone.down3", 5),
    ("backbone.stage3", 6),
    ("backbone.down4", 7),
    ("backbone.stage4", 8),
    ("backbone.sppf", 9),
    ("neck.lateral5", 10),
    ("neck.top_down4", 13),
    ("neck.lateral4", 14),
    ("neck.top_down3", 17),
    ("neck.down3", 18),
    ("neck.bottom_up4", 20),
    ("neck.down4", 21),
    ("neck.bottom_up5", 23),
    ("head", 24),
];

/// The name mapping of [`Yolov5`].
pub struct Yolov5Names;

impl TorchNames for Yolov5Names {
    fn torch_name(&self, burn_path: &str) -> String {
        for (prefix, index) in LAYERS {
            if let Some(rest) = burn_path
                .strip_prefix(prefix)
                .and_then(|r| r.strip_prefix('.'))
            {
                return format!("model.{index}.{rest}");
            }
        }
        burn_path.to_string()
    }

    fn ignorable(&self, torch_name: &str) -> bool {
        // `anchor_grid` is derived from the anchors (older files save it).
        torch_name.ends_with("num_batches_tracked") || torch_name == "model.24.anchor_grid"
    }
}

/// A loaded YOLOv5: the network, its config and its class names.
#[derive(Debug)]
pub struct LoadedYolov5 {
    /// The network.
    pub model: Yolov5,
    /// The config it was built from.
    pub config: Yolov5Config,
    /// Class names, index = class id.
    pub names: Vec<String>,
}

impl Yolov5 {
    /// Loads a converted checkpoint: config and names from the metadata, or, for a plain
    /// `save_file(model.state_dict())` without them, inferred from the tensor shapes.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<LoadedYolov5> {
        let file = WeightsFile::open(path)?;
        let (config, names) = read_config(&file)?;
        let model = Self::load_weights(&file, &config, device)?;
        Ok(LoadedYolov5 {
            model,
            config,
            names,
        })
    }

    /// Builds the model `config` describes and fills it from `file`.
    pub fn load_weights(
        file: &WeightsFile,
        config: &Yolov5Config,
        device: &Device,
    ) -> Result<Yolov5> {
        file.require(Family::Yolov5)?;
        // Every parameter must come from the file: a config several times larger than the file
        // holds (a corrupt or hostile header) is refused before its model is allocated.
        let holds = file.total_elements() as f64;
        let needs = config.approx_params();
        if needs > 4.0 * holds + 1e6 {
            return Err(Error::WrongModel {
                path: file.path().to_path_buf(),
                reason: format!(
                    "its config (depth {}, width {}, {} classes) needs about {needs:.0} parameters, the file holds only {holds:.0} values",
                    config.depth_multiple, config.width_multiple, config.num_classes
                ),
            });
        }
        file.load_into(config.init(device)?, &Yolov5Names, device)
    }
}

/// The config and names from the metadata, or inferred from the tensors.
pub fn read_config(file: &WeightsFile) -> Result<(Yolov5Config, Vec<String>)> {
    file.require(Family::Yolov5)?;
    let bad = |what: &str, e: serde_json::Error| Error::WrongModel {
        path: file.path().to_path_buf(),
        reason: format!("metadata `{what}` is not valid: {e}"),
    };
    let config = match file.metadata(META_CONFIG) {
        Some(json) => {
            let c: CheckpointConfig =
                serde_json::from_str(json).map_err(|e| bad(META_CONFIG, e))?;
            Yolov5Config::from_checkpoint(&c)?
        }
        None => infer_config(file)?,
    };
    let names = match file.metadata(META_NAMES) {
        Some(json) => serde_json::from_str::<Vec<String>>(json).map_err(|e| bad(META_NAMES, e))?,
        None => (0..config.num_classes)
            .map(|i| format!("class{i}"))
            .collect(),
    };
    if names.len() != config.num_classes {
        return Err(Error::WrongModel {
            path: file.path().to_path_buf(),
            reason: format!(
                "{} class names for a model of {} classes",
                names.len(),
                config.num_classes
            ),
        });
    }
    Ok((config, names))
}

/// Reads width, depth and classes off the tensor shapes of a standard P5 layout.
fn infer_config(file: &WeightsFile) -> Result<Yolov5Config> {
    let wrong = |reason: String| Error::WrongModel {
        path: file.path().to_path_buf(),
        reason,
    };
    let stem = file.shape("model.0.conv.weight").unwrap_or_default();
    let head = file
        .shape("model.24.m.0.weight")
        .ok_or_else(|| wrong("no `model.24.m.0.weight`: not a P5 detection model".into()))?;
    let width = stem[0] as f64 / 64.0;
    let outputs = head[0];
    if outputs % 3 != 0 || outputs < 18 {
        return Err(wrong(format!(
            "detection head has {outputs} outputs, not 3 * (nc + 5)"
        )));
    }
    // Layer 2 has max(round(3 d), 1) bottlenecks: 1, 2, 3, 4 for d = 0.33, 0.67, 1.0, 1.33.
    let bottlenecks = (0..)
        .take_while(|j| {
            file.shape(&format!("model.2.m.{j}.cv1.conv.weight"))
                .is_some()
        })
        .count();
    let depth = match bottlenecks {
        1 => 0.33,
        2 => 0.67,
        3 => 1.0,
        4 => 1.33,
        n => n as f64 / 3.0,
    };
    let mut config = Yolov5Config::new()
        .with_depth_multiple(depth)
        .with_width_multiple(width)
        .with_num_classes(outputs / 3 - 5);
    if let Ok((anchors, shape)) = file.read_f32("model.24.anchors")
        && shape == [3, 3, 2]
    {
        for (level, stride) in super::config::STRIDES.iter().enumerate() {
            for k in 0..6 {
                config.anchors[level][k] = anchors[level * 6 + k] * *stride as f32;
            }
        }
    }
    config.validate()?;
    Ok(config)
}
