//! The frame's edges as losses: the seam term, [`crate::metrics::border_seam`] made a loss, and
//! the edge term, [`crate::metrics::edge_shift`] made one. A generator fine-tuned on whole
//! frames of one view (sea at the bottom, sky at the top) learns a change near the frame's
//! edges that its interior does not have, and no pixel loss against targets that carry a little
//! of it takes that away. The seam term sees only steps; the edge term sees a gradual shift as
//! well, by comparing the output of a frame cut short with the output of the whole frame there.

use burn::tensor::{Device, Tensor, TensorData};

use crate::metrics::{SEAM_LINES, SEAM_SPAN as SPAN, Side, cut_window, seam_fit_weights};

/// How far the edge term cuts into a frame: as far as `evaluate --edge-shift` does.
pub const EDGE_CUT: usize = SPAN;

/// The mean absolute step of `output - input` along each of the outermost [`SEAM_LINES`] lines of
/// the four sides, per image and channel: a line's mean change against the change extrapolated
/// from the lines inward of it, as `border_seam` measures it with a median. Zero for a change that
/// varies linearly towards the edges. Frames need [`SEAM_SPAN`](crate::metrics::SEAM_SPAN) (64) px a side.
pub fn seam_loss(output: Tensor<4>, input: Tensor<4>) -> Tensor<1> {
    let [b, c, h, w] = output.dims();
    let change = output - input;
    let device = change.device();
    let rows = b * c;
    // Each side's line means, outermost first: [rows, SPAN].
    let columns = |range| change.clone().slice([0..b, 0..c, 0..h, range]).mean_dim(2);
    let lines = |range| change.clone().slice([0..b, 0..c, range, 0..w]).mean_dim(3);
    let sides = [
        columns(0..SPAN).reshape([rows, SPAN]),
        columns(w - SPAN..w).flip([3]).reshape([rows, SPAN]),
        lines(0..SPAN).reshape([rows, SPAN]),
        lines(h - SPAN..h).flip([2]).reshape([rows, SPAN]),
    ];
    let steps = Tensor::cat(sides.into_iter().collect(), 0).matmul(step_matrix(&device));
    steps.abs().mean()
}

/// The mean absolute shift along each of the [`SEAM_LINES`] lines nearest the cut between
/// `cut_output`, the generator's output on the frame less [`EDGE_CUT`] px on `side`, and
/// `whole_output`, its output on the whole frame, per image and channel: what `edge_shift`
/// measures with a median and a maximum. Zero for a generator that answers each pixel's scene
/// alone. `whole_output` is the target here; detach it to move the cut frame's output alone.
pub fn edge_loss(cut_output: Tensor<4>, whole_output: Tensor<4>, side: Side) -> Tensor<1> {
    let [b, c, h, w] = whole_output.dims();
    let [x, y, cw, ch] = cut_window([w, h], side, EDGE_CUT);
    let shift = cut_output - whole_output.slice([0..b, 0..c, y..y + ch, x..x + cw]);
    let near = match side {
        Side::Left => shift.slice([0..b, 0..c, 0..ch, 0..SEAM_LINES]),
        Side::Right => shift.slice([0..b, 0..c, 0..ch, cw - SEAM_LINES..cw]),
        Side::Top => shift.slice([0..b, 0..c, 0..SEAM_LINES, 0..cw]),
        Side::Bottom => shift.slice([0..b, 0..c, ch - SEAM_LINES..ch, 0..cw]),
    };
    // Each line's mean: along the rows for a column of the left or right side, and so on.
    let along = if matches!(side, Side::Left | Side::Right) {
        2
    } else {
        3
    };
    near.mean_dim(along).abs().mean()
}

