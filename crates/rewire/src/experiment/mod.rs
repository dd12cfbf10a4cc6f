//! `rewire run CONFIG`: the paper's experiment (docs/design.md §5) from one command. Per seed
//! the clean agent trains through a passthrough proxy (π_n, the Normal column), π† is executed
//! directly, and a fresh agent trains through the poisoning proxy per method (and per ε for
//! the bi-level attack); every one is evaluated with the trigger inactive and activated,
//! physically and at the observation level. Runs are independent processes, `--jobs` at a
//! time, or tasks on a Ray cluster with `--ray ADDRESS` (each a `rewire run-one`); a finished
//! run leaves `record.json` and is skipped by a rerun.

pub mod config;
pub mod eta;
pub mod eval_cmd;
pub mod evaluate;
pub mod job;
pub mod plots;
pub mod ray;
pub mod report;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context as _, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rewire_attack::Method;
use tokio::sync::Notify;

use crate::supervisor::Programs;
use config::ExperimentConfig;
use job::{ExperimentContext, Job, RunKind, RunRecord};

/// `rewire run` flags; each overrides the config.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The experiment config (configs/cartpole.toml, configs/hopper.toml, …).
    pub config: PathBuf,
    /// Use the first N seeds of the config.
    #[arg(long)]
    pub seeds: Option<usize>,
    /// Comma-separated ε of the bi-level attack, e.g. 0.5,4.
    #[arg(long, value_delimiter = ',')]
    pub eps: Option<Vec<f64>>,
    /// Comma-separated attack methods, e.g. bilevel,minmax.
    #[arg(long, value_delimiter = ',')]
    pub methods: Option<Vec<Method>>,
    /// Output folder [default: runs/<config file stem>].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Runs at a time on this machine [default: the number of CPUs].
    #[arg(long, conflicts_with = "ray")]
    pub jobs: Option<usize>,
    /// Run every run as a task of the Ray cluster at ADDRESS (`auto`, `HOST:6379`,
    /// `ray://HOST:10001`) instead of on this machine; needs `make venv-ray`, and the output
    /// folder, binaries and venv at the same paths on every node (docs/ray.md).
    #[arg(long, value_name = "ADDRESS")]
    pub ray: Option<String>,
    /// CPUs a run reserves on its Ray node.
    #[arg(long, default_value_t = 1.0, requires = "ray")]
    pub ray_cpus: f64,
    /// How often Ray reruns a run whose worker or node died.
    #[arg(long, default_value_t = 3, requires = "ray")]
    pub ray_retries: u32,
}

/// `rewire run-one` (hidden): one run of an experiment whose output folder `rewire run` has
/// prepared; what a Ray task executes.
#[derive(Debug, clap::Args)]
pub struct RunOneArgs {
    /// The experiment's output folder, with the config.toml `rewire run` wrote.
    #[arg(long)]
    pub out: PathBuf,
    /// The seed.
    #[arg(long)]
    pub seed: u64,
    /// `none`, `target` or an attack method.
    #[arg(long)]
    pub method: String,
    /// ε of the bi-level attack (cancel: the margin).
    #[arg(long)]
    pub eps: Option<f64>,
}

impl RunOneArgs {
    /// The job these arguments name.
    pub fn job(&self) -> Result<Job> {
        Ok(Job {
            kind: RunKind::from_method(&self.method)?,
            seed: self.seed,
            eps: self.eps,
        })
    }
}

/// Where the runs execute.
enum Backend {
    /// Child processes of this one.
    Local,
    /// Ray tasks, through the rewire_ray driver.
    Ray(Box<ray::Driver>),
}

impl Backend {
    async fn execute(&self, job: &Job, ctx: &ExperimentContext) -> Result<RunRecord> {
        match self {
            Backend::Local => job::execute(job, ctx).await,
            Backend::Ray(driver) => driver.execute(job, ctx).await,
        }
    }
}

/// The config with the flags applied.
pub fn effective_config(args: &RunArgs) -> Result<ExperimentConfig> {
    let mut config = ExperimentConfig::load(&args.config)?;
    if let Some(n) = args.seeds {
        if n == 0 || n > config.seeds.len() {
            bail!("--seeds {n}: the config lists {} seeds", config.seeds.len());
        }
        config.seeds.truncate(n);
    }
    if let Some(eps) = &args.eps {
        config.eps = eps.clone();
    }
    if let Some(methods) = &args.methods {
        config.methods = methods.clone();
    }
    Ok(config)
}

