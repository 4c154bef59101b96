//! Charts drawn with `plotters`: line charts (several series, optional error bars) and
//! grouped bar charts, laid out as panels of one figure, written as SVG or PNG (picked by
//! the file's extension, see [`Figure::save`]).
//!
//! SVG needs no font: the text is SVG text, laid out with the metrics of the embedded font
//! and drawn by the viewer. PNG comes from plotters' bitmap backend, which draws text with
//! `ab_glyph` from DejaVu Sans (embedded, `lab/assets/fonts/`, Bitstream Vera licence beside
//! it), and is encoded with the `png` crate; no system font or C library is involved, and
//! the same figure gives the same bytes on every machine.
//!
//! ```no_run
//! use tgraph_lab::plot::{Chart, Figure, LineChart, Series};
//! let chart = LineChart::new("accuracy", "n", "acc")
//!     .series(Series::new("none", vec![(2.0, 0.9), (3.0, 0.8)]));
//! Figure::new(vec![Chart::Line(chart)]).save("acc.svg").unwrap();
//! ```
use plotters::backend::{BitMapBackend, DrawingBackend, SVGBackend};
use plotters::chart::ChartBuilder;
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

/// An RGB colour.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Color(pub [u8; 3]);

impl Color {
    /// Background.
    pub const WHITE: Color = Color([255, 255, 255]);
    /// Text.
    pub const BLACK: Color = Color([0, 0, 0]);
    /// Grid lines.
    pub const GRID: Color = Color([228, 228, 228]);
    /// Axes and tick labels.
    pub const AXIS: Color = Color([90, 90, 90]);
}

/// Series colours in order (colour-blind-friendly, Okabe–Ito).
pub const PALETTE: [Color; 8] = [
    Color([0, 114, 178]),
    Color([213, 94, 0]),
    Color([0, 158, 115]),
    Color([204, 121, 167]),
    Color([230, 159, 0]),
    Color([86, 180, 233]),
    Color([240, 228, 66]),
    Color([0, 0, 0]),
];

/// One line of a [`LineChart`]: points in x order, optional symmetric error bars.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub label: String,
    /// `(x, y)` points; non-finite ones break the line.
    pub points: Vec<(f64, f64)>,
    /// Half-length of each point's error bar (same length as `points`).
    pub error: Option<Vec<f64>>,
    /// Draw a marker at every point (default on).
    pub markers: bool,
    /// Colour; `None` takes the series' index in [`PALETTE`].
    pub color: Option<Color>,
}

impl Series {
    /// A series with markers and no error bars.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series { label: label.into(), points, error: None, markers: true, color: None }
    }
    /// Adds error bars.
    pub fn with_error(mut self, error: Vec<f64>) -> Self {
        self.error = Some(error);
        self
    }
    /// Fixes the colour (e.g. to keep one colour per method across panels).
    pub fn color(mut self, c: Color) -> Self {
        self.color = Some(c);
        self
    }
    /// Switches the markers off (long curves).
    pub fn without_markers(mut self) -> Self {
        self.markers = false;
        self
    }
}

/// A line chart with axis labels and a legend.
#[derive(Clone, Debug, PartialEq)]
pub struct LineChart {
    /// Panel title.
    pub title: String,
    /// x-axis label.
    pub x_label: String,
    /// y-axis label (drawn vertically).
    pub y_label: String,
    /// The lines, coloured from [`PALETTE`] in order unless a series fixes its colour.
    pub series: Vec<Series>,
    /// Fixed y range; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
    /// Logarithmic y axis (non-positive values are skipped).
    pub log_y: bool,
    /// Put x ticks exactly at these values (e.g. integer n); `None` picks round numbers.
    pub x_ticks: Option<Vec<f64>>,
}

impl LineChart {
    /// An empty chart.
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Self {
        LineChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            y_range: None,
            log_y: false,
            x_ticks: None,
        }
    }
    /// Adds a series.
    pub fn series(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }
    /// Fixes the y range.
    pub fn y_range(mut self, lo: f64, hi: f64) -> Self {
        self.y_range = Some((lo, hi));
        self
    }
    /// Logarithmic y axis.
    pub fn log_y(mut self) -> Self {
        self.log_y = true;
        self
    }
    /// Ticks at exactly these x values.
    pub fn x_ticks(mut self, ticks: Vec<f64>) -> Self {
        self.x_ticks = Some(ticks);
        self
    }
}

/// One colour of a [`BarChart`]: a value per group.
#[derive(Clone, Debug, PartialEq)]
pub struct BarSeries {
    /// Legend entry.
    pub label: String,
    /// One value per group (non-finite values draw no bar).
    pub values: Vec<f64>,
    /// Half-length of each bar's error bar.
    pub error: Option<Vec<f64>>,
}

