//! Image-quality metrics as the field computes them: MSE on the 0-255 scale, PSNR, and SSIM
//! exactly as scikit-image's `structural_similarity(channel_axis=2, data_range=255)`; and
//! [`border_seam`], the band a dehazer paints along a frame's edges.

use image::RgbImage;

use crate::error::{Error, Result};

/// The SSIM window.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum SsimWindow {
    /// scikit-image's default: a 7x7 uniform window, sample covariances (N - 1).
    #[default]
    Uniform7,
    /// Wang et al.'s form: an 11x11 Gaussian window, sigma 1.5, population covariances
    /// (`gaussian_weights=True, sigma=1.5, use_sample_covariance=False`).
    Gaussian,
}

fn check_pair(a: &RgbImage, b: &RgbImage) -> Result<()> {
    if a.dimensions() != b.dimensions() {
        return Err(Error::InvalidInput(format!(
            "images differ in size: {:?} and {:?}",
            a.dimensions(),
            b.dimensions()
        )));
    }
    if a.width() == 0 || a.height() == 0 {
        return Err(Error::InvalidInput("images have no pixels".into()));
    }
    Ok(())
}

/// Mean squared error over all pixels and channels, on the 0-255 scale.
pub fn mse(a: &RgbImage, b: &RgbImage) -> Result<f64> {
    check_pair(a, b)?;
    let sum: f64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum();
    Ok(sum / a.as_raw().len() as f64)
}

/// Peak signal-to-noise ratio in dB for peak 255 (infinite for identical images).
pub fn psnr(a: &RgbImage, b: &RgbImage) -> Result<f64> {
    let m = mse(a, b)?;
    Ok(10.0 * (255.0f64 * 255.0 / m).log10())
}

/// 1-D window weights, normalised to sum 1.
fn window(kind: SsimWindow) -> Vec<f64> {
    match kind {
        SsimWindow::Uniform7 => vec![1.0 / 7.0; 7],
        SsimWindow::Gaussian => {
            // scipy's gaussian_filter1d: radius int(truncate * sigma + 0.5) with truncate 3.5.
            let sigma = 1.5f64;
            let radius = (3.5 * sigma + 0.5) as i64;
            let w: Vec<f64> = (-radius..=radius)
                .map(|x| (-0.5 * (x * x) as f64 / (sigma * sigma)).exp())
                .collect();
            let s: f64 = w.iter().sum();
            w.into_iter().map(|v| v / s).collect()
        }
    }
}

/// Separable correlation, kept only where the whole window fits ("valid"): a
/// `(w + 1 - n) x (h + 1 - n)` map for a window of `n`.
fn filter_valid(src: &[f64], w: usize, h: usize, k: &[f64]) -> Vec<f64> {
    let n = k.len();
    let (vw, vh) = (w + 1 - n, h + 1 - n);
    let mut tmp = vec![0f64; vw * h];
    for y in 0..h {
        for x in 0..vw {
            tmp[y * vw + x] = (0..n).map(|i| src[y * w + x + i] * k[i]).sum();
        }
    }
    let mut out = vec![0f64; vw * vh];
    for y in 0..vh {
        for x in 0..vw {
            out[y * vw + x] = (0..n).map(|i| tmp[(y + i) * vw + x] * k[i]).sum();
        }
    }
    out
}

