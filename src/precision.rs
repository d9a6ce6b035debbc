//! The float type a model computes in: f32 everywhere, or f16 on wgpu, where it halves the
//! weights' and activations' memory and, on GPUs with fast half-precision arithmetic, the
//! time. The CPU backends infer in f32 (burn-ndarray has no f16), or, on the CPU core, with
//! their convolutions multiplying in bf16 ([`Precision::Bf16`]), in training and inference, as
//! PyTorch's CPU autocast does.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{DType, Device, Tensor};

use crate::error::{Error, Result};
use crate::weights::track_path;

/// A model's float type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Precision {
    /// 32-bit floats, on every backend.
    #[default]
    F32,
    /// 16-bit floats, on wgpu only ([`Precision::check`]).
    F16,
    /// f32 tensors whose convolutions multiply in bf16: their operands rounded to bf16 (8 bits
    /// of mantissa), the products summed in f32, as PyTorch's CPU autocast does; on the CPU
    /// core (burn-flex) only ([`crate::conv::with_products_in`]). In inference the direct
    /// convolutions take it on CPUs with AVX512_BF16 (`VDPBF16PS`); Winograd's layers, those of
    /// at most 32 input channels on the broadcast path, and other CPUs compute in f32.
    Bf16,
}

impl Precision {
    /// The tensors' dtype.
    pub fn dtype(self) -> DType {
        match self {
            Precision::F32 | Precision::Bf16 => DType::F32,
            Precision::F16 => DType::F16,
        }
    }

    /// Whether `device` computes in this precision: f16 is refused on the CPU backends, and on
    /// a wgpu adapter without f16 shaders ([`crate::device::Adapter::require_f16`]), here
    /// rather than at the first shader compilation; bf16 everywhere but on the CPU core
    /// (burn-flex).
    pub fn check(self, device: &Device) -> Result<()> {
        match self {
            Precision::F32 => return Ok(()),
            Precision::Bf16 if *device == Device::flex() => return Ok(()),
            Precision::Bf16 => {
                return Err(Error::Unsupported {
                    device: format!("{device:?}"),
                    feature: "bf16 products".into(),
                    reason: "bf16 runs on the CPU core, on the flex backend only; use f32".into(),
                });
            }
            Precision::F16 => {}
        }
        if crate::device::is_cpu(device) {
            return Err(Error::Device {
                name: format!("{device:?}"),
                reason:
                    "f16 runs on wgpu only: the CPU convolution core computes in f32 or bf16 and \
                         burn-ndarray has no f16"
                        .into(),
            });
        }
        match crate::device::adapter(device) {
            Some(adapter) => adapter.require_f16(),
            None if device.supports_dtype(DType::F16) => Ok(()),
            None => Err(Error::Unsupported {
                device: format!("{device:?}"),
                feature: "f16 arithmetic".into(),
                reason: "the backend cannot compute in f16 on it; use f32".into(),
            }),
        }
    }

    /// Whether a model trains on `device` in this precision: f32 everywhere, bf16 on the CPU
    /// core (burn-flex, [`Precision::check`]), f16 nowhere.
    pub fn check_training(self, device: &Device) -> Result<()> {
        if self == Precision::F16 {
            return Err(Error::Unsupported {
                device: format!("{device:?}"),
                feature: "f16 training".into(),
                reason: "training runs in f32, or in bf16 on the CPU core".into(),
            });
        }
        self.check(device)
    }

    /// Runs `f` in this precision's products: [`crate::conv::with_products_in`] for bf16, `f`
    /// as it is otherwise (so that an f32 model called inside a bf16 region keeps it).
    pub fn run<R>(self, f: impl FnOnce() -> R) -> R {
        if self == Precision::Bf16 {
            crate::conv::with_products_in(self, f)
        } else {
            f()
        }
    }

    /// `x` in this precision (a no-op when it is already).
    pub fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        if x.dtype() == self.dtype() {
            x
        } else {
            x.cast(self.dtype())
        }
    }
}

/// As its name (`"f32"`, `"bf16"`): a training run's checkpoint records it.
impl serde::Serialize for Precision {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> serde::Deserialize<'de> for Precision {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

named_values!(Precision, "precision", {
    F32 => "f32" | "float32",
    F16 => "f16" | "float16" | "half",
    Bf16 => "bf16" | "bfloat16",
});

/// Casts every float tensor a module holds (weights, biases, BatchNorm statistics) to `dtype`,
/// or to f32 where `f32_at` names its path (burn's field names, dot-joined).
struct Cast<F> {
    dtype: DType,
    f32_at: F,
    path: Vec<String>,
}

impl<F: Fn(&str) -> bool> Cast<F> {
    fn target(&self) -> DType {
        if (self.f32_at)(&self.path.join(".")) {
            DType::F32
        } else {
            self.dtype
        }
    }
}

impl<F: Fn(&str) -> bool> ModuleMapper for Cast<F> {
    track_path!();

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let dtype = self.target();
        // A parameter not yet built (burn's lazy init, or a weight the CPU core rebuilds from
        // its packed copy when read: `conv::share_weight`) is built f32: left lazy for f32, so
        // that the inference forms keep holding those weights once.
        if dtype == DType::F32 && !param.is_initialized() {
            return param;
        }
        param.map(|t| if t.dtype() == dtype { t } else { t.cast(dtype) })
    }
}

/// Whether a [`Cast`] would change any tensor: it reads only built parameters.
struct Changes<F> {
    cast: Cast<F>,
    any: bool,
}

