//! PNG figures (plotters, bitmap backend). Text is drawn with DejaVu Sans embedded in the binary
//! (plotters' `ab_glyph` feature), so no system font library is needed.

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};
use std::path::Path;
use std::sync::Once;

/// DejaVu Sans (see assets/DejaVuSans-LICENSE.txt: free to redistribute and embed).
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// Figure size in pixels.
pub const WIDTH: u32 = 800;
pub const HEIGHT: u32 = 500;

fn ensure_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // A failure here would only mean a corrupt embedded font; tests render text.
        if register_font(FAMILY, FontStyle::Normal, FONT).is_err() {
            eprintln!("plot: the embedded font could not be registered");
        }
    });
}

/// One line of a plot.
pub struct Series<'a> {
    pub label: &'a str,
    pub points: &'a [(f64, f64)],
}

/// Colour of the i-th series (distinct, readable on white).
pub fn colour(i: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(255, 127, 14),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(23, 190, 207),
    ];
    C[i % C.len()]
}

/// Range covering every finite point, with a small margin; never empty.
fn bounds(series: &[Series]) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for s in series {
        for &(x, y) in s.points {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
    }
    if !x0.is_finite() {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let pad = |a: f64, b: f64, frac: f64| {
        let span = b - a;
        if span <= 1e-12 * a.abs().max(b.abs()).max(1e-12) {
            let d = a.abs().max(1.0) * 0.05;
            (a - d, b + d)
        } else {
            (a - span * frac, b + span * frac)
        }
    };
    (pad(x0, x1, 0.01), pad(y0, y1, 0.06))
}

/// Line plot to PNG (800x500), one colour per series, legend, axis labels.
pub fn lines(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()> {
    draw(path, title, x_label, y_label, series, Style::Lines)
}

/// Scatter plot (markers only) to PNG, same layout as [`lines`].
pub fn points(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()> {
    draw(path, title, x_label, y_label, series, Style::Points)
}

/// Each series drawn in its own style: markers (measured samples) or lines (fits, models).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    Lines,
    Points,
}

/// Mixed plot: `(series, style)` pairs, e.g. measured points with a fitted line.
pub fn mixed(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(Series, Style)],
) -> Result<()> {
    mixed_in(path, title, x_label, y_label, series, (WIDTH, HEIGHT), None)
}

/// A view from above, 640 × 640 with equal axes over `x`, `y` (m): paths as lines, places
/// as markers.
pub fn top_view(
    path: &Path,
    title: &str,
    x: (f64, f64),
    y: (f64, f64),
    series: &[(Series, Style)],
) -> Result<()> {
    mixed_in(
        path,
        title,
        "x [m]",
        "y [m]",
        series,
        (640, 640),
        Some((x, y)),
    )
}

/// [`mixed`] at `size`, over `range` (x, y) or the series' own.
fn mixed_in(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(Series, Style)],
    size: (u32, u32),
    range: Option<((f64, f64), (f64, f64))>,
) -> Result<()> {
    ensure_font();
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir)?;
        }
    }
    let plain: Vec<Series> = series
        .iter()
        .map(|(s, _)| Series {
            label: s.label,
            points: s.points,
        })
        .collect();
    let ((x0, x1), (y0, y1)) = range.unwrap_or_else(|| bounds(&plain));
    let root = BitMapBackend::new(path, size).into_drawing_area();
    let e = |e: &dyn std::fmt::Display| anyhow!("plot {}: {e}", path.display());
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, (FAMILY, 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|x| e(&x))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 16))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|x| e(&x))?;
    // lines first, markers on top
    for pass in [Style::Lines, Style::Points] {
        for (i, (s, style)) in series.iter().enumerate() {
            if *style != pass {
                continue;
            }
            let c = colour(i);
            let pts = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite());
            let anno = match style {
                Style::Lines => chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                    .map_err(|x| e(&x))?,
                Style::Points => chart
                    .draw_series(pts.map(|p| Circle::new(p, 4, c.filled())))
                    .map_err(|x| e(&x))?,
            };
            if !s.label.is_empty() {
                match style {
                    Style::Lines => anno.label(s.label).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
                    }),
                    Style::Points => anno
                        .label(s.label)
                        .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled())),
                };
            }
        }
    }
    if series.iter().any(|(s, _)| !s.label.is_empty()) {
        chart
            .configure_series_labels()
            .label_font((FAMILY, 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|x| e(&x))?;
    }
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

fn draw(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    style: Style,
) -> Result<()> {
    let s: Vec<(Series, Style)> = series
        .iter()
        .map(|s| {
            (
                Series {
                    label: s.label,
                    points: s.points,
                },
                style,
            )
        })
        .collect();
    mixed(path, title, x_label, y_label, &s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png_with_text() {
        let dir = std::env::temp_dir().join(format!("plot-test-{}", std::process::id()));
        let p = dir.join("sine.png");
        let a: Vec<(f64, f64)> = (0..200)
            .map(|i| (i as f64 * 0.05, (i as f64 * 0.05).sin()))
            .collect();
        let b: Vec<(f64, f64)> = (0..200)
            .map(|i| (i as f64 * 0.05, (i as f64 * 0.05).cos()))
            .collect();
        lines(
            &p,
            "sin and cos",
            "t [s]",
            "value",
            &[
                Series {
                    label: "sin",
                    points: &a,
                },
                Series {
                    label: "cos",
                    points: &b,
                },
            ],
        )
        .unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        // A flat series and an empty one must not fail.
        let flat = [(0.0, 1.0), (1.0, 1.0)];
        lines(
            &dir.join("flat.png"),
            "flat",
            "x",
            "y",
            &[
                Series {
                    label: "c",
                    points: &flat,
                },
                Series {
                    label: "none",
                    points: &[],
                },
            ],
        )
        .unwrap();
        if std::env::var_os("KEEP_PLOT").is_none() {
            std::fs::remove_dir_all(&dir).ok();
        }
    }
}

/// Heat map of a grid to PNG: cell (x, y) coloured by `value(xi, yi)` in 0..1 (red 0, green 1,
/// grey for NaN) and labelled with it in percent; the axes carry the grid's labels.
pub fn heatmap(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    x_ticks: &[String],
    y_ticks: &[String],
    value: &dyn Fn(usize, usize) -> f64,
) -> Result<()> {
    ensure_font();
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let (nx, ny) = (x_ticks.len(), y_ticks.len());
    let root = BitMapBackend::new(path, (WIDTH, HEIGHT)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, (FAMILY, 20))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..nx as f64, 0.0..ny as f64)
        .map_err(|e| anyhow!("{e}"))?;
    let xt = x_ticks.to_vec();
    let yt = y_ticks.to_vec();
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .x_labels(nx * 2 + 1)
        .y_labels(ny * 2 + 1)
        .x_label_formatter(&|x| {
            let i = (*x - 0.5).round();
            if (*x - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < xt.len() {
                xt[i as usize].clone()
            } else {
                String::new()
            }
        })
        .y_label_formatter(&|y| {
            let i = (*y - 0.5).round();
            if (*y - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < yt.len() {
                yt[i as usize].clone()
            } else {
                String::new()
            }
        })
        .label_style((FAMILY, 14))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    for xi in 0..nx {
        for yi in 0..ny {
            let v = value(xi, yi);
            let c = if v.is_finite() {
                let v = v.clamp(0.0, 1.0);
                RGBColor(
                    (220.0 * (1.0 - v) + 40.0 * v) as u8,
                    (60.0 * (1.0 - v) + 170.0 * v) as u8,
                    60,
                )
            } else {
                RGBColor(190, 190, 190)
            };
            let (x0, y0) = (xi as f64, yi as f64);
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0 + 0.02, y0 + 0.02), (x0 + 0.98, y0 + 0.98)],
                    c.filled(),
                )))
                .map_err(|e| anyhow!("{e}"))?;
            let label = if v.is_finite() {
                format!("{:.0} %", v * 100.0)
            } else {
                "—".into()
            };
            chart
                .draw_series(std::iter::once(Text::new(
                    label,
                    (x0 + 0.35, y0 + 0.6),
                    (FAMILY, 15).into_font().color(&WHITE),
                )))
                .map_err(|e| anyhow!("{e}"))?;
        }
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}
