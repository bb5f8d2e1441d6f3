//! PNG charts for training curves and evaluation figures (plotters, bitmap backend).
//!
//! Text needs a font; plotters' ab_glyph backend takes it from the system (DejaVu Sans, as
//! Debian ships it). Without one the charts are still drawn, only without labels.

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use std::path::Path;

const FONTS: [&str; 2] = ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/dejavu/DejaVuSans.ttf"];

/// Registers a system font once; false when none is installed.
fn font() -> bool {
    static FONT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FONT.get_or_init(|| {
        FONTS.iter().filter_map(|f| std::fs::read(f).ok()).any(|bytes| {
            let leaked: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, leaked).is_ok()
        })
    })
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("drawing a chart: {e}")
}

/// A line chart of (step, value).
pub fn loss_curve(points: &[(usize, f32)], label: &str, out: &Path) -> Result<()> {
    if points.is_empty() {
        return Ok(());
    }
    let labels = font();
    let root = BitMapBackend::new(out, (720, 400)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let x_max = points.iter().map(|p| p.0).max().unwrap_or(1) as f64;
    let y_max = points.iter().map(|p| p.1).fold(0f32, f32::max) as f64 * 1.05;
    let mut b = ChartBuilder::on(&root);
    b.margin(12).x_label_area_size(if labels { 36 } else { 4 }).y_label_area_size(if labels { 56 } else { 4 });
    if labels {
        b.caption(format!("{label} during training"), ("sans-serif", 20));
    }
    let mut chart = b.build_cartesian_2d(0f64..x_max, 0f64..y_max.max(1e-6)).map_err(err)?;
    let mut mesh = chart.configure_mesh();
    if labels {
        mesh.x_desc("step").y_desc(label);
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(err)?;
    chart
        .draw_series(LineSeries::new(points.iter().map(|&(s, v)| (s as f64, v as f64)), BLUE.stroke_width(2)))
        .map_err(err)?;
    root.present().map_err(err)
}

/// Grouped bars: for each group (x label), one bar per series, values in 0..=1.
pub fn grouped_bars(title: &str, groups: &[String], series: &[(String, Vec<f64>)], out: &Path) -> Result<()> {
    let labels = font();
    let root = BitMapBackend::new(out, (800, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let n = groups.len().max(1);
    let mut b = ChartBuilder::on(&root);
    b.margin(12).x_label_area_size(if labels { 36 } else { 4 }).y_label_area_size(if labels { 48 } else { 4 });
    if labels {
        b.caption(title, ("sans-serif", 20));
    }
    let mut chart = b.build_cartesian_2d(0f64..n as f64, 0f64..1.0).map_err(err)?;
    let mut mesh = chart.configure_mesh();
    let names = groups.to_vec();
    let fmt = move |x: &f64| {
        let i = x.floor() as usize;
        if (x - i as f64 - 0.5).abs() < 0.26 { names.get(i).cloned().unwrap_or_default() } else { String::new() }
    };
    if labels {
        mesh.x_labels(4 * n).x_label_formatter(&fmt).y_desc("rate").disable_x_mesh();
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(err)?;
    let width = 0.8 / series.len().max(1) as f64;
    for (si, (name, values)) in series.iter().enumerate() {
        let color = Palette99::pick(si).to_rgba();
        let bars = values.iter().enumerate().map(|(g, &v)| {
            let x0 = g as f64 + 0.1 + si as f64 * width;
            Rectangle::new([(x0, 0.0), (x0 + width * 0.9, v.clamp(0.0, 1.0))], color.filled())
        });
        let drawn = chart.draw_series(bars).map_err(err)?;
        if labels {
            drawn
                .label(name.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled()));
        }
    }
    if labels {
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(err)?;
    }
    root.present().map_err(err)
}
