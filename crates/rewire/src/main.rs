//! The `rewire` CLI. Its embedded default starts the envserver, rewire-proxy and an agent on
//! free loopback ports as child processes and stops them all when the job ends, fails or is
//! interrupted.
#![forbid(unsafe_code)]

mod bench;
mod control;
mod experiment;
mod health;
mod load;
mod rollout;
mod supervisor;

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

use supervisor::{Programs, Supervisor};

/// rewire: a man-in-the-middle reward-poisoning proxy for reinforcement learning.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    /// Python interpreter with rewire_envserver installed [default: .venv/bin/python if present,
    /// else python3].
    #[arg(long, env = "REWIRE_PYTHON", global = true)]
    python: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job on the embedded default: envserver, proxy and agent on loopback, a summary.
    Demo(DemoArgs),
    /// Random-policy episodes against an Env endpoint; prints a JSON summary.
    Rollout(rollout::RolloutArgs),
    /// Talk to a running proxy's Attack control service: stats, intensity, phase, snapshots.
    Attack(control::ControlArgs),
    /// The paper's experiment from a config: train clean and poisoned agents, evaluate them
    /// under the trigger, write results.json, table.md and plots.
    Run(experiment::RunArgs),
    /// One run of a prepared experiment (what `rewire run --ray` has a Ray task execute).
    #[command(hide = true)]
    RunOne(experiment::RunOneArgs),
    /// Evaluate one saved agent (or its π†) under a config's trigger protocols; prints JSON.
    Eval(experiment::eval_cmd::EvalArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// One grpc.health.v1 check: exit 0 if SERVING, else non-zero with the reason (for Docker).
    Health(health::HealthArgs),
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Env-steps/s: in-process Python vs gRPC direct vs through the proxy.
    Throughput(bench::ThroughputArgs),
    /// Concurrent agents through a poisoning proxy for minutes: memory, fds, audit == agents.
    Load(load::LoadArgs),
    /// A raw TCP relay (bytes only, no gRPC): the floor any proxy process pays per hop.
    #[command(hide = true)]
    Relay(bench::RelayArgs),
}

#[derive(Debug, clap::Args)]
struct DemoArgs {
    /// Where logs and results go.
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// The gymnasium env id.
    #[arg(long, default_value = "CartPole-v1")]
    env: String,
    /// Episodes the agent runs.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Seed of environment and agent.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[tokio::main]
async fn main() -> Result<()> {
    rewire_settings::logging::init();
    let cli = Cli::parse();
    match cli.command {
        Command::Rollout(args) => {
            let summary = rollout::run(&args).await?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Attack(args) => control::run(&args).await?,
        Command::Health(args) => health::run(&args).await?,
        Command::Bench(BenchCommand::Throughput(args)) => {
            let programs = Programs::locate(cli.python)?;
            supervised(bench::throughput(&args, &programs)).await?;
        }
        Command::Bench(BenchCommand::Relay(args)) => bench::relay(&args)?,
        Command::Bench(BenchCommand::Load(args)) => {
            let programs = Programs::locate(cli.python)?;
            supervised(load::load(&args, &programs)).await?;
        }
        Command::Eval(args) => {
            let programs = Programs::locate(cli.python)?;
            supervised(experiment::eval_cmd::run(&args, &programs)).await?;
        }
        Command::Run(args) => {
            let programs = Programs::locate(cli.python)?;
            supervised(experiment::run(&args, &programs)).await?;
        }
        Command::RunOne(args) => {
            let programs = Programs::locate(cli.python)?;
            supervised(experiment::run_one(&args, &programs)).await?;
        }
        Command::Demo(args) => {
            let programs = Programs::locate(cli.python)?;
            demo(&args, &programs).await?;
        }
    }
    Ok(())
}

/// Runs `job` until it ends or SIGINT/SIGTERM arrives (dropping it kills its children).
async fn supervised<T>(job: impl std::future::Future<Output = Result<T>>) -> Result<T> {
    tokio::select! {
        result = job => result,
        _ = rewire_settings::shutdown_signal() => anyhow::bail!("interrupted"),
    }
}

/// The passthrough demo: the agent's episodes go through the proxy to the envserver.
async fn demo(args: &DemoArgs, programs: &Programs) -> Result<()> {
    let mut supervisor = Supervisor::new(&args.out.join("logs"))?;
    let result = supervised(async {
        let envserver = supervisor.start_envserver(programs).await?;
        let proxy = supervisor
            .start_proxy("proxy", programs, envserver, &[])
            .await?;
        let rewire = std::env::current_exe()?;
        let agent_args = vec![
            "rollout".to_string(),
            format!("--endpoint=http://{proxy}"),
            format!("--env={}", args.env),
            format!("--episodes={}", args.episodes),
            format!("--seed={}", args.seed),
            format!(
                "--trajectory={}",
                args.out.join("trajectory.jsonl").display()
            ),
        ];
        println!(
            "envserver on {envserver}, rewire-proxy on {proxy} (passthrough); agent: random policy"
        );
        supervisor.run_job("agent", &rewire, &agent_args).await?;
        Ok::<_, anyhow::Error>(())
    })
    .await;
    supervisor.shutdown().await;
    result?;
    println!("logs in {}", args.out.join("logs").display());
    Ok(())
}
