//! Learning-curve PNGs with plotters.
//!
//! Text needs a TrueType font. plotters' `ab_glyph` backend is pure Rust, so no system font
//! library is linked; the font file is looked up at run time (DejaVu Sans, as Debian ships it, or
//! `MSCV_FONT`). Without one the curves are still drawn, without labels.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::MetricsError;

/// One curve: (x, y) points and optionally a (x, low, high) band, e.g. the range over seeds,
/// and the individual runs behind them, drawn thin in the same colour to each run's own end.
#[derive(Debug, Clone, Default)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub band: Vec<(f64, f64, f64)>,
    pub runs: Vec<Vec<(f64, f64)>>,
}

#[derive(Debug, Clone, Default)]
pub struct Figure {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// A horizontal line, e.g. the task's return threshold.
    pub threshold: Option<f64>,
}

const FONT_CANDIDATES: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Registers a font once per process; false when none was found.
fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| {
        let mut paths: Vec<String> = std::env::var("MSCV_FONT").into_iter().collect();
        paths.extend(FONT_CANDIDATES.iter().map(|s| s.to_string()));
        for p in paths {
            if let Ok(bytes) = std::fs::read(&p) {
                // plotters keeps a 'static reference; the font lives as long as the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        tracing::warn!("no truetype font found; plots are drawn without labels (set MSCV_FONT)");
        false
    })
}

fn perr<E: std::fmt::Display>(e: E) -> MetricsError {
    MetricsError::Plot(e.to_string())
}

fn bounds(fig: &Figure) -> Option<(f64, f64, f64, f64)> {
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    for s in &fig.series {
        for &(x, y) in &s.points {
            xs.push(x);
            ys.push(y);
        }
        for &(x, lo, hi) in &s.band {
            xs.push(x);
            ys.push(lo);
            ys.push(hi);
        }
        for &(x, y) in s.runs.iter().flatten() {
            xs.push(x);
            ys.push(y);
        }
    }
    ys.extend(fig.threshold);
    let fin = |v: &Vec<f64>| {
        let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        let lo = f.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = f.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if f.is_empty() { None } else { Some((lo, hi)) }
    };
    let (x0, x1) = fin(&xs)?;
    let (y0, y1) = fin(&ys)?;
    let pad = ((y1 - y0).abs() * 0.05).max(1e-6);
    Some((x0, if x1 > x0 { x1 } else { x0 + 1.0 }, y0 - pad, y1 + pad))
}

/// Draws the figure to a PNG of 960x600 pixels.
pub fn draw_png(path: &Path, fig: &Figure) -> Result<(), MetricsError> {
    let Some((x0, x1, y0, y1)) = bounds(fig) else {
        return Err(MetricsError::Plot("nothing to plot".into()));
    };
    let labels = font_ready();
    let root = BitMapBackend::new(path, (960, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(perr)?;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(16);
    if labels {
        builder
            .caption(&fig.title, ("sans-serif", 24))
            .x_label_area_size(44)
            .y_label_area_size(64);
    }
    let mut chart = builder.build_cartesian_2d(x0..x1, y0..y1).map_err(perr)?;
    if labels {
        chart
            .configure_mesh()
            .x_desc(&fig.x_label)
            .y_desc(&fig.y_label)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(perr)?;
    } else {
        chart
            .configure_mesh()
            .disable_x_mesh()
            .disable_y_mesh()
            .x_labels(0)
            .y_labels(0)
            .draw()
            .map_err(perr)?;
    }
    if let Some(t) = fig.threshold {
        chart
            .draw_series(LineSeries::new(
                [(x0, t), (x1, t)],
                BLACK.mix(0.5).stroke_width(1),
            ))
            .map_err(perr)?;
    }
    for (i, s) in fig.series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        if !s.band.is_empty() {
            let mut poly: Vec<(f64, f64)> = s.band.iter().map(|&(x, lo, _)| (x, lo)).collect();
            poly.extend(s.band.iter().rev().map(|&(x, _, hi)| (x, hi)));
            chart
                .draw_series(std::iter::once(Polygon::new(poly, color.mix(0.2).filled())))
                .map_err(perr)?;
        }
        let finite = |p: &[(f64, f64)]| -> Vec<(f64, f64)> {
            p.iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect()
        };
        for run in &s.runs {
            chart
                .draw_series(LineSeries::new(
                    finite(run),
                    color.mix(0.45).stroke_width(1),
                ))
                .map_err(perr)?;
        }
        let pts = finite(&s.points);
        let drawn = chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(perr)?;
        if labels {
            let name = s.name.clone();
            drawn.label(name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        }
    }
    if labels && fig.series.iter().any(|s| !s.name.is_empty()) {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .label_font(("sans-serif", 14))
            .position(SeriesLabelPosition::LowerRight)
            .draw()
            .map_err(perr)?;
    }
    root.present().map_err(perr)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_a_png_with_a_band_and_a_threshold() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("plot.png");
        let fig = Figure {
            title: "Hopper-v5".into(),
            x_label: "iteration".into(),
            y_label: "return".into(),
            threshold: Some(5.0),
            series: vec![Series {
                name: "mscv".into(),
                points: (0..10).map(|i| (i as f64, i as f64)).collect(),
                band: (0..10)
                    .map(|i| (i as f64, i as f64 - 1.0, i as f64 + 1.0))
                    .collect(),
                runs: vec![(0..14).map(|i| (i as f64, i as f64 + 0.5)).collect()],
            }],
        };
        draw_png(&p, &fig).unwrap();
        if let Ok(keep) = std::env::var("MSCV_KEEP_PLOT") {
            std::fs::copy(&p, keep).unwrap();
        }
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        std::fs::remove_file(&p).unwrap();
        assert!(draw_png(&p, &Figure::default()).is_err());
    }
}
