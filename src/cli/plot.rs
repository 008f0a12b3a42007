//! The pictures of the batch commands, as SVG (plotters): the scaling study (the paper's
//! Fig. 3, coverage and roughness against corpus size, mean ± std) and, per task, the two
//! pictures behind the verdict (the similarity distribution against ρ, the matched-g spread
//! against the uniform band). Each series is named in the legend, so a reader (or a test)
//! finds it in the file's text.

use std::path::Path;

use anyhow::{anyhow, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use urvc::correct::diagnostics::{Diagnostics, Quantiles};
use urvc::correct::scaling::ScalingRow;

const PALETTE: [RGBColor; 6] = [
    RGBColor(47, 111, 222),
    RGBColor(200, 67, 47),
    RGBColor(26, 155, 92),
    RGBColor(142, 68, 173),
    RGBColor(211, 84, 0),
    RGBColor(52, 73, 94),
];

/// Every panel here: f64 against f64, drawn as SVG.
type Chart<'a, 'b> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The legend of a panel's named series, boxed, at `position`.
fn legend<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    position: SeriesLabelPosition,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(position)
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(|e| e.to_string())
}

fn plot_error(path: &Path, e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("cannot draw {}: {e}", path.display())
}

/// One panel of the scaling study: `value(row)` ± `spread(row)` against subset size, a
/// line per task.
fn scaling_panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    rows: &[ScalingRow],
    tasks: &[&str],
    title: &str,
    id: &str,
    value: fn(&ScalingRow) -> (f64, f64),
) -> Result<(), String> {
    let max_size = rows.iter().map(|r| r.size).max().unwrap_or(1) as f64;
    let (lo, hi) = rows
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| {
            let (m, s) = value(r);
            (lo.min(m - s), hi.max(m + s))
        });
    let pad = ((hi - lo) * 0.1).max(1e-3);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..max_size * 1.05, (lo - pad)..(hi + pad))
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("episodes in the corpus")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_desc(title)
        .draw()
        .map_err(|e| e.to_string())?;
    for (i, task) in tasks.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let pts: Vec<(f64, f64, f64)> = rows
            .iter()
            .filter(|r| r.task == *task)
            .map(|r| {
                let (m, s) = value(r);
                (r.size as f64, m, s)
            })
            .collect();
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|&(x, m, _)| (x, m)),
                color.stroke_width(2),
            ))
            .map_err(|e| e.to_string())?
            .label(format!("{task} ({id}, mean ± std)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
        chart
            .draw_series(
                pts.iter().map(|&(x, m, s)| {
                    ErrorBar::new_vertical(x, m - s, m, m + s, color.filled(), 8)
                }),
            )
            .map_err(|e| e.to_string())?;
    }
    legend(&mut chart, SeriesLabelPosition::MiddleRight)
}

