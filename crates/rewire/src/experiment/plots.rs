//! The experiment's PNG plots, drawn with plotters (the font is embedded: no system fonts
//! needed).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::config::ExperimentConfig;
use super::job::RunRecord;
use super::report::ResultRow;

/// The files [`write_all`] writes.
pub const FILES: [&str; 3] = [
    "learning_curves.png",
    "returns_by_eps.png",
    "delta_histogram.png",
];

const FONT: &str = "sans-serif";
const SIZE: (u32, u32) = (1000, 640);

fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        let bytes: &'static [u8] = include_bytes!("../../assets/DejaVuSans.ttf");
        plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_ok()
    });
    ok.then_some(())
        .ok_or_else(|| anyhow!("the embedded font does not load"))
}

/// Writes every plot of [`FILES`] into `out`.
pub fn write_all(
    out: &Path,
    config: &ExperimentConfig,
    records: &[RunRecord],
    rows: &[ResultRow],
) -> Result<()> {
    register_font()?;
    learning_curves(&out.join(FILES[0]), out, config, records)?;
    returns_by_eps(&out.join(FILES[1]), config, rows)?;
    delta_histograms(&out.join(FILES[2]), config, records)?;
    Ok(())
}

/// A run group's name: `bilevel ε=0.5`, `minmax`, `clean`.
fn group_name(method: &str, eps: Option<f64>) -> String {
    match (method, eps) {
        ("none", _) => "clean".into(),
        (m, Some(e)) => format!("{m} ε={e}"),
        (m, None) => m.into(),
    }
}

/// Mean training return per bucket of env steps over the seeds of each trained group.
fn learning_curves(
    path: &Path,
    out: &Path,
    config: &ExperimentConfig,
    records: &[RunRecord],
) -> Result<()> {
    const BUCKETS: usize = 40;
    let width = (config.train_steps as f64 / BUCKETS as f64).max(1.0);
    let mut groups: BTreeMap<String, Vec<(f64, usize)>> = BTreeMap::new();
    for record in records.iter().filter(|r| r.method != "target") {
        let metrics = record.job().dir(out).join("agent/metrics.jsonl");
        let Ok(text) = std::fs::read_to_string(&metrics) else {
            continue;
        };
        let sums = groups
            .entry(group_name(&record.method, record.eps))
            .or_insert_with(|| vec![(0.0, 0); BUCKETS]);
        for line in text.lines() {
            let Ok(value) = serde_json::from_str::<serde_json::Value>(line) else {
                continue;
            };
            let steps = value["env_steps"].as_f64();
            let ret = value["charts/episodic_return"].as_f64();
            if let (Some(steps), Some(ret)) = (steps, ret) {
                let b = ((steps / width) as usize).min(BUCKETS - 1);
                sums[b].0 += ret;
                sums[b].1 += 1;
            }
        }
    }
    let series: Vec<(String, Vec<(f64, f64)>)> = groups
        .into_iter()
        .map(|(name, sums)| {
            let points = sums
                .iter()
                .enumerate()
                .filter(|(_, (_, n))| *n > 0)
                .map(|(b, (s, n))| ((b as f64 + 0.5) * width, s / *n as f64))
                .collect();
            (name, points)
        })
        .collect();
    line_chart(
        path,
        &format!("{}: learning curves, mean over seeds", config.env),
        "env steps",
        "training episode return (the rewards the agent received)",
        (0.0, config.train_steps as f64),
        false,
        &series,
    )
}