impl<F: Fn(&str) -> bool> ModuleVisitor for Changes<F> {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.cast.enter_module(name, container_type);
    }

    fn exit_module(&mut self, name: &str, container_type: &str) {
        self.cast.exit_module(name, container_type);
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let dtype = self.cast.target();
        if param.is_initialized() {
            self.any |= param.val().dtype() != dtype;
        } else {
            self.any |= dtype != DType::F32;
        }
    }
}

/// `module` with every float tensor it holds in `precision`, after checking its device takes
/// it: the model then expects inputs in that precision ([`Precision::apply`]).
pub fn cast<M: Module>(module: M, precision: Precision, device: &Device) -> Result<M> {
    cast_except(module, precision, device, |_| false)
}

/// [`cast`], but the tensors whose path `f32_at` names (burn's field names, dot-joined, as in
/// `res61.conv1.weight`) become f32: layers kept in f32 where half precision loses too much,
/// as an autocast does. The model's forward must cast its activations at those layers.
///
/// The original module is never changed, even where `module` is a clone of it: burn's clones
/// share their BatchNorm running statistics, and mapping those writes in place, so a cast
/// that changes anything maps a snapshot ([`Module::valid`]) with statistics of its own. That
/// snapshot carries no autodiff state: precisions are for inference.
pub fn cast_except<M: Module>(
    module: M,
    precision: Precision,
    device: &Device,
    f32_at: impl Fn(&str) -> bool,
) -> Result<M> {
    precision.check(device)?;
    Ok(cast_unchecked(module, precision.dtype(), f32_at))
}

fn cast_unchecked<M: Module>(module: M, dtype: DType, f32_at: impl Fn(&str) -> bool) -> M {
    let cast = Cast {
        dtype,
        f32_at,
        path: Vec::new(),
    };
    let mut changes = Changes { cast, any: false };
    module.visit(&mut changes);
    if !changes.any {
        return module;
    }
    module.valid().map(&mut changes.cast)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_f16_is_refused_on_the_cpu() {
        assert_eq!("F16".parse::<Precision>().unwrap(), Precision::F16);
        assert_eq!("bfloat16".parse::<Precision>().unwrap(), Precision::Bf16);
        for &p in Precision::VALUES {
            assert_eq!(p.name().parse::<Precision>().unwrap(), p);
        }
        assert!(
            "f8".parse::<Precision>()
                .unwrap_err()
                .to_string()
                .contains("f32, f16, bf16")
        );
        let cpu = Device::flex();
        assert!(Precision::F32.check(&cpu).is_ok());
        let err = Precision::F16.check(&cpu).unwrap_err().to_string();
        assert!(err.contains("wgpu only"), "{err}");
        assert!(Precision::Bf16.check(&cpu).is_ok());
        let ndarray = crate::device::select_device("ndarray");
        if let Ok(ndarray) = ndarray {
            let err = Precision::Bf16.check(&ndarray).unwrap_err().to_string();
            assert!(err.contains("flex"), "{err}");
        }
        assert!(Precision::Bf16.check_training(&cpu).is_ok());
        assert!(Precision::F32.check_training(&cpu).is_ok());
        assert!(Precision::F16.check_training(&cpu).is_err());
        assert_eq!(
            Precision::Bf16.dtype(),
            DType::F32,
            "bf16 keeps f32 tensors"
        );
    }

    #[test]
    fn f32_keeps_shared_weights_lazy() {
        let device = Device::flex();
        let g = crate::dehaze::GeneratorConfig::new()
            .init(&device)
            .for_inference();
        // 3x3 layers (Winograd at each call) and a 1x1 with its output norm folded in.
        let lazy = |g: &crate::dehaze::Generator| {
            let dense = &g.dense_block1.layers[0];
            [&g.res41.conv1.conv, &dense.conv2.conv, &dense.conv1.conv]
                .iter()
                .all(|c| !c.weight.is_initialized())
        };
        assert!(
            lazy(&g),
            "the inference form shares these weights with their packed copies"
        );
        let g = cast(g, Precision::F32, &device).unwrap();
        assert!(lazy(&g), "a cast to f32 rebuilt it");
    }

    /// burn's clones share BatchNorm running statistics: casting a clone must leave the
    /// original's as they were (flex holds f16 tensors, so the cast itself runs on the CPU).
    #[test]
    fn a_cast_clone_leaves_the_original_whole() {
        use burn::nn::{BatchNorm, BatchNormConfig};
        let device = Device::flex();
        let norm: BatchNorm = BatchNormConfig::new(4).init(&device);
        let x = Tensor::<4>::ones([1, 4, 2, 2], &device);
        let before = norm.forward(x.clone()).try_into_vec_as::<f32>().unwrap();
        let half = cast_unchecked(norm.clone(), DType::F16, |_| false);
        assert_eq!(half.running_var.value().dtype(), DType::F16);
        assert_eq!(half.gamma.val().dtype(), DType::F16);
        assert_eq!(norm.running_var.value().dtype(), DType::F32);
        assert_eq!(norm.running_mean.value().dtype(), DType::F32);
        let after = norm.forward(x).try_into_vec_as::<f32>().unwrap();
        assert_eq!(before, after);
    }

    #[test]
    fn f32_at_keeps_the_named_layers_in_f32() {
        use burn::nn::{BatchNorm, BatchNormConfig};
        let device = Device::flex();
        let layers: [BatchNorm; 2] = [0, 1].map(|_| BatchNormConfig::new(4).init(&device));
        let cast = cast_unchecked(layers.clone(), DType::F16, |path| path.starts_with("1."));
        assert_eq!(cast[0].running_var.value().dtype(), DType::F16);
        assert_eq!(cast[0].beta.val().dtype(), DType::F16);
        assert_eq!(cast[1].running_var.value().dtype(), DType::F32);
        assert_eq!(cast[1].beta.val().dtype(), DType::F32);
    }
}