/// Mean structural similarity of two RGB images, the mean of the per-channel SSIMs over the
/// pixels whose window lies inside the image (scikit-image crops the same border).
pub fn ssim(a: &RgbImage, b: &RgbImage, kind: SsimWindow) -> Result<f64> {
    check_pair(a, b)?;
    let k = window(kind);
    let (w, h) = (a.width() as usize, a.height() as usize);
    if w < k.len() || h < k.len() {
        return Err(Error::InvalidInput(format!(
            "SSIM needs images of at least {0}x{0}, got {w}x{h}",
            k.len()
        )));
    }
    let np = (k.len() * k.len()) as f64;
    let cov_norm = match kind {
        SsimWindow::Uniform7 => np / (np - 1.0),
        SsimWindow::Gaussian => 1.0,
    };
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let mut total = 0.0;
    for c in 0..3 {
        let channel = |img: &RgbImage| -> Vec<f64> {
            img.as_raw()
                .iter()
                .skip(c)
                .step_by(3)
                .map(|&v| v as f64)
                .collect()
        };
        let (x, y) = (channel(a), channel(b));
        let prod = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(u, v)| u * v).collect::<Vec<_>>();
        let [ux, uy, uxx, uyy, uxy] = [
            x.clone(),
            y.clone(),
            prod(&x, &x),
            prod(&y, &y),
            prod(&x, &y),
        ]
        .map(|v| filter_valid(&v, w, h, &k));
        let (vw, vh) = (w + 1 - k.len(), h + 1 - k.len());
        let mut s = 0.0;
        for i in 0..vw * vh {
            let vx = cov_norm * (uxx[i] - ux[i] * ux[i]);
            let vy = cov_norm * (uyy[i] - uy[i] * uy[i]);
            let vxy = cov_norm * (uxy[i] - ux[i] * uy[i]);
            let a1 = 2.0 * ux[i] * uy[i] + c1;
            let a2 = 2.0 * vxy + c2;
            let b1 = ux[i] * ux[i] + uy[i] * uy[i] + c1;
            let b2 = vx + vy + c2;
            s += (a1 * a2) / (b1 * b2);
        }
        total += s / (vw * vh) as f64;
    }
    Ok(total / 3.0)
}

/// Lines along each edge that [`border_seam`] inspects: wide enough for a learned band.
pub const SEAM_LINES: usize = 48;

/// Lines inward of each inspected line that [`border_seam`] extrapolates it from.
pub const SEAM_FIT: usize = 16;

/// Lines from each edge that [`border_seam`] reads: the inspected ones and those they are
/// predicted from. A frame needs this many pixels a side.
pub const SEAM_SPAN: usize = SEAM_LINES + SEAM_FIT;

/// The least-squares line through the values at offsets `1..=SEAM_FIT`, read at offset 0, as
/// weights on those values: how [`border_seam`] predicts a line's change from the lines inward.
pub fn seam_fit_weights() -> [f64; SEAM_FIT] {
    let n = SEAM_FIT as f64;
    let mean = (n + 1.0) / 2.0;
    let spread: f64 = (1..=SEAM_FIT).map(|k| (k as f64 - mean).powi(2)).sum();
    std::array::from_fn(|i| 1.0 / n - mean * ((i + 1) as f64 - mean) / spread)
}

/// The pixel at depth `l` from `side`, at position `p` along it: columns for the left and
/// right sides, rows for the top and bottom.
fn edge_pixel(w: usize, h: usize, side: Side, l: usize, p: usize) -> usize {
    let (x, y) = match side {
        Side::Left => (l, p),
        Side::Right => (w - 1 - l, p),
        Side::Top => (p, l),
        Side::Bottom => (p, h - 1 - l),
    };
    y * w + x
}

/// The upper median of a non-empty line of values (reordered in place): what the seam measures
/// read along an edge, so that an object the edge cuts does not count.
fn median(values: &mut [f64]) -> f64 {
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// How many pixels a line of side `side` holds.
fn edge_length(w: usize, h: usize, side: Side) -> usize {
    match side {
        Side::Left | Side::Right => h,
        Side::Top | Side::Bottom => w,
    }
}

/// A side of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The first column.
    Left,
    /// The last column.
    Right,
    /// The first row.
    Top,
    /// The last row.
    Bottom,
}

impl Side {
    /// The four, in the order the seam measures walk them.
    pub const ALL: [Side; 4] = [Side::Left, Side::Right, Side::Top, Side::Bottom];
}

/// `frame` less `cut` px on `side`: a frame whose edge lies over content, for [`edge_shift`].
pub fn cut_side(frame: &RgbImage, side: Side, cut: u32) -> Result<RgbImage> {
    let (w, h) = frame.dimensions();
    let across = if matches!(side, Side::Left | Side::Right) {
        w
    } else {
        h
    };
    if cut == 0 || across < cut + SEAM_LINES as u32 {
        return Err(Error::InvalidInput(format!(
            "cutting {cut} px off the {side:?} side of a {w}x{h} frame leaves under {SEAM_LINES} px"
        )));
    }
    let [x, y, cw, ch] = cut_window([w, h], side, cut);
    Ok(image::imageops::crop_imm(frame, x, y, cw, ch).to_image())
}

