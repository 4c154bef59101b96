//! Small PNG charts without system fonts or C libraries: line charts (several series,
//! optional error bars) and grouped bar charts, laid out as panels of one figure, with an
//! embedded 5 × 7 bitmap font. Written with the `png` crate.
//!
//! Why hand-drawn rather than `plotters`: its bitmap backend draws text through a TrueType
//! font — a system font via font-kit (fontconfig and FreeType, absent on a bare CI machine)
//! or an embedded TTF with its own rasteriser — while the lab needs only line and bar
//! panels with axis labels. This module is one file with no C dependency, and its output is
//! byte-for-byte reproducible, so a re-run of an experiment can be compared by its PNGs.
//!
//! ```no_run
//! use tgraph_lab::plot::{Chart, Figure, LineChart, Series};
//! let chart = LineChart::new("accuracy", "n", "acc")
//!     .series(Series::new("none", vec![(2.0, 0.9), (3.0, 0.8)]));
//! Figure::new(vec![Chart::Line(chart)]).save_png("acc.png").unwrap();
//! ```
use std::path::Path;
use tgraph::error::{Error, Result};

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
    /// Fixed y range; `None` is `[min(0, data), max(data)]`.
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

    /// Draws the figure.
    pub fn render(&self) -> Canvas {
        let cols = self.columns.max(1);
        let rows = self.charts.len().div_ceil(cols).max(1);
        let top = if self.title.is_some() { 34 } else { 0 };
        let (pw, ph) = self.panel;
        let mut c = Canvas::new(cols * pw, rows * ph + top);
        if let Some(t) = &self.title {
            let w = text_width(t, 2);
            c.text((c.width.saturating_sub(w) / 2) as i64, 8, t, 2, Color::BLACK);
        }
        for (k, chart) in self.charts.iter().enumerate() {
            let (x0, y0) = ((k % cols) * pw, top + (k / cols) * ph);
            let rect = Rect { x: x0 as i64, y: y0 as i64, w: pw as i64, h: ph as i64 };
            match chart {
                Chart::Line(l) => draw_line_chart(&mut c, rect, l),
                Chart::Bar(b) => draw_bar_chart(&mut c, rect, b),
            }
        }
        c
    }

    /// Renders and writes an 8-bit RGB PNG.
    pub fn save_png(&self, path: impl AsRef<Path>) -> Result<()> {
        self.render().save_png(path)
    }
}

/// An RGB pixel buffer.
#[derive(Clone, Debug)]
pub struct Canvas {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major RGB bytes.
    pub pixels: Vec<u8>,
}

#[derive(Clone, Copy, Debug)]
struct Rect {
    x: i64,
    y: i64,
    w: i64,
    h: i64,
}

impl Canvas {
    /// A white canvas.
    pub fn new(width: usize, height: usize) -> Canvas {
        Canvas { width, height, pixels: vec![255; width * height * 3] }
    }

    /// Sets one pixel (ignored outside the canvas).
    pub fn set(&mut self, x: i64, y: i64, c: Color) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let i = 3 * (y as usize * self.width + x as usize);
        self.pixels[i..i + 3].copy_from_slice(&c.0);
    }

    /// The colour of one pixel (white outside).
    pub fn get(&self, x: usize, y: usize) -> Color {
        if x >= self.width || y >= self.height {
            return Color::WHITE;
        }
        let i = 3 * (y * self.width + x);
        Color([self.pixels[i], self.pixels[i + 1], self.pixels[i + 2]])
    }

    /// Fills a rectangle.
    pub fn fill(&mut self, x: i64, y: i64, w: i64, h: i64, c: Color) {
        for yy in y..y + h {
            for xx in x..x + w {
                self.set(xx, yy, c);
            }
        }
    }

    /// A line `width` px wide (Bresenham with a square pen).
    pub fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), width: i64, c: Color) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        let lo = -(width - 1) / 2;
        loop {
            self.fill(x + lo, y + lo, width, width, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text with its top-left corner at (x, y), glyphs scaled by `scale`.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: usize, c: Color) {
        let sc = scale as i64;
        for (k, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            let gx = x + k as i64 * ADVANCE as i64 * sc;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (1 << (GLYPH_W - 1 - col)) != 0 {
                        self.fill(gx + col as i64 * sc, y + row as i64 * sc, sc, sc, c);
                    }
                }
            }
        }
    }

    /// Text turned 90° counter-clockwise (reading bottom to top), its bottom-left corner
    /// at (x, y) — for y-axis labels.
    pub fn text_up(&mut self, x: i64, y: i64, s: &str, scale: usize, c: Color) {
        let sc = scale as i64;
        for (k, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            let gy = y - k as i64 * ADVANCE as i64 * sc;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (1 << (GLYPH_W - 1 - col)) != 0 {
                        // (col, row) → (row, −col): glyph x runs up, glyph y runs right.
                        self.fill(x + row as i64 * sc, gy - (col as i64 + 1) * sc, sc, sc, c);
                    }
                }
            }
        }
    }

    /// Encodes the canvas as an 8-bit RGB PNG.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_compression(png::Compression::High);
            let mut w = enc.write_header().map_err(|e| Error::InvalidInput(format!("PNG header: {e}")))?;
            w.write_image_data(&self.pixels).map_err(|e| Error::InvalidInput(format!("PNG data: {e}")))?;
        }
        Ok(out)
    }

    /// Writes the PNG atomically (see [`tgraph::io::write_atomic`]): a failed write leaves
    /// no half image.
    pub fn save_png(&self, path: impl AsRef<Path>) -> Result<()> {
        tgraph::io::write_file(path.as_ref(), &self.to_png()?)
    }
}

