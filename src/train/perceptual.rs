//! The code's optional perceptual term: MSE between VGG-16 relu3_1 features of the fake and
//! the clear frame. No ImageNet weights can be fetched here, so the user supplies them: a
//! safetensors file of torchvision's `vgg16().features` (`features.{0,2,5,7,10}.{weight,bias}`).

use std::path::Path;

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::Result;
use crate::weights::{TorchNames, WeightsFile};

/// VGG-16 up to relu3_1.
#[derive(Module, Debug)]
pub struct Vgg16Relu31 {
    /// `features.0`, `features.2`, `features.5`, `features.7`, `features.10`.
    pub convs: Vec<Conv2d>,
    /// 2x2 max pool.
    pub pool: MaxPool2d,
}

impl Vgg16Relu31 {
    /// The layers, freshly initialised (their weights come from a file).
    pub fn new(device: &Device) -> Self {
        let conv = |c_in, c_out| {
            Conv2dConfig::new([c_in, c_out], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        Vgg16Relu31 {
            convs: vec![
                conv(3, 64),
                conv(64, 64),
                conv(64, 128),
                conv(128, 128),
                conv(128, 256),
            ],
            pool: MaxPool2dConfig::new([2, 2]).init(),
        }
    }
}

struct VggNames;

impl TorchNames for VggNames {
    fn torch_name(&self, burn_path: &str) -> String {
        const INDEX: [usize; 5] = [0, 2, 5, 7, 10];
        let mut parts = burn_path.splitn(3, '.');
        match (
            parts.next(),
            parts.next().and_then(|i| i.parse::<usize>().ok()),
            parts.next(),
        ) {
            (Some("convs"), Some(i), Some(rest)) if i < 5 => {
                format!("features.{}.{rest}", INDEX[i])
            }
            _ => burn_path.to_string(),
        }
    }

    fn ignorable(&self, torch_name: &str) -> bool {
        // The rest of VGG-16 may be in the file; only the first five convs are used.
        torch_name
            .strip_prefix("features.")
            .and_then(|r| r.split('.').next())
            .and_then(|i| i.parse::<usize>().ok())
            .is_none_or(|i| i > 10)
    }
}

/// The perceptual loss with fixed (not trained) VGG features.
#[derive(Debug)]
pub struct Perceptual {
    vgg: Vgg16Relu31,
}

impl Perceptual {
    /// Loads VGG-16 feature weights onto `device` (the training device).
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let vgg = Vgg16Relu31::new(device);
        let vgg = WeightsFile::open(path)?
            .load_into(vgg, &VggNames, device)?
            .no_grad();
        Ok(Perceptual { vgg })
    }

    fn features(&self, x: Tensor<4>) -> Tensor<4> {
        let device = x.device();
        // [-1, 1] -> ImageNet-normalised [0, 1].
        let mean = Tensor::<4>::from_data(
            TensorData::new(vec![0.485f32, 0.456, 0.406], [1, 3, 1, 1]),
            &device,
        );
        let std = Tensor::<4>::from_data(
            TensorData::new(vec![0.229f32, 0.224, 0.225], [1, 3, 1, 1]),
            &device,
        );
        let x = (x.add_scalar(1.0).mul_scalar(0.5) - mean) / std;
        let c = &self.vgg.convs;
        let x = relu(c[1].forward(relu(c[0].forward(x))));
        let x = relu(c[3].forward(relu(c[2].forward(self.vgg.pool.forward(x)))));
        relu(c[4].forward(self.vgg.pool.forward(x)))
    }

    /// `MSE(vgg(fake), vgg(real))`.
    pub fn loss(&self, fake: Tensor<4>, real: Tensor<4>) -> Tensor<1> {
        (self.features(fake) - self.features(real.detach()))
            .powi_scalar(2)
            .mean()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::{seeded, write_safetensors};

    #[test]
    fn perceptual_loss_loads_torchvision_names_and_trains() {
        let device = Device::flex().autodiff();
        let shape = Vgg16Relu31::new(&device);
        let mut tensors = seeded::state_dict(&shape, &VggNames);
        let names: Vec<&str> = tensors.iter().map(|t| t.0.as_str()).collect();
        assert!(
            names.contains(&"features.10.bias") && names.contains(&"features.5.weight"),
            "{names:?}"
        );
        // The rest of a torchvision VGG-16 may ride along unused.
        tensors.push(("features.12.weight".into(), vec![2], vec![0.0; 2]));
        let dir = crate::scratch::scratch("vgg");
        let path = dir.join("vgg.safetensors");
        write_safetensors(&path, &tensors, Default::default(), true).unwrap();
        let p = Perceptual::load(&path, &device).unwrap();

        let x = Tensor::<4>::random(
            [1, 3, 32, 32],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let y = Tensor::<4>::random(
            [1, 3, 32, 32],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let same = p.loss(x.clone(), x.clone()).into_scalar::<f32>();
        assert_eq!(same, 0.0);
        let x = x.require_grad();
        let loss = p.loss(x.clone(), y);
        assert!(loss.clone().into_scalar::<f32>() > 0.0);
        let grads = loss.backward();
        assert!(
            x.grad(&grads).is_some(),
            "the loss back-propagates into the generator's output"
        );
    }
}
