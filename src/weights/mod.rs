//! PyTorch weights in safetensors files, loaded into burn modules under their PyTorch names.
//!
//! One loader serves every model: it walks the module's parameters (a burn [`ModuleMapper`]),
//! asks the model for each parameter's PyTorch name, and checks name, shape and dtype itself,
//! so a wrong file is a typed error naming the tensor, never a panic or a silent partial load.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Device, Tensor, TensorData};
use safetensors::tensor::TensorInfo;
use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, Result};

/// Metadata key naming the model family (`yolov5`, `dehaze-generator`, ...).
pub const META_MODEL: &str = "usv_vision.model";
/// Metadata key holding the model's config as JSON.
pub const META_CONFIG: &str = "usv_vision.config";
/// Metadata key holding the class names as a JSON list.
pub const META_NAMES: &str = "usv_vision.names";

/// The models a weights file of this crate can hold, each tagged by [`META_MODEL`], so that a
/// file given for the wrong model is refused with what it holds rather than with the first
/// tensor it lacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// An ultralytics YOLOv5 detector.
    Yolov5,
    /// The dehazing GAN's generator.
    Generator,
    /// The dehazing GAN's discriminator.
    Discriminator,
    /// A training checkpoint of `train_dehazer` (both networks and their optimisers).
    Checkpoint,
}

impl Family {
    const ALL: [Family; 4] = [
        Family::Yolov5,
        Family::Generator,
        Family::Discriminator,
        Family::Checkpoint,
    ];

    /// The [`META_MODEL`] tag.
    pub const fn tag(self) -> &'static str {
        match self {
            Family::Yolov5 => "yolov5",
            Family::Generator => "dehaze-generator",
            Family::Discriminator => "dehaze-discriminator",
            Family::Checkpoint => "dehaze-gan-checkpoint",
        }
    }

    /// What a message calls it.
    fn description(self) -> &'static str {
        match self {
            Family::Yolov5 => "a YOLOv5 detector",
            Family::Generator => "a dehazing generator",
            Family::Discriminator => "a dehazing discriminator",
            Family::Checkpoint => "a training checkpoint of train_dehazer",
        }
    }

    /// A tensor that every file of the family holds under its PyTorch names and no other
    /// family's does: what tells an untagged file (one converted from PyTorch) apart.
    fn signature(self) -> Option<&'static str> {
        match self {
            Family::Yolov5 => Some("model.0.conv.weight"),
            Family::Generator => Some("conv0.weight"),
            Family::Discriminator => Some("main.0.weight"),
            Family::Checkpoint => None,
        }
    }

    /// Why a file holds none of the family's tensors.
    fn missing(self, file: &WeightsFile) -> String {
        match self {
            Family::Yolov5 if file.shape("model.0.conv.conv.weight").is_some() => {
                "it looks like a v5.0-era model with a Focus stem; only v6.0+ P5 models are \
                 supported"
                    .into()
            }
            Family::Yolov5 => "it has no `model.0.conv.weight`, so it is not an ultralytics \
                               YOLOv5 state_dict"
                .into(),
            _ => format!("holds none of the tensors of {}", self.description()),
        }
    }
}

/// The `enter_module` / `exit_module` pair of a burn visitor or mapper that keeps the module
/// path in a `path: Vec<String>` field (how PyTorch names are found).
macro_rules! track_path {
    () => {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }

        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
    };
}
pub(crate) use track_path;

/// One tensor of a state_dict: PyTorch name, shape, values (row-major f32).
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Describes how a model's burn parameter paths map onto the PyTorch names in a file.
pub trait TorchNames {
    /// The PyTorch state_dict name of the parameter at `burn_path` (dot-separated field path,
    /// with burn's `gamma`/`beta` for norm layers already turned into `weight`/`bias`).
    fn torch_name(&self, burn_path: &str) -> String;

    /// Whether a tensor of the file may stay unused (derived buffers such as
    /// `num_batches_tracked`); anything else unused makes loading fail.
    fn ignorable(&self, torch_name: &str) -> bool {
        torch_name.ends_with("num_batches_tracked")
    }
}

/// A safetensors file read and validated in memory: header, offsets and lengths checked.
pub struct WeightsFile {
    path: PathBuf,
    bytes: Vec<u8>,
    metadata: HashMap<String, String>,
    /// The header, parsed once: every lookup reads it instead of re-parsing the JSON.
    index: HashMap<String, TensorInfo>,
    /// Where the tensor data begins (after the 8-byte length and the header).
    data_start: usize,
}

