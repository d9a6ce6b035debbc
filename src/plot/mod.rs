//! Figures of line charts, drawn with `plotters`: loss curves, time series and the top view of
//! a run, as PNG or SVG. Text is set in the bundled DejaVu Sans (`FONT-LICENSE` beside this
//! file), so a figure looks the same on a machine without fonts.

use std::path::Path;
use std::sync::OnceLock;

use image::{Rgb, RgbImage};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::fsutil::{write_atomic, write_png};

/// One named series of `(x, y)` points; points that are not finite are left out.
pub struct Series<'a> {
    /// Legend label.
    pub label: &'a str,
    /// Line colour.
    pub color: Rgb<u8>,
    /// Points, in drawing order.
    pub points: Vec<(f64, f64)>,
}

/// Series on shared axes, with a title, axis labels (with units) and a legend.
pub struct Chart<'a> {
    /// Title above the chart.
    pub title: &'a str,
    /// The x axis' label.
    pub x_label: &'a str,
    /// The y axis' label.
    pub y_label: &'a str,
    /// The series.
    pub series: Vec<Series<'a>>,
    /// A unit as long across as up (a top view drawn to scale): the narrower range is widened
    /// to the plotting area's shape.
    pub equal_axes: bool,
}

/// Charts in columns of equal width, each column's charts stacked with equal heights.
pub struct Figure<'a> {
    /// Width and height in pixels (of the PNG; the SVG's view box).
    pub size: (u32, u32),
    /// The columns, left to right, each its charts top to bottom.
    pub columns: Vec<Vec<Chart<'a>>>,
}

/// Space for the tick labels and the axis label, left of and under the plotting area, pixels.
const Y_LABEL_AREA: u32 = 64;
const X_LABEL_AREA: u32 = 44;
/// Blank border around each chart, pixels.
const MARGIN: u32 = 12;
const FONT: &str = "sans-serif";

impl<'a> Figure<'a> {
    /// A figure of one chart.
    pub fn single(chart: Chart<'a>, size: (u32, u32)) -> Self {
        Figure {
            size,
            columns: vec![vec![chart]],
        }
    }

    /// The figure as an RGB image.
    pub fn to_image(&self) -> Result<RgbImage> {
        register_font()?;
        let (w, h) = self.size;
        let mut buffer = vec![0u8; w as usize * h as usize * 3];
        {
            let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(drawing)?;
        }
        Ok(RgbImage::from_raw(w, h, buffer).expect("sized for the figure"))
    }

    /// The figure as an SVG document.
    pub fn to_svg(&self) -> Result<String> {
        register_font()?;
        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, self.size).into_drawing_area();
            self.draw(&root)?;
            root.present().map_err(drawing)?;
        }
        Ok(svg)
    }

    /// Writes the figure atomically: SVG where `path` ends in `.svg`, PNG otherwise.
    pub fn save(&self, path: &Path) -> Result<()> {
        let svg = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("svg"));
        if svg {
            write_atomic(path, self.to_svg()?.as_bytes())
        } else {
            write_png(path, &self.to_image()?)
        }
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        root.fill(&WHITE).map_err(drawing)?;
        let columns = root.split_evenly((1, self.columns.len().max(1)));
        for (column, area) in self.columns.iter().zip(columns) {
            let cells = area.split_evenly((column.len().max(1), 1));
            for (chart, cell) in column.iter().zip(cells) {
                chart.draw(&cell)?;
            }
        }
        Ok(())
    }
}

