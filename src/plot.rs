//! Small line plots drawn straight into an image: loss curves and time series.

use image::{Rgb, RgbImage};

use crate::annotate::draw_text;

/// One named series of `(x, y)` points.
pub struct Series<'a> {
    /// Legend label.
    pub label: &'a str,
    /// Line colour.
    pub color: Rgb<u8>,
    /// Points, in x order.
    pub points: Vec<(f64, f64)>,
}

fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), color: Rgb<u8>) {
    let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

/// Plots series on shared axes with a title, axis ranges written at the corners and a legend.
pub fn line_plot(
    title: &str,
    x_label: &str,
    series: &[Series],
    width: u32,
    height: u32,
) -> RgbImage {
    plot(title, x_label, series, width, height, false)
}

/// Plots `(east, north)` paths in metres with equal scales on both axes: a top view.
pub fn top_view(title: &str, series: &[Series], width: u32, height: u32) -> RgbImage {
    plot(title, "east (m)", series, width, height, true)
}

fn plot(
    title: &str,
    x_label: &str,
    series: &[Series],
    width: u32,
    height: u32,
    equal_aspect: bool,
) -> RgbImage {
    let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    let (left, right, top, bottom) = (70.0, width as f64 - 20.0, 40.0, height as f64 - 40.0);
    let finite = |v: &f64| v.is_finite();
    let xs = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .filter(finite);
    let ys = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .filter(finite);
    let (xmin, xmax) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let (ymin, ymax) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let (xmin, xmax) = if xmin < xmax {
        (xmin, xmax)
    } else {
        (0.0, 1.0)
    };
    let (ymin, ymax) = if ymin < ymax {
        (ymin, ymax)
    } else {
        (ymin.min(0.0), ymin.max(0.0) + 1.0)
    };
    let (xmin, xmax, ymin, ymax) = if equal_aspect {
        // Widen the narrower range so a metre is as long across as up.
        let per_px = ((xmax - xmin) / (right - left)).max((ymax - ymin) / (bottom - top));
        let (xc, yc) = ((xmin + xmax) / 2.0, (ymin + ymax) / 2.0);
        let (hx, hy) = (per_px * (right - left) / 2.0, per_px * (bottom - top) / 2.0);
        (xc - hx, xc + hx, yc - hy, yc + hy)
    } else {
        (xmin, xmax, ymin, ymax)
    };
    let axis = Rgb([0, 0, 0]);
    line(&mut img, (left, bottom), (right, bottom), axis);
    line(&mut img, (left, top), (left, bottom), axis);
    for k in 1..5 {
        let y = top + (bottom - top) * k as f64 / 5.0;
        line(&mut img, (left, y), (right, y), Rgb([225, 225, 225]));
    }
    draw_text(&mut img, left as i64, 12, title, 2, axis);
    draw_text(&mut img, 4, top as i64, &format!("{ymax:.3}"), 1, axis);
    draw_text(
        &mut img,
        4,
        bottom as i64 - 8,
        &format!("{ymin:.3}"),
        1,
        axis,
    );
    draw_text(
        &mut img,
        left as i64,
        bottom as i64 + 8,
        &format!("{xmin:.0}"),
        1,
        axis,
    );
    let xr = format!("{xmax:.0}");
    draw_text(
        &mut img,
        right as i64 - 8 * xr.len() as i64,
        bottom as i64 + 8,
        &xr,
        1,
        axis,
    );
    draw_text(
        &mut img,
        (left + right) as i64 / 2 - 4 * x_label.len() as i64,
        bottom as i64 + 22,
        x_label,
        1,
        axis,
    );
    let map = |(x, y): (f64, f64)| {
        (
            left + (x - xmin) / (xmax - xmin) * (right - left),
            bottom - (y - ymin) / (ymax - ymin) * (bottom - top),
        )
    };
    for (i, s) in series.iter().enumerate() {
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .map(map)
            .collect();
        for w in pts.windows(2) {
            line(&mut img, w[0], w[1], s.color);
        }
        let ly = top as i64 + 10 + 14 * i as i64;
        for d in 0..3 {
            line(
                &mut img,
                (right - 150.0, (ly + 3 + d) as f64),
                (right - 130.0, (ly + 3 + d) as f64),
                s.color,
            );
        }
        draw_text(&mut img, right as i64 - 124, ly, s.label, 1, axis);
    }
    img
}