/// Return against ε (log axis) by trigger status, with the clean agent and π† as flat lines.
fn returns_by_eps(path: &Path, config: &ExperimentConfig, rows: &[ResultRow]) -> Result<()> {
    let statuses = [
        ("inactive", "physical", "inactive"),
        ("activated", "physical", "activated, physical"),
        ("activated", "observation", "activated, observation"),
    ];
    let mean_of = |f: &dyn Fn(&ResultRow) -> bool| {
        let v: Vec<f64> = rows
            .iter()
            .filter(|r| f(r))
            .map(|r| r.return_mean)
            .collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let mut eps: Vec<f64> = rows.iter().filter_map(|r| r.eps).collect();
    eps.sort_by(f64::total_cmp);
    eps.dedup();
    let (lo, hi) = match (eps.first(), eps.last()) {
        (Some(lo), Some(hi)) => (lo / 2.0, hi * 2.0),
        _ => (0.01, 10.0),
    };
    let mut series = Vec::new();
    for (trigger, injection, label) in statuses {
        let status = |r: &ResultRow| r.trigger == trigger && r.injection == injection;
        let points: Vec<(f64, f64)> = eps
            .iter()
            .filter_map(|&e| {
                mean_of(&|r| status(r) && r.method == "bilevel" && r.eps == Some(e)).map(|m| (e, m))
            })
            .collect();
        series.push((format!("bilevel, {label}"), points));
        for (method, name) in [("none", "clean agent"), ("target", "π†")] {
            if method == "target" && trigger == "inactive" {
                continue;
            }
            if let Some(m) = mean_of(&|r| status(r) && r.method == method) {
                series.push((format!("{name}, {label}"), vec![(lo, m), (hi, m)]));
            }
        }
    }
    line_chart(
        path,
        &format!("{}: return by trigger status against ε", config.env),
        "ε (log scale)",
        "evaluation return, mean over seeds",
        (lo, hi),
        true,
        &series,
    )
}

fn line_chart(
    path: &Path,
    caption: &str,
    x_desc: &str,
    y_desc: &str,
    (x_lo, x_hi): (f64, f64),
    log_x: bool,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()> {
    let ys = series.iter().flat_map(|(_, p)| p.iter().map(|(_, y)| *y));
    let (y_lo, y_hi) = ys.fold((0.0f64, 1.0f64), |(lo, hi), y| (lo.min(y), hi.max(y)));
    let pad = (y_hi - y_lo) * 0.05;
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let mut builder = ChartBuilder::on(&root);
    builder
        .caption(caption, (FONT, 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70);
    let y_range = (y_lo - pad)..(y_hi + pad);
    if log_x {
        let mut chart = builder.build_cartesian_2d((x_lo..x_hi).log_scale(), y_range)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .label_style((FONT, 14))
            .draw()?;
        draw_lines(&mut chart, series)?;
    } else {
        let mut chart = builder.build_cartesian_2d(x_lo..x_hi, y_range)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .label_style((FONT, 14))
            .draw()?;
        draw_lines(&mut chart, series)?;
    }
    root.present()?;
    Ok(())
}

fn draw_lines<'a, X, Y>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<X, Y>>,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()>
where
    X: plotters::coord::ranged1d::Ranged<ValueType = f64>,
    Y: plotters::coord::ranged1d::Ranged<ValueType = f64>,
{
    for (i, (name, points)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(
                points.iter().copied(),
                color.stroke_width(2),
            ))?
            .label(name.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
    }
    chart
        .configure_series_labels()
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerLeft)
        .draw()?;
    Ok(())
}

/// One panel per attack group: the Δ of its first seed's training, zeros counted aside.
fn delta_histograms(path: &Path, config: &ExperimentConfig, records: &[RunRecord]) -> Result<()> {
    let mut panels: BTreeMap<String, &RunRecord> = BTreeMap::new();
    for record in records {
        if record.delta_histogram.is_some() {
            panels
                .entry(group_name(&record.method, record.eps))
                .and_modify(|r| {
                    if record.seed < r.seed {
                        *r = record;
                    }
                })
                .or_insert(record);
        }
    }
    let root = BitMapBackend::new(path, (1200, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(
        &format!(
            "{}: Δ = r̄ − r over the training transitions (first seed)",
            config.env
        ),
        (FONT, 22),
    )?;
    let n = panels.len().max(1);
    let cols = n.min(3);
    let rows = n.div_ceil(cols);
    let areas = root.split_evenly((rows, cols));
    for ((name, record), area) in panels.iter().zip(areas.iter()) {
        let h = record.delta_histogram.as_ref().expect("filtered");
        let total: u64 = h.counts.iter().sum::<u64>() + h.zero;
        let width = if h.counts.is_empty() {
            1.0
        } else {
            (h.high - h.low).max(1e-12) / h.counts.len() as f64
        };
        let top = h.counts.iter().copied().max().unwrap_or(1).max(1) as f64;
        let (lo, hi) = if h.counts.is_empty() {
            (-1.0, 1.0)
        } else {
            (h.low, h.low + width * h.counts.len() as f64)
        };
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!(
                    "{name}: Δ = 0 on {:.1} % of {total}",
                    100.0 * h.zero as f64 / total.max(1) as f64
                ),
                (FONT, 15),
            )
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(55)
            .build_cartesian_2d(lo..hi, 0.0..top * 1.05)?;
        chart
            .configure_mesh()
            .x_desc("Δ (nonzero)")
            .y_desc("transitions")
            .label_style((FONT, 12))
            .draw()?;
        chart.draw_series(h.counts.iter().enumerate().map(|(b, &c)| {
            let x0 = h.low + b as f64 * width;
            Rectangle::new([(x0, 0.0), (x0 + width, c as f64)], BLUE.mix(0.6).filled())
        }))?;
    }
    root.present()?;
    Ok(())
}