/// Pixel width of `s` at `scale`.
pub fn text_width(s: &str, scale: usize) -> usize {
    let n = s.chars().count();
    if n == 0 {
        0
    } else {
        (n * ADVANCE - (ADVANCE - GLYPH_W)) * scale
    }
}

const SCALE: usize = 2;
const LINE_H: i64 = (GLYPH_H * SCALE) as i64;

/// The plot area of a panel and where its decorations go.
struct Frame {
    plot: Rect,
}

fn frame(c: &mut Canvas, r: Rect, labels: (&str, &str, &str), tick_w: usize, legend: &[String]) -> Frame {
    let (title, x_label, y_label) = labels;
    let legend_rows = legend_layout(legend, r.w - 20).len() as i64;
    let top = 10 + LINE_H + 10;
    let bottom = 8 + LINE_H + 8 + LINE_H + 8 + legend_rows * (LINE_H + 6);
    let left = 10 + LINE_H + 10 + tick_w as i64 + 8;
    let plot =
        Rect { x: r.x + left, y: r.y + top, w: (r.w - left - 14).max(20), h: (r.h - top - bottom).max(20) };
    let title = fit(title, (r.w - 8).max(0) as usize);
    let tw = text_width(&title, SCALE) as i64;
    c.text(r.x + (r.w - tw).max(0) / 2, r.y + 10, &title, SCALE, Color::BLACK);
    let xw = text_width(x_label, SCALE) as i64;
    c.text(plot.x + (plot.w - xw) / 2, plot.y + plot.h + 8 + LINE_H + 8, x_label, SCALE, Color::BLACK);
    let yw = text_width(y_label, SCALE) as i64;
    c.text_up(r.x + 10, plot.y + (plot.h + yw) / 2, y_label, SCALE, Color::BLACK);
    Frame { plot }
}

/// `s`, cut to fit `width` px (ending in ".." when cut).
fn fit(s: &str, width: usize) -> String {
    if text_width(s, SCALE) <= width {
        return s.to_string();
    }
    // n glyphs take (n·ADVANCE − 1)·SCALE px; keep as many as fit next to "..".
    let keep = ((width + (ADVANCE - GLYPH_W) * SCALE) / (ADVANCE * SCALE)).saturating_sub(2);
    s.chars().take(keep).chain("..".chars()).collect()
}