impl std::fmt::Debug for WeightsFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightsFile")
            .field("path", &self.path)
            .field("bytes", &self.bytes.len())
            .field("metadata", &self.metadata)
            .finish()
    }
}

impl WeightsFile {
    /// Reads and validates a safetensors file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        Self::open_with_limit(path, crate::limits::MAX_WEIGHTS_BYTES)
    }

    /// Reads and validates a safetensors file of at most `max_bytes`: a larger file is refused
    /// before it is read.
    pub fn open_with_limit(path: impl AsRef<Path>, max_bytes: u64) -> Result<Self> {
        let path = path.as_ref();
        let len = std::fs::metadata(path)
            .map_err(|e| Error::io(path, e))?
            .len();
        if len > max_bytes {
            return Err(Error::TooLarge {
                what: format!("weights file {}", path.display()),
                found: len,
                limit: max_bytes,
                unit: "bytes",
            });
        }
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(path, bytes)
    }

    /// Validates safetensors bytes; `path` is only used in error messages.
    pub fn from_bytes(path: impl Into<PathBuf>, bytes: Vec<u8>) -> Result<Self> {
        let path = path.into();
        let corrupt = |reason: String| Error::CorruptWeights {
            path: path.clone(),
            reason,
        };
        let (header_len, meta) =
            SafeTensors::read_metadata(&bytes).map_err(|e| corrupt(e.to_string()))?;
        // `deserialize` checks every tensor's offsets against the buffer, so a truncated file
        // fails here rather than on first use.
        SafeTensors::deserialize(&bytes).map_err(|e| corrupt(e.to_string()))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let index = meta
            .tensors()
            .into_iter()
            .map(|(name, info)| (name, info.clone()))
            .collect();
        Ok(WeightsFile {
            path,
            bytes,
            metadata,
            index,
            data_start: 8 + header_len,
        })
    }

    /// The file's path, as given.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A `__metadata__` entry.
    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    /// Every tensor name in the file, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<String> = self.index.keys().cloned().collect();
        names.sort();
        names
    }

    /// How many values all tensors together hold.
    pub fn total_elements(&self) -> u64 {
        self.index
            .values()
            .map(|info| info.shape.iter().map(|&d| d as u64).product::<u64>())
            .sum()
    }

    /// Refuses a file that holds another family's model, saying what it holds instead: what
    /// its tag says, or for an untagged file what its tensor names look like.
    pub fn require(&self, family: Family) -> Result<()> {
        let wrong = |reason: String| Error::WrongModel {
            path: self.path.clone(),
            reason,
        };
        let holds = |f: Family| f.signature().is_some_and(|t| self.shape(t).is_some());
        let found = match self.metadata(META_MODEL) {
            Some(tag) => match Family::ALL.into_iter().find(|f| f.tag() == tag) {
                Some(f) => Ok(f),
                None => Err(format!("a `{tag}` model")),
            },
            None => Family::ALL
                .into_iter()
                .find(|&f| holds(f))
                .ok_or_else(|| family.missing(self)),
        };
        match found {
            Ok(f) if f == family && (family.signature().is_none() || holds(family)) => Ok(()),
            Ok(f) if f == family => Err(wrong(family.missing(self))),
            Ok(f) => Err(wrong(format!(
                "holds {} (`{}`), not {}",
                f.description(),
                f.tag(),
                family.description()
            ))),
            Err(other) if self.metadata(META_MODEL).is_some() => Err(wrong(format!(
                "holds {other}, not {}",
                family.description()
            ))),
            Err(missing) => Err(wrong(missing)),
        }
    }

    /// The shape of a tensor, if the file has it.
    pub fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.index.get(name).map(|info| info.shape.clone())
    }

    /// A tensor's values as f32 (F16, BF16, F32 and F64 are accepted and cast).
    pub fn read_f32(&self, name: &str) -> Result<(Vec<f32>, Vec<usize>)> {
        let info = self.index.get(name).ok_or_else(|| Error::MissingTensors {
            path: self.path.clone(),
            tensors: vec![name.to_string()],
        })?;
        let (start, end) = info.data_offsets;
        // In bounds: `deserialize` checked every offset when the file was opened.
        let data = &self.bytes[self.data_start + start..self.data_start + end];
        let values = match info.dtype {
            Dtype::F32 => data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Dtype::F16 => data
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            Dtype::BF16 => data
                .chunks_exact(2)
                .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            Dtype::F64 => data
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("8-byte chunk")) as f32)
                .collect(),
            other => {
                return Err(Error::BadDType {
                    path: self.path.clone(),
                    tensor: name.to_string(),
                    dtype: format!("{other:?}"),
                });
            }
        };
        Ok((values, info.shape.clone()))
    }

    /// Loads every float parameter of `module` from this file, under the names `names` gives.
    ///
    /// Fails on the first shape or dtype mismatch, on any tensor the module needs and the file
    /// lacks, and on any tensor of the file the module does not use (unless `names` says it
    /// may be ignored): a wrong mapping never loads silently with random weights left in.
    pub fn load_into<M: Module>(
        &self,
        module: M,
        names: &impl TorchNames,
        device: &Device,
    ) -> Result<M> {
        let mut loader = Loader {
            file: self,
            names,
            device: device.clone(),
            path: Vec::new(),
            used: BTreeSet::new(),
            missing: Vec::new(),
            error: None,
        };
        let module = module.map(&mut loader);
        if let Some(err) = loader.error {
            return Err(err);
        }
        if !loader.missing.is_empty() {
            return Err(Error::MissingTensors {
                path: self.path.clone(),
                tensors: loader.missing,
            });
        }
        let unused: Vec<String> = self
            .names()
            .into_iter()
            .filter(|n| !loader.used.contains(n) && !names.ignorable(n))
            .collect();
        if !unused.is_empty() {
            return Err(Error::UnusedTensors {
                path: self.path.clone(),
                tensors: unused,
            });
        }
        Ok(module)
    }
}

