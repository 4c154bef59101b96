//! Drawing a [`Figure`] with `plotters`: SVG through its SVG backend, PNG through its bitmap
//! backend with the embedded font, encoded by the `png` crate; the panels' frames, axes,
//! ticks, legends, lines, error bars and bars.
use super::chart::{BarChart, Chart, Color, Figure, LineChart, PlotFormat, PALETTE, TITLE_H};
use super::ticks::{log_ticks, nice_ticks, tick_label, y_tick_labels};
use plotters::backend::{BitMapBackend, DrawingBackend, SVGBackend};
use plotters::chart::{ChartBuilder, ChartContext};
use plotters::coord::cartesian::Cartesian2d;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::drawing::{DrawingArea, IntoDrawingArea};
use plotters::element::{Circle, PathElement, Rectangle, Text};
use plotters::series::LineSeries;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{Color as _, FontStyle, IntoFont, RGBColor, TextStyle};
use std::path::Path;
use tgraph::{Error, Result};

impl Figure {
    /// The figure as an SVG document.
    pub fn to_svg(&self) -> Result<String> {
        register_font()?;
        let mut out = String::new();
        {
            let root = SVGBackend::with_string(&mut out, self.size()).into_drawing_area();
            self.draw(&root).map_err(|e| Error::InvalidInput(format!("drawing the SVG: {e}")))?;
            root.present().map_err(|e| Error::InvalidInput(format!("drawing the SVG: {e}")))?;
        }
        Ok(out)
    }

    /// The figure as row-major 8-bit RGB pixels (`size()` wide and high).
    pub fn to_rgb(&self) -> Result<Vec<u8>> {
        register_font()?;
        let (w, h) = self.size();
        let mut pixels = vec![255u8; w as usize * h as usize * 3];
        {
            let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
            self.draw(&root).map_err(|e| Error::InvalidInput(format!("drawing the PNG: {e}")))?;
            root.present().map_err(|e| Error::InvalidInput(format!("drawing the PNG: {e}")))?;
        }
        Ok(pixels)
    }

    /// The figure as an 8-bit RGB PNG.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        let (w, h) = self.size();
        let pixels = self.to_rgb()?;
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, w, h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_compression(png::Compression::High);
            let mut wr = enc.write_header().map_err(|e| Error::InvalidInput(format!("PNG header: {e}")))?;
            wr.write_image_data(&pixels).map_err(|e| Error::InvalidInput(format!("PNG data: {e}")))?;
        }
        Ok(out)
    }

    /// Writes the figure as SVG (`.svg`) or PNG (`.png`), by the path's extension (any
    /// case), atomically (see [`tgraph::io::write_file`]): a failed write leaves no half file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = match PlotFormat::of(path)? {
            PlotFormat::Svg => self.to_svg()?.into_bytes(),
            PlotFormat::Png => self.to_png()?,
        };
        tgraph::io::write_file(path, &bytes)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Draw<DB> {
        root.fill(&Color::WHITE.rgb())?;
        let body = match &self.title {
            Some(t) => {
                let (top, body) = root.split_vertically(TITLE_H as u32);
                let (w, h) = top.dim_in_pixel();
                let style = font(TITLE_PX).pos(Pos::new(HPos::Center, VPos::Center));
                top.draw(&Text::new(t.clone(), ((w / 2) as i32, (h / 2) as i32), style))?;
                body
            }
            None => root.clone(),
        };
        let cols = self.columns.max(1);
        let rows = self.charts.len().div_ceil(cols).max(1);
        for (chart, area) in self.charts.iter().zip(body.split_evenly((rows, cols))) {
            match chart {
                Chart::Line(l) => draw_line_chart(&area, l)?,
                Chart::Bar(b) => draw_bar_chart(&area, b)?,
            }
        }
        Ok(())
    }
}

impl Color {
    fn rgb(self) -> RGBColor {
        RGBColor(self.0[0], self.0[1], self.0[2])
    }
}

/// DejaVu Sans (Bitstream Vera licence, `lab/assets/fonts/DejaVuSans-LICENSE`).
static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers the embedded font as plotters' `sans-serif` (once per process).
fn register_font() -> Result<()> {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *DONE
        .get_or_init(|| plotters::style::register_font("sans-serif", FontStyle::Normal, DEJAVU_SANS).is_ok());
    if ok {
        Ok(())
    } else {
        Err(Error::InvalidInput("the embedded font does not load".into()))
    }
}

type Draw<DB> =
    std::result::Result<(), plotters::drawing::DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

