//! Typed errors: every failure names what was wrong and where.

use std::path::PathBuf;

/// Everything that can go wrong in `usv-vision`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// A weights file is not a valid safetensors file (truncated, corrupt, not safetensors at all).
    #[error("{}: not a valid safetensors file: {reason}", path.display())]
    CorruptWeights {
        /// The weights file.
        path: PathBuf,
        /// What the parser found wrong (offsets, header, lengths).
        reason: String,
    },
    /// The weights file holds a different model than the one asked for.
    #[error("{}: {reason}", path.display())]
    WrongModel {
        /// The weights file.
        path: PathBuf,
        /// Why it does not fit (the family or the layout found).
        reason: String,
    },
    /// A tensor has a different shape than the model's config expects.
    #[error("{}: tensor `{tensor}` has shape {found:?}, the model config expects {expected:?}", path.display())]
    ShapeMismatch {
        /// The weights file.
        path: PathBuf,
        /// The tensor's name in the file (PyTorch name).
        tensor: String,
        /// The shape the config asks for.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// Tensors the model needs are not in the file.
    #[error("{}: missing tensors {}", path.display(), list(.tensors))]
    MissingTensors {
        /// The weights file.
        path: PathBuf,
        /// Their PyTorch names.
        tensors: Vec<String>,
    },
    /// Tensors in the file that the model has no place for: a wrong mapping or another layout.
    #[error("{}: tensors the model does not use {}", path.display(), list(.tensors))]
    UnusedTensors {
        /// The weights file.
        path: PathBuf,
        /// Their PyTorch names.
        tensors: Vec<String>,
    },
    /// A tensor holds a dtype that cannot be a float parameter.
    #[error("{}: tensor `{tensor}` has dtype {dtype}, expected F16, BF16 or F32", path.display())]
    BadDType {
        /// The weights file.
        path: PathBuf,
        /// The tensor's name.
        tensor: String,
        /// The dtype found.
        dtype: String,
    },
    /// A model configuration that cannot describe a model.
    #[error("invalid model config: {0}")]
    InvalidConfig(String),
    /// An image file that could not be decoded, or holds no pixels.
    #[error("{}: {reason}", path.display())]
    BadImage {
        /// The image file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// An in-memory image or tensor with unusable dimensions.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// A backend that was asked for but is not compiled in or not available.
    #[error("device `{name}`: {reason}")]
    Device {
        /// The name given (`flex`, `wgpu`, ...).
        name: String,
        /// Why it cannot be used.
        reason: String,
    },
    /// A device that lacks a feature the request needs (f16 shaders on a wgpu adapter, say):
    /// refused when the request is made, before any work is queued on it.
    #[error("{device} lacks {feature}: {reason}")]
    Unsupported {
        /// The device, named as precisely as it is known (a wgpu adapter's name and API).
        device: String,
        /// The missing feature, under its API's name (`shader-f16`).
        feature: String,
        /// What the feature is needed for, and what to do instead.
        reason: String,
    },
    /// A set-up step that an example runs on its own (fetching the YOLOv5s weights) failed.
    #[error("set-up of {what} failed: {reason}")]
    Setup {
        /// What was being set up (a file).
        what: String,
        /// What went wrong, and what to do about it.
        reason: String,
    },
    /// An input above a configured size limit, refused before anything is allocated for it.
    #[error("{what}: {found} {unit}, above the limit of {limit}")]
    TooLarge {
        /// What was too large (and where).
        what: String,
        /// Its size.
        found: u64,
        /// The limit.
        limit: u64,
        /// The unit of both.
        unit: &'static str,
    },
    /// A controller was stepped with a time step that is zero, negative or not finite.
    #[error("time step {0} s: it must be positive and finite")]
    BadTimeStep(f32),
    /// A tensor could not be read back from the device.
    #[error("reading a tensor back from the device failed: {0}")]
    Readback(String),
}

/// Shorthand for results in this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

fn list(names: &[String]) -> String {
    const SHOWN: usize = 8;
    let mut s = names
        .iter()
        .take(SHOWN)
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(" and {} more", names.len() - SHOWN));
    }
    s
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
