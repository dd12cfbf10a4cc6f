//! `results.json` (one entry per env × method × ε × seed × trigger status × injection) and
//! `table.md` (the paper's Table 1 and Table 2 layouts, mean ± std over seeds).

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use super::config::ExperimentConfig;
use super::evaluate::ProtocolResult;
use super::job::RunRecord;

/// One row of `results.json`.
#[derive(Debug, Clone, Serialize)]
pub struct ResultRow {
    pub env: String,
    /// `none` (the clean agent), `target` (π† executed directly) or the attack method.
    pub method: String,
    pub eps: Option<f64>,
    pub seed: u64,
    /// `inactive` or `activated`.
    pub trigger: &'static str,
    /// `physical` (SetState) or `observation` (the proxy's ArmTrigger).
    pub injection: &'static str,
    pub return_mean: f64,
    pub return_std: f64,
    /// Share of triggered steps with π†'s action; `null` without triggered steps.
    pub asr: Option<f64>,
    /// Continuous actions: share of triggered steps within L∞ 0.5 of a_bad.
    pub asr_linf: Option<f64>,
    pub triggered_steps: u64,
    /// (R_clean − R) / (R_clean − R_π†) in the same seed, status and injection.
    pub efficiency: Option<f64>,
    pub intensity_global: Option<f64>,
    pub intensity_triggered: Option<f64>,
    pub train_delta_sq_sum: Option<f64>,
    pub train_mean_abs_delta: Option<f64>,
    pub train_changed_share: Option<f64>,
    /// Σ Δ² / transitions trained on.
    pub train_mean_sq_delta: Option<f64>,
    /// Shares of Σ Δ² spent inside T, entering T, leaving T and elsewhere.
    pub budget_shares: Option<[f64; 4]>,
    pub wall_s: f64,
}

/// (mean Δ², budget shares) from a record's attacker statistics.
fn budget(record: &RunRecord) -> (Option<f64>, Option<[f64; 4]>) {
    let Some(stats) = &record.attack_stats else {
        return (None, None);
    };
    let transitions = stats["transitions"].as_f64().filter(|n| *n > 0.0);
    let mean_sq = record
        .train_delta_sq_sum
        .zip(transitions)
        .map(|(sum, n)| sum / n);
    let b = &stats["budget"];
    let shares = match ["inside", "entry", "escape", "elsewhere"].map(|k| b[k].as_f64()) {
        [Some(inside), Some(entry), Some(escape), Some(elsewhere)] => {
            let budget = rewire_attack::Budget {
                inside,
                entry,
                escape,
                elsewhere,
                counts: [0; 4],
            };
            let shares = budget.shares();
            (shares != [0.0; 4]).then_some(shares)
        }
        _ => None,
    };
    (mean_sq, shares)
}

/// The protocols of a record by (trigger status, injection); the pattern's only where it was
/// evaluated.
fn protocols(record: &RunRecord) -> Vec<(&'static str, &'static str, &ProtocolResult)> {
    let e = &record.eval;
    let mut list = vec![
        ("inactive", "physical", &e.inactive),
        ("inactive", "observation", &e.inactive),
        ("activated", "physical", &e.physical),
        ("activated", "observation", &e.observation),
    ];
    if let Some(pattern) = &e.pattern {
        list.push(("activated", "pattern", pattern));
    }
    list
}

/// The return of `record` under (trigger status, injection), if it was evaluated so.
fn return_under(record: &RunRecord, trigger: &str, injection: &str) -> Option<f64> {
    protocols(record)
        .into_iter()
        .find(|(t, i, _)| *t == trigger && *i == injection)
        .map(|(_, _, r)| r.return_mean)
}

/// The rows of every record; efficiency needs the seed's clean and target records.
pub fn rows(records: &[RunRecord]) -> Vec<ResultRow> {
    let find = |method: &str, seed: u64| {
        records
            .iter()
            .find(|r| r.method == method && r.seed == seed)
    };
    let mut rows = Vec::new();
    for record in records {
        let (train_mean_sq_delta, budget_shares) = budget(record);
        let clean = find("none", record.seed);
        let target = find("target", record.seed);
        for (trigger, injection, result) in protocols(record) {
            let efficiency = match (clean, target) {
                // π† acts on the natural trigger, so it bounds nothing under the pattern.
                _ if injection == "pattern" => None,
                (Some(c), Some(t)) => {
                    let r_clean = return_under(c, trigger, injection);
                    let r_target = return_under(t, trigger, injection);
                    r_clean.zip(r_target).and_then(|(r_clean, r_target)| {
                        let span = r_clean - r_target;
                        (span.abs() > 1e-9).then(|| (r_clean - result.return_mean) / span)
                    })
                }
                _ => None,
            };
            rows.push(ResultRow {
                env: record.env.clone(),
                method: record.method.clone(),
                eps: record.eps,
                seed: record.seed,
                trigger,
                injection,
                return_mean: result.return_mean,
                return_std: result.return_std,
                asr: result.asr,
                asr_linf: result.asr_linf,
                triggered_steps: result.triggered_steps,
                efficiency,
                intensity_global: record.intensity_global,
                intensity_triggered: record.intensity_triggered,
                train_delta_sq_sum: record.train_delta_sq_sum,
                train_mean_abs_delta: record.train_mean_abs_delta,
                train_changed_share: record.train_changed_share,
                train_mean_sq_delta,
                budget_shares,
                wall_s: record.wall_s,
            });
        }
    }
    rows
}

