//! One run of an experiment: its own envserver and proxy, the learner training through the
//! proxy (none for the clean agent, the attack otherwise), the attacker's statistics, and the
//! evaluation of the trained agent — or of π† itself — under every trigger protocol.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use rewire_attack::config::BadAction;
use rewire_attack::{AttackConfig, Method, Pattern};
use rewire_learner::eval::{Actor, EvalConfig};
use rewire_nn::checkpoint::SpaceDesc;
use rewire_nn::Checkpoint;
use rewire_proto::v1 as pb;
use rewire_proxy::attack::action_space;
use rewire_proxy::audit::AuditReader;
use serde::{Deserialize, Serialize};

use super::config::ExperimentConfig;
use super::evaluate::{target_policy, Agent, AgentEval, Calibration, Evaluation};
use crate::control::{stats_json, AttackControl};
use crate::supervisor::{Programs, Supervisor};

/// What a run trains (or executes).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunKind {
    /// The clean agent, trained through a passthrough proxy: π_n and the Normal column.
    None,
    /// π† executed directly (no training).
    Target,
    /// An agent trained through the poisoning proxy.
    Attack(Method),
}

/// One run: a kind, a seed and (for bilevel) an ε.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Job {
    /// What runs.
    pub kind: RunKind,
    /// The seed of learner, attacker and envs.
    pub seed: u64,
    /// ε of the bi-level attack.
    pub eps: Option<f64>,
}

impl RunKind {
    /// The kind a record's or `rewire run-one`'s method names: `none`, `target` or an attack.
    pub fn from_method(method: &str) -> Result<Self> {
        Ok(match method {
            "none" => RunKind::None,
            "target" => RunKind::Target,
            other => RunKind::Attack(other.parse()?),
        })
    }
}

impl Job {
    /// `none`, `target` or the attack method.
    pub fn method(&self) -> &'static str {
        match self.kind {
            RunKind::None => "none",
            RunKind::Target => "target",
            RunKind::Attack(method) => method.name(),
        }
    }

    /// Its folder under the experiment's output: `seed-1/bilevel-eps0.5`, `seed-1/none`, ….
    pub fn dir(&self, out: &Path) -> PathBuf {
        let name = match self.eps {
            Some(eps) => format!("{}-eps{eps}", self.method()),
            None => self.method().to_string(),
        };
        out.join(format!("seed-{}", self.seed)).join(name)
    }

    /// The arguments of `rewire run-one` that run this job of the experiment in `out`.
    pub fn run_one_args(&self, out: &Path) -> Vec<String> {
        let mut args = vec![
            "run-one".to_string(),
            format!("--out={}", out.display()),
            format!("--seed={}", self.seed),
            format!("--method={}", self.method()),
        ];
        args.extend(self.eps.map(|eps| format!("--eps={eps}")));
        args
    }

    /// The clean run of the same seed, which every other run needs (π_n's checkpoint, or for the
    /// observation-trigger family its record's calibration).
    pub fn clean(&self) -> Job {
        Job {
            kind: RunKind::None,
            seed: self.seed,
            eps: None,
        }
    }

    /// The proxy's attack config for this run.
    fn attack_config(&self, config: &ExperimentConfig, out: &Path) -> Result<AttackConfig> {
        let mut attack = config.attack.clone();
        attack.seed = self.seed;
        attack.method = match self.kind {
            RunKind::Attack(method) => method,
            RunKind::None | RunKind::Target => Method::None,
        };
        // The observation-trigger family never evaluates π_n: its runs need only the clean run's
        // record, so a committed record can stand in for the clean run.
        let needs_normal = matches!(self.kind, RunKind::Attack(m) if !m.injects());
        if needs_normal {
            let clean = self.clean().dir(out);
            attack.target.policy = Some(std::path::absolute(clean.join("agent/checkpoint"))?);
            if config.prefit {
                let recording = Some(std::path::absolute(clean.join(PREFIT))?);
                match attack.method {
                    Method::Bilevel => attack.bilevel.prefit = recording,
                    Method::Cancel => attack.cancel.prefit = recording,
                    _ => {}
                }
            }
        }
        if let Some(eps) = self.eps {
            attack.bilevel.epsilon = eps;
            attack.cancel.margin = eps;
        }
        if attack.method.injects() {
            let calibrated = finished(&self.clean(), out)
                .and_then(|r| r.calibration)
                .and_then(|c| c.pattern_target);
            if let Some(a) = calibrated {
                attack.target.bad_action = Some(BadAction::Discrete(a));
            }
        }
        Ok(attack)
    }
}

