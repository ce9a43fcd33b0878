//! Plots written to files: the accuracy of a comparison (`cubeqc compare`), the reproducibility over
//! configurations (`cubeqc reproducibility`) and the fibre-line pass fraction against line length
//! (`cubeqc assembly mc --plot`). Drawn with `plotters`, with axes, units and legends: a `.svg`
//! path gives a vector file, anything else a PNG. Text uses egui's Ubuntu font, registered once, so
//! no system font library is needed.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum PlotError {
    #[error("cannot draw {path}: {message}")]
    Draw { path: String, message: String },
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
    #[error("nothing to plot: {0}")]
    Empty(String),
}

/// One panel of a scatter plot: difference against value, say.
#[derive(Clone, Debug)]
pub struct ScatterPanel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub points: Vec<(f64, f64)>,
}

/// One named series of a line chart.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

const FONT: &str = "sans-serif";
const PALETTE: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
];

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The font is compiled in and valid; a failure would only leave text undrawn.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT);
    });
}

/// A picture that draws itself on any plotters backend (SVG text or an RGB bitmap).
trait Drawing {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String>;
}

/// Draws `chart` into `path` (SVG by extension, else PNG) on a canvas of `size` pixels.
fn render(path: &Path, size: (u32, u32), chart: &impl Drawing) -> Result<(), PlotError> {
    register_font();
    let name = path.display().to_string();
    let draw_err = |message: String| PlotError::Draw { path: name.clone(), message };
    let write_err = |message: String| PlotError::Write { path: name.clone(), message };
    let svg = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("svg"));
    let tmp = path.with_extension(format!("{}.tmp", path.extension().and_then(|e| e.to_str()).unwrap_or("png")));
    if svg {
        let mut text = String::new();
        {
            let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
            chart.draw(&root).map_err(draw_err)?;
            root.present().map_err(|e| draw_err(e.to_string()))?;
        }
        std::fs::write(&tmp, text).map_err(|e| write_err(e.to_string()))?;
    } else {
        let mut rgb = vec![0u8; (size.0 * size.1 * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
            chart.draw(&root).map_err(draw_err)?;
            root.present().map_err(|e| draw_err(e.to_string()))?;
        }
        let img = image::RgbImage::from_raw(size.0, size.1, rgb).ok_or_else(|| write_err("canvas size".into()))?;
        img.save_with_format(&tmp, image::ImageFormat::Png).map_err(|e| write_err(e.to_string()))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| write_err(e.to_string()))
}

fn span(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) =
        values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| (a.0.min(v), a.1.max(v)));
    if !lo.is_finite() {
        return None;
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { 0.5f64.max(lo.abs() * 0.05) };
    Some((lo - pad, hi + pad))
}

fn e2s<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

type Chart<'a, DB> =
    ChartContext<'a, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>;

/// Axes with their descriptions and a light grid, in the plots' font.
fn mesh<'a, DB: DrawingBackend + 'a>(chart: &mut Chart<'a, DB>, x_desc: &str, y_desc: &str) -> Result<(), String> {
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(e2s)
}

/// The legend of the series drawn with labels.
fn legend<'a, DB: DrawingBackend + 'a>(chart: &mut Chart<'a, DB>, position: SeriesLabelPosition) -> Result<(), String> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.3))
        .label_font((FONT, 14))
        .position(position)
        .draw()
        .map_err(e2s)
}

fn scatter_into<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, panels: &[ScatterPanel]) -> Result<(), String> {
    root.fill(&WHITE).map_err(e2s)?;
    for (area, p) in root.split_evenly((panels.len(), 1)).iter().zip(panels) {
        let (x0, x1) = span(p.points.iter().map(|q| q.0)).unwrap_or((0.0, 1.0));
        let ymax = p.points.iter().map(|q| q.1.abs()).filter(|v| v.is_finite()).fold(1e-3, f64::max) * 1.15;
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, (FONT, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, -ymax..ymax)
            .map_err(e2s)?;
        mesh(&mut chart, &p.x_label, &p.y_label)?;
        chart.draw_series(LineSeries::new([(x0, 0.0), (x1, 0.0)], BLACK.mix(0.5))).map_err(e2s)?;
        chart
            .draw_series(p.points.iter().map(|&(x, y)| Circle::new((x, y), 2, PALETTE[0].mix(0.7).filled())))
            .map_err(e2s)?
            .label(format!("{} faces", p.points.len()))
            .legend(|(x, y)| Circle::new((x + 8, y), 3, PALETTE[0].filled()));
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    }
    Ok(())
}

/// Scatter panels stacked vertically, each with its zero line.
pub fn scatter_panels(panels: &[ScatterPanel], path: &Path) -> Result<(), PlotError> {
    if panels.is_empty() {
        return Err(PlotError::Empty("no quantity to compare".into()));
    }
    let size = (1000, 300 * panels.len() as u32);
    struct Scatter<'a>(&'a [ScatterPanel]);
    impl Drawing for Scatter<'_> {
        fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
            scatter_into(root, self.0)
        }
    }
    render(path, size, &Scatter(panels))
}

