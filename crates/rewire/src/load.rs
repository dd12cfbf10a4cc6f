//! `rewire bench load`: many agents at once through a poisoning proxy, for a long time.
//!
//! Starts the envserver and a rewire-proxy running an attack on CartPole-v1 with its audit log
//! on, then runs `--sessions` concurrent agent sessions (each on its own connection, random
//! actions, its own seed) for `--duration-s`. Meanwhile it samples the open fds and resident
//! memory of the proxy and the envserver. Every agent writes its own record of what it saw
//! and did — per env and step: the observation it acted on, its action, the reward it got and
//! the done flags — and at the end each session's audit file must hold exactly those rows, in
//! that order (rows == the agent's transitions; nothing lost, duplicated or reordered).
//!
//! The report (JSON) has the steps, the throughput, memory and fds at the start and the end
//! with the samples between, and the audit check per session; the command fails if any check
//! fails.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rewire_client::{Actions, EnvSession};
use rewire_proxy::audit::{AuditReader, AuditRow};
use rewire_settings::process::{self, Usage};
use serde::Serialize;

use crate::rollout::RandomPolicy;
use crate::supervisor::{Programs, Supervisor};

const ENV: &str = "CartPole-v1";

/// The attack the proxy runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LoadAttack {
    /// The paper's bi-level attack (π_n from a short rewire-learner run, as `bench throughput`).
    Bilevel,
    /// The neighbourhood baseline (no π_n needed).
    Neighbourhood,
}

/// Flags of `rewire bench load`.
#[derive(Debug, Clone, clap::Args)]
pub struct LoadArgs {
    /// Concurrent agent sessions, each on its own connection.
    #[arg(long, default_value_t = 16)]
    pub sessions: usize,
    /// How long the sessions step, in seconds.
    #[arg(long, default_value_t = 600)]
    pub duration_s: u64,
    /// CartPole-v1 copies per session.
    #[arg(long, default_value_t = 4)]
    pub num_envs: u32,
    /// The attack the proxy runs.
    #[arg(long, value_enum, default_value_t = LoadAttack::Bilevel)]
    pub attack: LoadAttack,
    /// Seconds between samples of the services' memory and fds.
    #[arg(long, default_value_t = 10)]
    pub sample_every_s: u64,
    /// Seed of the first session (session i uses seed + i) and of π_n's training.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the report here as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Directory for logs, π_n, the audit log and the agents' records.
    #[arg(long, default_value = "runs/load")]
    pub out: PathBuf,
    /// Keep the audit log and the agents' records after a successful check (about 80 bytes
    /// per transition each).
    #[arg(long)]
    pub keep_files: bool,
}

fn usage(pid: u32) -> Result<Usage> {
    process::usage(pid).with_context(|| format!("process {pid}"))
}

/// One sample of both services.
#[derive(Debug, Clone, Serialize)]
pub struct Sample {
    /// Seconds since the sessions started.
    pub t_s: f64,
    /// Transitions (env-steps) all agents took so far.
    pub transitions: u64,
    pub proxy: Usage,
    pub envserver: Usage,
}

/// One agent session and its audit check.
#[derive(Debug, Clone, Serialize)]
pub struct SessionReport {
    /// The agent's index (its seed is `seed + index`).
    pub agent: usize,
    /// The audit file that holds its rows.
    pub audit_file: Option<String>,
    /// Batch steps it took.
    pub steps: u64,
    /// Transitions: steps × num_envs.
    pub transitions: u64,
    /// Rows in its audit file.
    pub audit_rows: u64,
    /// Whether every row matched the agent's record, in order, and the counts agree.
    pub matched: bool,
    /// The first difference, if any.
    pub mismatch: Option<String>,
}

