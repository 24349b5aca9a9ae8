//! Line charts with plotters, the one plotter of `cel`: the training curve of `cel train`, and
//! `cel eval`'s SR / RPL against a sweep's values and the training curves of several agents
//! (the paper's Figs. 4-5). SVG, and PNG through plotters' bitmap backend; text in DejaVu Sans,
//! which the `dejavu` crate embeds, so neither needs a system library or font.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// One line of a chart: points (x, y) with an optional SD drawn as an error bar.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64, Option<f64>)>,
    /// RGB.
    pub colour: (u8, u8, u8),
    pub stroke: u32,
    /// Mark every point (sweeps: few points) or only draw the line (training curves).
    pub marks: bool,
}

/// A chart: title, axis names and its lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Fixed y range (SR in %: 0-100); None: from the data.
    pub y_range: Option<(f64, f64)>,
}

/// Colours of the agents' lines, in order.
pub const PALETTE: [(u8, u8, u8); 8] = [
    (31, 78, 140),
    (214, 96, 39),
    (44, 140, 60),
    (170, 40, 50),
    (120, 80, 160),
    (140, 100, 70),
    (200, 90, 160),
    (90, 90, 90),
];

const SIZE: (u32, u32) = (800, 460);
const FONT: &str = "sans-serif";

/// Registers the embedded DejaVu Sans as plotters' "sans-serif" (once).
fn fonts() -> Result<(), String> {
    static REGISTERED: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular())
                .map_err(|_| "the embedded DejaVu Sans is not a usable font".to_string())
        })
        .clone()
}

/// The chart as an SVG document.
pub fn svg(chart: &Chart) -> Result<String, String> {
    fonts()?;
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, SIZE).into_drawing_area();
        draw(&root, chart)?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(text)
}

/// The chart as a PNG file.
pub fn png(chart: &Chart, path: &Path) -> Result<(), String> {
    fonts()?;
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    draw(&root, chart)?;
    root.present()
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// Writes `<stem>.svg` and `<stem>.png` into `dir`; returns the files written.
pub fn write(chart: &Chart, dir: &Path, stem: &str) -> Result<Vec<std::path::PathBuf>, String> {
    let svg_path = dir.join(format!("{stem}.svg"));
    std::fs::write(&svg_path, svg(chart)?).map_err(|e| format!("{}: {e}", svg_path.display()))?;
    let png_path = dir.join(format!("{stem}.png"));
    png(chart, &png_path)?;
    Ok(vec![svg_path, png_path])
}

fn span(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// The x axis: the points' span, padded 4 % (2 wide around a single x); none without points.
fn x_range(chart: &Chart) -> Option<(f64, f64)> {
    let (x0, x1) = span(
        chart
            .series
            .iter()
            .flat_map(|s| s.points.iter())
            .map(|p| p.0),
    )?;
    Some(if x1 - x0 < 1e-9 {
        (x0 - 1.0, x1 + 1.0)
    } else {
        let pad = (x1 - x0) * 0.04;
        (x0 - pad, x1 + pad)
    })
}

/// The y axis: the chart's own, or the span of the points and their error bars, padded 5 %.
fn y_range(chart: &Chart) -> (f64, f64) {
    if let Some(r) = chart.y_range {
        return r;
    }
    let points = chart.series.iter().flat_map(|s| s.points.iter());
    let (lo, hi) = span(points.flat_map(|&(_, y, sd)| {
        let sd = sd.unwrap_or(0.0);
        [y - sd, y + sd]
    }))
    .unwrap_or((0.0, 1.0));
    if hi - lo < 1e-9 {
        (lo - 1.0, hi + 1.0)
    } else {
        let pad = (hi - lo) * 0.05;
        (lo - pad, hi + pad)
    }
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, chart: &Chart) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(err)?;
    let Some((x0, x1)) = x_range(chart) else {
        root.draw(&Text::new(
            "no data yet",
            ((SIZE.0 / 2) as i32 - 40, (SIZE.1 / 2) as i32),
            (FONT, 16).into_font(),
        ))
        .map_err(err)?;
        return Ok(());
    };
    let (y0, y1) = y_range(chart);
    let mut c = ChartBuilder::on(root)
        .caption(&chart.title, (FONT, 18))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    c.configure_mesh()
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .label_style((FONT, 13))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    for s in &chart.series {
        let colour = RGBColor(s.colour.0, s.colour.1, s.colour.2);
        let line = colour.stroke_width(s.stroke);
        c.draw_series(LineSeries::new(s.points.iter().map(|p| (p.0, p.1)), line))
            .map_err(err)?
            .label(s.label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], line));
        if s.marks {
            c.draw_series(
                s.points
                    .iter()
                    .map(|p| Circle::new((p.0, p.1), 3, colour.filled())),
            )
            .map_err(err)?;
        }
        c.draw_series(s.points.iter().filter_map(|&(x, y, sd)| {
            sd.filter(|sd| *sd > 0.0)
                .map(|sd| ErrorBar::new_vertical(x, y - sd, y, y + sd, colour.stroke_width(1), 8))
        }))
        .map_err(err)?;
    }
    c.configure_series_labels()
        .label_font((FONT, 13))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart() -> Chart {
        Chart {
            title: "SR <test-2>".into(),
            x_label: "occlusion_ratio".into(),
            y_label: "SR (%)".into(),
            series: vec![
                Series {
                    label: "CEL(Rules)".into(),
                    points: vec![(0.4, 80.0, Some(10.0)), (0.7, 50.0, Some(5.0))],
                    colour: PALETTE[0],
                    stroke: 2,
                    marks: true,
                },
                Series {
                    label: "EL(EA)".into(),
                    points: vec![(0.4, 20.0, None), (0.7, 0.0, Some(0.0))],
                    colour: PALETTE[1],
                    stroke: 2,
                    marks: true,
                },
            ],
            y_range: Some((0.0, 100.0)),
        }
    }

    #[test]
    fn a_chart_has_its_escaped_title_axis_and_series_in_the_svg() {
        let svg = svg(&chart()).expect("svg");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("SR &lt;test-2&gt;"), "{svg}");
        assert!(svg.contains("CEL(Rules)") && svg.contains("EL(EA)"));
        assert!(svg.contains("occlusion_ratio"));
    }

    #[test]
    fn a_chart_is_also_a_png() {
        let dir = std::env::temp_dir().join(format!("cel-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let files = write(&chart(), &dir, "sr").expect("written");
        assert_eq!(files.len(), 2);
        let png = std::fs::read(dir.join("sr.png")).expect("png");
        assert_eq!(&png[1..4], b"PNG");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_empty_chart_says_so() {
        let mut c = chart();
        c.series.clear();
        assert!(svg(&c).expect("svg").contains("no data yet"));
    }
}