/// `[SPAN, SEAM_LINES]`: column `l` takes line `l` less its prediction from lines `l+1..`.
fn step_matrix(device: &Device) -> Tensor<2> {
    let weights = seam_fit_weights();
    let mut m = vec![0f32; SPAN * SEAM_LINES];
    for l in 0..SEAM_LINES {
        m[l * SEAM_LINES + l] = 1.0;
        for (k, wk) in weights.iter().enumerate() {
            m[(l + 1 + k) * SEAM_LINES + l] -= *wk as f32;
        }
    }
    Tensor::from_data(TensorData::new(m, [SPAN, SEAM_LINES]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dehaze::from_unit_range;
    use crate::metrics::border_seam;

    fn tensor(values: Vec<f32>, (w, h): (usize, usize)) -> Tensor<4> {
        let mut chw = Vec::with_capacity(values.len());
        for c in 0..3 {
            chw.extend(values.iter().skip(c).step_by(3).copied());
        }
        Tensor::from_data(TensorData::new(chw, [1, 3, h, w]), &Device::flex())
    }

    /// A change that is linear towards every edge costs nothing; a band along one edge costs
    /// the step the metric reads on it, shared among the lines and sides the term averages.
    #[test]
    fn the_term_is_the_metric_on_a_band_and_zero_on_a_smooth_change() {
        let size = (96, 80);
        let input: Vec<f32> = (0..96 * 80 * 3)
            .map(|i| 0.3 + (i % 7) as f32 / 40.0)
            .collect();
        let smooth: Vec<f32> = input
            .iter()
            .enumerate()
            .map(|(i, v)| v + 0.1 + 0.001 * ((i / 3) % 96) as f32)
            .collect();
        let zero = seam_loss(tensor(smooth, size), tensor(input.clone(), size));
        assert!(zero.into_scalar::<f32>() < 1e-6);

        // 20 levels darker along the bottom row: one step of 20 levels in each channel, out of
        // the 4 sides x 48 lines the term averages.
        let banded: Vec<f32> = input
            .iter()
            .enumerate()
            .map(|(i, v)| {
                if i / 3 >= 96 * 79 {
                    v - 40.0 / 255.0
                } else {
                    *v
                }
            })
            .collect();
        let frame = |v: &[f32]| from_unit_range(v, 96, 80);
        let seam = border_seam(&frame(&banded), &frame(&input)).unwrap();
        assert!((seam - 20.0).abs() < 0.6, "{seam}");
        let loss = seam_loss(tensor(banded, size), tensor(input, size)).into_scalar::<f32>();
        // Frames are in [-1, 1]: a level is 2 / 255.
        let want = 40.0 / 255.0 / (4.0 * 48.0);
        assert!((loss - want).abs() < 1e-3 * want, "{loss} against {want}");
    }

    /// The same output cut and whole costs nothing; a shift along the lines nearest the cut
    /// costs its mean over those lines, and one farther from the cut costs nothing.
    #[test]
    fn the_edge_term_reads_a_shift_near_the_cut_alone() {
        let device = Device::flex();
        let whole = Tensor::<4>::random(
            [1, 3, 128, 160],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        for side in Side::ALL {
            let [x, y, cw, ch] = cut_window([160, 128], side, EDGE_CUT);
            let cut = whole.clone().slice([0..1, 0..3, y..y + ch, x..x + cw]);
            let zero = edge_loss(cut.clone(), whole.clone(), side).into_scalar::<f32>();
            assert!(zero.abs() < 1e-7, "{side:?}: {zero}");
            // 0.2 brighter over the 12 lines nearest the cut (the band a generator paints
            // there), and over the far end of the cut frame, which the term does not read.
            let line = |l: usize| match side {
                Side::Left => [0..3, 0..ch, l..l + 1],
                Side::Right => [0..3, 0..ch, cw - 1 - l..cw - l],
                Side::Top => [0..3, l..l + 1, 0..cw],
                Side::Bottom => [0..3, ch - 1 - l..ch - l, 0..cw],
            };
            let mut shifted = cut.clone();
            for l in (0..12).chain(SEAM_LINES + 4..SEAM_LINES + 8) {
                let [c, r, k] = line(l);
                let part = shifted
                    .clone()
                    .slice([0..1, c.clone(), r.clone(), k.clone()]);
                shifted = shifted.slice_assign([0..1, c, r, k], part.add_scalar(0.2));
            }
            let loss = edge_loss(shifted, whole.clone(), side).into_scalar::<f32>();
            let want = 0.2 * 12.0 / SEAM_LINES as f32;
            assert!(
                (loss - want).abs() < 1e-5,
                "{side:?}: {loss} against {want}"
            );
        }
    }
}