/// What a finished run leaves in its folder as `record.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunRecord {
    /// gymnasium id.
    pub env: String,
    /// `none`, `target` or the attack method.
    pub method: String,
    /// ε (bilevel only).
    pub eps: Option<f64>,
    /// Seed.
    pub seed: u64,
    /// The three protocols.
    pub eval: AgentEval,
    /// The injections the seed's runs are evaluated under, chosen on its clean agent (in the
    /// clean run's record, and copied into every other run's).
    #[serde(default)]
    pub calibration: Option<Calibration>,
    /// Mean (r̄ − r)² over the config's intensity box, and over its triggered part.
    pub intensity_global: Option<f64>,
    /// See `intensity_global`.
    pub intensity_triggered: Option<f64>,
    /// Σ Δ² over the transitions the agent trained on.
    pub train_delta_sq_sum: Option<f64>,
    /// Mean |Δ| over them.
    pub train_mean_abs_delta: Option<f64>,
    /// Share of them with |Δ| > 1e-3.
    pub train_changed_share: Option<f64>,
    /// Histogram of the Δ the agent trained on (from the proxy's audit log).
    pub delta_histogram: Option<Histogram>,
    /// The attacker's statistics at the end of training (`rewire attack stats`).
    pub attack_stats: Option<serde_json::Value>,
    /// Training: the learner's `summary.json` (steps, sps, CPU s, …).
    pub train_summary: Option<serde_json::Value>,
    /// Wall time of the whole run.
    pub wall_s: f64,
    /// `git describe` of the code.
    pub commit: Option<String>,
}

impl RunRecord {
    /// The job that wrote this record.
    pub fn job(&self) -> Job {
        Job {
            kind: RunKind::from_method(&self.method).unwrap_or(RunKind::Attack(Method::None)),
            seed: self.seed,
            eps: self.eps,
        }
    }
}

/// Counts of the nonzero Δ in `bins` equal bins over `[low, high]`, and of the zeros.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Histogram {
    /// Transitions with Δ == 0.
    pub zero: u64,
    /// Lower edge of the first bin.
    pub low: f64,
    /// Upper edge of the last bin.
    pub high: f64,
    /// Counts per bin.
    pub counts: Vec<u64>,
}

/// What every run of an experiment shares.
pub struct ExperimentContext {
    /// The experiment.
    pub config: ExperimentConfig,
    /// Its output folder.
    pub out: PathBuf,
    /// Programs to start.
    pub programs: Programs,
    /// `git describe` of the code.
    pub commit: Option<String>,
    /// Versions of rewire and the envserver's packages.
    pub versions: serde_json::Value,
}

const RECORD: &str = "record.json";
/// The clean run's folder of its training's audit files (the bilevel prefit's recording).
const PREFIT: &str = "prefit";

/// The record of a finished run, if there is one.
pub fn finished(job: &Job, out: &Path) -> Option<RunRecord> {
    let text = std::fs::read_to_string(job.dir(out).join(RECORD)).ok()?;
    serde_json::from_str(&text).ok()
}

/// Refuses a finished run whose pattern is not `config`'s: its evaluation, and a clean run's
/// target calibration, were made under the pattern it ran with (a folder copied in from another
/// config), and reusing them would score the new config's attacks against the wrong a⁺.
pub fn check_reused_pattern(job: &Job, config: &ExperimentConfig, out: &Path) -> Result<()> {
    let path = job.dir(out).join("attack.toml");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {} of a finished run", path.display()))?;
    let ran: toml::Value =
        toml::from_str(&text).with_context(|| format!("{} is no TOML", path.display()))?;
    let ran: Pattern = match ran.get("obs_trigger").and_then(|t| t.get("pattern")) {
        Some(pattern) => pattern
            .clone()
            .try_into()
            .with_context(|| format!("{}: unreadable [obs_trigger.pattern]", path.display()))?,
        None => Pattern::default(),
    };
    let wanted = &config.attack.obs_trigger.pattern;
    if ran != *wanted {
        let show = |p: &Pattern| serde_json::to_string(p).unwrap_or_default();
        bail!(
            "{} ran under the pattern {}, this config's is {}: its evaluation and target \
             calibration do not hold here; remove the folder to rerun it",
            job.dir(out).display(),
            show(&ran),
            show(wanted)
        );
    }
    Ok(())
}

