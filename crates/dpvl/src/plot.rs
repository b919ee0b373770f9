//! Training curves as PNG (the paper's Fig. 4 is the proxy-voting distance per epoch): the
//! loss components on a log scale, and the mean proxy-voting distance in pixels, each smoothed
//! over a window of steps.

use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

const FONT: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ =
            plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, FONT);
    });
}

/// One named column of a log, by step.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// Reads columns of a `log.csv` (header first).
pub fn read_columns(log: &Path, columns: &[&str]) -> Result<Vec<Series>> {
    let text =
        std::fs::read_to_string(log).with_context(|| format!("cannot read {}", log.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().context("empty log")?.split(',').collect();
    let step_col = header
        .iter()
        .position(|h| *h == "step")
        .context("log has no step column")?;
    let idx: Vec<usize> = columns
        .iter()
        .map(|c| {
            header
                .iter()
                .position(|h| h == c)
                .with_context(|| format!("log has no column {c}"))
        })
        .collect::<Result<_>>()?;
    let mut out: Vec<Series> = columns
        .iter()
        .map(|c| Series {
            name: c.to_string(),
            points: vec![],
        })
        .collect();
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        let Some(step) = f.get(step_col).and_then(|s| s.parse::<f64>().ok()) else {
            continue;
        };
        for (k, &i) in idx.iter().enumerate() {
            if let Some(v) = f
                .get(i)
                .and_then(|s| s.parse::<f64>().ok())
                .filter(|v| v.is_finite())
            {
                out[k].points.push((step, v));
            }
        }
    }
    Ok(out)
}

/// A centred moving average over `window` points.
pub fn smooth(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let h = window / 2;
    (0..points.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(h), (i + h + 1).min(points.len()));
            let mean = points[a..b].iter().map(|p| p.1).sum::<f64>() / (b - a) as f64;
            (points[i].0, mean)
        })
        .collect()
}

/// Draws line series into one panel.
fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    series: &[Series],
    log_y: bool,
    x_desc: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let all: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .collect();
    if all.is_empty() {
        bail!("nothing to plot");
    }
    let x1 = all.iter().map(|p| p.0).fold(f64::MIN, f64::max).max(1.0);
    let (lo, hi) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), p| (l.min(p.1), h.max(p.1)));
    let colors = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
    ];
    let mut b = ChartBuilder::on(area);
    b.caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(55);
    macro_rules! draw {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(x_desc)
                .light_line_style(WHITE)
                .draw()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            for (s, c) in series.iter().zip(colors.iter().cycle()) {
                chart
                    .draw_series(LineSeries::new(s.points.iter().copied(), c.stroke_width(2)))
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?
                    .label(s.name.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        }};
    }
    if log_y {
        let (lo, hi) = (lo.max(1e-6), hi.max(lo.max(1e-6) * 10.0));
        draw!(b
            .build_cartesian_2d(0.0..x1, (lo..hi).log_scale())
            .map_err(|e| anyhow::anyhow!("{e:?}"))?);
    } else {
        let pad = (hi - lo).abs().max(1e-9) * 0.05;
        draw!(b
            .build_cartesian_2d(0.0..x1, (lo - pad)..(hi + pad))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?);
    }
    Ok(())
}

/// Plots a training log: loss components (log scale), the mean proxy-voting distance, and,
/// for runs balanced by GradNorm, the task weights.
pub fn plot_training_log(log: &Path, png: &Path) -> Result<PathBuf> {
    register_font();
    let cols = read_columns(log, &["seg", "vector", "proxy_voting", "proxy_distance_px"])?;
    let window = (cols[0].points.len() / 50).clamp(1, 50);
    let smoothed: Vec<Series> = cols
        .into_iter()
        .map(|s| Series {
            points: smooth(&s.points, window),
            name: s.name,
        })
        .collect();
    let (losses, dist) = smoothed.split_at(3);
    // Logs from before the weights were logged, and fixed-weight runs, get no weight panel.
    let weights = read_columns(log, &["weight_seg", "weight_vector"])
        .ok()
        .filter(|w| w.iter().any(|s| s.points.iter().any(|p| p.1 != 1.0)));
    let width = if weights.is_some() { 1440 } else { 1000 };
    let root = BitMapBackend::new(png, (width, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let (left, right) = root.split_horizontally(560);
    panel(&left, "losses (smoothed)", losses, true, "step")?;
    match &weights {
        Some(w) => {
            let (mid, last) = right.split_horizontally(440);
            panel(&mid, "proxy-voting distance (px)", dist, false, "step")?;
            panel(&last, "GradNorm task weights", w, false, "step")?;
        }
        None => panel(&right, "proxy-voting distance (px)", dist, false, "step")?,
    }
    root.present()
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e:?}", png.display()))?;
    Ok(png.to_path_buf())
}

/// Side-by-side panels of line series against `x_desc` (linear axes), one per title: the
/// experiment's figures.
pub fn plot_panels(png: &Path, panels: &[(String, Vec<Series>)], x_desc: &str) -> Result<PathBuf> {
    register_font();
    if panels.is_empty() {
        bail!("nothing to plot");
    }
    let root = BitMapBackend::new(png, (520 * panels.len() as u32, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    for (area, (title, series)) in root.split_evenly((1, panels.len())).iter().zip(panels) {
        panel(area, title, series, false, x_desc)?;
    }
    root.present()
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e:?}", png.display()))?;
    Ok(png.to_path_buf())
}