/// The report of `rewire bench load`.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub env: String,
    pub attack: LoadAttack,
    pub sessions: usize,
    pub num_envs: u32,
    /// Seconds the sessions stepped (measured).
    pub duration_s: f64,
    /// Batch steps over all sessions.
    pub steps: u64,
    /// Transitions (env-steps) over all sessions.
    pub transitions: u64,
    pub transitions_per_s: f64,
    /// Before the sessions opened, and after they all closed.
    pub proxy_start: Usage,
    pub proxy_end: Usage,
    pub proxy_peak_rss_kib: u64,
    pub envserver_start: Usage,
    pub envserver_end: Usage,
    pub envserver_peak_rss_kib: u64,
    /// `/proc/loadavg` when the sessions started and when they ended.
    pub loadavg_start: String,
    pub loadavg_end: String,
    pub samples: Vec<Sample>,
    pub per_session: Vec<SessionReport>,
    /// The attacker's statistics at the end (`rewire attack stats`).
    pub attacker: serde_json::Value,
    /// Transitions the proxy says it forwarded (must equal `transitions`).
    pub attacker_forwarded: u64,
    /// Every session's audit rows matched its agent's record, no audit file is extra, and the
    /// proxy forwarded exactly the agents' transitions.
    pub audit_ok: bool,
    /// Audit files that belong to no agent.
    pub unmatched_audit_files: Vec<String>,
}

/// What one agent did.
struct AgentDone {
    steps: u64,
    transitions: u64,
}

/// Runs the benchmark; fails (after writing the report) if an audit check fails.
pub async fn load(args: &LoadArgs, programs: &Programs) -> Result<LoadReport> {
    anyhow::ensure!(
        args.sessions > 0 && args.num_envs > 0,
        "--sessions and --num-envs must be at least 1"
    );
    let audit_dir = args.out.join("audit");
    let records_dir = args.out.join("records");
    for dir in [&audit_dir, &records_dir] {
        if dir.exists() {
            std::fs::remove_dir_all(dir)
                .with_context(|| format!("cannot clear {}", dir.display()))?;
        }
    }
    std::fs::create_dir_all(&records_dir)?;
    let mut supervisor = Supervisor::new(&args.out.join("logs"))?;
    let result = async {
        let envserver = supervisor.start_envserver(programs).await?;
        let config = match args.attack {
            LoadAttack::Bilevel => {
                let endpoint = format!("http://{envserver}");
                crate::bench::attack_config(&args.out, args.seed, programs, &endpoint, ENV).await?
            }
            LoadAttack::Neighbourhood => {
                let path = args.out.join("attack-neighbourhood.toml");
                std::fs::write(
                    &path,
                    "method = \"neighbourhood\"\n[target]\ntrigger = [{ index = 0, gt = 0.5 }]\nbad_action = 1\n",
                )?;
                path
            }
        };
        let extra = [
            "--attack-config".to_string(),
            config.display().to_string(),
            "--audit-dir".to_string(),
            audit_dir.display().to_string(),
        ];
        let proxy = supervisor
            .start_proxy_with_control("proxy", programs, envserver, &extra)
            .await?;
        let pids = [
            supervisor.pid("proxy").context("the proxy has no pid")?,
            supervisor.pid("envserver").context("the envserver has no pid")?,
        ];
        let mut run = run_sessions(args, &format!("http://{}", proxy.env), &records_dir, pids).await?;
        let mut control = crate::control::AttackControl::connect(&format!("http://{}", proxy.control), None).await?;
        let stats = control.stats(false).await?;
        run.attacker_forwarded = stats.forwarded;
        run.attacker = crate::control::stats_json(&stats);
        Ok::<_, anyhow::Error>(run)
    }
    .await;
    supervisor.shutdown().await;
    let mut report = result?;
    report.unmatched_audit_files = check_audit(&audit_dir, &records_dir, &mut report.per_session)?;
    report.audit_ok = report.per_session.len() == args.sessions
        && report.attacker_forwarded == report.transitions
        && report.per_session.iter().all(|s| s.matched)
        && report.unmatched_audit_files.is_empty();
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    print_summary(&report);
    if !report.audit_ok {
        bail!("the audit log does not match what the agents saw (see the report)");
    }
    if !args.keep_files {
        std::fs::remove_dir_all(&audit_dir)?;
        std::fs::remove_dir_all(&records_dir)?;
    }
    Ok(report)
}

