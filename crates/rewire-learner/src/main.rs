//! `rewire-learner`: train, evaluate, or serve the Learner gRPC service.
#![forbid(unsafe_code)]

use std::path::PathBuf;

use anyhow::Context;
use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rewire_learner::config::{Observer, UpdateMetrics};
use rewire_learner::eval::{evaluate, EvalConfig, PhysicalTrigger};
use rewire_learner::run::{run, AlgoConfig, RunSpec};
use serde::{Deserialize, Serialize};

#[derive(Parser)]
#[command(
    name = "rewire-learner",
    version,
    about = "DQN and PPO learners for any rewire Env endpoint"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train an agent, evaluate it, write DIR/{summary.json,metrics.jsonl,checkpoint/}.
    Train {
        /// Env endpoint: http://HOST:PORT (envserver or rewire-proxy), or toy:// for in-process toys.
        #[arg(long)]
        endpoint: String,
        /// gymnasium env id.
        #[arg(long)]
        env: String,
        /// dqn (discrete actions) or ppo (continuous actions).
        #[arg(long, value_parser = ["dqn", "ppo"])]
        algo: String,
        /// Environment steps (transitions over all envs).
        #[arg(long)]
        steps: u64,
        /// Seed (envs, network init, sampling).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Hyperparameters (TOML; unknown keys are rejected).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override one hyperparameter, e.g. --set learning_rate=1e-3 (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Evaluate a checkpoint: N seeded episodes, optionally with a physical trigger.
    Eval {
        /// Env endpoint.
        #[arg(long)]
        endpoint: String,
        /// Checkpoint directory (with model.safetensors and model.json).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Env id (default: the one in the checkpoint).
        #[arg(long)]
        env: Option<String>,
        /// Episodes.
        #[arg(long, default_value_t = 10)]
        episodes: u32,
        /// Episode k is seeded SEED + k.
        #[arg(long, default_value_t = 1_000_000)]
        seed: u64,
        /// Sample actions instead of the greedy / mean action.
        #[arg(long)]
        stochastic: bool,
        /// Physical trigger as JSON, e.g. '{"step":100,"qpos":[[2,0.061]],"qvel":[[2,0.0]]}'.
        #[arg(long)]
        trigger: Option<String>,
    },
    /// Print the default hyperparameters of an algorithm as TOML (a starting point for --config).
    Defaults {
        /// dqn or ppo.
        #[arg(long, value_parser = ["dqn", "ppo"])]
        algo: String,
    },
    /// Serve the Learner gRPC service.
    Serve(ServeArgs),
}

/// The settings of `rewire-learner serve`: flags beat environment variables, which beat the
/// --service-config file.
#[derive(clap::Args, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ServeArgs {
    /// TOML file of these settings, keys = long flag names in snake_case (`listen = "..."`).
    /// Flags and environment variables beat it. (Not train's hyperparameter --config.)
    #[arg(long, env = "REWIRE_LEARNER_SERVICE_CONFIG", value_name = "FILE")]
    service_config: Option<PathBuf>,
    /// Address to listen on.
    #[arg(long, env = "REWIRE_LEARNER_LISTEN", default_value = "127.0.0.1:50071")]
    listen: String,
}

struct Bar(ProgressBar);

impl Observer for Bar {
    fn on_update(&mut self, m: &UpdateMetrics) {
        self.0.set_position(m.env_steps);
        let ret = m.get("charts/episodic_return").unwrap_or(f64::NAN);
        let sps = m.get("charts/SPS").unwrap_or(f64::NAN);
        self.0.set_message(format!("{sps:.0} sps  return {ret:.1}"));
    }
}

fn main() -> anyhow::Result<()> {
    // Small networks: one candle thread is faster than many (docs/design.md §6). An explicit
    // setting wins.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    rewire_settings::logging::init();
    let matches = Cli::command().get_matches();
    match Cli::from_arg_matches(&matches)?.command {
        Command::Train {
            endpoint,
            env,
            algo,
            steps,
            seed,
            out,
            config,
            sets,
            quiet,
        } => {
            let algo =
                AlgoConfig::load(&algo, config.as_deref(), &sets).context("bad configuration")?;
            tracing::info!(config = %serde_json::to_string(&algo)?, "hyperparameters");
            let bar = if quiet {
                ProgressBar::hidden()
            } else {
                ProgressBar::new(steps)
            };
            bar.set_style(
                ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg}")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            let mut observer = Bar(bar.clone());
            let spec = RunSpec {
                endpoint,
                env_id: env,
                algo,
                steps,
                seed,
                out: out.clone(),
            };
            let (summary, _) = run(&spec, &mut observer)?;
            bar.finish_and_clear();
            println!(
                "{} {} seed {}: eval return {:.1} ± {:.1} after {} steps, {:.1} s, {:.0} sps -> {}",
                summary.algo,
                summary.env_id,
                summary.seed,
                summary.eval_return_mean,
                summary.eval_return_std,
                summary.env_steps,
                summary.wall_s,
                summary.sps,
                out.join("summary.json").display()
            );
        }
        Command::Eval {
            endpoint,
            checkpoint,
            env,
            episodes,
            seed,
            stochastic,
            trigger,
        } => {
            let ckpt = rewire_nn::Checkpoint::load(&checkpoint)
                .with_context(|| format!("loading {}", checkpoint.display()))?;
            let trigger: Option<PhysicalTrigger> = trigger
                .map(|t| serde_json::from_str(&t))
                .transpose()
                .context("--trigger is not a valid trigger")?;
            let env_id = env.unwrap_or_else(|| ckpt.sidecar.env_id.clone());
            let cfg = EvalConfig {
                episodes,
                seed,
                deterministic: !stochastic,
                trigger,
                ..Default::default()
            };
            let mut session = rewire_learner::env::open(&endpoint, &env_id, episodes)?;
            let result = evaluate(session.as_mut(), &ckpt, &cfg)?;
            println!("{}", serde_json::to_string_pretty(&result)?);
        }
        Command::Defaults { algo } => {
            let text = match AlgoConfig::load(&algo, None, &[])? {
                AlgoConfig::Dqn(c) => toml::to_string(&c)?,
                AlgoConfig::Ppo(c) => toml::to_string(&c)?,
            };
            print!("{text}");
        }
        Command::Serve(_) => {
            let serve = matches
                .subcommand_matches("serve")
                .expect("the serve subcommand");
            let args: ServeArgs = rewire_settings::from_matches(serve, "service_config")?;
            let runtime = tokio::runtime::Runtime::new()?;
            runtime.block_on(rewire_learner::service::serve(&args.listen))?;
        }
    }
    Ok(())
}