/// A grouped bar chart: for each group, one bar per series side by side.
#[derive(Clone, Debug, PartialEq)]
pub struct BarChart {
    /// Panel title.
    pub title: String,
    /// x-axis label.
    pub x_label: String,
    /// y-axis label (drawn vertically).
    pub y_label: String,
    /// Group names under the x axis.
    pub groups: Vec<String>,
    /// The bars of each group, coloured from [`PALETTE`] in order.
    pub series: Vec<BarSeries>,
    /// Fixed y range; `None` is `[min(0, data), max(data)]` and 5 % above.
    pub y_range: Option<(f64, f64)>,
}

impl BarChart {
    /// An empty chart over the given group names.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
        groups: Vec<String>,
    ) -> Self {
        BarChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            groups,
            series: Vec::new(),
            y_range: None,
        }
    }
    /// Adds a series (one value per group).
    pub fn series(mut self, label: impl Into<String>, values: Vec<f64>, error: Option<Vec<f64>>) -> Self {
        self.series.push(BarSeries { label: label.into(), values, error });
        self
    }
    /// Fixes the y range.
    pub fn y_range(mut self, lo: f64, hi: f64) -> Self {
        self.y_range = Some((lo, hi));
        self
    }
}

/// A panel of a [`Figure`].
#[derive(Clone, Debug, PartialEq)]
pub enum Chart {
    /// A line chart.
    Line(LineChart),
    /// A grouped bar chart.
    Bar(BarChart),
}

/// Panels on a grid, with an optional title on top.
#[derive(Clone, Debug, PartialEq)]
pub struct Figure {
    /// Centred on top of the figure.
    pub title: Option<String>,
    /// The panels, row by row.
    pub charts: Vec<Chart>,
    /// Panels per row.
    pub columns: usize,
    /// Size of one panel in pixels.
    pub panel: (usize, usize),
}

impl Figure {
    /// All charts in one row, 480 × 360 px each.
    pub fn new(charts: Vec<Chart>) -> Self {
        let columns = charts.len().max(1);
        Figure { title: None, charts, columns, panel: (480, 360) }
    }
    /// Sets the title.
    pub fn title(mut self, t: impl Into<String>) -> Self {
        self.title = Some(t.into());
        self
    }
    /// Sets the panels per row.
    pub fn columns(mut self, c: usize) -> Self {
        self.columns = c.max(1);
        self
    }
    /// Sets the panel size.
    pub fn panel_size(mut self, w: usize, h: usize) -> Self {
        self.panel = (w.max(160), h.max(120));
        self
    }

    /// Width and height of the whole figure in pixels.
    pub fn size(&self) -> (u32, u32) {
        let cols = self.columns.max(1);
        let rows = self.charts.len().div_ceil(cols).max(1);
        let (pw, ph) = self.panel;
        ((cols * pw) as u32, (rows * ph + self.title_height()) as u32)
    }

    fn title_height(&self) -> usize {
        if self.title.is_some() {
            TITLE_H
        } else {
            0
        }
    }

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

/// The file formats of [`Figure::save`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlotFormat {
    /// Scalable vector graphics (text drawn by the viewer).
    Svg,
    /// 8-bit RGB PNG (text drawn with the embedded font).
    Png,
}

impl PlotFormat {
    /// The format a path's extension names; any other extension is an error.
    pub fn of(path: &Path) -> Result<PlotFormat> {
        let ext = path.extension().map(|e| e.to_string_lossy().to_lowercase());
        match ext.as_deref() {
            Some("svg") => Ok(PlotFormat::Svg),
            Some("png") => Ok(PlotFormat::Png),
            _ => Err(Error::InvalidInput(format!(
                "{}: a plot is written as .svg or .png, by its extension",
                path.display()
            ))),
        }
    }
}

impl Color {
    fn rgb(self) -> RGBColor {
        RGBColor(self.0[0], self.0[1], self.0[2])
    }
}

/// DejaVu Sans (Bitstream Vera licence, `lab/assets/fonts/DejaVuSans-LICENSE`).
static DEJAVU_SANS: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");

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

/// Height of a figure's title row.
const TITLE_H: usize = 36;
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
    c.configure_mesh()
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .x_label_formatter(&|v| tick_label(*v, x_step))
        .y_label_formatter(&y_label_of)
        .label_style(font(TICK_PX).color(&Color::AXIS.rgb()))
        .axis_desc_style(font(LABEL_PX))
        .bold_line_style(Color::GRID.rgb())
        .light_line_style(Color::WHITE.rgb())
        .axis_style(Color::AXIS.rgb())
        .draw()?;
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
    c.configure_mesh()
        .disable_x_mesh()
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .x_label_formatter(&group_of)
        .y_label_formatter(&y_label_of)
        .label_style(font(TICK_PX).color(&Color::AXIS.rgb()))
        .axis_desc_style(font(LABEL_PX))
        .bold_line_style(Color::GRID.rgb())
        .light_line_style(Color::WHITE.rgb())
        .axis_style(Color::AXIS.rgb())
        .draw()?;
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

