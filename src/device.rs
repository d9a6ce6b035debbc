//! One way to pick a backend: `--device flex|ndarray|wgpu|cpu` in every example.

use std::fmt;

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
    /// Every backend compiled in whose device can start here (a wgpu without an adapter is
    /// left out), with its device: what benchmarks sweep.
    pub fn available() -> Vec<(Backend, Device)> {
        Backend::VALUES
            .iter()
            .copied()
            .filter(|b| b.is_compiled())
            .filter_map(|b| Some((b, b.device().ok()?)))
            .collect()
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

named_values!(Backend, "device", {
    Flex => "flex" | "cpu",
    NdArray => "ndarray",
    Wgpu => "wgpu" | "gpu",
});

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

/// What a wgpu device runs on, as wgpu reports it: shown by the tests and checked before a
/// model is cast to f16, so that a missing feature is refused up front rather than failing at
/// the first shader compilation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Adapter {
    /// The adapter's name: a GPU's model, or Mesa's `llvmpipe (LLVM ...)` in software.
    pub name: String,
    /// The graphics API wgpu drives it through (`Vulkan`, `Gl`, `Metal`, ...).
    pub api: String,
    /// The kind of device (`Cpu` for a software rasteriser, `DiscreteGpu`, ...).
    pub kind: String,
    /// The driver and its version, where reported.
    pub driver: String,
    /// Whether its shaders compute in f16 (wgpu's `shader-f16`, Vulkan's `shaderFloat16`).
    pub shader_f16: bool,
}

impl Adapter {
    /// Ok where the adapter computes in f16; else the typed refusal that names it and the
    /// missing feature.
    pub fn require_f16(&self) -> Result<()> {
        if self.shader_f16 {
            return Ok(());
        }
        Err(Error::Unsupported {
            device: format!("wgpu adapter {self}"),
            feature: "shader-f16".into(),
            reason: "its shaders cannot compute in f16; use f32, or a driver that has the \
                     feature (Mesa's Vulkan lavapipe has it, its OpenGL llvmpipe does not)"
                .into(),
        })
    }
}

impl fmt::Display for Adapter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "`{}` on {} ({}", self.name, self.api, self.kind)?;
        if !self.driver.is_empty() {
            write!(f, ", driver {}", self.driver)?;
        }
        f.write_str(")")
    }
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
    wgpu_on(burn::tensor::wgpu::WgpuBackend::Auto)
}

/// The wgpu devices opened in this process, by graphics API, with their adapters (or why none
/// came up): each API's runtime can only be initialised once.
#[cfg(feature = "wgpu")]
type Opened = Vec<(
    burn::tensor::wgpu::WgpuBackend,
    std::result::Result<(Device, Adapter), String>,
)>;

#[cfg(feature = "wgpu")]
static OPENED: std::sync::Mutex<Opened> = std::sync::Mutex::new(Vec::new());

/// Opens wgpu on one graphics API (`Auto`, what `--device wgpu` opens, lets wgpu pick: Vulkan
/// where a driver exists, else OpenGL), once per process and then shared; the adapter it found
/// is then known to [`adapter`].
#[cfg(feature = "wgpu")]
pub fn wgpu_on(api: burn::tensor::wgpu::WgpuBackend) -> Result<Device> {
    let mut opened = OPENED.lock().unwrap_or_else(|e| e.into_inner());
    let found = match opened.iter().find(|(a, _)| *a == api) {
        Some((_, found)) => found.clone(),
        None => {
            let found = open_wgpu(api);
            opened.push((api, found.clone()));
            found
        }
    };
    found
        .map(|(device, _)| device)
        .map_err(|reason| Error::Device {
            name: format!("wgpu ({api:?})"),
            reason: format!("no usable adapter: {reason}"),
        })
}

#[cfg(feature = "wgpu")]
fn open_wgpu(
    api: burn::tensor::wgpu::WgpuBackend,
) -> std::result::Result<(Device, Adapter), String> {
    // A panic inside the adapter search (no Vulkan loader, say) must not take the caller down.
    let (device, setup) = std::panic::catch_unwind(|| {
        Device::wgpu_options()
            .graphics_api(api)
            .init_with_setup()
            .map_err(|e| e.to_string())
    })
    .unwrap_or_else(|_| Err("the wgpu runtime panicked while starting".into()))?;
    let info = setup.adapter.get_info();
    let adapter = Adapter {
        name: info.name,
        api: format!("{:?}", info.backend),
        kind: format!("{:?}", info.device_type),
        driver: [info.driver, info.driver_info]
            .into_iter()
            .filter(|s| !s.is_empty())
            .collect::<Vec<_>>()
            .join(" "),
        // What the runtime will compile, which on Vulkan follows the driver's `shaderFloat16`
        // rather than wgpu's feature list.
        shader_f16: device.supports_dtype(burn::tensor::DType::F16),
    };
    Ok((device, adapter))
}

/// The adapter behind a wgpu device opened by [`select_device`] or [`wgpu_on`]; `None` for
/// the CPU backends and for devices opened elsewhere.
#[cfg(feature = "wgpu")]
pub fn adapter(device: &Device) -> Option<Adapter> {
    let opened = OPENED.lock().unwrap_or_else(|e| e.into_inner());
    opened.iter().find_map(|(_, found)| match found {
        Ok((d, a)) if d == device => Some(a.clone()),
        _ => None,
    })
}

/// The adapter behind a wgpu device: always `None` in a build without wgpu.
#[cfg(not(feature = "wgpu"))]
pub fn adapter(_device: &Device) -> Option<Adapter> {
    None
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
        for &b in Backend::VALUES {
            assert_eq!(b.name().parse::<Backend>().unwrap(), b);
        }
        let err = "tpu".parse::<Backend>().unwrap_err().to_string();
        assert!(err.contains("tpu") && err.contains("flex"), "{err}");
    }

    #[test]
    fn f16_is_refused_by_name_where_the_adapter_lacks_it() {
        let gl = Adapter {
            name: "llvmpipe (LLVM 15.0.6, 256 bits)".into(),
            api: "Gl".into(),
            kind: "Cpu".into(),
            driver: String::new(),
            shader_f16: false,
        };
        let err = gl.require_f16().unwrap_err();
        assert!(matches!(err, Error::Unsupported { .. }), "{err:?}");
        let msg = err.to_string();
        for part in ["llvmpipe (LLVM 15.0.6, 256 bits)", "on Gl", "shader-f16"] {
            assert!(msg.contains(part), "{msg}");
        }
        let lavapipe = Adapter {
            api: "Vulkan".into(),
            shader_f16: true,
            ..gl
        };
        assert!(lavapipe.require_f16().is_ok());
        assert!(adapter(&Device::flex()).is_none());
    }

    #[test]
    fn flex_is_always_there() {
        assert!(select_device("cpu").is_ok());
    }
}