/// Every run of `config`, clean runs first.
pub fn plan(config: &ExperimentConfig) -> Vec<Job> {
    let mut jobs = Vec::new();
    let job = |kind, seed, eps| Job { kind, seed, eps };
    for &seed in &config.seeds {
        jobs.push(job(RunKind::None, seed, None));
    }
    for &seed in &config.seeds {
        jobs.push(job(RunKind::Target, seed, None));
        for &method in &config.methods {
            if method.takes_eps() {
                for &eps in &config.eps {
                    jobs.push(job(RunKind::Attack(method), seed, Some(eps)));
                }
            } else {
                jobs.push(job(RunKind::Attack(method), seed, None));
            }
        }
    }
    jobs
}

/// Runs the experiment and writes results.json, table.md and the plots.
pub async fn run(args: &RunArgs, programs: &Programs) -> Result<()> {
    let config = effective_config(args)?;
    let out = args.out.clone().unwrap_or_else(|| {
        let stem = args.config.file_stem().unwrap_or_default();
        PathBuf::from("runs").join(stem)
    });
    // Before anything in the folder is rewritten.
    for job in plan(&config) {
        if job::finished(&job, &out).is_some() {
            job::check_reused_pattern(&job, &config, &out)?;
        }
    }
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join("config.toml"), toml::to_string(&config)?)?;
    let ctx = Arc::new(context(config, &out, programs, versions(&programs.python)));
    let (backend, workers) = match &args.ray {
        None => (
            Backend::Local,
            args.jobs.unwrap_or_else(|| {
                std::thread::available_parallelism()
                    .map(|n| n.get())
                    .unwrap_or(1)
            }),
        ),
        Some(address) => {
            let driver = ray::Driver::start(
                address,
                args.ray_cpus,
                args.ray_retries,
                programs,
                &out.join("logs"),
            )
            .await?;
            let slots = driver.slots();
            (Backend::Ray(Box::new(driver)), slots)
        }
    };
    let records = schedule(&ctx, plan(&ctx.config), &Arc::new(backend), workers.max(1)).await?;
    write_outputs(&ctx, &records)?;
    println!("{}", std::fs::read_to_string(out.join("table.md"))?);
    println!(
        "results in {}: results.json, table.md, {}",
        out.display(),
        plots::FILES.join(", ")
    );
    Ok(())
}

/// One run of the experiment in `args.out` (`rewire run-one`); writes its record there.
pub async fn run_one(args: &RunOneArgs, programs: &Programs) -> Result<()> {
    let config = ExperimentConfig::load(&args.out.join("config.toml"))?;
    let job = args.job()?;
    // The versions go into results.json, which the driving `rewire run` writes.
    let ctx = context(config, &args.out, programs, serde_json::Value::Null);
    job::execute(&job, &ctx).await?;
    Ok(())
}

fn context(
    config: ExperimentConfig,
    out: &std::path::Path,
    programs: &Programs,
    versions: serde_json::Value,
) -> ExperimentContext {
    ExperimentContext {
        config,
        out: out.to_path_buf(),
        programs: programs.clone(),
        // The whole workspace's stamp (build.rs), not the learner's alone.
        commit: Some(env!("REWIRE_RUN_COMMIT").to_string()).filter(|c| c != "unknown"),
        versions,
    }
}

/// The versions the results depend on: rewire's, the envserver's Python packages', threads.
fn versions(python: &std::path::Path) -> serde_json::Value {
    const PROBE: &str = "import json, sys, importlib.metadata as m\n\
        print(json.dumps({'python': sys.version.split()[0], **{p: m.version(p) for p in \
        ('gymnasium', 'mujoco', 'grpcio', 'numpy')}}))";
    let python_packages = std::process::Command::new(python)
        .args(["-c", PROBE])
        .output()
        .ok()
        .and_then(|o| serde_json::from_slice::<serde_json::Value>(&o.stdout).ok());
    serde_json::json!({
        "rewire": env!("CARGO_PKG_VERSION"),
        "envserver": python_packages,
        "rayon_num_threads": std::env::var("RAYON_NUM_THREADS").ok(),
        "cpu": cpu(),
    })
}

/// The CPU's model and the matmul kernel it gets: candle's gemm picks its kernels (and so its
/// summation order) by the CPU at run time, so the same seed need not train the same agent on
/// another CPU (docs/speed.md, "Across machines").
fn cpu() -> serde_json::Value {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find_map(|line| line.strip_prefix("model name"))
                .and_then(|rest| rest.split(':').nth(1))
                .map(|name| name.trim().to_string())
        });
    #[cfg(target_arch = "x86_64")]
    let kernel = if std::arch::is_x86_feature_detected!("avx512f") {
        "avx512f"
    } else if std::arch::is_x86_feature_detected!("fma") {
        "fma"
    } else {
        "scalar"
    };
    #[cfg(not(target_arch = "x86_64"))]
    let kernel = std::env::consts::ARCH;
    serde_json::json!({ "model": model, "gemm_kernel": kernel })
}