fn histograms_into<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    series: &[(&str, &[f64])],
) -> Result<(), String> {
    root.fill(&WHITE).map_err(e2s)?;
    let (lo, hi) = span(series.iter().flat_map(|(_, v)| v.iter().copied())).unwrap_or((0.0, 1.0));
    let lo = lo.min(0.0);
    let bins = 40usize;
    let width = (hi - lo) / bins as f64;
    let counts: Vec<Vec<usize>> = series
        .iter()
        .map(|(_, v)| {
            let mut c = vec![0usize; bins];
            for &x in v.iter().filter(|x| x.is_finite()) {
                c[(((x - lo) / width) as usize).min(bins - 1)] += 1;
            }
            c
        })
        .collect();
    let top = counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64 * 1.15;
    let mut chart = ChartBuilder::on(root)
        .caption(title, (FONT, 22))
        .margin(14)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(lo..hi, 0.0..top)
        .map_err(e2s)?;
    mesh(&mut chart, x_label, "faces")?;
    for (k, ((name, values), c)) in series.iter().zip(&counts).enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let mean = values.iter().sum::<f64>() / values.len().max(1) as f64;
        chart
            .draw_series(c.iter().enumerate().filter(|(_, &n)| n > 0).map(|(i, &n)| {
                let x = lo + i as f64 * width;
                Rectangle::new([(x, 0.0), (x + width, n as f64)], colour.mix(0.45).filled())
            }))
            .map_err(e2s)?
            .label(format!("{name} (mean {mean:.2}, {} faces)", values.len()))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], colour.mix(0.6).filled()));
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    Ok(())
}

/// Overlaid histograms of several series (40 bins over their common range), with a legend giving
/// each series' mean.
pub fn histograms(title: &str, x_label: &str, series: &[(&str, &[f64])], path: &Path) -> Result<(), PlotError> {
    if series.iter().all(|(_, v)| v.is_empty()) {
        return Err(PlotError::Empty(format!("{title}: no values")));
    }
    struct Histograms<'a>(&'a str, &'a str, &'a [(&'a str, &'a [f64])]);
    impl Drawing for Histograms<'_> {
        fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
            histograms_into(root, self.0, self.1, self.2)
        }
    }
    render(path, (1000, 500), &Histograms(title, x_label, series))
}

fn lines_into<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    axes: (&str, &str),
    y_range: Option<(f64, f64)>,
    series: &[Series],
) -> Result<(), String> {
    root.fill(&WHITE).map_err(e2s)?;
    let (x0, x1) = span(series.iter().flat_map(|s| s.points.iter().map(|p| p.0))).unwrap_or((0.0, 1.0));
    let (y0, y1) =
        y_range.or_else(|| span(series.iter().flat_map(|s| s.points.iter().map(|p| p.1)))).unwrap_or((0.0, 1.0));
    let mut chart = ChartBuilder::on(root)
        .caption(title, (FONT, 22))
        .margin(14)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(e2s)?;
    mesh(&mut chart, axes.0, axes.1)?;
    for (k, s) in series.iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        chart
            .draw_series(LineSeries::new(s.points.iter().copied(), colour.stroke_width(2)))
            .map_err(e2s)?
            .label(&s.name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(2)));
        chart.draw_series(s.points.iter().map(|&p| Circle::new(p, 3, colour.filled()))).map_err(e2s)?;
    }
    legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
    Ok(())
}

/// A line chart of several series with markers and a legend; `y_range` fixes the vertical axis.
pub fn lines(
    title: &str,
    axes: (&str, &str),
    y_range: Option<(f64, f64)>,
    series: &[Series],
    path: &Path,
) -> Result<(), PlotError> {
    if series.iter().all(|s| s.points.is_empty()) {
        return Err(PlotError::Empty(format!("{title}: no points")));
    }
    struct Lines<'a>(&'a str, (&'a str, &'a str), Option<(f64, f64)>, &'a [Series]);
    impl Drawing for Lines<'_> {
        fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
            lines_into(root, self.0, self.1, self.2, self.3)
        }
    }
    render(path, (1000, 560), &Lines(title, axes, y_range, series))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_and_svg_are_written_with_their_labels() {
        let dir = tempfile::tempdir().unwrap();
        let panels = vec![ScatterPanel {
            title: "x_hole: bias 0.01 µm".into(),
            x_label: "reference x_hole [mm]".into(),
            y_label: "measured − reference [µm]".into(),
            points: vec![(2.0, 0.3), (2.1, -0.2), (2.2, 0.1)],
        }];
        let png = dir.path().join("c.png");
        scatter_panels(&panels, &png).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1000, 300));
        // Not a blank canvas: the points and the text are drawn in colour and black.
        assert!(img.pixels().filter(|p| p.0 != [255, 255, 255]).count() > 2000);
        let svg = dir.path().join("l.svg");
        let s = Series { name: "categories".into(), points: vec![(10.0, 100.0), (192.0, 96.0)] };
        lines("pass", ("cubes per line", "lines passing [%]"), Some((0.0, 100.0)), &[s], &svg).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.contains("lines passing [%]") && text.contains("categories"), "{}", &text[..200.min(text.len())]);
        let e = histograms("t", "sd [µm]", &[("before", &[])], &dir.path().join("h.png")).unwrap_err();
        assert!(e.to_string().contains("no values"), "{e}");
    }
}