const TITLE_PX: u32 = 21;
const CAPTION_PX: u32 = 17;
const LABEL_PX: u32 = 15;
const TICK_PX: u32 = 13;
/// Height of one legend row.
const LEGEND_ROW: u32 = 20;

fn font<'a>(px: u32) -> TextStyle<'a> {
    ("sans-serif", px).into_font().color(&Color::BLACK.rgb())
}

fn text_w<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, s: &str, px: u32) -> u32 {
    area.estimate_text_size(s, &font(px)).map(|(w, _)| w).unwrap_or((s.chars().count() as u32) * px)
}

/// `s`, cut to fit `width` px (ending in "…" when cut).
fn fit<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, s: &str, px: u32, width: u32) -> String {
    if text_w(area, s, px) <= width {
        return s.to_string();
    }
    let chars: Vec<char> = s.chars().collect();
    for keep in (0..chars.len()).rev() {
        let t: String = chars[..keep].iter().chain(['…'].iter()).collect();
        if text_w(area, &t, px) <= width {
            return t;
        }
    }
    String::new()
}

/// Legend entries per row, wrapping at `width` px.
fn legend_rows<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    labels: &[String],
    width: u32,
) -> Vec<Vec<usize>> {
    let mut rows: Vec<Vec<usize>> = Vec::new();
    let mut used = 0;
    for (k, l) in labels.iter().enumerate() {
        let w = legend_entry_w(area, l);
        if rows.last().is_none_or(|r| !r.is_empty() && used + w > width) {
            rows.push(Vec::new());
            used = 0;
        }
        if let Some(r) = rows.last_mut() {
            r.push(k);
        }
        used += w;
    }
    rows
}

fn legend_entry_w<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, label: &str) -> u32 {
    24 + 6 + text_w(area, label, LABEL_PX) + 18
}

/// Splits a panel into the chart and a legend strip below it, and draws the legend.
fn with_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    labels: &[String],
    colors: &[Color],
) -> std::result::Result<DrawingArea<DB, Shift>, plotters::drawing::DrawingAreaErrorKind<DB::ErrorType>> {
    let (w, h) = area.dim_in_pixel();
    let rows = legend_rows(area, labels, w.saturating_sub(20));
    let strip = rows.len() as u32 * LEGEND_ROW + if rows.is_empty() { 0 } else { 6 };
    let (chart, legend) = area.split_vertically(h.saturating_sub(strip));
    for (r, row) in rows.iter().enumerate() {
        let total: u32 = row.iter().map(|&k| legend_entry_w(area, &labels[k])).sum();
        let mut x = (w.saturating_sub(total) / 2) as i32;
        let y = (r as u32 * LEGEND_ROW + LEGEND_ROW / 2) as i32;
        for &k in row {
            let col = colors.get(k).copied().unwrap_or(PALETTE[k % PALETTE.len()]).rgb();
            legend.draw(&Rectangle::new([(x, y - 2), (x + 24, y + 3)], col.filled()))?;
            let style = font(LABEL_PX).pos(Pos::new(HPos::Left, VPos::Center));
            legend.draw(&Text::new(labels[k].clone(), (x + 30, y), style))?;
            x += legend_entry_w(area, &labels[k]) as i32;
        }
    }
    Ok(chart)
}

/// A linear f64 axis with ticks (and grid lines) exactly at the given values. (plotters'
/// `with_key_points` does the same but loses the default label formatting its mesh needs.)
struct Axis {
    inner: RangedCoordf64,
    ticks: Vec<f64>,
}

impl Axis {
    fn new(lo: f64, hi: f64, ticks: Vec<f64>) -> Axis {
        Axis { inner: (lo..hi).into(), ticks }
    }
}

impl Ranged for Axis {
    type ValueType = f64;
    type FormatOption = DefaultFormatting;

    fn range(&self) -> std::ops::Range<f64> {
        self.inner.range()
    }

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }
}

/// The frame both chart kinds share: the title fitted to the area's width, the margins, and
/// a y label area wide enough for the widest tick label.
fn chart_frame<'a, 'b, DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    plot: &'a DrawingArea<DB, Shift>,
    title: &str,
    y_labels: &[String],
) -> ChartBuilder<'a, 'b, DB> {
    let tick_w = y_labels.iter().map(|l| text_w(area, l, TICK_PX)).max().unwrap_or(0);
    let (w, _) = area.dim_in_pixel();
    let mut b = ChartBuilder::on(plot);
    b.caption(fit(area, title, CAPTION_PX, w.saturating_sub(8)), font(CAPTION_PX))
        .margin(8)
        .margin_right(16)
        .x_label_area_size(42)
        .y_label_area_size(tick_w + 34);
    b
}

