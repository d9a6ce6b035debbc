//! Training gradients against PyTorch's (`tools/make_grad_goldens.py`, fixture
//! `tests/fixtures/dehaze/gradients.*`): every kind of layer of the generator and the
//! discriminator, in training mode, on burn-flex with autodiff, where their convolutions run
//! on the core's own forward and backward passes ([`crate::conv::conv2d_trained`]). The
//! script says why the cases are parts of the generator and not the whole of it. In bf16
//! ([`crate::conv::with_products_in`]) each gradient is held to the error that PyTorch's own
//! CPU bf16 autocast shows against its f32 (`tools/make_bf16_grad_bounds.py`, fixture
//! `gradients-bf16.json`).

use std::collections::BTreeMap;
use std::path::PathBuf;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor, TensorData};
use serde::Deserialize;

use super::densenet::DenseBlock;
use super::discriminator::DiscriminatorNames;
use super::generator::{GeneratorNames, Tail};
use super::*;
use crate::conv::with_products_in;
use crate::ops::max_pool;
use crate::precision::Precision;
use crate::weights::{Family, META_MODEL, TorchNames, seeded, torch_name_of, write_safetensors};

/// The issue's bound: each gradient within 1e-4 of PyTorch's, relative, in the 2-norm.
const TOLERANCE: f64 = 1e-4;

#[derive(Deserialize)]
struct Golden {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    case: String,
    net: String,
    inputs: Vec<(String, usize, usize, usize)>,
    output: Vec<usize>,
    tensors: Vec<Recorded>,
}

/// PyTorch's bf16 autocast error against its f32, per case and gradient.
#[derive(Deserialize)]
struct Bf16Bounds {
    cases: Vec<Bf16Case>,
}

#[derive(Deserialize)]
struct Bf16Case {
    case: String,
    bf16_vs_f32: BTreeMap<String, f64>,
}

#[derive(Deserialize)]
struct Recorded {
    name: String,
    shape: Vec<usize>,
    offset: usize,
    f32_vs_f64: f64,
}

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/dehaze")
        .join(name)
}

/// `2 u - 1` from the seeded stream `name` (the script's `seeded_input`), as a tracked tensor.
fn seeded_input(name: &str, shape: [usize; 4], device: &Device) -> Tensor<4> {
    let n = shape.iter().product();
    let v: Vec<f32> = seeded::uniform(name, n)
        .into_iter()
        .map(|u| (2.0 * u - 1.0) as f32)
        .collect();
    Tensor::from_data(TensorData::new(v, shape), device).require_grad()
}

/// The seeded weights of `module` as a safetensors file, the form a user's weights come in
/// (loaded, a module is made trainable again by `train()`, as the trainer does).
fn seeded_file(
    module: &impl Module,
    names: &impl TorchNames,
    family: Family,
    tag: &str,
) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("usv-grad-parity-{}-{tag}", std::process::id()));
    let path = dir.join(format!("{}.safetensors", family.tag()));
    let meta = [(META_MODEL.to_string(), family.tag().to_string())].into();
    write_safetensors(&path, &seeded::state_dict(module, names), meta, false).unwrap();
    path
}

/// Every parameter gradient of a module, by PyTorch name.
struct Collect<'a, N> {
    names: &'a N,
    grads: &'a Gradients,
    path: Vec<String>,
    found: BTreeMap<String, Vec<f32>>,
}

impl<N: TorchNames> ModuleVisitor for Collect<'_, N> {
    crate::weights::track_path!();

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = param.val().grad(self.grads) {
            let name = torch_name_of(&self.path, self.names);
            self.found.insert(name, g.try_into_vec_as::<f32>().unwrap());
        }
    }
}

fn collect<M: Module>(
    module: &M,
    names: &impl TorchNames,
    grads: &Gradients,
) -> BTreeMap<String, Vec<f32>> {
    let mut c = Collect {
        names,
        grads,
        path: Vec::new(),
        found: BTreeMap::new(),
    };
    module.visit(&mut c);
    c.found
}