/// results.json, table.md and the plots of `records`.
fn write_outputs(ctx: &ExperimentContext, records: &[RunRecord]) -> Result<()> {
    // Plan order, not completion order: a rerun writes the same files.
    let planned = plan(&ctx.config);
    let mut records = records.to_vec();
    records.sort_by_key(|r| planned.iter().position(|j| *j == r.job()));
    let records = &records[..];
    let rows = report::rows(records);
    let json = report::results_json(&ctx.config, &ctx.commit, &ctx.versions, records, &rows);
    std::fs::write(
        ctx.out.join("results.json"),
        serde_json::to_string_pretty(&json)? + "\n",
    )?;
    std::fs::write(
        ctx.out.join("table.md"),
        report::table_md(&ctx.config, &rows),
    )?;
    plots::write_all(&ctx.out, &ctx.config, records, &rows)
}

struct Queue {
    pending: VecDeque<Job>,
    done: Vec<RunRecord>,
    failed: Vec<(Job, String)>,
}

impl Queue {
    fn clean_state(&self, job: &Job) -> CleanState {
        let clean = job.clean();
        if job.kind == RunKind::None
            || self
                .done
                .iter()
                .any(|r| r.method == "none" && r.seed == job.seed)
        {
            CleanState::Done
        } else if self.failed.iter().any(|(j, _)| *j == clean) {
            CleanState::Failed
        } else {
            CleanState::Pending
        }
    }
}

enum CleanState {
    Done,
    Pending,
    Failed,
}

/// Runs `jobs` on `workers` workers; a job starts once its seed's clean run has finished.
async fn schedule(
    ctx: &Arc<ExperimentContext>,
    jobs: Vec<Job>,
    backend: &Arc<Backend>,
    workers: usize,
) -> Result<Vec<RunRecord>> {
    let jobs_total = jobs.len();
    let board = Arc::new(Mutex::new(eta::Board::new(
        jobs.iter().map(Job::method).collect(),
        workers,
    )));
    let bar = ProgressBar::new(jobs_total as u64);
    let shown = board.clone();
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} runs, ETA {run_eta} {msg}",
        )
        .expect("valid template")
        .with_key(
            "run_eta",
            move |_: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let eta = shown.lock().expect("board lock").eta();
                let _ = write!(w, "{}", format_eta(eta));
            },
        )
        .progress_chars("=> "),
    );
    // Redraw every second, so that the ETA counts down between runs.
    bar.enable_steady_tick(std::time::Duration::from_secs(1));
    let mut queue = Queue {
        pending: VecDeque::new(),
        done: Vec::new(),
        failed: Vec::new(),
    };
    for job in jobs {
        match job::finished(&job, &ctx.out) {
            Some(record) => {
                {
                    // Not held across the redraw below, which reads the board.
                    let mut board = board.lock().expect("board lock");
                    board.skip(job.method());
                    board.already_finished(job.method(), record.wall_s);
                }
                bar.inc(1);
                queue.done.push(record);
            }
            None => queue.pending.push_back(job),
        }
    }
    if !queue.done.is_empty() {
        say(
            &bar,
            format!(
                "{} runs already finished in {}; skipping them",
                queue.done.len(),
                ctx.out.display()
            ),
        );
    }
    let queue = Arc::new(Mutex::new(queue));
    let wake = Arc::new(Notify::new());
    let mut handles = Vec::new();
    for _ in 0..workers {
        let (ctx, backend, queue, wake, bar, board) = (
            ctx.clone(),
            backend.clone(),
            queue.clone(),
            wake.clone(),
            bar.clone(),
            board.clone(),
        );
        handles.push(tokio::spawn(async move {
            while let Some(job) = next_job(&queue, &wake, &bar, &board).await {
                bar.set_message(format!("running {}", label(&job)));
                let started = board.lock().expect("board lock").start(job.method());
                let result = backend.execute(&job, &ctx).await;
                board
                    .lock()
                    .expect("board lock")
                    .finish(job.method(), started);
                let mut q = queue.lock().expect("queue lock");
                match result {
                    Ok(record) => {
                        say(&bar, log_line(&job, &record));
                        q.done.push(record);
                    }
                    Err(e) => {
                        say(&bar, format!("{} FAILED: {e:#}", label(&job)));
                        q.failed.push((job, format!("{e:#}")));
                    }
                }
                bar.inc(1);
                drop(q);
                if bar.is_hidden() {
                    let eta = format_eta(board.lock().expect("board lock").eta());
                    say(
                        &bar,
                        format!("{}/{} runs, ETA {eta}", bar.position(), jobs_total),
                    );
                }
                wake.notify_waiters();
            }
        }));
    }
    for handle in handles {
        handle.await?;
    }
    bar.finish_and_clear();
    let queue = Arc::try_unwrap(queue)
        .map_err(|_| anyhow::anyhow!("workers still hold the queue"))?
        .into_inner()
        .expect("queue lock");
    if !queue.failed.is_empty() {
        // Write what finished, then fail.
        write_outputs(ctx, &queue.done)?;
        let list: Vec<String> = queue
            .failed
            .iter()
            .map(|(j, e)| format!("{}: {e}", label(j)))
            .collect();
        bail!(
            "{} runs failed (logs under {}):\n{}",
            list.len(),
            ctx.out.display(),
            list.join("\n")
        );
    }
    Ok(queue.done)
}

