//! Deterministic test weights: the same numbers in Rust and in `tools/dehaze_reference.py`,
//! so parity tests need no committed weights. Each tensor is drawn from its own PyTorch name:
//! splitmix64 over `fnv1a(name) + i * 0x9E3779B97F4A7C15`, top 24 bits as `u` in [0, 1); then
//! `running_var` and 1-D `weight`s are `0.5 + u`, `running_mean` is `0.2 (2u - 1)`, other 1-D
//! tensors `0.1 (2u - 1)`, and weights `(2u - 1) sqrt(3 / fan_in)` with
//! `fan_in = shape[1] * shape[2] * ...`, all computed in f64 and rounded to f32. Behind the
//! `test-support` feature (the crate's own tests turn it on).

use super::*;

fn fnv1a(name: &str) -> u64 {
    name.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01B3)
    })
}

/// `n` values in [0, 1) derived from `name`.
pub fn uniform(name: &str, n: usize) -> Vec<f64> {
    let h = fnv1a(name);
    (0..n as u64)
        .map(|i| {
            let mut x = h.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15));
            x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            x ^= x >> 31;
            (x >> 40) as f64 / (1u64 << 24) as f64
        })
        .collect()
}

/// The seeded values of a tensor with this PyTorch name and shape.
pub fn values(name: &str, shape: &[usize]) -> Vec<f32> {
    let n = shape.iter().product();
    let u = uniform(name, n);
    let f: Box<dyn Fn(f64) -> f64> = if name.ends_with("running_var") {
        Box::new(|u| 0.5 + u)
    } else if name.ends_with("running_mean") {
        Box::new(|u| 0.2 * (2.0 * u - 1.0))
    } else if shape.len() == 1 && name.ends_with("weight") {
        Box::new(|u| 0.5 + u)
    } else if shape.len() == 1 {
        Box::new(|u| 0.1 * (2.0 * u - 1.0))
    } else {
        let fan_in: usize = shape[1..].iter().product();
        let a = (3.0 / fan_in as f64).sqrt();
        Box::new(move |u| (2.0 * u - 1.0) * a)
    };
    u.into_iter().map(|u| f(u) as f32).collect()
}

/// The seeded state_dict of a module, under its PyTorch names (ready for
/// [`write_safetensors`]).
pub fn state_dict<M: Module>(module: &M, names: &impl TorchNames) -> Vec<NamedTensor> {
    super::collect(module, names, false)
        .expect("shapes only, nothing read back")
        .into_iter()
        .map(|(name, shape, _)| {
            let v = values(&name, &shape);
            (name, shape, v)
        })
        .collect()
}