/// `|got - want| / |want|` in the 2-norm, in f64.
fn relative_error(got: &[f32], want: &[f32]) -> f64 {
    let (mut diff, mut norm) = (0f64, 0f64);
    for (&a, &b) in got.iter().zip(want) {
        diff += (a as f64 - b as f64).powi(2);
        norm += (b as f64).powi(2);
    }
    (diff / norm.max(f64::MIN_POSITIVE)).sqrt()
}

/// In bf16 no gradient may lie farther than this many times PyTorch's autocast error from
/// PyTorch's f32 one: rounding errors of the same size fall either side of PyTorch's from one
/// tensor to the next (measured: 0.47 to 1.68 times), a path in a worse precision far beyond.
const BF16_OUTLIER: f64 = 2.0;

/// PyTorch's bf16 autocast error for each gradient, by case and name (`None` in f32).
fn bf16_bounds(precision: Precision) -> Option<Bf16Bounds> {
    (precision == Precision::Bf16).then(|| {
        let text = std::fs::read_to_string(fixture("gradients-bf16.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    })
}

/// PyTorch's bf16 autocast error for gradient `name` of `case`.
fn autocast_error(bounds: &Bf16Bounds, case: &str, name: &str) -> f64 {
    bounds
        .cases
        .iter()
        .find(|c| c.case == case)
        .and_then(|c| c.bf16_vs_f32.get(name))
        .copied()
        .unwrap_or_else(|| panic!("{case}: no bf16 bound for {name}"))
}

#[test]
fn training_gradients_match_pytorch_on_every_layer_kind() {
    parity(Precision::F32);
}

#[test]
fn bf16_training_gradients_stay_within_pytorchs_bf16_autocast_error() {
    parity(Precision::Bf16);
}

/// The cases' gradients in `precision` against PyTorch's f32 ones: in f32 each within
/// [`TOLERANCE`]; in bf16 as far from them, over all the cases, as PyTorch's own autocast
/// gradients are from its f32 ones, and none beyond [`BF16_OUTLIER`] times its.
fn parity(precision: Precision) {
    let bf16 = bf16_bounds(precision);
    // (our error, PyTorch's autocast error) of every gradient, in bf16.
    let mut errors: Vec<(f64, f64)> = Vec::new();
    let golden: Golden =
        serde_json::from_str(&std::fs::read_to_string(fixture("gradients.json")).unwrap()).unwrap();
    let values: Vec<f32> = std::fs::read(fixture("gradients.bin"))
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let device = Device::flex().autodiff();
    let shape = GeneratorConfig::new().init(&device);
    let g = Generator::load(
        seeded_file(&shape, &GeneratorNames, Family::Generator, precision.name()),
        &device,
    )
    .unwrap()
    .train();
    let config = DiscriminatorConfig::new();
    let shape = config.init(&device).unwrap();
    let path = seeded_file(
        &shape,
        &DiscriminatorNames,
        Family::Discriminator,
        precision.name(),
    );
    let d = Discriminator::load(&path, &config, &device)
        .unwrap()
        .train();
    // Both seeded files are loaded: their folder (one per precision and process) goes.
    if let Some(dir) = path.parent() {
        let _ = std::fs::remove_dir_all(dir);
    }
    let tracked = crate::conv::TRACKED.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(golden.cases.len(), 5, "the script's cases");
    for case in &golden.cases {
        let inputs: Vec<Tensor<4>> = case
            .inputs
            .iter()
            .map(|(name, c, h, w)| {
                seeded_input(&format!("{}.{name}", case.case), [1, *c, *h, *w], &device)
            })
            .collect();
        let x = || inputs[0].clone();
        // The forward pass and the backward one in `precision`.
        let grads = with_products_in(precision, || {
            let y = match case.case.as_str() {
                "stem" => max_pool(&g.pool0, g.conv0.forward(x())),
                "two_dense_layers" => DenseBlock {
                    layers: g.dense_block1.layers[..2].to_vec(),
                }
                .forward(x()),
                "transition" => g.trans_block1.forward(x()),
                "decoder_from_half" => g.forward_tail(Tail::Half, x(), inputs[1].clone()).unwrap(),
                "discriminator" => d.forward(x()).unwrap(),
                other => panic!("a case this test does not know: {other}"),
            };
            assert_eq!(
                y.dims().to_vec(),
                case.output,
                "{}: output shape",
                case.case
            );
            let r = seeded_input(&format!("{}.r", case.case), y.dims(), &device);
            (y * r.detach()).sum().backward()
        });
        let mut found = if case.net == "generator" {
            collect(&g, &GeneratorNames, &grads)
        } else {
            collect(&d, &DiscriminatorNames, &grads)
        };
        for ((name, ..), x) in case.inputs.iter().zip(&inputs) {
            let grad = x.grad(&grads).expect("the input's gradient");
            found.insert(
                format!("input:{name}"),
                grad.try_into_vec_as::<f32>().unwrap(),
            );
        }
        let mut worst = (0f64, "", String::new());
        for t in &case.tensors {
            let n: usize = t.shape.iter().product();
            let want = &values[t.offset..t.offset + n];
            let got = found
                .get(&t.name)
                .unwrap_or_else(|| panic!("{}: no gradient for {}", case.case, t.name));
            assert_eq!(
                got.len(),
                n,
                "{}: {} has {} values",
                case.case,
                t.name,
                got.len()
            );
            let e = relative_error(got, want);
            let (bound, what) = match &bf16 {
                None => (
                    TOLERANCE,
                    format!("PyTorch's own f32 is {:.2e} from its f64", t.f32_vs_f64),
                ),
                Some(b) => {
                    let theirs = autocast_error(b, &case.case, &t.name);
                    errors.push((e, theirs));
                    let what = format!("PyTorch's bf16 autocast is {theirs:.2e} from its f32");
                    (BF16_OUTLIER * theirs, what)
                }
            };
            assert!(
                e <= bound,
                "{precision}: {}: {} is {e:.2e} from PyTorch's f32 ({what})",
                case.case,
                t.name,
            );
            if e > worst.0 {
                worst = (e, &t.name, what);
            }
        }
        eprintln!(
            "{precision}: {}: {} gradients, at most {:.2e} from PyTorch's f32 ({}; {} there)",
            case.case,
            case.tensors.len(),
            worst.0,
            worst.1,
            worst.2
        );
        // bf16's rounding ran: f32's gradients lie within 1e-6 of PyTorch's.
        assert!(
            bf16.is_none() || worst.0 > 1e-3,
            "{}: bf16 gradients as close as f32's ({:.2e}): were the products rounded?",
            case.case,
            worst.0
        );
    }
    if !errors.is_empty() {
        let n = errors.len() as f64;
        let rms = |pick: fn(&(f64, f64)) -> f64| {
            (errors.iter().map(|e| pick(e).powi(2)).sum::<f64>() / n).sqrt()
        };
        let (ours, theirs) = (rms(|e| e.0), rms(|e| e.1));
        let geo = (errors.iter().map(|(a, b)| (a / b).ln()).sum::<f64>() / n).exp();
        eprintln!(
            "bf16: over {n} gradients, {ours:.3e} from PyTorch's f32 in the mean square, its \
             autocast {theirs:.3e}; our error {geo:.3} times its in the geometric mean"
        );
        assert!(
            ours <= theirs && geo <= 1.0,
            "bf16: over the cases our gradients are farther from PyTorch's f32 ({ours:.3e} in \
             the mean square, {geo:.3} times per gradient) than its bf16 autocast ({theirs:.3e})"
        );
    }
    assert!(
        crate::conv::TRACKED.load(std::sync::atomic::Ordering::Relaxed) > tracked,
        "the convolutions ran on the core's operation"
    );
}
