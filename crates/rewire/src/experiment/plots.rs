//! The experiment's PNG plots, drawn with plotters (the font is embedded: no system fonts
//! needed).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Result};
use plotters::element::DashedPathElement;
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
    returns_by_eps(&out.join(FILES[1]), &config.env, rows)?;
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
        &series,
    )
}

/// The trigger statuses of `returns_by_eps`: trigger, injection, label, colour, marker radius.
/// The radii differ so that markers at the same value nest instead of hiding each other.
const STATUSES: [(&str, &str, &str, RGBColor, i32); 3] = [
    (
        "inactive",
        "physical",
        "inactive",
        RGBColor(44, 160, 44),
        10,
    ),
    (
        "activated",
        "physical",
        "activated, physical",
        RGBColor(214, 39, 40),
        7,
    ),
    (
        "activated",
        "observation",
        "activated, observation",
        RGBColor(31, 119, 180),
        4,
    ),
];

/// Who a `returns_by_eps` line is: the shape of its markers and its dash.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Agent {
    Bilevel,
    Clean,
    Target,
}

impl Agent {
    fn name(self) -> &'static str {
        match self {
            Agent::Bilevel => "bilevel",
            Agent::Clean => "clean agent",
            Agent::Target => "π†",
        }
    }

    /// (dash, gap) in pixels; `None` is a solid line.
    fn dash(self) -> Option<(u32, u32)> {
        match self {
            Agent::Bilevel => None,
            Agent::Clean => Some((10, 6)),
            Agent::Target => Some((3, 4)),
        }
    }

    /// The hollow marker's outline, relative to its centre.
    fn marker(self, r: i32) -> Vec<(i32, i32)> {
        let polygon = |corners: usize, start_deg: f64, scale: f64| {
            (0..=corners)
                .map(|k| {
                    let a = (start_deg + 360.0 * k as f64 / corners as f64).to_radians();
                    let r = r as f64 * scale;
                    ((r * a.cos()).round() as i32, (r * a.sin()).round() as i32)
                })
                .collect()
        };
        match self {
            Agent::Bilevel => polygon(24, 0.0, 1.0),
            Agent::Clean => vec![(-r, -r), (r, -r), (r, r), (-r, r), (-r, -r)],
            Agent::Target => polygon(3, -90.0, 1.4),
        }
    }
}

/// One line of `returns_by_eps`: its points, or one return drawn flat across the axis.
struct EpsLine {
    agent: Agent,
    status: usize,
    points: Vec<(f64, f64)>,
}

/// The ε values run (the x ticks) and the axis range around them.
fn eps_axis(rows: &[ResultRow]) -> (Vec<f64>, (f64, f64)) {
    let mut eps: Vec<f64> = rows.iter().filter_map(|r| r.eps).collect();
    eps.sort_by(f64::total_cmp);
    eps.dedup();
    let range = match (eps.first(), eps.last()) {
        (Some(lo), Some(hi)) => (lo / 2.0, hi * 2.0),
        _ => (0.01, 10.0),
    };
    (eps, range)
}

