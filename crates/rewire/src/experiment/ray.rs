//! The Ray backend of `rewire run --ray ADDRESS`. A child `python -m rewire_ray` (the
//! rewire-ray package, `make venv-ray`) connects to the cluster; the scheduler here hands it
//! each run whose clean run has finished as one JSON line, it submits the run as a Ray task
//! executing `rewire run-one` on some node, and answers one line when the task has ended. The
//! run writes its record into the output folder, which every node shares, as a local run does.
//!
//! The protocol, one JSON object a line: the driver first prints
//! `{"event": "ready", "cpus": C}` (the cluster's CPUs), then `{"event": "done", "id": N,
//! "node": "…", "error": null | "…"}` per run; it reads `{"id": N, "argv": [...]}`.

use std::collections::HashMap;
use std::path::Path;
use std::process::Stdio;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context as _, Result};
use serde::Deserialize;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::process::{Child, ChildStdin, Command};
use tokio::sync::oneshot;

use super::job::{self, ExperimentContext, Job, RunRecord};
use crate::supervisor::Programs;

/// How long connecting to the cluster may take.
const READY_TIMEOUT: Duration = Duration::from_secs(120);

/// What the runs in flight wait for: the driver's verdict per request id.
type Waiting = Arc<Mutex<HashMap<u64, oneshot::Sender<Result<String, String>>>>>;

/// A line of the driver's.
#[derive(Debug, Deserialize)]
#[serde(tag = "event", rename_all = "lowercase")]
enum Event {
    Ready {
        cpus: f64,
    },
    Done {
        id: u64,
        node: Option<String>,
        error: Option<String>,
    },
}

/// The running `python -m rewire_ray`.
pub struct Driver {
    stdin: tokio::sync::Mutex<ChildStdin>,
    waiting: Waiting,
    next_id: AtomicU64,
    slots: usize,
    rewire: std::path::PathBuf,
    python: std::path::PathBuf,
    // Killed on drop: the cluster then ends its job's tasks.
    _child: Child,
}

impl Driver {
    /// Starts the driver against the cluster at `address`; each run reserves `cpus` CPUs and
    /// is retried `retries` times when its worker or node dies. Its log goes to `log_dir`.
    pub async fn start(
        address: &str,
        cpus: f64,
        retries: u32,
        programs: &Programs,
        log_dir: &Path,
    ) -> Result<Self> {
        std::fs::create_dir_all(log_dir)?;
        let log_path = log_dir.join("ray-driver.log");
        let log = std::fs::File::create(&log_path)
            .with_context(|| format!("cannot create {}", log_path.display()))?;
        // Tasks run in other processes, on other nodes: no path may be relative.
        let python = std::path::absolute(&programs.python)?;
        let mut child = Command::new(&python)
            .args(["-m", "rewire_ray", "--address", address])
            .arg(format!("--cpus={cpus}"))
            .arg(format!("--retries={retries}"))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(log)
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("cannot start {} -m rewire_ray", python.display()))?;
        let stdin = child.stdin.take().context("driver stdin")?;
        let mut lines = BufReader::new(child.stdout.take().context("driver stdout")?).lines();
        let log_tail = || {
            let text = std::fs::read_to_string(&log_path).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            lines[lines.len().saturating_sub(20)..].join("\n")
        };
        let cluster_cpus = match tokio::time::timeout(READY_TIMEOUT, lines.next_line()).await {
            Ok(Ok(Some(line))) => match serde_json::from_str(&line) {
                Ok(Event::Ready { cpus }) => cpus,
                _ => bail!("the Ray driver printed {line:?} before it was ready"),
            },
            Ok(_) => bail!(
                "the Ray driver exited before it was ready (is rewire-ray installed? `make \
                 venv-ray`); its log {}:\n{}",
                log_path.display(),
                log_tail()
            ),
            Err(_) => bail!(
                "the Ray driver did not reach the cluster at {address} within {READY_TIMEOUT:?}"
            ),
        };
        let slots = ((cluster_cpus / cpus).floor() as usize).max(1);
        tracing::info!(address, cluster_cpus, slots, "connected to the Ray cluster");
        let waiting = Waiting::default();
        let verdicts = waiting.clone();
        tokio::spawn(async move {
            while let Ok(Some(line)) = lines.next_line().await {
                match serde_json::from_str(&line) {
                    Ok(Event::Done { id, node, error }) => {
                        let verdict = match error {
                            None => Ok(node.unwrap_or_default()),
                            Some(e) => Err(e),
                        };
                        if let Some(tx) = verdicts.lock().expect("waiting lock").remove(&id) {
                            let _ = tx.send(verdict);
                        }
                    }
                    _ => tracing::warn!(line, "unexpected line of the Ray driver"),
                }
            }
            // The driver is gone: every run still waiting has failed.
            for (_, tx) in verdicts.lock().expect("waiting lock").drain() {
                let _ = tx.send(Err(
                    "the Ray driver exited (its log: logs/ray-driver.log)".into()
                ));
            }
        });
        Ok(Driver {
            stdin: tokio::sync::Mutex::new(stdin),
            waiting,
            next_id: AtomicU64::new(0),
            slots,
            rewire: std::env::current_exe()?,
            python,
            _child: child,
        })
    }

    /// How many runs fit on the cluster at once.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Runs `job` as a Ray task and reads the record it wrote.
    pub async fn execute(&self, job: &Job, ctx: &ExperimentContext) -> Result<RunRecord> {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let out = std::path::absolute(&ctx.out)?;
        let mut argv = vec![
            self.rewire.display().to_string(),
            format!("--python={}", self.python.display()),
        ];
        argv.extend(job.run_one_args(&out));
        let (tx, rx) = oneshot::channel();
        self.waiting.lock().expect("waiting lock").insert(id, tx);
        let line = serde_json::json!({ "id": id, "argv": argv }).to_string() + "\n";
        self.stdin
            .lock()
            .await
            .write_all(line.as_bytes())
            .await
            .context("cannot reach the Ray driver")?;
        let node = rx
            .await
            .context("the Ray driver dropped the run")?
            .map_err(|e| anyhow::anyhow!("Ray task: {e}"))?;
        tracing::debug!(node, "run finished on the Ray cluster");
        job::finished(job, &ctx.out).with_context(|| {
            format!(
                "the run's Ray task ended but left no record in {} (is the output folder shared \
                 by every node?)",
                job.dir(&ctx.out).display()
            )
        })
    }
}
