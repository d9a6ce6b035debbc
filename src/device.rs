//! One way to pick a backend: `--device flex|ndarray|wgpu|cpu` in every example.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;

use crate::error::{Error, Result};

/// A compute backend, chosen by name at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Backend {
    /// burn-flex, the pure-Rust CPU backend (the default; `cpu` names it too).
    #[default]
    Flex,
    /// burn-ndarray, the older CPU backend (cargo feature `ndarray`).
    NdArray,
    /// burn-wgpu on the best adapter found (cargo feature `wgpu`).
    Wgpu,
}

impl Backend {
    /// Every backend, compiled in or not.
    pub const ALL: [Backend; 3] = [Backend::Flex, Backend::NdArray, Backend::Wgpu];

    /// Every backend compiled in whose device can start here (a wgpu without an adapter is
    /// left out), with its device: what benchmarks sweep.
    pub fn available() -> Vec<(Backend, Device)> {
        Backend::ALL
            .into_iter()
            .filter(|b| b.is_compiled())
            .filter_map(|b| Some((b, b.device().ok()?)))
            .collect()
    }

    /// The name used on command lines.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Flex => "flex",
            Backend::NdArray => "ndarray",
            Backend::Wgpu => "wgpu",
        }
    }

    /// Whether this build carries the backend (its cargo feature is on).
    pub fn is_compiled(self) -> bool {
        match self {
            Backend::Flex => true,
            Backend::NdArray => cfg!(feature = "ndarray"),
            Backend::Wgpu => cfg!(feature = "wgpu"),
        }
    }

    /// Opens the backend's device. wgpu is initialised once per process and then shared,
    /// because its runtime cannot be initialised twice.
    pub fn device(self) -> Result<Device> {
        match self {
            Backend::Flex => Ok(Device::flex()),
            Backend::NdArray => ndarray_device(),
            Backend::Wgpu => wgpu_device(),
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Backend {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "cpu" | "flex" => Ok(Backend::Flex),
            "ndarray" => Ok(Backend::NdArray),
            "wgpu" | "gpu" => Ok(Backend::Wgpu),
            _ => Err(Error::Device {
                name: s.to_string(),
                reason: "unknown device; expected one of cpu, flex, ndarray, wgpu".into(),
            }),
        }
    }
}

/// Whether `device` is one of the CPU backends' (burn-flex, burn-ndarray).
pub fn is_cpu(device: &Device) -> bool {
    if *device == Device::flex() {
        return true;
    }
    #[cfg(feature = "ndarray")]
    #[allow(deprecated)]
    if *device == Device::ndarray() {
        return true;
    }
    false
}

/// Parses a device name and opens it: what `--device NAME` does in every example.
pub fn select_device(name: &str) -> Result<Device> {
    name.parse::<Backend>()?.device()
}

#[cfg(not(all(feature = "ndarray", feature = "wgpu")))]
fn not_compiled(backend: Backend) -> Error {
    Error::Device {
        name: backend.name().into(),
        reason: format!(
            "not compiled in; rebuild with `--features {}`",
            backend.name()
        ),
    }
}

#[cfg(feature = "ndarray")]
#[allow(deprecated)] // burn-ndarray is deprecated upstream; the design card still asks for it.
fn ndarray_device() -> Result<Device> {
    Ok(Device::ndarray())
}

#[cfg(not(feature = "ndarray"))]
fn ndarray_device() -> Result<Device> {
    Err(not_compiled(Backend::NdArray))
}

#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device> {
    use std::sync::OnceLock;
    static WGPU: OnceLock<std::result::Result<Device, String>> = OnceLock::new();
    WGPU.get_or_init(|| {
        // A panic inside the adapter search (no Vulkan loader, say) must not take the caller down.
        std::panic::catch_unwind(|| Device::wgpu_options().init().map_err(|e| e.to_string()))
            .unwrap_or_else(|_| Err("the wgpu runtime panicked while starting".into()))
    })
    .clone()
    .map_err(|reason| Error::Device {
        name: "wgpu".into(),
        reason: format!("no usable adapter: {reason}"),
    })
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_device() -> Result<Device> {
    Err(not_compiled(Backend::Wgpu))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_round_trip() {
        assert_eq!("cpu".parse::<Backend>().unwrap(), Backend::Flex);
        for b in Backend::ALL {
            assert_eq!(b.name().parse::<Backend>().unwrap(), b);
        }
        let err = "tpu".parse::<Backend>().unwrap_err().to_string();
        assert!(err.contains("tpu") && err.contains("flex"), "{err}");
    }

    #[test]
    fn flex_is_always_there() {
        assert!(select_device("cpu").is_ok());
    }
}
