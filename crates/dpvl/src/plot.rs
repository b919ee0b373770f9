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
                // Left out here rather than at drawing: smoothed first, one absurd value
                // would take its whole window's points off the curve with it.
                .filter(|&v| plotted(&(step, v)))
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

/// Beyond any step, loss or distance a run logs: a larger value is a corrupt or edited log.
/// Plotters' tick search never ends on an axis whose span overflows (a linear one from 0 to
/// 1.7e308, a log one over 300 decades), so such points are left out of the plot.
const LARGEST_PLOTTED: f64 = 1e12;

/// Whether a point is drawn: finite, and within [`LARGEST_PLOTTED`].
fn plotted(p: &(f64, f64)) -> bool {
    p.0.abs() <= LARGEST_PLOTTED && p.1.abs() <= LARGEST_PLOTTED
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
        .flat_map(|s| s.points.iter().copied().filter(plotted))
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
                    .draw_series(LineSeries::new(
                        s.points.iter().copied().filter(plotted),
                        c.stroke_width(2),
                    ))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// `f` on a thread, failing the test if it has not returned within 60 s (a hang).
    fn within_a_minute<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
        let (send, receive) = std::sync::mpsc::channel();
        std::thread::spawn(move || send.send(f()));
        receive
            .recv_timeout(std::time::Duration::from_secs(60))
            .expect("plotting hung")
    }

    /// A log holding values no run logs (an edited or corrupt file) is plotted without them,
    /// where plotters' tick search never ended on an axis from 0 to 1.7e308, or over 300
    /// decades; a panel of nothing but such values is an error, not a hang.
    #[test]
    fn a_log_with_absurd_values_is_plotted_without_them() {
        let dir = std::env::temp_dir().join(format!("dpvl-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("log.csv");
        let mut text = "step,seg,vector,proxy_voting,proxy_distance_px\n".to_string();
        for step in 1..=60 {
            let (seg, dist) = match step {
                7 => ("1e303", "1.7e308"),
                8 => ("1e-300", "-1.7e308"),
                _ => ("0.5", "12.0"),
            };
            text += &format!("{step},{seg},0.1,0.01,{dist}\n");
        }
        std::fs::write(&log, text).unwrap();
        // Dropped as the log is read, so that smoothing never averages them into their
        // neighbours (which would leave those off the curve too).
        let cols = read_columns(&log, &["seg", "proxy_distance_px"]).unwrap();
        // seg loses step 7's 1e303 (its 1e-300 is drawn, the log axis clamped at 1e-6);
        // the distance loses both of its.
        for (c, n) in cols.iter().zip([59, 58]) {
            assert_eq!(c.points.len(), n, "{}", c.name);
            assert!(smooth(&c.points, 5).iter().all(plotted), "{}", c.name);
        }
        let png = dir.join("curves.png");
        let (l, p) = (log.clone(), png.clone());
        within_a_minute(move || plot_training_log(&l, &p)).unwrap();
        assert!(image::open(&png).unwrap().width() == 1000);
        let only_absurd = vec![(
            "absurd".to_string(),
            vec![Series {
                name: "d".into(),
                points: vec![(0.0, 1.7e308), (1.0, 0.0), (f64::INFINITY, 2.0)],
            }],
        )];
        let p = png.clone();
        // One point is left: a flat line, drawn.
        within_a_minute(move || plot_panels(&p, &only_absurd, "epoch")).unwrap();
        let nothing = vec![(
            "nothing".to_string(),
            vec![Series {
                name: "d".into(),
                points: vec![(0.0, f64::NAN), (1.0, 1e300)],
            }],
        )];
        let p = png.clone();
        let e = within_a_minute(move || plot_panels(&p, &nothing, "epoch")).unwrap_err();
        assert!(e.to_string().contains("nothing to plot"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