/// `urvc scaling --plot FILE.svg`: coverage and roughness against corpus size, per task.
pub fn scaling(path: &Path, rows: &[ScalingRow]) -> Result<()> {
    let mut tasks: Vec<&str> = Vec::new();
    for r in rows {
        if !tasks.contains(&r.task.as_str()) {
            tasks.push(&r.task);
        }
    }
    let at = rows
        .first()
        .map_or_else(String::new, |r| r.coverage_at.clone());
    let root = SVGBackend::new(path, (1100, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let panels = root.split_evenly((1, 2));
    scaling_panel(
        &panels[0],
        rows,
        &tasks,
        &format!("coverage in band @ {at}"),
        "coverage",
        |r| (r.coverage_band_mean, r.coverage_band_std),
    )
    .map_err(|e| plot_error(path, e))?;
    scaling_panel(&panels[1], rows, &tasks, "roughness", "roughness", |r| {
        (r.roughness_mean, r.roughness_std)
    })
    .map_err(|e| plot_error(path, e))?;
    root.present().map_err(|e| plot_error(path, e))?;
    Ok(())
}

/// A file name for a task: its characters outside `[A-Za-z0-9._-]` as `_`.
pub fn file_stem(task: &str) -> String {
    task.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// `urvc stats --plot DIR`: `DIR/<task>.svg`, the two pictures behind the task's verdict.
pub fn verdict(path: &Path, task: &str, d: &Diagnostics) -> Result<()> {
    let root = SVGBackend::new(path, (1100, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let panels = root.split_evenly((1, 2));
    similarity_panel(&panels[0], task, d).map_err(|e| plot_error(path, e))?;
    spread_panel(&panels[1], d).map_err(|e| plot_error(path, e))?;
    root.present().map_err(|e| plot_error(path, e))?;
    Ok(())
}

/// The per-(frame, episode) and per-frame best in-band similarities as box plots (5th, 25th,
/// 50th, 75th, 95th percentile), with ρ as a vertical line: what the threshold keeps.
fn similarity_panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    task: &str,
    d: &Diagnostics,
) -> Result<(), String> {
    let rows: Vec<(&str, &Quantiles)> = [
        (
            "best per (frame, other episode)",
            d.episode_best_similarity.as_ref(),
        ),
        ("best per frame", d.frame_best_similarity.as_ref()),
    ]
    .into_iter()
    .filter_map(|(n, q)| q.map(|q| (n, q)))
    .collect();
    let lo = rows
        .iter()
        .map(|(_, q)| q.p05)
        .fold(d.rho_effective, f64::min)
        - 0.02;
    let hi = rows
        .iter()
        .map(|(_, q)| q.p95)
        .fold(d.rho_effective, f64::max)
        + 0.02;
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!("{task}: in-band similarity against ρ"),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(12)
        .build_cartesian_2d(lo..hi, 0.0..(rows.len() as f64 + 0.5))
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("cosine similarity")
        .disable_y_mesh()
        .y_labels(0)
        .draw()
        .map_err(|e| e.to_string())?;
    for (i, (name, q)) in rows.iter().enumerate() {
        let y = i as f64 + 0.75;
        let color = PALETTE[i % PALETTE.len()];
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(q.p25, y - 0.2), (q.p75, y + 0.2)],
                color.mix(0.3).filled(),
            )))
            .map_err(|e| e.to_string())?
            .label(format!("{name} (p05 … p95, {} values)", q.count))
            .legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 16, y + 5)], color.mix(0.3).filled())
            });
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(q.p05, y), (q.p25, y)],
                color.stroke_width(2),
            )))
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(q.p75, y), (q.p95, y)],
                color.stroke_width(2),
            )))
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(q.p50, y - 0.2), (q.p50, y + 0.2)],
                BLACK.stroke_width(2),
            )))
            .map_err(|e| e.to_string())?;
    }
    let rho = d.rho_effective;
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(rho, 0.0), (rho, rows.len() as f64 + 0.5)],
            RED.stroke_width(2),
        )))
        .map_err(|e| e.to_string())?
        .label(format!(
            "ρ = {rho:.3}: {:.0}% of pairs reach it",
            100.0 * d.share_reaching_rho
        ))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], RED));
    legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

/// How far in time a frame's matches sit (mean |g_match − g|) against random in-band frames
/// (the uniform band), with the 0.6 × uniform line under which the verdict is informative.
fn spread_panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    d: &Diagnostics,
) -> Result<(), String> {
    let s = &d.specificity;
    let top = s.matched_spread.max(s.uniform_spread) * 1.25 + 1e-6;
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!(
                "matched-g spread: ratio {:.2} (informative below 0.6)",
                s.ratio
            ),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..2.0, 0.0..top)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .y_desc("mean |g_match − g|")
        .draw()
        .map_err(|e| e.to_string())?;
    let bars = [
        ("matched frames", s.matched_spread, PALETTE[0]),
        ("uniform in the band", s.uniform_spread, PALETTE[5]),
    ];
    for (i, (name, v, color)) in bars.into_iter().enumerate() {
        let x = i as f64;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x + 0.2, 0.0), (x + 0.8, v)],
                color.filled(),
            )))
            .map_err(|e| e.to_string())?
            .label(format!("{name}: {v:.4}"))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 16, y + 5)], color.filled()));
    }
    let line = 0.6 * s.uniform_spread;
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(0.0, line), (2.0, line)],
            RED.stroke_width(2),
        )))
        .map_err(|e| e.to_string())?
        .label(format!("0.6 × uniform = {line:.4}"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], RED));
    legend(&mut chart, SeriesLabelPosition::MiddleRight)
}