/// The window `[x, y, width, height]` of a `[width, height]` frame that [`cut_side`] keeps
/// (`cut` below the frame's size across `side`).
pub fn cut_window<T>([w, h]: [T; 2], side: Side, cut: T) -> [T; 4]
where
    T: Copy + Default + std::ops::Sub<Output = T>,
{
    let zero = T::default();
    match side {
        Side::Left => [cut, zero, w - cut, h],
        Side::Right => [zero, zero, w - cut, h],
        Side::Top => [zero, cut, w, h - cut],
        Side::Bottom => [zero, zero, w, h - cut],
    }
}

/// How much a dehazer's output depends on where the frame ends, in 8-bit levels: `cut_output`
/// is its output on [`cut_side`]`(frame, side, cut)`, `whole_output` its output on the whole
/// frame. For each of the [`SEAM_LINES`] lines nearest the cut, the median along it of the two
/// outputs' difference; the result is the largest magnitude over those lines and the channels.
/// A dehazer that answers only the scene scores 0 wherever the frame is cut; one that paints
/// along its edges scores what it paints, a step or a gradual shift alike, which
/// [`border_seam`] (steps only, and also the scene's own) cannot tell apart.
pub fn edge_shift(
    cut_output: &RgbImage,
    whole_output: &RgbImage,
    side: Side,
    cut: u32,
) -> Result<f64> {
    let whole_cut = cut_side(whole_output, side, cut)?;
    check_pair(cut_output, &whole_cut)?;
    let (w, h) = (cut_output.width() as usize, cut_output.height() as usize);
    let (a, b) = (cut_output.as_raw(), whole_cut.as_raw());
    let along = edge_length(w, h, side);
    let mut worst = 0f64;
    for c in 0..3 {
        for l in 0..SEAM_LINES {
            let mut diffs: Vec<f64> = (0..along)
                .map(|p| {
                    let k = edge_pixel(w, h, side, l, p) * 3 + c;
                    a[k] as f64 - b[k] as f64
                })
                .collect();
            worst = worst.max(median(&mut diffs).abs());
        }
    }
    Ok(worst)
}