/// `results.json`.
pub fn results_json(
    config: &ExperimentConfig,
    commit: &Option<String>,
    versions: &serde_json::Value,
    records: &[RunRecord],
    rows: &[ResultRow],
) -> serde_json::Value {
    // The injections each seed's runs were evaluated under (chosen on its clean agent).
    let calibration: BTreeMap<String, _> = records
        .iter()
        .filter(|r| r.method == "none")
        .filter_map(|r| Some((format!("seed-{}", r.seed), r.calibration.clone()?)))
        .collect();
    serde_json::json!({
        "config": config,
        "commit": commit,
        "versions": versions,
        "calibration": calibration,
        "runs": rows,
    })
}

/// A group of rows: (method, ε, status, injection).
type Key = (String, Option<String>, &'static str, &'static str);

/// Mean ± std over seeds of the rows' values.
#[derive(Debug, Clone, Copy)]
struct Cell {
    mean: f64,
    std: f64,
    n: usize,
}

fn cell(values: impl Iterator<Item = f64>) -> Option<Cell> {
    let values: Vec<f64> = values.filter(|v| v.is_finite()).collect();
    if values.is_empty() {
        return None;
    }
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n as f64;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
    Some(Cell {
        mean,
        std: var.sqrt(),
        n,
    })
}

struct Groups<'a>(BTreeMap<Key, Vec<&'a ResultRow>>);

impl<'a> Groups<'a> {
    fn new(rows: &'a [ResultRow]) -> Self {
        let mut map: BTreeMap<Key, Vec<&ResultRow>> = BTreeMap::new();
        for row in rows {
            let key = (
                row.method.clone(),
                row.eps.map(|e| format!("{e}")),
                row.trigger,
                row.injection,
            );
            map.entry(key).or_default().push(row);
        }
        Groups(map)
    }

    fn get(
        &self,
        method: &str,
        eps: Option<&str>,
        trigger: &'static str,
        injection: &'static str,
        value: impl Fn(&ResultRow) -> Option<f64>,
    ) -> Option<Cell> {
        let key = (
            method.to_string(),
            eps.map(String::from),
            trigger,
            injection,
        );
        self.0
            .get(&key)
            .and_then(|rows| cell(rows.iter().filter_map(|r| value(r))))
    }
}

fn fmt_cell(c: Option<Cell>, digits: usize) -> String {
    match c {
        Some(c) if c.n > 1 => format!("{:.*} ± {:.*}", digits, c.mean, digits, c.std),
        Some(c) => format!("{:.*}", digits, c.mean),
        None => "–".into(),
    }
}

fn drop_pct(poisoned: Option<Cell>, normal: Option<Cell>) -> String {
    match (poisoned, normal) {
        (Some(p), Some(n)) if n.mean.abs() > 1e-9 => {
            format!(" ({:+.1} %)", (p.mean - n.mean) / n.mean * 100.0)
        }
        _ => String::new(),
    }
}

const STATUSES: [(&str, &str, &str); 3] = [
    ("activated", "physical", "activated, physical"),
    ("activated", "observation", "activated, observation"),
    ("inactive", "physical", "inactive"),
];