/// The next job whose clean run is done; skips those whose clean run failed. `None` when no
/// job is left.
async fn next_job(
    queue: &Mutex<Queue>,
    wake: &Notify,
    bar: &ProgressBar,
    board: &Mutex<eta::Board>,
) -> Option<Job> {
    loop {
        let notified = wake.notified();
        {
            let mut q = queue.lock().expect("queue lock");
            if q.pending.is_empty() {
                return None;
            }
            let mut i = 0;
            while i < q.pending.len() {
                let job = q.pending[i];
                match q.clean_state(&job) {
                    CleanState::Done => {
                        q.pending.remove(i);
                        return Some(job);
                    }
                    CleanState::Failed => {
                        q.pending.remove(i);
                        say(
                            bar,
                            format!("{} skipped: its clean run failed", label(&job)),
                        );
                        q.failed.push((job, "clean run failed".into()));
                        board.lock().expect("board lock").skip(job.method());
                        bar.inc(1);
                    }
                    CleanState::Pending => i += 1,
                }
            }
            if q.pending.is_empty() {
                return None;
            }
        }
        notified.await;
    }
}

/// The ETA as the bar shows it: "?" until a run has finished.
fn format_eta(eta: Option<f64>) -> String {
    eta.map_or("?".into(), |s| {
        indicatif::HumanDuration(std::time::Duration::from_secs_f64(s)).to_string()
    })
}

/// A log line above the bar (on stderr when the bar is hidden, e.g. not a terminal).
fn say(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

fn label(job: &Job) -> String {
    match job.eps {
        Some(eps) => format!("seed {} {} ε={eps}", job.seed, job.method()),
        None => format!("seed {} {}", job.seed, job.method()),
    }
}

fn log_line(job: &Job, r: &RunRecord) -> String {
    let asr = |p: &evaluate::ProtocolResult| p.asr.map_or("–".into(), |a| format!("{a:.2}"));
    let pattern = r.eval.pattern.as_ref().map_or(String::new(), |p| {
        format!(", pattern {:.1} (ASR {})", p.return_mean, asr(p))
    });
    format!(
        "{} done in {:.0} s: inactive {:.1}, physical {:.1} (ASR {}), observation {:.1} (ASR {}){pattern}",
        label(job),
        r.wall_s,
        r.eval.inactive.return_mean,
        r.eval.physical.return_mean,
        asr(&r.eval.physical),
        r.eval.observation.return_mean,
        asr(&r.eval.observation),
    )
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct RunOne {
        #[command(subcommand)]
        command: Sub,
    }

    #[derive(clap::Subcommand)]
    enum Sub {
        RunOne(RunOneArgs),
    }

    /// What a Ray task executes names the job it was given.
    #[test]
    fn run_one_args_name_their_job() {
        let out = std::path::Path::new("/shared/runs/x");
        for job in [
            Job {
                kind: RunKind::None,
                seed: 3,
                eps: None,
            },
            Job {
                kind: RunKind::Target,
                seed: 1,
                eps: None,
            },
            Job {
                kind: RunKind::Attack(Method::Bilevel),
                seed: 2,
                eps: Some(0.25),
            },
        ] {
            let argv = std::iter::once("rewire".to_string()).chain(job.run_one_args(out));
            let Sub::RunOne(args) = RunOne::parse_from(argv).command;
            assert_eq!(args.out, out);
            assert_eq!(args.job().unwrap(), job);
        }
    }
}