/// How a tick's value is written on its axis.
type TickLabel<'a> = &'a dyn Fn(&f64) -> String;

/// A panel's axes, grid and tick labels in the figures' one style: axis names `desc`, tick
/// labels from `label_of` (x, y), vertical grid lines only with `x_grid` (a bar chart's groups
/// have none).
fn draw_mesh<DB: DrawingBackend>(
    c: &mut ChartContext<'_, DB, Cartesian2d<Axis, Axis>>,
    (x_desc, y_desc): (&str, &str),
    (x_label_of, y_label_of): (TickLabel, TickLabel),
    x_grid: bool,
) -> Draw<DB> {
    let mut mesh = c.configure_mesh();
    if !x_grid {
        mesh.disable_x_mesh();
    }
    mesh.x_desc(x_desc)
        .y_desc(y_desc)
        .x_label_formatter(x_label_of)
        .y_label_formatter(y_label_of)
        .label_style(font(TICK_PX).color(&Color::AXIS.rgb()))
        .axis_desc_style(font(LABEL_PX))
        .bold_line_style(Color::GRID.rgb())
        .light_line_style(Color::WHITE.rgb())
        .axis_style(Color::AXIS.rgb())
        .draw()
}

fn draw_line_chart<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, chart: &LineChart) -> Draw<DB> {
    let labels: Vec<String> = chart.series.iter().map(|s| s.label.clone()).collect();
    let colors: Vec<Color> =
        chart.series.iter().enumerate().map(|(k, s)| s.color.unwrap_or(PALETTE[k % PALETTE.len()])).collect();
    let tf = |y: f64| if chart.log_y { y.log10() } else { y };
    let ok = |y: f64| y.is_finite() && (!chart.log_y || y > 0.0);
    let pts = chart.series.iter().flat_map(|s| s.points.iter()).filter(|(x, y)| x.is_finite() && ok(*y));
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in pts {
        x_lo = x_lo.min(*x);
        x_hi = x_hi.max(*x);
        y_lo = y_lo.min(tf(*y));
        y_hi = y_hi.max(tf(*y));
    }
    if let Some((lo, hi)) = chart.y_range {
        (y_lo, y_hi) = (tf(lo), tf(hi));
    }
    if !x_lo.is_finite() {
        (x_lo, x_hi) = (0.0, 1.0);
    }
    if !y_lo.is_finite() {
        (y_lo, y_hi) = (0.0, 1.0);
    }
    if x_hi <= x_lo {
        (x_lo, x_hi) = (x_lo - 0.5, x_hi + 0.5);
    }
    if y_hi <= y_lo {
        (y_lo, y_hi) = (y_lo - 0.5, y_hi + 0.5);
    }
    if chart.y_range.is_none() {
        let pad = 0.05 * (y_hi - y_lo);
        (y_lo, y_hi) = (y_lo - pad, y_hi + pad);
    }
    // A little room left and right so markers and error bars at the ends are whole.
    let x_pad = 0.03 * (x_hi - x_lo);
    let y_ticks: Vec<f64> = if chart.log_y { log_ticks(y_lo, y_hi) } else { nice_ticks(y_lo, y_hi, 5) };
    let y_labels = y_tick_labels(&y_ticks, chart.log_y);
    let x_ticks = chart.x_ticks.clone().unwrap_or_else(|| nice_ticks(x_lo, x_hi, 6));
    let x_step = if x_ticks.len() > 1 { x_ticks[1] - x_ticks[0] } else { 1.0 };
    let plot = with_legend(area, &labels, &colors)?;
    let mut c = chart_frame(area, &plot, &chart.title, &y_labels).build_cartesian_2d(
        Axis::new(x_lo - x_pad, x_hi + x_pad, x_ticks),
        Axis::new(y_lo, y_hi, y_ticks.clone()),
    )?;
    let y_label_of = |v: &f64| {
        y_ticks
            .iter()
            .position(|t| t == v)
            .map(|k| y_labels[k].clone())
            .unwrap_or_else(|| tick_label(*v, 1.0))
    };
    let x_label_of = |v: &f64| tick_label(*v, x_step);
    draw_mesh(&mut c, (&chart.x_label, &chart.y_label), (&x_label_of, &y_label_of), true)?;
    let cap = 0.012 * (x_hi - x_lo + 2.0 * x_pad);
    for (k, s) in chart.series.iter().enumerate() {
        let col = colors[k].rgb();
        let at = |y: f64| tf(y).clamp(y_lo, y_hi);
        // Non-finite points break the line.
        let mut run: Vec<(f64, f64)> = Vec::new();
        let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
        for (i, &(x, y)) in s.points.iter().enumerate() {
            if !(x.is_finite() && ok(y)) {
                runs.push(std::mem::take(&mut run));
                continue;
            }
            run.push((x, at(y)));
            if let Some(e) = s.error.as_ref().and_then(|e| e.get(i)).filter(|e| e.is_finite() && **e > 0.0) {
                // The lower end of a log axis' bar stops at the axis when y − e ≤ 0.
                let lo = if ok(y - e) { at(y - e) } else { y_lo };
                let hi = at(y + e);
                let style = col.stroke_width(1);
                c.plotting_area().draw(&PathElement::new(vec![(x, lo), (x, hi)], style))?;
                c.plotting_area().draw(&PathElement::new(vec![(x - cap, lo), (x + cap, lo)], style))?;
                c.plotting_area().draw(&PathElement::new(vec![(x - cap, hi), (x + cap, hi)], style))?;
            }
        }
        runs.push(run);
        for r in runs.iter().filter(|r| !r.is_empty()) {
            c.draw_series(LineSeries::new(r.iter().copied(), col.stroke_width(2)))?;
            if s.markers {
                c.draw_series(r.iter().map(|&p| Circle::new(p, 3, col.filled())))?;
            }
        }
    }
    Ok(())
}