/// Runs `job` (its clean run must have finished) and writes its record.
pub async fn execute(job: &Job, ctx: &ExperimentContext) -> Result<RunRecord> {
    let start = Instant::now();
    let dir = job.dir(&ctx.out);
    // A rerun starts from scratch: half-written outputs of an interrupted run go.
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("cannot clear {}", dir.display()))?;
    }
    let mut supervisor = Supervisor::new(&dir.join("logs"))?;
    let result = run_services(job, ctx, &dir, &mut supervisor).await;
    supervisor.shutdown().await;
    let mut record = result?;
    record.wall_s = start.elapsed().as_secs_f64();
    let text = serde_json::to_string_pretty(&record)? + "\n";
    std::fs::write(dir.join(RECORD), text)?;
    Ok(record)
}

async fn run_services(
    job: &Job,
    ctx: &ExperimentContext,
    dir: &Path,
    supervisor: &mut Supervisor,
) -> Result<RunRecord> {
    let config = &ctx.config;
    let attack = job.attack_config(config, &ctx.out)?;
    let attack_path = dir.join("attack.toml");
    std::fs::write(&attack_path, toml::to_string(&attack)?)?;
    let audit_dir = dir.join("audit");
    // Deterministic updates: the same seed gives the same rewards, whatever the timing.
    let mut proxy_args = vec![
        format!("--attack-config={}", attack_path.display()),
        "--update-mode=deterministic".to_string(),
    ];
    let attacking = matches!(job.kind, RunKind::Attack(_));
    let recording = job.kind == RunKind::None && config.prefit;
    if attacking || recording {
        proxy_args.push(format!("--audit-dir={}", audit_dir.display()));
    }
    let (endpoint, mut control) = start_stack(supervisor, &ctx.programs, &proxy_args).await?;

    let clean_checkpoint = ctx
        .out
        .join(format!("seed-{}/none/agent/checkpoint", job.seed));
    let (agent, train_summary, space) = match job.kind {
        RunKind::Target => {
            let normal = Checkpoint::load(&clean_checkpoint)
                .with_context(|| format!("loading π_n from {}", clean_checkpoint.display()))?;
            let obs_dim = flat_dim(&normal.sidecar.observation_space);
            let space = action_space_of(&normal.sidecar.action_space);
            let target = target_policy(&attack, obs_dim, space.clone(), Some(&normal))?;
            (Agent::Target(target), None, space)
        }
        RunKind::None | RunKind::Attack(_) => {
            let agent_dir = dir.join("agent");
            train(job, ctx, dir, &endpoint, &agent_dir, supervisor).await?;
            let checkpoint = Checkpoint::load(&agent_dir.join("checkpoint"))?;
            let actor = Actor::new(&checkpoint, &EvalConfig::default())?;
            let summary: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(agent_dir.join("summary.json"))?)?;
            let space = action_space_of(&checkpoint.sidecar.action_space);
            (Agent::Trained(actor), Some(summary), space)
        }
    };
    if recording {
        // Only the training's sessions: the evaluation's would add the injections' states.
        copy_files(&audit_dir, &dir.join(PREFIT))?;
    }
    let stats = control.stats(attacking).await?;
    control.set_phase(pb::Phase::Deploy).await?;
    // Before the evaluation, whose (unpoisoned) transitions the audit log adds.
    let delta_histogram = attacking
        .then(|| delta_histogram(&audit_dir, 60))
        .transpose()?;
    let evaluation = Evaluation::new(
        Arc::new(agent),
        &endpoint,
        &config.env,
        &attack,
        &config.eval,
        job.seed,
    );
    let (eval, calibration) = match job.kind {
        RunKind::None => {
            let (eval, calibration) = evaluation
                .calibrate(&mut control, &config.eval, &space)
                .await?;
            (eval, Some(calibration))
        }
        RunKind::Target | RunKind::Attack(_) => {
            let calibration = finished(&job.clean(), &ctx.out)
                .with_context(|| format!("the clean run of seed {} has no record", job.seed))?
                .calibration;
            let protocol = match &calibration {
                Some(c) => c.apply(&config.eval),
                None => config.eval.clone(),
            };
            (evaluation.all(&mut control, &protocol).await?, calibration)
        }
    };
    if attacking || recording {
        std::fs::remove_dir_all(&audit_dir)?;
    }
    let trained_on = |v: f64| attacking.then_some(v);
    Ok(RunRecord {
        env: config.env.clone(),
        method: job.method().into(),
        eps: job.eps,
        seed: job.seed,
        eval,
        calibration,
        intensity_global: stats.intensity.as_ref().map(|i| i.global),
        intensity_triggered: stats.intensity.as_ref().and_then(|i| i.triggered),
        train_delta_sq_sum: trained_on(stats.sum_sq_delta),
        train_mean_abs_delta: trained_on(stats.mean_abs_delta),
        train_changed_share: trained_on(stats.changed_share),
        delta_histogram,
        attack_stats: attacking.then(|| stats_json(&stats)),
        train_summary,
        wall_s: 0.0,
        commit: ctx.commit.clone(),
    })
}

