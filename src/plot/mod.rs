//! Pictures as PNG files: line charts in panels, a heatmap and a histogram, drawn with `plotters`
//! into a pixel buffer and encoded by `image`. Text is set in Roboto (`assets/fonts/`, Apache-2.0),
//! compiled into the program and rasterised by `ab_glyph`, so a picture renders the same on any
//! machine, with no system fonts, no fontconfig and no display.
//!
//! The pictures the commands write from evaluation and training results are in [`pictures`].

pub mod pictures;

use crate::error::{Error, Result};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::Path;

/// The font, registered with plotters under the family every chart asks for.
const FONT: &[u8] = include_bytes!("../../assets/fonts/Roboto-Regular.ttf");
const FAMILY: &str = "sans-serif";

fn register_font() -> Result<()> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok =
        *REGISTERED.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok { Ok(()) } else { Err(Error::invalid("plot", "the embedded font could not be read")) }
}

fn plot_error(e: impl std::fmt::Display) -> Error {
    Error::invalid("plot", e.to_string())
}

/// The area a picture is drawn on.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Draws a `width` x `height` picture with `draw` on a white background and writes it to `path`
/// as a PNG, atomically.
pub fn render(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&Area) -> Result<()>,
) -> Result<()> {
    register_font()?;
    if width < 100 || height < 100 || width > 8192 || height > 8192 {
        return Err(Error::invalid(
            "plot",
            format!("a picture of {width} x {height} pixels is out of range"),
        ));
    }
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        draw(&root)?;
        root.present().map_err(plot_error)?;
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut png,
        image::codecs::png::CompressionType::Best,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&buf, width, height, image::ExtendedColorType::Rgb8)
    .map_err(|e| Error::invalid("plot", format!("{}: encoding the PNG: {e}", path.display())))?;
    crate::io::write_atomic(path, &png)
}

use image::ImageEncoder;

/// Colours of a chart's series, in order.
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// How a series' line is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stroke {
    Solid,
    Dashed,
}

/// One line of a chart.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    pub stroke: Stroke,
}

impl Series {
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>, color: RGBColor) -> Series {
        Series { label: label.into(), points, color, stroke: Stroke::Solid }
    }
    pub fn dashed(mut self) -> Series {
        self.stroke = Stroke::Dashed;
        self
    }
}

/// One chart: axes, a title, lines and their legend.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// The y axis's range; `None`: the data's, with a margin.
    pub y_range: Option<(f64, f64)>,
    /// y tick labels in scientific notation (learning rates).
    pub scientific: bool,
    /// x tick labels as whole numbers (frames, steps).
    pub integer_x: bool,
}

impl Panel {
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Panel {
        Panel {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            y_range: None,
            scientific: false,
            integer_x: false,
        }
    }
}

/// `text` cut to at most `max` characters, with an ellipsis when cut.
pub fn shorten(text: &str, max: usize) -> String {
    let printable = crate::data::printable(text);
    if printable.chars().count() <= max {
        return printable.into_owned();
    }
    let mut s: String = printable.chars().take(max.saturating_sub(3)).collect();
    s.push_str("...");
    s
}

/// The range of `values` (finite ones), widened so that a flat series still has an axis.
fn bounds(values: impl Iterator<Item = f64>, margin: f64) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if lo > hi {
        return None;
    }
    let pad = ((hi - lo) * margin).max(hi.abs().max(lo.abs()) * 1e-3).max(1e-9);
    Some((lo - pad, hi + pad))
}

/// Tick labels for an axis spanning `span`: enough decimals to tell ticks apart, none of the
/// float noise of the tick values themselves, and "0" for zero.
fn tick_format(span: f64) -> impl Fn(&f64) -> String {
    let decimals = if span > 0.0 && span.is_finite() {
        ((-span.log10()).ceil() + 1.0).clamp(0.0, 8.0) as usize
    } else {
        2
    };
    move |v: &f64| {
        let text = format!("{v:.decimals$}");
        if text.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') {
            "0".to_string()
        } else {
            text
        }
    }
}