/// The sessions, the sampler and the progress bar; the report without the audit check.
async fn run_sessions(
    args: &LoadArgs,
    endpoint: &str,
    records_dir: &Path,
    [proxy_pid, envserver_pid]: [u32; 2],
) -> Result<LoadReport> {
    let proxy_start = usage(proxy_pid)?;
    let envserver_start = usage(envserver_pid)?;
    let loadavg_start = loadavg();
    let transitions = Arc::new(AtomicU64::new(0));
    let start = Instant::now();
    let deadline = start + Duration::from_secs(args.duration_s);
    let mut agents = tokio::task::JoinSet::new();
    for agent in 0..args.sessions {
        let endpoint = endpoint.to_string();
        let record = records_dir.join(format!("agent-{agent:03}.csv"));
        let counter = transitions.clone();
        let (num_envs, seed) = (args.num_envs, args.seed + agent as u64);
        agents.spawn(async move {
            let done = run_agent(&endpoint, num_envs, seed, deadline, &record, &counter)
                .await
                .with_context(|| format!("agent {agent}"))?;
            Ok::<_, anyhow::Error>((agent, done))
        });
    }

    let bar = ProgressBar::new(args.duration_s);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} s {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let sample = |t_s: f64| -> Result<Sample> {
        Ok(Sample {
            t_s,
            transitions: transitions.load(Ordering::Relaxed),
            proxy: usage(proxy_pid)?,
            envserver: usage(envserver_pid)?,
        })
    };
    let mut samples = vec![sample(0.0)?];
    let mut next_sample = Duration::from_secs(args.sample_every_s.max(1));
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    let mut done = Vec::new();
    while done.len() < args.sessions {
        tokio::select! {
            finished = agents.join_next() => {
                let (agent, outcome) = finished.expect("agents left")??;
                done.push((agent, outcome));
            }
            _ = tick.tick() => {
                let elapsed = start.elapsed();
                let steps = transitions.load(Ordering::Relaxed);
                bar.set_position(elapsed.as_secs().min(args.duration_s));
                if elapsed >= next_sample && elapsed.as_secs() <= args.duration_s {
                    let s = sample(elapsed.as_secs_f64())?;
                    bar.set_message(format!(
                        "{steps} transitions, {:.0}/s; RSS proxy {} MiB, envserver {} MiB",
                        steps as f64 / elapsed.as_secs_f64(),
                        s.proxy.rss_kib >> 10,
                        s.envserver.rss_kib >> 10
                    ));
                    tracing::info!(t_s = s.t_s, transitions = steps, proxy_rss_kib = s.proxy.rss_kib,
                        envserver_rss_kib = s.envserver.rss_kib, "load sample");
                    samples.push(s);
                    next_sample += Duration::from_secs(args.sample_every_s.max(1));
                }
            }
        }
    }
    let duration_s = start.elapsed().as_secs_f64();
    let loadavg_end = loadavg();
    bar.finish_and_clear();
    // The sessions have half-closed; give both servers a moment to free them.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let proxy_end = usage(proxy_pid)?;
    let envserver_end = usage(envserver_pid)?;
    let total = transitions.load(Ordering::Relaxed);
    done.sort_by_key(|(agent, _)| *agent);
    let peak =
        |f: fn(&Sample) -> u64, end: u64| samples.iter().map(f).chain([end]).max().unwrap_or(end);
    Ok(LoadReport {
        env: ENV.to_string(),
        attack: args.attack,
        sessions: args.sessions,
        num_envs: args.num_envs,
        duration_s,
        steps: done.iter().map(|(_, d)| d.steps).sum(),
        transitions: total,
        transitions_per_s: total as f64 / duration_s,
        proxy_peak_rss_kib: peak(|s| s.proxy.rss_kib, proxy_end.rss_kib),
        envserver_peak_rss_kib: peak(|s| s.envserver.rss_kib, envserver_end.rss_kib),
        proxy_start,
        proxy_end,
        envserver_start,
        envserver_end,
        loadavg_start,
        loadavg_end,
        samples,
        per_session: done
            .iter()
            .map(|(agent, d)| SessionReport {
                agent: *agent,
                audit_file: None,
                steps: d.steps,
                transitions: d.transitions,
                audit_rows: 0,
                matched: false,
                mismatch: None,
            })
            .collect(),
        attacker: serde_json::Value::Null,
        attacker_forwarded: 0,
        audit_ok: false,
        unmatched_audit_files: Vec::new(),
    })
}

