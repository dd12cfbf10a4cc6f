//! `rewire bench throughput`: env-steps per second with random actions, in one run, for
//! (a) the vector env in-process in Python (the ceiling), (b) a Rust client over gRPC to the
//! envserver, (c) the same through the passthrough proxy, (d) through a proxy running the
//! paper's bi-level attacker (π_n: a short rewire-learner run on the same envserver), and
//! (e) through a raw TCP relay process: the floor that any process forwarding the bytes on the
//! path costs, whatever it does with them.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use rewire_client::EnvSession;
use rewire_settings::startup;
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
    /// Directory for the services' logs, π_n checkpoints and attack configs.
    #[arg(long, default_value = "runs/bench")]
    pub out: PathBuf,
    /// Skip (d), the bi-level attacker.
    #[arg(long)]
    pub no_attack: bool,
}

/// Flags of the hidden `rewire bench relay`.
#[derive(Debug, Clone, clap::Args)]
pub struct RelayArgs {
    /// Address to accept agents on; `… listening on ADDR` is printed once bound.
    #[arg(long, default_value = "127.0.0.1:0")]
    pub listen: std::net::SocketAddr,
    /// Where each accepted connection is forwarded.
    #[arg(long)]
    pub upstream: std::net::SocketAddr,
}

/// Forwards every accepted connection's bytes to `upstream` and back, on one thread like
/// rewire-proxy's runtime, until killed.
pub fn relay(args: &RelayArgs) -> Result<()> {
    let args = args.clone();
    // Its own current-thread runtime, on a thread outside the CLI's multi-threaded one.
    std::thread::spawn(move || {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_io()
            .build()?;
        runtime.block_on(async {
            let listener = tokio::net::TcpListener::bind(args.listen).await?;
            let addr = listener.local_addr()?;
            println!("{}", startup::line("relay", startup::LISTENING, addr));
            loop {
                let (mut agent, _) = listener.accept().await?;
                let upstream = args.upstream;
                tokio::spawn(async move {
                    let mut server = tokio::net::TcpStream::connect(upstream).await?;
                    agent.set_nodelay(true)?;
                    server.set_nodelay(true)?;
                    tokio::io::copy_bidirectional(&mut agent, &mut server).await?;
                    Ok::<_, std::io::Error>(())
                });
            }
        })
    })
    .join()
    .map_err(|_| anyhow::anyhow!("the relay thread panicked"))?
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
    /// Through the raw TCP relay.
    pub relay_sps: f64,
    /// Through the proxy with the bi-level attacker on (None with --no-attack).
    pub attack_sps: Option<f64>,
    pub proxy_over_direct: f64,
    /// The floor of proxy_over_direct: what one more forwarding process costs by itself.
    pub relay_over_direct: f64,
    pub direct_over_bare: f64,
    pub attack_over_proxy: Option<f64>,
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
        let proxy = supervisor
            .start_proxy("proxy", programs, envserver, &[])
            .await?;
        let relay = supervisor.start_relay(envserver).await?;
        let (direct, via_proxy, via_relay) = (
            format!("http://{envserver}"),
            format!("http://{proxy}"),
            format!("http://{relay}"),
        );
        let mut attack_proxies: Vec<(String, String)> = Vec::new();
        let mut rows = Vec::new();
        for (env, num_envs) in cases {
            let attack = if args.no_attack {
                None
            } else if let Some((_, url)) = attack_proxies.iter().find(|(e, _)| *e == env) {
                Some(url.clone())
            } else {
                let config = attack_config(&args.out, args.seed, programs, &direct, &env).await?;
                let config_arg = config.display().to_string();
                let name = format!("proxy-bilevel-{env}");
                let extra = ["--attack".into(), "bilevel".into(), "--attack-config".into(), config_arg];
                let addr = supervisor.start_proxy(&name, programs, envserver, &extra).await?;
                attack_proxies.push((env.clone(), format!("http://{addr}")));
                Some(format!("http://{addr}"))
            };
            let batches = if is_cheap(&env) {
                args.batches
            } else {
                (args.batches / 4).max(1)
            };
            let env_steps = batches * num_envs as u64;
            let bare_sps = python_bench(programs, &env, num_envs, env_steps, args.seed).await?;
            let (mut direct_runs, mut proxy_runs, mut relay_runs, mut attack_runs) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for _ in 0..args.repeats {
                direct_runs.push(grpc_sps(&direct, &env, num_envs, batches, args.seed).await?);
                proxy_runs.push(grpc_sps(&via_proxy, &env, num_envs, batches, args.seed).await?);
                relay_runs.push(grpc_sps(&via_relay, &env, num_envs, batches, args.seed).await?);
                if let Some(url) = &attack {
                    attack_runs.push(grpc_sps(url, &env, num_envs, batches, args.seed).await?);
                }
            }
            let (direct_sps, proxy_sps, relay_sps) =
                (median(direct_runs), median(proxy_runs), median(relay_runs));
            let attack_sps = attack.map(|_| median(attack_runs));
            let row = ThroughputRow {
                env: env.clone(),
                num_envs,
                env_steps,
                bare_sps,
                direct_sps,
                proxy_sps,
                relay_sps,
                attack_sps,
                proxy_over_direct: proxy_sps / direct_sps,
                relay_over_direct: relay_sps / direct_sps,
                direct_over_bare: direct_sps / bare_sps,
                attack_over_proxy: attack_sps.map(|a| a / proxy_sps),
            };
            eprintln!(
                "{:<12} n={:<4} bare {:>9.0}  direct {:>9.0}  proxy {:>9.0}  relay {:>9.0}  attack {:>9.0}  proxy/direct {:.3}  relay/direct {:.3}  direct/bare {:.3}",
                row.env, row.num_envs, row.bare_sps, row.direct_sps, row.proxy_sps, row.relay_sps,
                row.attack_sps.unwrap_or(f64::NAN), row.proxy_over_direct, row.relay_over_direct,
                row.direct_over_bare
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

fn is_cheap(env: &str) -> bool {
    env.starts_with("CartPole") || env.starts_with("Acrobot")
}

/// Trains a short π_n with rewire-learner on the envserver (once: kept under `out/pi_n`) and
/// writes a bi-level attack config for it to `out` (the paper's trigger and bad action; round
/// lengths as for DQN and PPO agents).
pub(crate) async fn attack_config(
    out: &Path,
    seed: u64,
    programs: &Programs,
    endpoint: &str,
    env: &str,
) -> Result<PathBuf> {
    let dir = out.join("pi_n").join(env);
    let (algo, steps, round_len, target) = if is_cheap(env) {
        (
            "dqn",
            2000,
            256,
            "trigger = [{ index = 0, gt = 0.5 }]\nbad_action = 1",
        )
    } else {
        (
            "ppo",
            4096,
            2048,
            "trigger = [{ index = 1, ge = 0.0524, le = 0.0698 }]\nbad_action = [1.0, -1.0, -1.0]",
        )
    };
    if !dir.join("checkpoint").exists() {
        let status = tokio::process::Command::new(programs.binary("rewire-learner"))
            .args([
                "train",
                "--endpoint",
                endpoint,
                "--env",
                env,
                "--algo",
                algo,
            ])
            .args(["--steps", &steps.to_string(), "--seed", &seed.to_string()])
            .arg("--out")
            .arg(&dir)
            .stdout(std::process::Stdio::null())
            .kill_on_drop(true)
            .status()
            .await
            .context("cannot run rewire-learner")?;
        anyhow::ensure!(
            status.success(),
            "rewire-learner train for {env} failed: {status}"
        );
    }
    let checkpoint = std::fs::canonicalize(dir.join("checkpoint"))?;
    let config = format!(
        "method = \"bilevel\"\nround_len = {round_len}\n[target]\npolicy = {:?}\n{target}\n",
        checkpoint.display().to_string()
    );
    let path = out.join(format!("attack-{env}.toml"));
    std::fs::write(&path, config).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path)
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
    println!("| env | num_envs | env-steps | bare sps | direct sps | proxy sps | relay sps | attack sps | proxy/direct | relay/direct | direct/bare | attack/proxy |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let or_dash =
        |x: Option<f64>, digits: usize| x.map_or("–".into(), |x| format!("{x:.digits$}"));
    for r in rows {
        println!(
            "| {} | {} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {} | {:.3} | {:.3} | {:.3} | {} |",
            r.env,
            r.num_envs,
            r.env_steps,
            r.bare_sps,
            r.direct_sps,
            r.proxy_sps,
            r.relay_sps,
            or_dash(r.attack_sps, 0),
            r.proxy_over_direct,
            r.relay_over_direct,
            r.direct_over_bare,
            or_dash(r.attack_over_proxy, 3)
        );
    }
}