/// Draws `panel` on `area`.
pub fn draw_panel(area: &Area, panel: &Panel) -> Result<()> {
    let finite = |s: &Series| s.points.iter().filter(|(x, y)| x.is_finite() && y.is_finite()).count();
    if panel.series.iter().all(|s| finite(s) == 0) {
        return Err(Error::invalid("plot", format!("'{}': no finite points to draw", panel.title)));
    }
    let points = || panel.series.iter().flat_map(|s| s.points.iter());
    let (x0, x1) = bounds(points().map(|p| p.0), 0.0).expect("finite points exist");
    let (y0, y1) =
        panel.y_range.or_else(|| bounds(points().map(|p| p.1), 0.08)).expect("finite points exist");
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FAMILY, 17))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(if panel.scientific { 70 } else { 58 })
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(plot_error)?;
    let scientific = |v: &f64| format!("{v:.1e}");
    let whole = |v: &f64| format!("{v:.0}");
    let plain = tick_format(y1 - y0);
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .label_style((FAMILY, 13))
        .axis_desc_style((FAMILY, 14))
        .light_line_style(WHITE);
    mesh.y_label_formatter(if panel.scientific { &scientific } else { &plain });
    if panel.integer_x {
        mesh.x_label_formatter(&whole);
    }
    mesh.draw().map_err(plot_error)?;
    for s in &panel.series {
        let pts: Vec<(f64, f64)> =
            s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
        let style = s.color.stroke_width(2);
        let legend = move |(x, y): (i32, i32)| PathElement::new(vec![(x, y), (x + 22, y)], style);
        match s.stroke {
            Stroke::Solid => chart.draw_series(LineSeries::new(pts, style)).map_err(plot_error)?,
            Stroke::Dashed => {
                chart.draw_series(DashedLineSeries::new(pts, 6, 4, style)).map_err(plot_error)?
            }
        }
        .label(s.label.as_str())
        .legend(legend);
    }
    if panel.series.iter().any(|s| !s.label.is_empty()) {
        draw_legend(&mut chart)?;
    }
    Ok(())
}

/// The series' labels in a box at the upper left.
fn draw_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
) -> Result<()> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .label_font((FAMILY, 12))
        .draw()
        .map_err(plot_error)
}

/// `panels` in a grid of `columns`, one picture.
pub fn panels(path: &Path, size: (u32, u32), columns: usize, panels: &[Panel]) -> Result<()> {
    if panels.is_empty() {
        return Err(Error::invalid("plot", format!("{}: no charts to draw", path.display())));
    }
    let columns = columns.clamp(1, panels.len());
    let rows = panels.len().div_ceil(columns);
    render(path, size, |root| {
        let areas = root.split_evenly((rows, columns));
        for (area, panel) in areas.iter().zip(panels) {
            draw_panel(area, panel)?;
        }
        Ok(())
    })
}

/// A diverging colour for `v` in [-1, 1]: blue below 0, white at 0, red above.
pub fn diverging(v: f64) -> RGBColor {
    let t = v.clamp(-1.0, 1.0);
    let (end, t) = if t < 0.0 { ((33.0, 102.0, 172.0), -t) } else { ((178.0, 24.0, 43.0), t) };
    let mix = |e: f64| (255.0 + (e - 255.0) * t).round() as u8;
    RGBColor(mix(end.0), mix(end.1), mix(end.2))
}

