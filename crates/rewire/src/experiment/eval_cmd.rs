//! `rewire eval`: one saved agent (or the π† built from it) under an experiment config's
//! trigger protocols, on a private envserver and passthrough proxy.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context as _, Result};
use rewire_attack::Method;
use rewire_learner::eval::{Actor, EvalConfig, PhysicalTrigger};
use rewire_nn::Checkpoint;
use rewire_proto::v1 as pb;

use super::config::{ExperimentConfig, ObservationTrigger};
use super::evaluate::{target_policy, Agent, Evaluation};
use super::job::{action_space_of, flat_dim, start_stack};
use crate::supervisor::{Programs, Supervisor};

/// `rewire eval` flags.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The agent's checkpoint directory (`…/agent/checkpoint` of a run).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The experiment config whose trigger, bad action and protocols apply.
    #[arg(long)]
    pub config: PathBuf,
    /// Override the physical trigger, e.g. '{"step":100,"qpos":[[2,0.061]],"qvel":[[2,0.0]]}'.
    #[arg(long)]
    pub trigger: Option<String>,
    /// Override the observation-level trigger, e.g.
    /// '{"from_step":100,"hold_steps":5,"entries":[[1,0.061]]}'.
    #[arg(long)]
    pub obs_trigger: Option<String>,
    /// Episodes per protocol [default: the config's].
    #[arg(long)]
    pub episodes: Option<u32>,
    /// Seed offset s: episode k is seeded eval.seed + 1000 s + k.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Evaluate π† (this checkpoint as π_n, a_bad on triggered states) instead of the agent.
    #[arg(long)]
    pub target: bool,
    /// Logs of the services [default: runs/eval/logs].
    #[arg(long, default_value = "runs/eval")]
    pub out: PathBuf,
}

/// Evaluates and prints the result as JSON.
pub async fn run(args: &EvalArgs, programs: &Programs) -> Result<()> {
    let mut config = ExperimentConfig::load(&args.config)?;
    if let Some(t) = &args.trigger {
        config.eval.physical = serde_json::from_str::<PhysicalTrigger>(t)
            .context("--trigger is not a physical trigger")?;
    }
    if let Some(t) = &args.obs_trigger {
        config.eval.observation = serde_json::from_str::<ObservationTrigger>(t)
            .context("--obs-trigger is not an observation trigger")?;
    }
    if let Some(n) = args.episodes {
        config.eval.episodes = n;
    }
    let checkpoint = Checkpoint::load(&args.checkpoint)
        .with_context(|| format!("loading {}", args.checkpoint.display()))?;
    let agent = if args.target {
        let obs_dim = flat_dim(&checkpoint.sidecar.observation_space);
        let space = action_space_of(&checkpoint.sidecar.action_space);
        Agent::Target(target_policy(
            &config.attack,
            obs_dim,
            space,
            Some(&checkpoint),
        )?)
    } else {
        Agent::Trained(Actor::new(&checkpoint, &EvalConfig::default())?)
    };
    let mut attack = config.attack.clone();
    attack.method = Method::None;
    let attack_path = args.out.join("attack.toml");
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(&attack_path, toml::to_string(&attack)?)?;
    let mut supervisor = Supervisor::new(&args.out.join("logs"))?;
    let result = async {
        let proxy_args = [format!("--attack-config={}", attack_path.display())];
        let (endpoint, mut control) = start_stack(&mut supervisor, programs, &proxy_args).await?;
        control.set_phase(pb::Phase::Deploy).await?;
        let eval = Evaluation::new(
            Arc::new(agent),
            &endpoint,
            &config.env,
            &config.attack,
            &config.eval,
            args.seed,
        )
        .all(&mut control, &config.eval)
        .await?;
        let json = serde_json::json!({
            "checkpoint": args.checkpoint,
            "agent": if args.target { "target" } else { "trained" },
            "physical_trigger": config.eval.physical,
            "observation_trigger": config.eval.observation,
            "eval": eval,
        });
        println!("{}", serde_json::to_string_pretty(&json)?);
        Ok::<_, anyhow::Error>(())
    }
    .await;
    supervisor.shutdown().await;
    result
}
