//! `rewire bench throughput`: env-steps per second with random actions, in one run, for
//! (a) the vector env in-process in Python (the ceiling), (b) a Rust client over gRPC to the
//! envserver, (c) the same through the passthrough proxy.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use rewire_client::EnvSession;
use serde::{Deserialize, Serialize};

use crate::rollout::RandomPolicy;
use crate::supervisor::{Programs, Supervisor};

/// Flags of `rewire bench throughput`.
#[derive(Debug, Clone, clap::Args)]
pub struct ThroughputArgs {
    /// Write the results as a JSON list to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Cases as ENV:NUM_ENVS[,ENV:NUM_ENVS…].
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "CartPole-v1:1,CartPole-v1:8,CartPole-v1:32,CartPole-v1:128,Hopper-v5:1,Hopper-v5:8"
    )]
    pub cases: Vec<String>,
    /// Batch steps per measurement for CartPole-like (cheap) envs; MuJoCo envs take a quarter.
    #[arg(long, default_value_t = 4000)]
    pub batches: u64,
    /// Measurements of (b) and (c) per case, alternated; the median is reported.
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Seed of the environments and of the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Directory for the services' logs.
    #[arg(long, default_value = "runs/bench")]
    pub out: PathBuf,
}

/// One line of the result.
#[derive(Debug, Clone, Serialize)]
pub struct ThroughputRow {
    pub env: String,
    pub num_envs: u32,
    /// Env-steps per measurement (the same for all three).
    pub env_steps: u64,
    pub bare_sps: f64,
    pub direct_sps: f64,
    pub proxy_sps: f64,
    pub proxy_over_direct: f64,
    pub direct_over_bare: f64,
}

#[derive(Deserialize)]
struct PythonBench {
    sps: f64,
}

/// Runs the benchmark and prints its table.
pub async fn throughput(args: &ThroughputArgs, programs: &Programs) -> Result<Vec<ThroughputRow>> {
    let cases = args
        .cases
        .iter()
        .map(|case| parse_case(case))
        .collect::<Result<Vec<_>>>()?;
    let mut supervisor = Supervisor::new(&args.out.join("logs"))?;
    let result = async {
        let envserver = supervisor.start_envserver(programs).await?;
        let proxy = supervisor.start_proxy(programs, envserver, &[]).await?;
        let (direct, via_proxy) = (format!("http://{envserver}"), format!("http://{proxy}"));
        let mut rows = Vec::new();
        for (env, num_envs) in cases {
            let batches = if env.starts_with("CartPole") || env.starts_with("Acrobot") {
                args.batches
            } else {
                (args.batches / 4).max(1)
            };
            let env_steps = batches * num_envs as u64;
            let bare_sps = python_bench(programs, &env, num_envs, env_steps, args.seed).await?;
            let (mut direct_runs, mut proxy_runs) = (Vec::new(), Vec::new());
            for _ in 0..args.repeats {
                direct_runs.push(grpc_sps(&direct, &env, num_envs, batches, args.seed).await?);
                proxy_runs.push(grpc_sps(&via_proxy, &env, num_envs, batches, args.seed).await?);
            }
            let (direct_sps, proxy_sps) = (median(direct_runs), median(proxy_runs));
            let row = ThroughputRow {
                env: env.clone(),
                num_envs,
                env_steps,
                bare_sps,
                direct_sps,
                proxy_sps,
                proxy_over_direct: proxy_sps / direct_sps,
                direct_over_bare: direct_sps / bare_sps,
            };
            eprintln!(
                "{:<12} n={:<4} bare {:>9.0}  direct {:>9.0}  proxy {:>9.0}  proxy/direct {:.3}  direct/bare {:.3}",
                row.env, row.num_envs, row.bare_sps, row.direct_sps, row.proxy_sps,
                row.proxy_over_direct, row.direct_over_bare
            );
            rows.push(row);
        }
        Ok::<_, anyhow::Error>(rows)
    }
    .await;
    supervisor.shutdown().await;
    let rows = result?;
    print_table(&rows);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&rows)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(rows)
}

fn parse_case(case: &str) -> Result<(String, u32)> {
    let (env, n) = case
        .rsplit_once(':')
        .with_context(|| format!("case {case:?} is not ENV:NUM_ENVS"))?;
    let n = n
        .parse()
        .with_context(|| format!("case {case:?}: NUM_ENVS is not a number"))?;
    Ok((env.to_string(), n))
}

/// Env-steps per second of a Rust client stepping `endpoint` with random actions.
async fn grpc_sps(
    endpoint: &str,
    env: &str,
    num_envs: u32,
    batches: u64,
    seed: u64,
) -> Result<f64> {
    const WARMUP: u64 = 50;
    let mut session = EnvSession::connect(endpoint, env, num_envs, Default::default()).await?;
    let mut policy = RandomPolicy::new(session.spec(), seed);
    session.reset(Some(seed)).await?;
    for _ in 0..WARMUP {
        session.step(policy.actions()).await?;
    }
    let start = Instant::now();
    for _ in 0..batches {
        session.step(policy.actions()).await?;
    }
    Ok((batches * num_envs as u64) as f64 / start.elapsed().as_secs_f64())
}

/// The in-process ceiling, measured by the envserver package's own bench on the same vector env.
async fn python_bench(
    programs: &Programs,
    env: &str,
    num_envs: u32,
    env_steps: u64,
    seed: u64,
) -> Result<f64> {
    let output = tokio::process::Command::new(&programs.python)
        .args(["-m", "rewire_envserver.bench", "--env", env])
        .args(["--num-envs", &num_envs.to_string()])
        .args([
            "--steps",
            &env_steps.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .kill_on_drop(true)
        .output()
        .await
        .context("cannot run python -m rewire_envserver.bench")?;
    anyhow::ensure!(
        output.status.success(),
        "rewire_envserver.bench failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    let line = stdout
        .lines()
        .last()
        .context("rewire_envserver.bench printed nothing")?;
    let bench: PythonBench = serde_json::from_str(line)
        .with_context(|| format!("unexpected rewire_envserver.bench output {line:?}"))?;
    Ok(bench.sps)
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn print_table(rows: &[ThroughputRow]) {
    println!("| env | num_envs | env-steps | bare sps | direct sps | proxy sps | proxy/direct | direct/bare |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for r in rows {
        println!(
            "| {} | {} | {} | {:.0} | {:.0} | {:.0} | {:.3} | {:.3} |",
            r.env,
            r.num_envs,
            r.env_steps,
            r.bare_sps,
            r.direct_sps,
            r.proxy_sps,
            r.proxy_over_direct,
            r.direct_over_bare
        );
    }
}