/// Legend entries per row, wrapping at `width` px.
fn legend_layout(labels: &[String], width: i64) -> Vec<Vec<usize>> {
    let mut rows: Vec<Vec<usize>> = Vec::new();
    let mut used = 0;
    for (k, l) in labels.iter().enumerate() {
        let w = legend_entry_width(l);
        if rows.is_empty() || (used + w > width && !rows.last().is_some_and(|r| r.is_empty())) {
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

fn legend_entry_width(label: &str) -> i64 {
    24 + 6 + text_width(label, SCALE) as i64 + 18
}

fn draw_legend(c: &mut Canvas, r: Rect, labels: &[String], colors: &[Color]) {
    let rows = legend_layout(labels, r.w - 20);
    let mut y = r.y + r.h - rows.len() as i64 * (LINE_H + 6) - 4;
    for row in rows {
        let total: i64 = row.iter().map(|&k| legend_entry_width(&labels[k])).sum();
        let mut x = r.x + (r.w - total).max(0) / 2;
        for k in row {
            let col = colors.get(k).copied().unwrap_or(PALETTE[k % PALETTE.len()]);
            c.fill(x, y + LINE_H / 2 - 2, 24, 5, col);
            c.text(x + 30, y, &labels[k], SCALE, Color::BLACK);
            x += legend_entry_width(&labels[k]);
        }
        y += LINE_H + 6;
    }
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

fn draw_line_chart(c: &mut Canvas, r: Rect, chart: &LineChart) {
    let labels: Vec<String> = chart.series.iter().map(|s| s.label.clone()).collect();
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
    let y_ticks: Vec<f64> = if chart.log_y { log_ticks(y_lo, y_hi) } else { nice_ticks(y_lo, y_hi, 5) };
    let y_labels = y_tick_labels(&y_ticks, chart.log_y);
    let tick_w = y_labels.iter().map(|l| text_width(l, SCALE)).max().unwrap_or(0);
    let f = frame(c, r, (&chart.title, &chart.x_label, &chart.y_label), tick_w, &labels);
    let p = f.plot;
    let px = |x: f64| p.x + ((x - x_lo) / (x_hi - x_lo) * p.w as f64).round() as i64;
    let py = |y: f64| p.y + p.h - ((y - y_lo) / (y_hi - y_lo) * p.h as f64).round() as i64;
    y_grid(c, p, &y_ticks, &y_labels, py);
    let x_ticks = chart.x_ticks.clone().unwrap_or_else(|| nice_ticks(x_lo, x_hi, 6));
    let x_step = if x_ticks.len() > 1 { x_ticks[1] - x_ticks[0] } else { 1.0 };
    for &t in &x_ticks {
        let x = px(t);
        c.line((x, p.y), (x, p.y + p.h), 1, Color::GRID);
        let label = tick_label(t, x_step);
        let w = text_width(&label, SCALE) as i64;
        c.text(x - w / 2, p.y + p.h + 8, &label, SCALE, Color::AXIS);
    }
    axes(c, p);
    for (k, s) in chart.series.iter().enumerate() {
        let col = s.color.unwrap_or(PALETTE[k % PALETTE.len()]);
        let mut prev: Option<(i64, i64)> = None;
        for (i, &(x, y)) in s.points.iter().enumerate() {
            if !(x.is_finite() && ok(y)) {
                prev = None;
                continue;
            }
            let q = (px(x), py(tf(y).clamp(y_lo, y_hi)));
            if let Some(pp) = prev {
                c.line(pp, q, 2, col);
            }
            if let Some(e) = s.error.as_ref().and_then(|e| e.get(i)).filter(|e| e.is_finite() && **e > 0.0) {
                let (a, b) = (py(tf(y - e).clamp(y_lo, y_hi)), py(tf(y + e).clamp(y_lo, y_hi)));
                error_bar(c, q.0, (a, b), 4, col);
            }
            if s.markers {
                c.fill(q.0 - 3, q.1 - 3, 7, 7, col);
            }
            prev = Some(q);
        }
    }
    let colors: Vec<Color> =
        chart.series.iter().enumerate().map(|(k, s)| s.color.unwrap_or(PALETTE[k % PALETTE.len()])).collect();
    draw_legend(c, r, &labels, &colors);
}

/// Horizontal grid lines at the y ticks, labelled left of the plot area.
fn y_grid(c: &mut Canvas, p: Rect, ticks: &[f64], labels: &[String], py: impl Fn(f64) -> i64) {
    for (&t, label) in ticks.iter().zip(labels) {
        let y = py(t);
        c.line((p.x, y), (p.x + p.w, y), 1, Color::GRID);
        let w = text_width(label, SCALE) as i64;
        c.text(p.x - 8 - w, y - LINE_H / 2, label, SCALE, Color::AXIS);
    }
}

/// A vertical error bar at `x` from pixel row `a` to `b`, with whiskers `half` wide.
fn error_bar(c: &mut Canvas, x: i64, (a, b): (i64, i64), half: i64, col: Color) {
    c.line((x, a), (x, b), 1, col);
    c.line((x - half, a), (x + half, a), 1, col);
    c.line((x - half, b), (x + half, b), 1, col);
}

fn axes(c: &mut Canvas, p: Rect) {
    c.line((p.x, p.y), (p.x, p.y + p.h), 1, Color::AXIS);
    c.line((p.x, p.y + p.h), (p.x + p.w, p.y + p.h), 1, Color::AXIS);
}

fn draw_bar_chart(c: &mut Canvas, r: Rect, chart: &BarChart) {
    let labels: Vec<String> = chart.series.iter().map(|s| s.label.clone()).collect();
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
    let ticks = nice_ticks(lo, hi, 5);
    let y_labels = y_tick_labels(&ticks, false);
    let tick_w = y_labels.iter().map(|l| text_width(l, SCALE)).max().unwrap_or(0);
    let f = frame(c, r, (&chart.title, &chart.x_label, &chart.y_label), tick_w, &labels);
    let p = f.plot;
    let py = |y: f64| p.y + p.h - ((y.clamp(lo, hi) - lo) / (hi - lo) * p.h as f64).round() as i64;
    y_grid(c, p, &ticks, &y_labels, py);
    let groups = chart.groups.len().max(1) as i64;
    let gw = p.w / groups;
    let ns = chart.series.len().max(1) as i64;
    let bw = ((gw * 3 / 4) / ns).max(1);
    for (g, name) in chart.groups.iter().enumerate() {
        let gx = p.x + g as i64 * gw;
        let w = text_width(name, SCALE) as i64;
        c.text(gx + (gw - w) / 2, p.y + p.h + 8, name, SCALE, Color::AXIS);
        let x0 = gx + (gw - bw * ns) / 2;
        for (k, s) in chart.series.iter().enumerate() {
            let Some(&v) = s.values.get(g) else { continue };
            if !v.is_finite() {
                continue;
            }
            let col = PALETTE[k % PALETTE.len()];
            let (a, b) = (py(0f64.max(lo)), py(v));
            let x = x0 + k as i64 * bw;
            c.fill(x, a.min(b), (bw - 2).max(1), (a - b).abs().max(1), col);
            if let Some(e) = s.error.as_ref().and_then(|e| e.get(g)).filter(|e| e.is_finite() && **e > 0.0) {
                let xm = x + (bw - 2) / 2;
                error_bar(c, xm, (py(v - e), py(v + e)), 3, Color::BLACK);
            }
        }
    }
    axes(c, p);
    let colors: Vec<Color> = (0..labels.len()).map(|k| PALETTE[k % PALETTE.len()]).collect();
    draw_legend(c, r, &labels, &colors);
}

// ---- the font ------------------------------------------------------------------------

const GLYPH_W: usize = 5;
/// Rows of a character cell: 7 for the glyph art plus 2 below the baseline, where the
/// descenders of g, p, q, y go (their art is drawn 2 rows lower).
const GLYPH_H: usize = 9;
const ART_H: usize = 7;
/// Horizontal distance between glyph origins (one column of spacing).
const ADVANCE: usize = 6;

/// The glyph of a character in its 5 × 9 cell, rows top to bottom, bit 4 = leftmost
/// column. Printable ASCII plus ° ± λ Δ · —; anything else draws as '?'.
fn glyph(ch: char) -> [u8; GLYPH_H] {
    let (art, shift) = match ch {
        'g' => (".####/#...#/#...#/#...#/.####/....#/.###.", 2),
        'p' => ("####./#...#/#...#/#...#/####./#..../#....", 2),
        'q' => (".####/#...#/#...#/#...#/.####/....#/....#", 2),
        'y' => ("#...#/#...#/#...#/#...#/.####/....#/.###.", 2),
        _ => (art_of(ch), 0),
    };
    let mut out = [0u8; GLYPH_H];
    for (row, bits) in art.split('/').take(ART_H).enumerate() {
        out[row + shift] = bits.bytes().fold(0u8, |acc, b| (acc << 1) | u8::from(b == b'#'));
    }
    out
}

fn art_of(ch: char) -> &'static str {
    match ch {
        ' '..='~' => FONT[ch as usize - 32],
        '°' => ".##../#..#./#..#./.##../...../...../.....",
        '±' => "..#../..#../#####/..#../..#../...../#####",
        'λ' => "#..../.#.../..#../.##../#..#./#...#/.....",
        'Δ' => "...../..#../.#.#./#...#/#...#/#####/.....",
        '·' => "...../...../...../..#../...../...../.....",
        '—' | '–' => "...../...../...../#####/...../...../.....",
        _ => FONT['?' as usize - 32],
    }
}

/// ASCII 32..=126 as 7 rows of 5 pixels ('#' on, '.' off), rows separated by '/'.
const FONT: [&str; 95] = [
    "...../...../...../...../...../...../.....", // space
    "..#../..#../..#../..#../..#../...../..#..", // !
    ".#.#./.#.#./...../...../...../...../.....", // "
    ".#.#./.#.#./#####/.#.#./#####/.#.#./.#.#.", // #
    "..#../.####/#.#../.###./..#.#/####./..#..", // $
    "##.../##..#/...#./..#../.#.../#..##/...##", // %
    ".##../#..#./#.#../.#.../#.#.#/#..#./.##.#", // &
    "..#../..#../...../...../...../...../.....", // '
    "...#./..#../.#.../.#.../.#.../..#../...#.", // (
    ".#.../..#../...#./...#./...#./..#../.#...", // )
    "...../..#../#.#.#/.###./#.#.#/..#../.....", // *
    "...../..#../..#../#####/..#../..#../.....", // +
    "...../...../...../...../.##../..#../.#...", // ,
    "...../...../...../#####/...../...../.....", // -
    "...../...../...../...../...../.##../.##..", // .
    "...../....#/...#./..#../.#.../#..../.....", // /
    ".###./#...#/#..##/#.#.#/##..#/#...#/.###.", // 0
    "..#../.##../..#../..#../..#../..#../.###.", // 1
    ".###./#...#/....#/...#./..#../.#.../#####", // 2
    "#####/...#./..#../...#./....#/#...#/.###.", // 3
    "...#./..##./.#.#./#..#./#####/...#./...#.", // 4
    "#####/#..../####./....#/....#/#...#/.###.", // 5
    "..##./.#.../#..../####./#...#/#...#/.###.", // 6
    "#####/....#/...#./..#../.#.../.#.../.#...", // 7
    ".###./#...#/#...#/.###./#...#/#...#/.###.", // 8
    ".###./#...#/#...#/.####/....#/...#./.##..", // 9
    "...../.##../.##../...../.##../.##../.....", // :
    "...../.##../.##../...../.##../..#../.#...", // ;
    "...#./..#../.#.../#..../.#.../..#../...#.", // <
    "...../...../#####/...../#####/...../.....", // =
    ".#.../..#../...#./....#/...#./..#../.#...", // >
    ".###./#...#/....#/...#./..#../...../..#..", // ?
    ".###./#...#/....#/.##.#/#.#.#/#.#.#/.###.", // @
    ".###./#...#/#...#/#####/#...#/#...#/#...#", // A
    "####./#...#/#...#/####./#...#/#...#/####.", // B
    ".###./#...#/#..../#..../#..../#...#/.###.", // C
    "###../#..#./#...#/#...#/#...#/#..#./###..", // D
    "#####/#..../#..../####./#..../#..../#####", // E
    "#####/#..../#..../####./#..../#..../#....", // F
    ".###./#...#/#..../#.###/#...#/#...#/.####", // G
    "#...#/#...#/#...#/#####/#...#/#...#/#...#", // H
    ".###./..#../..#../..#../..#../..#../.###.", // I
    "..###/...#./...#./...#./...#./#..#./.##..", // J
    "#...#/#..#./#.#../##.../#.#../#..#./#...#", // K
    "#..../#..../#..../#..../#..../#..../#####", // L
    "#...#/##.##/#.#.#/#.#.#/#...#/#...#/#...#", // M
    "#...#/#...#/##..#/#.#.#/#..##/#...#/#...#", // N
    ".###./#...#/#...#/#...#/#...#/#...#/.###.", // O
    "####./#...#/#...#/####./#..../#..../#....", // P
    ".###./#...#/#...#/#...#/#.#.#/#..#./.##.#", // Q
    "####./#...#/#...#/####./#.#../#..#./#...#", // R
    ".####/#..../#..../.###./....#/....#/####.", // S
    "#####/..#../..#../..#../..#../..#../..#..", // T
    "#...#/#...#/#...#/#...#/#...#/#...#/.###.", // U
    "#...#/#...#/#...#/#...#/#...#/.#.#./..#..", // V
    "#...#/#...#/#...#/#.#.#/#.#.#/#.#.#/.#.#.", // W
    "#...#/#...#/.#.#./..#../.#.#./#...#/#...#", // X
    "#...#/#...#/#...#/.#.#./..#../..#../..#..", // Y
    "#####/....#/...#./..#../.#.../#..../#####", // Z
    ".###./.#.../.#.../.#.../.#.../.#.../.###.", // [
    "...../#..../.#.../..#../...#./....#/.....", // backslash
    ".###./...#./...#./...#./...#./...#./.###.", // ]
    "..#../.#.#./#...#/...../...../...../.....", // ^
    "...../...../...../...../...../...../#####", // _
    ".#.../..#../...#./...../...../...../.....", // `
    "...../...../.###./....#/.####/#...#/.####", // a
    "#..../#..../#.##./##..#/#...#/#...#/####.", // b
    "...../...../.###./#..../#..../#...#/.###.", // c
    "....#/....#/.##.#/#..##/#...#/#...#/.####", // d
    "...../...../.###./#...#/#####/#..../.###.", // e
    "..##./.#..#/.#.../###../.#.../.#.../.#...", // f
    "...../.####/#...#/#...#/.####/....#/.###.", // g
    "#..../#..../#.##./##..#/#...#/#...#/#...#", // h
    "..#../...../.##../..#../..#../..#../.###.", // i
    "...#./...../..##./...#./...#./#..#./.##..", // j
    "#..../#..../#..#./#.#../##.../#.#../#..#.", // k
    ".##../..#../..#../..#../..#../..#../.###.", // l
    "...../...../##.#./#.#.#/#.#.#/#...#/#...#", // m
    "...../...../#.##./##..#/#...#/#...#/#...#", // n
    "...../...../.###./#...#/#...#/#...#/.###.", // o
    "...../...../#.##./##..#/####./#..../#....", // p
    "...../...../.##.#/#..##/.####/....#/....#", // q
    "...../...../#.##./##..#/#..../#..../#....", // r
    "...../...../.###./#..../.###./....#/####.", // s
    ".#.../.#.../###../.#.../.#.../.#..#/..##.", // t
    "...../...../#...#/#...#/#...#/#..##/.##.#", // u
    "...../...../#...#/#...#/#...#/.#.#./..#..", // v
    "...../...../#...#/#...#/#.#.#/#.#.#/.#.#.", // w
    "...../...../#...#/.#.#./..#../.#.#./#...#", // x
    "...../...../#...#/#...#/.####/....#/.###.", // y
    "...../...../#####/...#./..#../.#.../#####", // z
    "...#./..#../..#../.#.../..#../..#../...#.", // {
    "..#../..#../..#../..#../..#../..#../..#..", // |
    ".#.../..#../..#../...#./..#../..#../.#...", // }
    "...../...../.#.../#.#.#/...#./...../.....", // ~
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn font_rows_are_well_formed() {
        for (k, art) in FONT.iter().enumerate() {
            let rows: Vec<&str> = art.split('/').collect();
            assert_eq!(rows.len(), ART_H, "glyph {:?}", (k as u8 + 32) as char);
            assert!(rows.iter().all(|r| r.len() == GLYPH_W), "glyph {:?}", (k as u8 + 32) as char);
        }
        assert_eq!(glyph(' '), [0; GLYPH_H]);
        assert_eq!(glyph('|')[..ART_H], [0b00100; ART_H]);
        assert_eq!(glyph('p')[GLYPH_H - 1], 0b10000);
    }

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(nice_ticks(0.0, 1.0, 5), vec![0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]);
        let t = nice_ticks(0.13, 0.87, 4);
        assert!(t.first().is_some_and(|v| *v >= 0.13) && t.last().is_some_and(|v| *v <= 0.87));
    }

    #[test]
    fn charts_render_and_encode() {
        let line = LineChart::new("t", "x", "y")
            .series(Series::new("a", vec![(0.0, 1.0), (1.0, 0.5)]).with_error(vec![0.1, 0.1]))
            .series(Series::new("b", vec![(0.0, f64::NAN), (1.0, 2.0)]));
        let bar =
            BarChart::new("b", "g", "v", vec!["x".into(), "y".into()]).series("s", vec![1.0, -0.5], None);
        let fig = Figure::new(vec![Chart::Line(line), Chart::Bar(bar)]).title("fig");
        let c = fig.render();
        assert_eq!((c.width, c.height), (960, 360 + 34));
        let png = c.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        assert_eq!(fit("abcdefghij", text_width("abcdef", SCALE)), "abcd..");
        assert_eq!(fit("abc", 1000), "abc");
        // Something was drawn in the first series' colour.
        assert!(c.pixels.chunks(3).any(|p| p == PALETTE[0].0));
    }
}