impl Chart<'_> {
    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<()> {
        let area = area.margin(MARGIN, MARGIN, MARGIN, MARGIN);
        let area = area
            .titled(self.title, (FONT, 20).into_font())
            .map_err(drawing)?;
        let (w, h) = area.dim_in_pixel();
        let plot_size = (
            w.saturating_sub(Y_LABEL_AREA).max(1) as f64,
            h.saturating_sub(X_LABEL_AREA).max(1) as f64,
        );
        let (x, y) = self.ranges(plot_size);
        let (x_ticks, y_ticks) = (decimals(&x), decimals(&y));
        let mut chart = ChartBuilder::on(&area)
            .x_label_area_size(X_LABEL_AREA)
            .y_label_area_size(Y_LABEL_AREA)
            .build_cartesian_2d(x, y)
            .map_err(drawing)?;
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .y_desc(self.y_label)
            .x_label_formatter(&|v| format!("{v:.x_ticks$}"))
            .y_label_formatter(&|v| format!("{v:.y_ticks$}"))
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .light_line_style(RGBColor(240, 240, 240))
            .draw()
            .map_err(drawing)?;
        for s in &self.series {
            let color = RGBColor(s.color[0], s.color[1], s.color[2]);
            let points = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite());
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))
                .map_err(drawing)?
                .label(s.label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
                });
        }
        chart
            .configure_series_labels()
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(drawing)?;
        Ok(())
    }

    /// The axes' ranges: the data's, a constant series' widened to show it, and with
    /// `equal_axes` the narrower widened about its centre to the plotting area's shape.
    fn ranges(&self, (width, height): (f64, f64)) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
        let finite = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|(x, y)| x.is_finite() && y.is_finite());
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (x, y) in finite {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
        let widen = |lo: f64, hi: f64| {
            if lo > hi {
                (0.0, 1.0)
            } else if lo == hi {
                let pad = (lo.abs() * 0.05).max(0.5);
                (lo - pad, hi + pad)
            } else {
                (lo, hi)
            }
        };
        let ((x0, x1), (y0, y1)) = (widen(x0, x1), widen(y0, y1));
        if !self.equal_axes {
            return (x0..x1, y0..y1);
        }
        let per_px = ((x1 - x0) / width).max((y1 - y0) / height);
        let (xc, yc) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let (hx, hy) = (per_px * width / 2.0, per_px * height / 2.0);
        (xc - hx..xc + hx, yc - hy..yc + hy)
    }
}

/// Decimals that tell apart the ticks of a range (about ten of them): none for a range of tens.
fn decimals(range: &std::ops::Range<f64>) -> usize {
    let step = (range.end - range.start) / 10.0;
    (-step.log10().floor()).clamp(0.0, 6.0) as usize
}

/// Registers the bundled font with plotters, once.
fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, include_bytes!("DejaVuSans.ttf"))
            .is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(Error::InvalidInput(
            "the bundled plot font does not parse".into(),
        ))
    }
}

fn drawing<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> Error {
    Error::InvalidInput(format!("drawing a figure: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(equal_axes: bool) -> Chart<'static> {
        Chart {
            title: "track",
            x_label: "east (m)",
            y_label: "north (m)",
            series: vec![Series {
                label: "USV",
                color: Rgb([20, 90, 200]),
                points: (0..50).map(|i| (i as f64 * 2.0, i as f64 * 0.5)).collect(),
            }],
            equal_axes,
        }
    }

    /// With equal axes a metre spans as many pixels east as north, whatever the data's shape.
    #[test]
    fn equal_axes_draw_to_scale() {
        let (x, y) = track(true).ranges((400.0, 300.0));
        let per_px = ((x.end - x.start) / 400.0, (y.end - y.start) / 300.0);
        assert!((per_px.0 - per_px.1).abs() < 1e-12, "{per_px:?}");
        assert!(x.start <= 0.0 && x.end >= 98.0 && y.start <= 0.0 && y.end >= 24.5);
        let (x, y) = track(false).ranges((400.0, 300.0));
        assert_eq!((x, y), (0.0..98.0, 0.0..24.5));
    }

    /// The figure draws the series' colour and text, in PNG and in SVG.
    #[test]
    fn figures_draw_lines_and_text() {
        let figure = Figure {
            size: (640, 360),
            columns: vec![vec![track(true)], vec![track(false), track(false)]],
        };
        let image = figure.to_image().unwrap();
        assert_eq!(image.dimensions(), (640, 360));
        assert!(image.pixels().any(|p| p.0 == [20, 90, 200]));
        // Anti-aliased glyphs leave grey levels that lines of pure colours do not.
        assert!(
            image
                .pixels()
                .any(|p| p.0[0] == p.0[1] && (60..200).contains(&p.0[0]))
        );
        let svg = figure.to_svg().unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("north (m)") && svg.contains("USV"));
    }
}