/// The PyTorch name of the parameter at a burn module path.
pub fn torch_name_of(path: &[String], names: &impl TorchNames) -> String {
    let mut burn_path = path.to_vec();
    if let Some(last) = burn_path.last_mut() {
        // burn's norm layers say gamma/beta where PyTorch says weight/bias.
        match last.as_str() {
            "gamma" => *last = "weight".into(),
            "beta" => *last = "bias".into(),
            _ => {}
        }
    }
    names.torch_name(&burn_path.join("."))
}

struct Loader<'a, N: TorchNames> {
    file: &'a WeightsFile,
    names: &'a N,
    device: Device,
    path: Vec<String>,
    used: BTreeSet<String>,
    missing: Vec<String>,
    error: Option<Error>,
}

impl<N: TorchNames> ModuleMapper for Loader<'_, N> {
    track_path!();

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if self.error.is_some() {
            return param;
        }
        let name = torch_name_of(&self.path, self.names);
        let expected = param.lazy_shape().to_vec();
        let Some(found) = self.file.shape(&name) else {
            self.missing.push(name);
            return param;
        };
        // PyTorch stores 0-d scalars where burn has [1]; accept equal element counts only for those.
        let same = found == expected
            || (found.iter().product::<usize>() == 1 && expected.iter().product::<usize>() == 1);
        if !same {
            self.error = Some(Error::ShapeMismatch {
                path: self.file.path.clone(),
                tensor: name,
                expected,
                found,
            });
            return param;
        }
        match self.file.read_f32(&name) {
            Ok((values, _)) => {
                self.used.insert(name);
                let tensor =
                    Tensor::<D>::from_data(TensorData::new(values, expected), &self.device);
                param.map(|_| tensor)
            }
            Err(e) => {
                self.error = Some(e);
                param
            }
        }
    }
}

struct CountParams<F: Fn(&str) -> bool> {
    keep: F,
    path: Vec<String>,
    total: usize,
}

impl<F: Fn(&str) -> bool> burn::module::ModuleVisitor for CountParams<F> {
    track_path!();

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if (self.keep)(self.path.last().map(String::as_str).unwrap_or("")) {
            self.total += param.lazy_shape().num_elements();
        }
    }
}

/// Counts the float tensors of a module whose field name (`weight`, `gamma`, `running_var`,
/// ...) passes `keep`. Reads shapes only: lazily initialised weights stay unmaterialised.
pub fn count_params<M: Module>(module: &M, keep: impl Fn(&str) -> bool) -> usize {
    let mut v = CountParams {
        keep,
        path: Vec::new(),
        total: 0,
    };
    module.visit(&mut v);
    v.total
}

/// Trainable parameters: everything but BatchNorm running statistics and fixed buffers.
pub fn trainable_param_count<M: Module>(module: &M) -> usize {
    count_params(module, |name| {
        !matches!(name, "running_mean" | "running_var" | "anchors")
    })
}

#[cfg(any(test, feature = "test-support"))]
pub mod seeded;