/// Round tick values covering [lo, hi] (about `target` of them).
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() * step;
    let mut out = Vec::new();
    let mut k = 0;
    while first + k as f64 * step <= hi + step * 1e-9 {
        out.push(first + k as f64 * step);
        k += 1;
    }
    out
}

/// Ticks of a log axis spanning 10^lo..10^hi, as log10 values: decades, else 1-2-5 steps,
/// else every integer multiple, else round linear values (a range inside one decade).
fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let within = |mults: &[f64]| -> Vec<f64> {
        let mut out = Vec::new();
        for e in (lo.floor() as i64)..=(hi.ceil() as i64) {
            for m in mults {
                let t = (m * 10f64.powi(e as i32)).log10();
                if t >= lo - 1e-9 && t <= hi + 1e-9 {
                    out.push(t);
                }
            }
        }
        out
    };
    for mults in [&[1.0][..], &[1.0, 2.0, 5.0], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]] {
        let t = within(mults);
        if t.len() >= 3 {
            return t;
        }
    }
    nice_ticks(10f64.powf(lo), 10f64.powf(hi), 4).into_iter().filter(|v| *v > 0.0).map(f64::log10).collect()
}

/// A tick label with as few decimals as the tick step needs (0.25 keeps two).
fn tick_label(v: f64, step: f64) -> String {
    if v.abs() >= 1e4 || (v != 0.0 && v.abs() < 1e-3) {
        return format!("{v:.0e}");
    }
    let decimals = (0..=4)
        .find(|&d| {
            let x = step * 10f64.powi(d);
            (x - x.round()).abs() < 1e-6 * x.abs().max(1.0)
        })
        .unwrap_or(4) as usize;
    format!("{v:.decimals$}")
}

/// Tick labels of the y axis (the left margin is sized to the widest).
fn y_tick_labels(ticks: &[f64], log: bool) -> Vec<String> {
    let step = if ticks.len() > 1 { ticks[1] - ticks[0] } else { 1.0 };
    ticks
        .iter()
        .map(|&t| {
            if log {
                // As many decimals as the value itself needs (0.15, 0.2, 3).
                let v = 10f64.powf(t);
                tick_label(v, v)
            } else {
                tick_label(t, step)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(nice_ticks(0.0, 1.0, 5), vec![0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]);
        let t = nice_ticks(0.13, 0.87, 4);
        assert!(t.first().is_some_and(|v| *v >= 0.13) && t.last().is_some_and(|v| *v <= 0.87));
    }

    fn figure() -> Figure {
        let line = LineChart::new("t", "x", "y")
            .series(Series::new("a", vec![(0.0, 1.0), (1.0, 0.5)]).with_error(vec![0.1, 0.1]))
            .series(Series::new("b", vec![(0.0, f64::NAN), (1.0, 2.0)]));
        let bar =
            BarChart::new("b", "g", "v", vec!["x".into(), "y".into()]).series("s", vec![1.0, -0.5], None);
        Figure::new(vec![Chart::Line(line), Chart::Bar(bar)]).title("fig")
    }

    #[test]
    fn charts_render_as_png_and_svg() {
        let fig = figure();
        assert_eq!(fig.size(), (960, 360 + TITLE_H as u32));
        let rgb = fig.to_rgb().unwrap();
        assert_eq!(rgb.len(), 960 * (360 + TITLE_H) * 3);
        // Something was drawn in the first series' colour, and text in black.
        assert!(rgb.chunks(3).any(|p| p == PALETTE[0].0));
        assert!(rgb.chunks(3).any(|p| p == Color::BLACK.0));
        let png = fig.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        // The same figure gives the same bytes.
        assert_eq!(png, fig.to_png().unwrap());
        let svg = fig.to_svg().unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains(">\nfig\n</text>") && svg.contains("#0072B2"),
            "{svg}"
        );
    }

    #[test]
    fn the_extension_picks_the_format() {
        assert_eq!(PlotFormat::of(Path::new("a/b.svg")).unwrap(), PlotFormat::Svg);
        assert_eq!(PlotFormat::of(Path::new("b.PNG")).unwrap(), PlotFormat::Png);
        for bad in ["b.jpg", "b"] {
            let e = PlotFormat::of(Path::new(bad)).unwrap_err().to_string();
            assert!(e.contains(".svg or .png"), "{e}");
        }
        let dir = tempfile::tempdir().unwrap();
        let fig = figure();
        fig.save(dir.path().join("f.svg")).unwrap();
        fig.save(dir.path().join("f.png")).unwrap();
        assert!(std::fs::read_to_string(dir.path().join("f.svg")).unwrap().starts_with("<svg"));
        assert_eq!(&std::fs::read(dir.path().join("f.png")).unwrap()[1..4], b"PNG");
        assert!(fig.save(dir.path().join("f.gif")).is_err());
    }
}