/// `output` with the band [`border_seam`] measures taken out of its `lines` outermost lines a
/// side: there its change from `input` becomes the mean change of the [`SEAM_FIT`] lines just
/// inward, at that position along the edge, plus the side's depth trend (the median over the
/// positions of their least-squares slope over those lines). For training targets made by a
/// generator that leaves a band: a target with one teaches it. Frames need `lines +
/// SEAM_FIT` px a side.
pub fn flatten_seam(output: &RgbImage, input: &RgbImage, lines: usize) -> Result<RgbImage> {
    check_pair(output, input)?;
    let (w, h) = (output.width() as usize, output.height() as usize);
    let span = lines + SEAM_FIT;
    if w < span || h < span {
        return Err(Error::InvalidInput(format!(
            "flatten_seam over {lines} lines needs {span} px a side, the frame is {w}x{h}"
        )));
    }
    let i = input.as_raw();
    let mut flat = output.clone();
    let centre = lines as f64 + (SEAM_FIT as f64 - 1.0) / 2.0;
    let spread: f64 = (0..SEAM_FIT)
        .map(|k| (k as f64 - (SEAM_FIT as f64 - 1.0) / 2.0).powi(2))
        .sum();
    for side in Side::ALL {
        let along = edge_length(w, h, side);
        for c in 0..3 {
            // Read from the frame as flattened so far: a corner another side has set stays
            // consistent with it.
            let o = flat.as_raw();
            let change = |l: usize, p: usize| {
                let k = edge_pixel(w, h, side, l, p) * 3 + c;
                o[k] as f64 - i[k] as f64
            };
            let means: Vec<f64> = (0..along)
                .map(|p| (lines..span).map(|l| change(l, p)).sum::<f64>() / SEAM_FIT as f64)
                .collect();
            let mut slopes: Vec<f64> = (0..along)
                .map(|p| {
                    (lines..span)
                        .map(|l| (l as f64 - centre) * (change(l, p) - means[p]))
                        .sum::<f64>()
                        / spread
                })
                .collect();
            let slope = median(&mut slopes);
            let raw: &mut [u8] = &mut flat;
            for (p, mean) in means.iter().enumerate() {
                for l in 0..lines {
                    let k = edge_pixel(w, h, side, l, p) * 3 + c;
                    let value = i[k] as f64 + mean + slope * (l as f64 - centre);
                    raw[k] = value.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    Ok(flat)
}

/// The band a dehazer leaves along the frame's edges, in 8-bit levels. For each pixel of one of
/// the [`SEAM_LINES`] outermost lines (columns or rows) of a side, the change `output - input`
/// is compared with that pixel's change extrapolated (a least-squares line) from the 16 pixels
/// just inward of it; the line's step is the median of those differences along it, and the
/// result the largest step over the lines, the four sides and the three channels. A dehazer
/// changes a frame smoothly, even where the scene's depth changes from row to row; a seam is a
/// step all along an edge. The median keeps an object the edge cuts (under half of the line)
/// from counting as one. Frames need 64 px a side.
pub fn border_seam(output: &RgbImage, input: &RgbImage) -> Result<f64> {
    check_pair(output, input)?;
    let (w, h) = (output.width() as usize, output.height() as usize);
    let span = SEAM_SPAN;
    if w < span || h < span {
        return Err(Error::InvalidInput(format!(
            "border_seam needs {span} px a side, the frame is {w}x{h}"
        )));
    }
    let (o, i) = (output.as_raw(), input.as_raw());
    let change = |side: Side, l: usize, p: usize, c: usize| {
        let k = edge_pixel(w, h, side, l, p) * 3 + c;
        o[k] as f64 - i[k] as f64
    };
    let weights = seam_fit_weights();
    let mut worst = 0f64;
    for side in Side::ALL {
        let along = edge_length(w, h, side);
        for c in 0..3 {
            for l in 0..SEAM_LINES {
                let mut steps: Vec<f64> = (0..along)
                    .map(|p| {
                        let predicted: f64 = weights
                            .iter()
                            .enumerate()
                            .map(|(k, wk)| wk * change(side, l + 1 + k, p, c))
                            .sum();
                        change(side, l, p, c) - predicted
                    })
                    .collect();
                worst = worst.max(median(&mut steps).abs());
            }
        }
    }
    Ok(worst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_images_score_perfectly() {
        let a = RgbImage::from_fn(20, 12, |x, y| {
            image::Rgb([(x * 9) as u8, (y * 17) as u8, 40])
        });
        assert_eq!(mse(&a, &a).unwrap(), 0.0);
        assert!(psnr(&a, &a).unwrap().is_infinite());
        assert!((ssim(&a, &a, SsimWindow::Uniform7).unwrap() - 1.0).abs() < 1e-12);
        assert!((ssim(&a, &a, SsimWindow::Gaussian).unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn size_mismatch_and_tiny_images_are_errors() {
        let a = RgbImage::new(8, 8);
        assert!(mse(&a, &RgbImage::new(8, 9)).is_err());
        assert!(ssim(&a, &a, SsimWindow::Gaussian).is_err());
        assert!(border_seam(&a, &a).is_err());
    }

    #[test]
    fn a_band_along_one_edge_is_a_seam_and_a_smooth_change_is_not() {
        let input = RgbImage::from_fn(200, 150, |x, y| {
            image::Rgb([(x % 200) as u8, (y + 50) as u8, ((x + y) % 200) as u8])
        });
        // A change that varies smoothly across the frame and grows towards the bottom (as
        // dehazing the near sea does): no seam.
        let smooth = RgbImage::from_fn(200, 150, |x, y| {
            let p = input.get_pixel(x, y).0;
            let step = (x as f32 / 25.0 + (y as f32 / 12.0).powi(2) / 4.0).round() as u8;
            image::Rgb(p.map(|v| v.saturating_add(step)))
        });
        let s = border_seam(&smooth, &input).unwrap();
        assert!(s < 1.5, "smooth change scored {s}");
        // The same, plus 3 dark columns of blue along the right edge.
        let mut banded = smooth.clone();
        for y in 0..150 {
            for x in 197..200 {
                banded.get_pixel_mut(x, y).0[2] = banded.get_pixel(x, y).0[2].saturating_sub(30);
            }
        }
        let b = border_seam(&banded, &input).unwrap();
        assert!(b > 25.0, "band scored {b}, smooth {s}");
        // A faint band 40 columns wide along the left edge.
        let mut wide = smooth.clone();
        for y in 0..150 {
            for x in 0..40 {
                wide.get_pixel_mut(x, y).0[0] = wide.get_pixel(x, y).0[0].saturating_sub(5);
            }
        }
        let b = border_seam(&wide, &input).unwrap();
        assert!((b - 5.0).abs() < 1.5, "5-level band scored {b}");
        // A dark hull cut by the right edge, brightened 60 levels by the dehazer: content, not
        // a seam.
        let mut hull = smooth.clone();
        for y in 60..110 {
            for x in 150..200 {
                hull.get_pixel_mut(x, y).0 = [250, 250, 250];
            }
        }
        let b = border_seam(&hull, &input).unwrap();
        assert!(b < 1.5, "a hull at the edge scored {b}");
    }

    #[test]
    fn edge_shift_is_zero_for_a_pointwise_dehazer_and_finds_a_painted_edge() {
        let frame = RgbImage::from_fn(160, 120, |x, y| {
            image::Rgb([(x + 40) as u8, (y + 60) as u8, ((x * y) % 97) as u8])
        });
        // Answers each pixel alone: no edge.
        let pointwise = |f: &RgbImage| {
            RgbImage::from_fn(f.width(), f.height(), |x, y| {
                image::Rgb(f.get_pixel(x, y).0.map(|v| v / 2 + 60))
            })
        };
        // Darkens the 10 rows and columns along its own frame's edges by 6 levels, the two
        // rows nearest by 12.
        let painter = |f: &RgbImage| {
            let (w, h) = f.dimensions();
            RgbImage::from_fn(w, h, |x, y| {
                let d = x.min(y).min(w - 1 - x).min(h - 1 - y);
                let dark = if d < 2 {
                    12
                } else if d < 10 {
                    6
                } else {
                    0
                };
                image::Rgb(f.get_pixel(x, y).0.map(|v| v.saturating_sub(dark)))
            })
        };
        for side in Side::ALL {
            let cut = cut_side(&frame, side, 30).unwrap();
            let e = edge_shift(&pointwise(&cut), &pointwise(&frame), side, 30).unwrap();
            assert_eq!(e, 0.0, "{side:?}");
            let e = edge_shift(&painter(&cut), &painter(&frame), side, 30).unwrap();
            assert_eq!(e, 12.0, "{side:?}");
        }
        assert!(cut_side(&frame, Side::Left, 120).is_err());
        assert!(edge_shift(&frame, &frame, Side::Top, 30).is_err());
    }

    #[test]
    fn flattening_takes_out_a_band_and_keeps_the_trend_and_the_interior() {
        let input = RgbImage::from_fn(160, 120, |x, y| {
            image::Rgb([(x + 40) as u8, (y + 60) as u8, ((x * y) % 97) as u8])
        });
        // A change that grows towards the bottom, plus a 12-row band 9 levels dark there.
        let trend = |y: u32| (y as f64 / 10.0).round() as u8;
        let banded = RgbImage::from_fn(160, 120, |x, y| {
            let p = input.get_pixel(x, y).0.map(|v| v.saturating_add(trend(y)));
            image::Rgb(if y >= 108 {
                p.map(|v| v.saturating_sub(9))
            } else {
                p
            })
        });
        assert!(border_seam(&banded, &input).unwrap() > 7.0);
        let flat = flatten_seam(&banded, &input, 16).unwrap();
        let s = border_seam(&flat, &input).unwrap();
        assert!(s < 1.5, "flattened frame scored {s}");
        // The bottom rows carry the trend on: about 11-12 levels brighter than the input.
        let lift = flat.get_pixel(80, 119).0[0] as i32 - input.get_pixel(80, 119).0[0] as i32;
        assert!((11..=13).contains(&lift), "bottom row lifted {lift}");
        for y in 16..104 {
            for x in 16..144 {
                assert_eq!(flat.get_pixel(x, y), banded.get_pixel(x, y));
            }
        }
        assert!(flatten_seam(&banded, &input, 110).is_err());
    }
}