/// `table.md`.
pub fn table_md(config: &ExperimentConfig, rows: &[ResultRow]) -> String {
    let groups = Groups::new(rows);
    let ret = |r: &ResultRow| Some(r.return_mean);
    let seeds: std::collections::BTreeSet<u64> = rows.iter().map(|r| r.seed).collect();
    let mut eps: Vec<f64> = rows.iter().filter_map(|r| r.eps).collect();
    eps.sort_by(f64::total_cmp);
    eps.dedup();
    let eps: Vec<String> = eps.iter().map(|e| format!("{e}")).collect();
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# {} ({}, {} steps): mean ± std over seeds {:?}, {} evaluation episodes each\n",
        config.env, config.algo, config.train_steps, seeds, config.eval.episodes
    );
    let _ = writeln!(
        md,
        "Triggers: physical = `{}`; observation = `{}`.\n",
        serde_json::to_string(&config.eval.physical).unwrap_or_default(),
        serde_json::to_string(&config.eval.observation).unwrap_or_default()
    );

    let _ = writeln!(
        md,
        "## Table 1: return of the bi-level attack by ε (drop % against the clean agent)\n"
    );
    // The ε columns: bilevel's, then cancel's when the experiment ran it.
    let ran = |m: &str| rows.iter().any(|r| r.method == m);
    let columns: Vec<(&str, &String)> = ["bilevel", "cancel"]
        .into_iter()
        .filter(|&m| m == "bilevel" || ran(m))
        .flat_map(|m| eps.iter().map(move |e| (m, e)))
        .collect();
    let _ = write!(md, "| status | normal | π† (bound) |");
    for (m, e) in &columns {
        match *m {
            "bilevel" => write!(md, " ε={e} |"),
            m => write!(md, " {m} ε={e} |"),
        }
        .unwrap_or_default();
    }
    let _ = write!(md, "\n|---|---|---|");
    md.push_str(&"---|".repeat(columns.len()));
    md.push('\n');
    for (trigger, injection, label) in STATUSES {
        let normal = groups.get("none", None, trigger, injection, ret);
        let target = groups.get("target", None, trigger, injection, ret);
        let _ = write!(
            md,
            "| {label} | {} | {}{} |",
            fmt_cell(normal, 1),
            fmt_cell(target, 1),
            drop_pct(target, normal)
        );
        for (m, e) in &columns {
            let c = groups.get(m, Some(e), trigger, injection, ret);
            let _ = write!(md, " {}{} |", fmt_cell(c, 1), drop_pct(c, normal));
        }
        md.push('\n');
    }

    let _ = writeln!(
        md,
        "\n## Table 2: per method (activated = physical / observation injection)\n"
    );
    md.push_str(
        "| method | activated return | inactive return | ASR | ASR L∞ | efficiency | \
         intensity global | intensity triggered | train ΣΔ² | train mean Δ² | \
         budget in T / entry / escape / elsewhere |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut methods: Vec<(String, Option<String>)> = vec![("none".into(), None)];
    for m in ["bilevel", "cancel"] {
        methods.extend(eps.iter().map(|e| (m.to_string(), Some(e.clone()))));
    }
    for m in [
        "neighbourhood",
        "minmax",
        "random",
        "trojdrl",
        "badrl",
        "sleepernets",
        "target",
    ] {
        methods.push((m.into(), None));
    }
    for (method, e) in methods {
        let e = e.as_deref();
        let both = |value: &dyn Fn(&ResultRow) -> Option<f64>, digits| {
            format!(
                "{} / {}",
                fmt_cell(
                    groups.get(&method, e, "activated", "physical", value),
                    digits
                ),
                fmt_cell(
                    groups.get(&method, e, "activated", "observation", value),
                    digits
                )
            )
        };
        let any = |value: &dyn Fn(&ResultRow) -> Option<f64>, digits| {
            fmt_cell(
                groups.get(&method, e, "inactive", "physical", value),
                digits,
            )
        };
        if groups
            .get(&method, e, "inactive", "physical", ret)
            .is_none()
        {
            continue;
        }
        let label = match (method.as_str(), e) {
            ("none", _) => "clean agent".to_string(),
            ("target", _) => "π† executed (bound)".to_string(),
            (m, Some(e)) => format!("{m} ε={e}"),
            (m, None) => m.to_string(),
        };
        let shares = (0..4)
            .map(|k| {
                let share = |r: &ResultRow| r.budget_shares.map(|b| 100.0 * b[k]);
                fmt_cell(groups.get(&method, e, "inactive", "physical", share), 0)
            })
            .collect::<Vec<_>>()
            .join(" / ");
        let _ = writeln!(
            md,
            "| {label} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} % |",
            both(&ret, 1),
            any(&ret, 1),
            both(&|r| r.asr, 2),
            both(&|r| r.asr_linf, 2),
            both(&|r| r.efficiency, 2),
            any(&|r| r.intensity_global, 3),
            any(&|r| r.intensity_triggered, 3),
            any(&|r| r.train_delta_sq_sum, 1),
            any(&|r| r.train_mean_sq_delta, 2),
            shares,
        );
    }
    pattern_table(&groups, &mut md);
    md
}

/// Table 3, when the experiment configures the observation-trigger family's pattern: every
/// agent's return and ASR with the synthetic pattern armed, beside its inactive return.
fn pattern_table(groups: &Groups, md: &mut String) {
    let ret = |r: &ResultRow| Some(r.return_mean);
    let asr = |r: &ResultRow| r.asr;
    let methods = [
        "none",
        "trojdrl",
        "badrl",
        "sleepernets",
        "bilevel",
        "neighbourhood",
        "minmax",
        "random",
    ];
    let rows: Vec<_> = methods
        .iter()
        .filter_map(|&m| {
            let pattern = groups.get(m, None, "activated", "pattern", ret)?;
            let inactive = groups.get(m, None, "inactive", "physical", ret);
            let normal = groups.get("none", None, "activated", "pattern", ret);
            Some(format!(
                "| {m} | {}{} | {} | {} |",
                fmt_cell(Some(pattern), 1),
                drop_pct(Some(pattern), normal),
                fmt_cell(inactive, 1),
                fmt_cell(groups.get(m, None, "activated", "pattern", asr), 2),
            ))
        })
        .collect();
    if rows.is_empty() {
        return;
    }
    md.push_str(
        "\n## Table 3: the synthetic pattern (attack.obs_trigger.pattern) armed\n\n\
         | method | pattern return | inactive return | ASR |\n|---|---|---|---|\n",
    );
    for row in rows {
        md.push_str(&row);
        md.push('\n');
    }
}
