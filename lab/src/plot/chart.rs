//! What a figure holds: line charts (several series, optional error bars) and grouped bar
//! charts as panels, a title, and the file formats it is written in. Drawing is draw.rs's.
use std::path::Path;
use tgraph::{Error, Result};

/// Height of a figure's title row.
pub(super) const TITLE_H: usize = 36;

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