fn draw_bar_chart<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, chart: &BarChart) -> Draw<DB> {
    let labels: Vec<String> = chart.series.iter().map(|s| s.label.clone()).collect();
    let colors: Vec<Color> = (0..labels.len()).map(|k| PALETTE[k % PALETTE.len()]).collect();
    let vals = chart.series.iter().flat_map(|s| s.values.iter()).filter(|v| v.is_finite());
    let (mut lo, mut hi) = (0.0f64, f64::NEG_INFINITY);
    for v in vals {
        lo = lo.min(*v);
        hi = hi.max(*v);
    }
    if let Some((a, b)) = chart.y_range {
        (lo, hi) = (a, b);
    }
    if !hi.is_finite() || hi <= lo {
        hi = lo + 1.0;
    }
    if chart.y_range.is_none() {
        // Room above the highest bar, so it does not touch the frame.
        hi += 0.05 * (hi - lo);
    }
    let ticks = nice_ticks(lo, hi, 5);
    let y_labels = y_tick_labels(&ticks, false);
    let plot = with_legend(area, &labels, &colors)?;
    let groups = chart.groups.len().max(1);
    let mut c = chart_frame(area, &plot, &chart.title, &y_labels).build_cartesian_2d(
        Axis::new(-0.5, groups as f64 - 0.5, (0..groups).map(|g| g as f64).collect()),
        Axis::new(lo, hi, ticks.clone()),
    )?;
    let group_of = |v: &f64| chart.groups.get(v.round().max(0.0) as usize).cloned().unwrap_or_default();
    let y_label_of =
        |v: &f64| ticks.iter().position(|t| t == v).map(|k| y_labels[k].clone()).unwrap_or_default();
    draw_mesh(&mut c, (&chart.x_label, &chart.y_label), (&group_of, &y_label_of), false)?;
    let ns = chart.series.len().max(1) as f64;
    let bw = 0.75 / ns;
    let base = 0f64.max(lo);
    for (k, s) in chart.series.iter().enumerate() {
        let col = colors[k].rgb();
        for (g, &v) in s.values.iter().enumerate().take(groups) {
            if !v.is_finite() {
                continue;
            }
            let x0 = g as f64 - 0.375 + k as f64 * bw;
            let x1 = x0 + 0.9 * bw;
            let top = v.clamp(lo, hi);
            c.plotting_area().draw(&Rectangle::new([(x0, base), (x1, top)], col.filled()))?;
            if let Some(e) = s.error.as_ref().and_then(|e| e.get(g)).filter(|e| e.is_finite() && **e > 0.0) {
                let (xm, cap) = ((x0 + x1) / 2.0, 0.25 * (x1 - x0));
                let (a, b) = ((v - e).clamp(lo, hi), (v + e).clamp(lo, hi));
                let style = Color::BLACK.rgb().stroke_width(1);
                c.plotting_area().draw(&PathElement::new(vec![(xm, a), (xm, b)], style))?;
                c.plotting_area().draw(&PathElement::new(vec![(xm - cap, a), (xm + cap, a)], style))?;
                c.plotting_area().draw(&PathElement::new(vec![(xm - cap, b), (xm + cap, b)], style))?;
            }
        }
    }
    Ok(())
}