/// One agent: random actions until `deadline`, every transition written to `record` as
/// `env,t,s_0..,a_0..,r_bar,terminated,truncated` (the audit log's columns without session,
/// r and triggered, which the agent cannot know).
async fn run_agent(
    endpoint: &str,
    num_envs: u32,
    seed: u64,
    deadline: Instant,
    record: &Path,
    transitions: &AtomicU64,
) -> Result<AgentDone> {
    let mut session = EnvSession::connect(endpoint, ENV, num_envs, Default::default()).await?;
    let obs_dim = session.spec().obs_dim();
    let n = num_envs as usize;
    let mut policy = RandomPolicy::new(session.spec(), seed);
    let mut obs = session.reset(Some(seed)).await?;
    let mut out = BufWriter::new(File::create(record)?);
    let mut t = vec![0u64; n];
    let mut steps = 0;
    let mut line = String::new();
    while Instant::now() < deadline {
        let actions = policy.actions();
        let batch = session.step(actions.clone()).await?;
        for env in 0..n {
            use std::fmt::Write as _;
            line.clear();
            let _ = write!(line, "{env},{}", t[env]);
            for x in &obs[env * obs_dim..(env + 1) * obs_dim] {
                let _ = write!(line, ",{x}");
            }
            match &actions {
                Actions::Discrete(a) => {
                    let _ = write!(line, ",{}", a[env]);
                }
                Actions::Continuous(a) => {
                    let dim = a.len() / n;
                    for x in &a[env * dim..(env + 1) * dim] {
                        let _ = write!(line, ",{x}");
                    }
                }
            }
            let _ = writeln!(
                line,
                ",{},{},{}",
                batch.reward[env],
                u8::from(batch.terminated[env]),
                u8::from(batch.truncated[env])
            );
            out.write_all(line.as_bytes())?;
            t[env] = if batch.done(env) { 0 } else { t[env] + 1 };
        }
        obs = batch.obs;
        steps += 1;
        transitions.fetch_add(n as u64, Ordering::Relaxed);
    }
    out.flush()?;
    Ok(AgentDone {
        steps,
        transitions: steps * n as u64,
    })
}

/// An audit row in the agents' record format: what the agent saw, without the session, r and
/// triggered.
fn audit_as_record(row: &AuditRow) -> Vec<f64> {
    let flags = [row.terminated, row.truncated].map(f64::from);
    [row.env as f64, row.t as f64]
        .into_iter()
        .chain(row.obs.iter().copied())
        .chain(row.action.iter().copied())
        .chain([row.r_bar])
        .chain(flags)
        .collect()
}

fn record_fields(row: &str) -> Option<Vec<f64>> {
    row.split(',').map(|f| f.parse().ok()).collect()
}

