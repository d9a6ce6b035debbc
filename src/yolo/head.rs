//! The YOLOv5 detection head (ultralytics' `Detect`): per level a 1x1 conv to `3 * (nc + 5)`
//! channels, and the decode of those maps into boxes in input pixels.

use burn::module::{Module, Param};
use burn::nn::conv::Conv2dConfig;
use burn::tensor::{Device, Tensor, TensorData};

use crate::conv::{Activation, Winograd};
use crate::nn::in_place::{self, DetectLayout};
use crate::nn::{FusedConv, Prologue};
use crate::ops::sigmoid_inference;

use super::config::{STRIDES, Yolov5Config};

/// Anchors per level.
pub const NUM_ANCHORS: usize = 3;

/// `model.24`: the detection head, ultralytics' `Detect` (named apart from
/// [`crate::pipeline::Detect`], the trait that any detector of the closed loop implements).
#[derive(Module, Debug)]
pub struct DetectHead {
    /// `model.24.m.{0,1,2}`: one 1x1 prediction conv per level.
    pub m: Vec<FusedConv>,
    /// `model.24.anchors`: `[3 levels, 3 anchors, (w, h)]` in stride units, as ultralytics
    /// stores them (multiply by the level's stride for pixels).
    pub anchors: Param<Tensor<3>>,
    /// Classes predicted.
    pub num_classes: usize,
}

impl DetectHead {
    /// Builds the head for input maps of `channels` (P3, P4, P5).
    pub fn init(cfg: &Yolov5Config, channels: [usize; 3], device: &Device) -> Self {
        let out = NUM_ANCHORS * cfg.outputs_per_anchor();
        let anchors: Vec<f32> = cfg
            .anchors
            .iter()
            .zip(STRIDES)
            .flat_map(|(level, s)| level.iter().map(move |a| a / s as f32))
            .collect();
        DetectHead {
            m: channels
                .iter()
                .map(|&c| {
                    let conv = Conv2dConfig::new([c, out], [1, 1]).init(device);
                    FusedConv::new(conv, Activation::Identity)
                })
                .collect(),
            anchors: Param::from_tensor(Tensor::from_data(
                TensorData::new(anchors, [3, NUM_ANCHORS, 2]),
                device,
            )),
            num_classes: cfg.num_classes,
        }
    }

    /// Packs the prediction convs for the CPU core (a no-op off burn-flex).
    pub fn fuse(self) -> Self {
        DetectHead {
            m: self
                .m
                .into_iter()
                .map(|m| m.pack(Prologue::None, None, Winograd::Off))
                .collect(),
            ..self
        }
    }

    /// The raw prediction maps, `[B, 3 * (nc + 5), H / s, W / s]` per level.
    pub fn forward_raw(&self, features: [Tensor<4>; 3]) -> [Tensor<4>; 3] {
        let [p3, p4, p5] = features;
        [
            self.m[0].forward(p3),
            self.m[1].forward(p4),
            self.m[2].forward(p5),
        ]
    }

    /// Decodes raw maps into `[B, rows, nc + 5]` rows of `(cx, cy, w, h, obj, classes...)` in
    /// input pixels, ordered level, anchor, row, column: the inference output of ultralytics.
    pub fn decode(&self, raw: [Tensor<4>; 3]) -> Tensor<3> {
        if let Some(rows) = in_place::detect_decode(&raw, self.layout()) {
            return rows;
        }
        let levels = raw
            .into_iter()
            .enumerate()
            .map(|(i, x)| self.decode_level(i, x))
            .collect();
        Tensor::cat(levels, 1)
    }

    /// What the one-pass decode on the CPU core needs ([`in_place::detect_decode`]).
    fn layout(&self) -> DetectLayout<'_> {
        DetectLayout {
            anchors_per_level: NUM_ANCHORS,
            outputs: self.num_classes + 5,
            strides: &STRIDES,
            anchors: self.anchors.val(),
        }
    }

    fn decode_level(&self, level: usize, x: Tensor<4>) -> Tensor<3> {
        let [b, _, ny, nx] = x.dims();
        let no = self.num_classes + 5;
        let na = NUM_ANCHORS;
        let (device, dtype) = (x.device(), x.dtype());
        let stride = STRIDES[level] as f32;
        // [B, na, no, ny, nx] -> [B, na, ny, nx, no], as `view(...).permute(0, 1, 3, 4, 2)`
        // (the sigmoid first, on the contiguous map).
        let s = sigmoid_inference(x)
            .reshape([b, na, no, ny, nx])
            .permute([0, 1, 3, 4, 2]);
        let xy = s.clone().slice([0..b, 0..na, 0..ny, 0..nx, 0..2]);
        let wh = s.clone().slice([0..b, 0..na, 0..ny, 0..nx, 2..4]);
        let rest = s.slice([0..b, 0..na, 0..ny, 0..nx, 4..no]);

        // The grid already holds the -0.5 offset, as ultralytics' `_make_grid` does.
        let grid: Vec<f32> = (0..ny)
            .flat_map(|y| (0..nx).flat_map(move |x| [x as f32 - 0.5, y as f32 - 0.5]))
            .collect();
        // In the map's float type (f16 on wgpu, see `crate::precision`).
        let grid = Tensor::<5>::from_data(TensorData::new(grid, [1, 1, ny, nx, 2]), &device);
        let grid = if grid.dtype() == dtype {
            grid
        } else {
            grid.cast(dtype)
        };
        let anchor_grid = self
            .anchors
            .val()
            .slice([level..level + 1, 0..na, 0..2])
            .reshape([1, na, 1, 1, 2])
            .mul_scalar(stride);

        let xy = (xy.mul_scalar(2.0) + grid).mul_scalar(stride);
        let wh2 = wh.mul_scalar(2.0);
        let wh = wh2.clone() * wh2 * anchor_grid;
        Tensor::cat(vec![xy, wh, rest], 4).reshape([b, na * ny * nx, no])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// The host decode against burn's operations: the same arithmetic, so the same values,
    /// over two images, odd map sizes and a class count that is not 80.
    #[test]
    fn the_host_decode_equals_burn_operations() {
        let device = Device::flex();
        let cfg = Yolov5Config::new().with_num_classes(3);
        let head = DetectHead::init(&cfg, [8, 16, 32], &device);
        let c = NUM_ANCHORS * cfg.outputs_per_anchor();
        let raw = [[9, 13], [5, 7], [3, 4]].map(|[h, w]| {
            Tensor::<4>::random([2, c, h, w], Distribution::Uniform(-4.0, 4.0), &device)
        });
        let want: Vec<Tensor<3>> = raw
            .iter()
            .enumerate()
            .map(|(i, x)| head.decode_level(i, x.clone()))
            .collect();
        let want = Tensor::cat(want, 1);
        let got = in_place::detect_decode(&raw, head.layout()).expect("maps of the head's shape");
        assert_eq!(got.dims(), [2, 3 * (9 * 13 + 5 * 7 + 3 * 4), 8]);
        let (got, want) = (
            got.into_data().try_into_vec::<f32>().unwrap(),
            want.into_data().try_into_vec::<f32>().unwrap(),
        );
        assert_eq!(got, want);
        // A map of the wrong channel count is left to burn's path.
        let odd = [
            raw[0].clone(),
            raw[1].clone(),
            raw[2].clone().slice([0..2, 0..c - 1]),
        ];
        assert!(in_place::detect_decode(&odd, head.layout()).is_none());
    }
}