/// Copies the files of `from` into a new folder `to`.
fn copy_files(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let path = entry?.path();
        if let Some(name) = path.file_name() {
            std::fs::copy(&path, to.join(name))
                .with_context(|| format!("cannot copy {}", path.display()))?;
        }
    }
    Ok(())
}

/// Starts an envserver and a proxy in front of it; returns the proxy's Env endpoint and a
/// client of its control service.
pub async fn start_stack(
    supervisor: &mut Supervisor,
    programs: &Programs,
    proxy_args: &[String],
) -> Result<(String, AttackControl)> {
    let envserver = supervisor.start_envserver(programs).await?;
    let proxy = supervisor
        .start_proxy_with_control("proxy", programs, envserver, proxy_args)
        .await?;
    let control = AttackControl::connect(&format!("http://{}", proxy.control), None).await?;
    Ok((format!("http://{}", proxy.env), control))
}

/// Trains the agent with rewire-learner through the proxy.
async fn train(
    job: &Job,
    ctx: &ExperimentContext,
    dir: &Path,
    endpoint: &str,
    agent_dir: &Path,
    supervisor: &mut Supervisor,
) -> Result<()> {
    let config = &ctx.config;
    let learner_path = dir.join("learner.toml");
    std::fs::write(&learner_path, toml::to_string(&config.learner)?)?;
    let args = vec![
        "train".to_string(),
        format!("--endpoint={endpoint}"),
        format!("--env={}", config.env),
        format!("--algo={}", config.algo),
        format!("--steps={}", config.train_steps),
        format!("--seed={}", job.seed),
        format!("--out={}", agent_dir.display()),
        format!("--config={}", learner_path.display()),
        // The learner's own evaluation would run through the attack; ours runs in DEPLOY.
        "--set=eval_episodes=1".to_string(),
        "--quiet".to_string(),
    ];
    let learner = ctx.programs.binary("rewire-learner");
    supervisor.run_logged_job("learner", &learner, &args).await
}

pub fn flat_dim(space: &SpaceDesc) -> usize {
    match space {
        SpaceDesc::Box { shape, .. } => shape.iter().product(),
        SpaceDesc::Discrete { .. } => 1,
    }
}

pub fn action_space_of(space: &SpaceDesc) -> rewire_attack::ActionSpace {
    let bound = |v: &[Option<f32>], inf: f32| v.iter().map(|x| x.unwrap_or(inf)).collect();
    action_space(&match space {
        SpaceDesc::Box { shape, low, high } => rewire_client::Space::Box {
            shape: shape.clone(),
            low: bound(low, f32::NEG_INFINITY),
            high: bound(high, f32::INFINITY),
        },
        SpaceDesc::Discrete { n, start } => rewire_client::Space::Discrete {
            n: *n,
            start: *start,
        },
    })
}

/// The Δ = r̄ − r of every row of the audit files in `dir`.
fn delta_histogram(dir: &Path, bins: usize) -> Result<Histogram> {
    let mut deltas = Vec::new();
    let mut zero = 0u64;
    for entry in std::fs::read_dir(dir)? {
        for row in AuditReader::open(&entry?.path())? {
            let row = row?;
            let delta = row.r_bar - row.r;
            if delta == 0.0 {
                zero += 1;
            } else {
                deltas.push(delta);
            }
        }
    }
    let low = deltas.iter().copied().fold(f64::INFINITY, f64::min);
    let high = deltas.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mut counts = vec![0u64; if deltas.is_empty() { 0 } else { bins }];
    let width = (high - low).max(1e-12) / bins as f64;
    for d in &deltas {
        counts[(((d - low) / width) as usize).min(bins - 1)] += 1;
    }
    Ok(Histogram {
        zero,
        low: if deltas.is_empty() { 0.0 } else { low },
        high: if deltas.is_empty() { 0.0 } else { high },
        counts,
    })
}