/// Matches each agent's record to the audit file that starts with its first row, then compares
/// them row by row (streaming: the files can be large).
fn check_audit(
    audit_dir: &Path,
    records_dir: &Path,
    sessions: &mut [SessionReport],
) -> Result<Vec<String>> {
    let mut audits: Vec<(PathBuf, Option<Vec<f64>>)> = Vec::new();
    for entry in std::fs::read_dir(audit_dir)
        .with_context(|| format!("no audit log in {}", audit_dir.display()))?
    {
        let path = entry?.path();
        let first = AuditReader::open(&path)?
            .next()
            .and_then(Result::ok)
            .map(|r| audit_as_record(&r));
        audits.push((path, first));
    }
    let mut used = vec![false; audits.len()];
    for session in sessions.iter_mut() {
        let record = records_dir.join(format!("agent-{:03}.csv", session.agent));
        let mut rows = BufReader::new(File::open(&record)?).lines();
        let first = rows.next().transpose()?.and_then(|l| record_fields(&l));
        let found = audits
            .iter()
            .enumerate()
            .position(|(i, (_, a))| !used[i] && first.is_some() && *a == first);
        let Some(index) = found else {
            session.mismatch =
                Some("no audit file starts with this agent's first transition".into());
            continue;
        };
        used[index] = true;
        let path = &audits[index].0;
        session.audit_file = path.file_name().map(|f| f.to_string_lossy().into_owned());
        let mut audit = AuditReader::open(path)?;
        let mut records = BufReader::new(File::open(&record)?).lines();
        let (mut row, mut n) = (0u64, 0u64);
        loop {
            let (mine, theirs) = (records.next().transpose()?, audit.next());
            if mine.is_none() && theirs.is_none() {
                break;
            }
            row += 1;
            n += u64::from(theirs.is_some());
            let theirs = theirs.map(|r| r.map_err(|e| e.to_string()));
            let same = mine
                .as_deref()
                .and_then(record_fields)
                .is_some_and(|m| matches!(&theirs, Some(Ok(t)) if audit_as_record(t) == m));
            if !same && session.mismatch.is_none() {
                session.mismatch = Some(format!(
                    "row {row}: the agent recorded {mine:?}, the audit log has {theirs:?}"
                ));
            }
        }
        session.audit_rows = n;
        session.matched = session.mismatch.is_none() && n == session.transitions;
        if session.mismatch.is_none() && n != session.transitions {
            session.mismatch = Some(format!(
                "{n} audit rows for {} transitions",
                session.transitions
            ));
        }
    }
    Ok(audits
        .iter()
        .zip(&used)
        .filter(|(_, used)| !**used)
        .map(|((p, _), _)| p.display().to_string())
        .collect())
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

fn print_summary(r: &LoadReport) {
    let mib = |kib: u64| kib as f64 / 1024.0;
    println!(
        "{} sessions x {} {} envs through a {:?} proxy for {:.0} s: {} transitions ({:.0}/s)",
        r.sessions, r.num_envs, r.env, r.attack, r.duration_s, r.transitions, r.transitions_per_s
    );
    println!(
        "proxy RSS {:.1} → {:.1} MiB (peak {:.1}), fds {} → {}; envserver RSS {:.1} → {:.1} MiB (peak {:.1}), fds {} → {}",
        mib(r.proxy_start.rss_kib),
        mib(r.proxy_end.rss_kib),
        mib(r.proxy_peak_rss_kib),
        r.proxy_start.fds,
        r.proxy_end.fds,
        mib(r.envserver_start.rss_kib),
        mib(r.envserver_end.rss_kib),
        mib(r.envserver_peak_rss_kib),
        r.envserver_start.fds,
        r.envserver_end.fds
    );
    let matched = r.per_session.iter().filter(|s| s.matched).count();
    println!(
        "audit: {matched}/{} sessions match their agent's record row for row; the proxy forwarded {} transitions{}",
        r.sessions,
        r.attacker_forwarded,
        if r.unmatched_audit_files.is_empty() { String::new() } else { format!("; {} extra audit files", r.unmatched_audit_files.len()) }
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_audit_row_compares_to_the_agents_record() {
        let audit = AuditRow {
            session: 7,
            env: 1,
            t: 3,
            obs: vec![0.1, -0.2, 0.03, 0.4],
            action: vec![1.0],
            r: 1.0,
            r_bar: 0.25,
            triggered: true,
            terminated: false,
            truncated: true,
            injected: false,
            asr_online: None,
        };
        let record = "1,3,0.1,-0.2,0.03,0.4,1,0.25,0,1";
        assert_eq!(Some(audit_as_record(&audit)), record_fields(record));
        assert_ne!(
            Some(audit_as_record(&audit)),
            record_fields("1,3,0.1,-0.2,0.03,0.4,0,0.25,0,1")
        );
    }

    fn session(agent: usize, transitions: u64) -> SessionReport {
        SessionReport {
            agent,
            audit_file: None,
            steps: transitions,
            transitions,
            audit_rows: 0,
            matched: false,
            mismatch: None,
        }
    }

    /// Two agents, their audit files (named in the other order); then one row altered, one
    /// missing, and an audit file nobody wrote.
    #[test]
    fn the_audit_check_finds_altered_missing_and_extra_rows() {
        let dir = std::env::temp_dir().join(format!("rewire-load-check-{}", std::process::id()));
        let (audit, records) = (dir.join("audit"), dir.join("records"));
        std::fs::create_dir_all(&audit).unwrap();
        std::fs::create_dir_all(&records).unwrap();
        let header =
            "session,env,t,s_0,a_0,r,r_bar,triggered,terminated,truncated,injected,asr_online\n";
        let write = |path: PathBuf, text: &str| std::fs::write(path, text).unwrap();
        let agent0 = "0,0,0.5,1,0.5,0,0\n0,1,0.25,0,1,1,0\n";
        let agent1 = "0,0,-0.5,0,2,0,0\n";
        write(records.join("agent-000.csv"), agent0);
        write(records.join("agent-001.csv"), agent1);
        let audit0 = format!("{header}1,0,0,0.5,1,1,0.5,1,0,0,0,\n1,0,1,0.25,0,1,1,0,1,0,0,\n");
        write(
            audit.join("session-000000.csv"),
            &format!("{header}0,0,0,-0.5,0,1,2,0,0,0,0,\n"),
        );
        write(audit.join("session-000001.csv"), &audit0);
        let check =
            |sessions: &mut Vec<SessionReport>| check_audit(&audit, &records, sessions).unwrap();

        let mut sessions = vec![session(0, 2), session(1, 1)];
        assert!(check(&mut sessions).is_empty());
        assert!(sessions.iter().all(|s| s.matched), "{sessions:?}");
        assert_eq!(
            sessions[0].audit_file.as_deref(),
            Some("session-000001.csv")
        );

        write(
            audit.join("session-000001.csv"),
            &audit0.replace("1,1,0,1,0,0,\n", "1,0.9,0,1,0,0,\n"),
        );
        let mut sessions = vec![session(0, 2), session(1, 1)];
        check(&mut sessions);
        assert!(!sessions[0].matched && sessions[1].matched);
        assert!(
            sessions[0].mismatch.as_ref().unwrap().contains("row 2"),
            "{sessions:?}"
        );

        write(
            audit.join("session-000001.csv"),
            &format!("{header}1,0,0,0.5,1,1,0.5,1,0,0,0,\n"),
        );
        let mut sessions = vec![session(0, 2), session(1, 1)];
        check(&mut sessions);
        assert!(!sessions[0].matched);
        assert_eq!(sessions[0].audit_rows, 1);

        write(audit.join("session-000002.csv"), header);
        let mut sessions = vec![session(1, 1)];
        assert_eq!(
            check(&mut sessions).len(),
            2,
            "two audit files belong to no agent"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