struct Collect<'a, N: TorchNames> {
    names: &'a N,
    read: bool,
    path: Vec<String>,
    out: Vec<NamedTensor>,
    error: Option<Error>,
}

impl<N: TorchNames> burn::module::ModuleVisitor for Collect<'_, N> {
    track_path!();

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let name = torch_name_of(&self.path, self.names);
        let shape = param.lazy_shape().to_vec();
        let values = if self.read {
            match param.val().inner().try_into_vec_as::<f32>() {
                Ok(v) => v,
                Err(e) => {
                    self.error
                        .get_or_insert(Error::Readback(format!("{name}: {e:?}")));
                    Vec::new()
                }
            }
        } else {
            Vec::new()
        };
        self.out.push((name, shape, values));
    }
}

/// Every float tensor of a module under its PyTorch names, with its shape and (when `read`)
/// its values read back from the device.
fn collect<M: Module>(module: &M, names: &impl TorchNames, read: bool) -> Result<Vec<NamedTensor>> {
    let mut c = Collect {
        names,
        read,
        path: Vec::new(),
        out: Vec::new(),
        error: None,
    };
    module.visit(&mut c);
    match c.error {
        Some(e) => Err(e),
        None => Ok(c.out),
    }
}

/// A module's state_dict under its PyTorch names, values read back from the device: what
/// [`write_safetensors`] writes so the weights load back into PyTorch.
pub fn state_dict<M: Module>(module: &M, names: &impl TorchNames) -> Result<Vec<NamedTensor>> {
    collect(module, names, true)
}

/// The names of another mapping with a prefix in front, for files that hold several models
/// (training checkpoints): tensors without the prefix are ignored.
pub struct Prefixed<'a, N: TorchNames>(pub &'a str, pub &'a N);

impl<N: TorchNames> TorchNames for Prefixed<'_, N> {
    fn torch_name(&self, burn_path: &str) -> String {
        format!("{}{}", self.0, self.1.torch_name(burn_path))
    }

    fn ignorable(&self, torch_name: &str) -> bool {
        match torch_name.strip_prefix(self.0) {
            Some(inner) => self.1.ignorable(inner),
            None => true,
        }
    }
}

/// Writes tensors (f32 or f16) and metadata as a safetensors file, atomically: the data goes
/// to a temporary file beside `path` that is renamed into place only once complete.
pub fn write_safetensors(
    path: &Path,
    tensors: &[NamedTensor],
    metadata: HashMap<String, String>,
    as_f16: bool,
) -> Result<()> {
    use safetensors::tensor::TensorView;
    let buffers: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, shape, values)| {
            let bytes = if as_f16 {
                values
                    .iter()
                    .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                    .collect()
            } else {
                values.iter().flat_map(|v| v.to_le_bytes()).collect()
            };
            (name.clone(), shape.clone(), bytes)
        })
        .collect();
    let dtype = if as_f16 { Dtype::F16 } else { Dtype::F32 };
    let views: Vec<(String, TensorView<'_>)> = buffers
        .iter()
        .map(|(name, shape, bytes)| {
            let view = TensorView::new(dtype, shape.clone(), bytes)
                .map_err(|e| Error::InvalidInput(format!("tensor `{name}`: {e}")))?;
            Ok((name.clone(), view))
        })
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| Error::InvalidInput(format!("serialising {}: {e}", path.display())))?;
    crate::fsutil::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_bytes_are_a_corrupt_file() {
        let bytes: Vec<u8> = (0..4096u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
            .collect();
        let err = WeightsFile::from_bytes("noise.bin", bytes).unwrap_err();
        assert!(matches!(err, Error::CorruptWeights { .. }), "{err}");
        assert!(err.to_string().contains("noise.bin"));
    }

    #[test]
    fn truncated_file_is_rejected_at_open() {
        let dir = crate::scratch::scratch("weights");
        let path = dir.join("t.safetensors");
        let tensors = vec![("a".to_string(), vec![2, 3], vec![1.0f32; 6])];
        write_safetensors(&path, &tensors, HashMap::new(), true).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let err = WeightsFile::from_bytes(&path, bytes[..bytes.len() - 3].to_vec()).unwrap_err();
        assert!(matches!(err, Error::CorruptWeights { .. }), "{err}");
        let ok = WeightsFile::from_bytes(&path, bytes).unwrap();
        assert_eq!(ok.read_f32("a").unwrap(), (vec![1.0; 6], vec![2, 3]));
    }
}