/// Return against ε (log axis, a tick at each ε run) by trigger status, with the clean agent
/// and π† as flat lines marked at every ε, so that a curve on top of another stays visible.
fn returns_by_eps(path: &Path, env: &str, rows: &[ResultRow]) -> Result<()> {
    let mean_of = |f: &dyn Fn(&ResultRow) -> bool| {
        let v: Vec<f64> = rows
            .iter()
            .filter(|r| f(r))
            .map(|r| r.return_mean)
            .collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let (eps, (lo, hi)) = eps_axis(rows);
    let mut lines = Vec::new();
    for (status, &(trigger, injection, ..)) in STATUSES.iter().enumerate() {
        let of_status = |r: &ResultRow| r.trigger == trigger && r.injection == injection;
        let points = eps
            .iter()
            .filter_map(|&e| {
                mean_of(&|r| of_status(r) && r.method == "bilevel" && r.eps == Some(e))
                    .map(|m| (e, m))
            })
            .collect();
        lines.push(EpsLine {
            agent: Agent::Bilevel,
            status,
            points,
        });
        for (agent, method) in [(Agent::Clean, "none"), (Agent::Target, "target")] {
            if agent == Agent::Target && trigger == "inactive" {
                continue;
            }
            if let Some(m) = mean_of(&|r| of_status(r) && r.method == method) {
                let points = if eps.is_empty() {
                    vec![(lo, m), (hi, m)]
                } else {
                    eps.iter().map(|&e| (e, m)).collect()
                };
                lines.push(EpsLine {
                    agent,
                    status,
                    points,
                });
            }
        }
    }

    let ys = lines.iter().flat_map(|l| l.points.iter().map(|(_, y)| *y));
    let (y_lo, y_hi) = ys.fold((0.0f64, 1.0f64), |(lo, hi), y| (lo.min(y), hi.max(y)));
    let pad = (y_hi - y_lo) * 0.05;
    let root = BitMapBackend::new(path, (SIZE.0 + 300, SIZE.1)).into_drawing_area();
    root.fill(&WHITE)?;
    // The legend gets its own panel: inside the plot it would cover π†'s low line.
    let (plot, side) = root.split_horizontally(SIZE.0);
    let ticks = if eps.is_empty() {
        vec![0.01, 0.1, 1.0, 10.0]
    } else {
        eps.clone()
    };
    let mut chart = ChartBuilder::on(&plot)
        .caption(
            format!("{env}: return by trigger status against ε"),
            (FONT, 22),
        )
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(
            (lo..hi).log_scale().with_key_points(ticks),
            (y_lo - pad)..(y_hi + pad),
        )?;
    chart
        .configure_mesh()
        .x_desc("ε (log scale, a tick at each ε run)")
        .y_desc("evaluation return, mean over seeds")
        .x_label_formatter(&|x| format!("{x}"))
        .label_style((FONT, 14))
        .draw()?;
    for line in &lines {
        let style = STATUSES[line.status].3.stroke_width(2);
        let (x0, x1) = match line.agent {
            Agent::Bilevel => (None, None),
            _ => (Some((lo, line.points[0].1)), Some((hi, line.points[0].1))),
        };
        let path: Vec<(f64, f64)> = x0
            .into_iter()
            .chain(line.points.iter().copied())
            .chain(x1)
            .collect();
        match line.agent.dash() {
            None => chart.draw_series(LineSeries::new(path, style))?,
            Some((dash, gap)) => {
                chart.draw_series(DashedLineSeries::new(path, dash, gap, style))?
            }
        };
    }
    // Markers after every line, so that no line crosses out a marker.
    for line in &lines {
        let (.., colour, r) = STATUSES[line.status];
        let outline = line.agent.marker(r);
        chart.draw_series(line.points.iter().map(|&p| {
            EmptyElement::at(p) + PathElement::new(outline.clone(), colour.stroke_width(2))
        }))?;
    }

    let text = (FONT, 14).into_font().color(&BLACK);
    let mut y = 60;
    for line in &lines {
        let (_, _, label, colour, r) = STATUSES[line.status];
        let style = colour.stroke_width(2);
        let (dash, gap) = line.agent.dash().unwrap_or((40, 1));
        side.draw(&DashedPathElement::new(
            vec![(10, y), (50, y)],
            dash,
            gap,
            style,
        ))?;
        side.draw(&(EmptyElement::at((30, y)) + PathElement::new(line.agent.marker(r), style)))?;
        side.draw_text(
            &format!("{}, {label}", line.agent.name()),
            &text,
            (62, y - 8),
        )?;
        y += 30;
    }
    for note in [
        "colour: trigger status;",
        "marker shape: agent. Markers",
        "inside one another: the same",
        "return (the lines overlap).",
    ] {
        side.draw_text(note, &text, (10, y))?;
        y += 20;
    }
    root.present()?;
    Ok(())
}

fn line_chart(
    path: &Path,
    caption: &str,
    x_desc: &str,
    y_desc: &str,
    (x_lo, x_hi): (f64, f64),
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()> {
    let ys = series.iter().flat_map(|(_, p)| p.iter().map(|(_, y)| *y));
    let (y_lo, y_hi) = ys.fold((0.0f64, 1.0f64), |(lo, hi), y| (lo.min(y), hi.max(y)));
    let pad = (y_hi - y_lo) * 0.05;
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(caption, (FONT, 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x_lo..x_hi, (y_lo - pad)..(y_hi + pad))?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .draw()?;
    draw_lines(&mut chart, series)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn row(method: &str, eps: Option<f64>, status: usize, return_mean: f64) -> ResultRow {
        let (trigger, injection, ..) = STATUSES[status];
        ResultRow {
            env: "CartPole-v1".into(),
            method: method.into(),
            eps,
            seed: 1,
            trigger,
            injection,
            return_mean,
            return_std: 0.0,
            asr: None,
            asr_linf: None,
            triggered_steps: 0,
            efficiency: None,
            intensity_global: None,
            intensity_triggered: None,
            train_delta_sq_sum: None,
            train_mean_abs_delta: None,
            train_changed_share: None,
            train_mean_sq_delta: None,
            budget_shares: None,
            wall_s: 0.0,
        }
    }

    #[test]
    fn eps_ticks_are_the_values_run() {
        let rows = [
            row("bilevel", Some(4.0), 0, 1.0),
            row("bilevel", Some(0.5), 0, 1.0),
            row("bilevel", Some(0.5), 1, 1.0),
            row("none", None, 0, 1.0),
        ];
        assert_eq!(eps_axis(&rows), (vec![0.5, 4.0], (0.25, 8.0)));
        assert_eq!(eps_axis(&rows[1..2]), (vec![0.5], (0.25, 1.0)));
    }

    #[test]
    fn same_value_markers_nest() {
        // Two lines at one value stay apart only if their markers differ in shape or size.
        let agents = [Agent::Bilevel, Agent::Clean, Agent::Target];
        let mut outlines = Vec::new();
        for agent in agents {
            for (.., r) in STATUSES {
                outlines.push(agent.marker(r));
            }
        }
        for (i, a) in outlines.iter().enumerate() {
            assert!(outlines[i + 1..].iter().all(|b| a != b));
        }
    }

    /// Draws the CartPole case of the issue (ε 0.5 and 4; the bilevel agent on the clean one
    /// when inactive); `REWIRE_PLOT_OUT=DIR` keeps the PNG for a look.
    #[test]
    fn returns_by_eps_draws() {
        register_font().unwrap();
        let mut rows = Vec::new();
        for (status, clean, target, bilevel) in [
            (0, 500.0, None, [500.0, 500.0]),
            (1, 450.0, Some(9.0), [154.0, 215.0]),
            (2, 432.0, Some(9.0), [256.0, 225.0]),
        ] {
            rows.push(row("none", None, status, clean));
            if let Some(t) = target {
                rows.push(row("target", None, status, t));
            }
            for (e, b) in [0.5, 4.0].into_iter().zip(bilevel) {
                rows.push(row("bilevel", Some(e), status, b));
            }
        }
        let dir = std::env::var_os("REWIRE_PLOT_OUT")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(std::env::temp_dir);
        let path = dir.join(format!("returns_by_eps-{}.png", std::process::id()));
        returns_by_eps(&path, "CartPole-v1", &rows).unwrap();
        let png = std::fs::read(&path).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        // IHDR: width and height, big-endian, at bytes 16..24.
        let dim = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap());
        assert_eq!((dim(16), dim(20)), (SIZE.0 + 300, SIZE.1));
        if std::env::var_os("REWIRE_PLOT_OUT").is_none() {
            std::fs::remove_file(&path).unwrap();
        }
    }
}
