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
mod chart;
mod draw;
mod ticks;

pub use chart::{BarChart, BarSeries, Chart, Color, Figure, LineChart, PlotFormat, Series, PALETTE};
pub use ticks::nice_ticks;

#[cfg(test)]
mod tests {
    use super::chart::TITLE_H;
    use super::*;
    use std::path::Path;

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