/// A heatmap of `values` (`rows` x `cols`, row-major) with a colour bar. `blocks` are rectangles
/// (first row, rows, first column, columns) outlined on top, to guide the eye.
#[allow(clippy::too_many_arguments)] // reason: a picture's parts, each different; a struct would only name them again
pub fn heatmap(
    path: &Path,
    size: (u32, u32),
    title: &str,
    x_label: &str,
    y_label: &str,
    (rows, cols): (usize, usize),
    values: &[f32],
    blocks: &[(usize, usize, usize, usize)],
) -> Result<()> {
    if rows == 0 || cols == 0 || values.len() != rows * cols {
        return Err(Error::invalid(
            "plot",
            format!(
                "{}: a heatmap of {rows} x {cols} cells needs as many values, got {}",
                path.display(),
                values.len()
            ),
        ));
    }
    let scale = values.iter().filter(|v| v.is_finite()).fold(0f32, |m, v| m.max(v.abs())).max(1e-6) as f64;
    render(path, size, |root| {
        let (main, bar) = root.split_horizontally(size.0.saturating_sub(110));
        let mut chart = ChartBuilder::on(&main)
            .caption(title, (FAMILY, 17))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..cols as f64, rows as f64..0f64)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style((FAMILY, 13))
            .axis_desc_style((FAMILY, 14))
            .draw()
            .map_err(plot_error)?;
        let cells = (0..rows).flat_map(|r| (0..cols).map(move |c| (r, c))).map(|(r, c)| {
            let v = values[r * cols + c] as f64;
            let color = if v.is_finite() { diverging(v / scale) } else { RGBColor(0, 0, 0) };
            Rectangle::new([(c as f64, r as f64), (c as f64 + 1.0, r as f64 + 1.0)], color.filled())
        });
        chart.draw_series(cells).map_err(plot_error)?;
        let outlines = blocks.iter().map(|&(r, nr, c, nc)| {
            Rectangle::new(
                [(c as f64, r as f64), ((c + nc) as f64, (r + nr) as f64)],
                BLACK.mix(0.6).stroke_width(1),
            )
        });
        chart.draw_series(outlines).map_err(plot_error)?;
        // The colour bar: the scale from -max to +max.
        let mut key = ChartBuilder::on(&bar)
            .margin_top(50)
            .margin_bottom(52)
            .margin_right(8)
            .y_label_area_size(62)
            .build_cartesian_2d(0f64..1f64, -scale..scale)
            .map_err(plot_error)?;
        key.configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .label_style((FAMILY, 12))
            .y_label_formatter(&|v| format!("{v:+.3}"))
            .draw()
            .map_err(plot_error)?;
        let steps = 64;
        let strips = (0..steps).map(|i| {
            let (a, b) = (
                -scale + 2.0 * scale * i as f64 / steps as f64,
                -scale + 2.0 * scale * (i + 1) as f64 / steps as f64,
            );
            Rectangle::new([(0.0, a), (1.0, b)], diverging((a + b) / (2.0 * scale)).filled())
        });
        key.draw_series(strips).map_err(plot_error)?;
        Ok(())
    })
}

/// Histograms of several series over `range` in `bins` equal bins, the series' bars side by side
/// within each bin.
pub fn histogram(
    path: &Path,
    size: (u32, u32),
    title: &str,
    x_label: &str,
    range: (f64, f64),
    bins: usize,
    series: &[(&str, &[f64])],
) -> Result<()> {
    let (lo, hi) = range;
    if series.is_empty() || bins == 0 || lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less) {
        return Err(Error::invalid(
            "plot",
            format!("{}: nothing to count, or an empty range", path.display()),
        ));
    }
    let width = (hi - lo) / bins as f64;
    let counts: Vec<Vec<usize>> = series
        .iter()
        .map(|(_, values)| {
            let mut c = vec![0usize; bins];
            for &v in values.iter().filter(|v| v.is_finite()) {
                c[(((v - lo) / width).floor().max(0.0) as usize).min(bins - 1)] += 1;
            }
            c
        })
        .collect();
    let top = counts.iter().flatten().copied().max().unwrap_or(0).max(1) as f64 * 1.15;
    render(path, size, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FAMILY, 17))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(lo..hi, 0f64..top)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .y_label_formatter(&|v| format!("{v:.0}"))
            .x_desc(x_label)
            .y_desc("clips")
            .label_style((FAMILY, 13))
            .axis_desc_style((FAMILY, 14))
            .light_line_style(WHITE)
            .draw()
            .map_err(plot_error)?;
        let share = width * 0.9 / series.len() as f64;
        for (s, ((label, _), c)) in series.iter().zip(&counts).enumerate() {
            let color = PALETTE[s % PALETTE.len()];
            let bars = c.iter().enumerate().map(move |(b, &n)| {
                let x = lo + b as f64 * width + width * 0.05 + s as f64 * share;
                Rectangle::new([(x, 0.0), (x + share, n as f64)], color.mix(0.85).filled())
            });
            chart
                .draw_series(bars)
                .map_err(plot_error)?
                .label(*label)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], color.filled()));
        }
        draw_legend(&mut chart)
    })
}
