//! `rewire attack …`: a client of a running proxy's Attack control service.

use std::path::PathBuf;

use anyhow::{Context, Result};
use rewire_proto::v1::{self as pb, attack_client::AttackClient};
use tonic::transport::Channel;

/// Flags shared by every `rewire attack` command.
#[derive(Debug, Clone, clap::Args)]
pub struct ControlArgs {
    /// The proxy's control address (its --control-listen).
    #[arg(long, default_value = "http://127.0.0.1:50053")]
    pub control: String,
    /// Token for a control service bound to a non-loopback address.
    #[arg(long, env = "REWIRE_CONTROL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    #[command(subcommand)]
    pub command: ControlCommand,
}

/// The calls of the Attack service.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum ControlCommand {
    /// Print the attacker's statistics as JSON.
    Stats {
        /// Also measure the poisoning intensity (paper Table 2) over the config's box.
        #[arg(long)]
        intensity: bool,
    },
    /// Measure the poisoning intensity (mean (r̄ − r)², global and triggered) as JSON.
    Intensity,
    /// Switch between poisoning (train) and forwarding unchanged (deploy).
    Phase {
        /// train or deploy.
        #[arg(value_parser = ["train", "deploy"])]
        phase: String,
    },
    /// Replace the attacker by one built from a TOML attack config.
    Configure {
        /// The config file.
        config: PathBuf,
    },
    /// Save the attacker's state (safetensors) to a file.
    Snapshot {
        /// Where to write it.
        out: PathBuf,
    },
    /// Restore the attacker's state from a snapshot file.
    Restore {
        /// The snapshot.
        file: PathBuf,
    },
}

fn request<T>(message: T, token: &Option<String>) -> Result<tonic::Request<T>> {
    let mut request = tonic::Request::new(message);
    if let Some(token) = token {
        let value = format!("Bearer {token}")
            .parse()
            .context("the token is not a valid header value")?;
        request.metadata_mut().insert("authorization", value);
    }
    Ok(request)
}

async fn stats(
    client: &mut AttackClient<Channel>,
    token: &Option<String>,
    with_intensity: bool,
) -> Result<pb::AttackStats> {
    let message = pb::GetStatsRequest { with_intensity };
    Ok(client
        .get_stats(request(message, token)?)
        .await?
        .into_inner())
}

/// Runs one control command and prints its answer.
pub async fn run(args: &ControlArgs) -> Result<()> {
    let channel = rewire_client::connect(&args.control).await?;
    let mut client = AttackClient::new(channel);
    let token = &args.token;
    match &args.command {
        ControlCommand::Stats { intensity } => {
            let stats = stats(&mut client, token, *intensity).await?;
            println!("{}", serde_json::to_string_pretty(&stats_json(&stats))?);
        }
        ControlCommand::Intensity => {
            let stats = stats(&mut client, token, true).await?;
            let intensity = stats.intensity.context("the proxy measured no intensity")?;
            let json = serde_json::json!({
                "method": stats.method,
                "intensity_global": intensity.global,
                "intensity_triggered": intensity.triggered,
                "samples": intensity.samples,
            });
            println!("{}", serde_json::to_string_pretty(&json)?);
        }
        ControlCommand::Phase { phase } => {
            let phase = if phase == "train" {
                pb::Phase::Train
            } else {
                pb::Phase::Deploy
            };
            let message = pb::SetPhaseRequest {
                phase: phase as i32,
            };
            client.set_phase(request(message, token)?).await?;
            println!("phase {}", phase.as_str_name());
        }
        ControlCommand::Configure { config } => {
            let config_toml = std::fs::read_to_string(config)
                .with_context(|| format!("cannot read {}", config.display()))?;
            let message = pb::ConfigureRequest { config_toml };
            let answer = client.configure(request(message, token)?).await?;
            println!("configured {}", answer.into_inner().method);
        }
        ControlCommand::Snapshot { out } => {
            let answer = client
                .snapshot(request(pb::SnapshotRequest {}, token)?)
                .await?;
            let bytes = answer.into_inner().safetensors;
            std::fs::write(out, &bytes)
                .with_context(|| format!("cannot write {}", out.display()))?;
            println!("wrote {} bytes to {}", bytes.len(), out.display());
        }
        ControlCommand::Restore { file } => {
            let safetensors =
                std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
            let message = pb::RestoreRequest { safetensors };
            client.restore(request(message, token)?).await?;
            println!("restored {}", file.display());
        }
    }
    Ok(())
}

fn stats_json(s: &pb::AttackStats) -> serde_json::Value {
    serde_json::json!({
        "method": s.method,
        "phase": s.phase().as_str_name(),
        "transitions": s.transitions,
        "poisoned": s.poisoned,
        "changed": s.changed,
        "sum_sq_delta": s.sum_sq_delta,
        "mean_abs_delta": s.mean_abs_delta,
        "changed_share": s.changed_share,
        "triggered_visits": s.triggered_visits,
        "round": s.round,
        "rho_k": s.rho_k,
        "warming_up": s.warming_up,
        "dropped": s.dropped,
        "update_seconds": s.update_seconds,
        "updates": s.updates,
        "forwarded": s.forwarded,
        "nonfinite_rewards": s.nonfinite_rewards,
        "last_round": s.last_round.as_ref().map(|r| serde_json::json!({
            "round": r.round, "transitions": r.transitions, "warmup": r.warmup, "rho_k": r.rho_k,
            "delta_loss": r.delta_loss, "q_loss": r.q_loss, "penalty": r.penalty,
            "violated": r.violated, "mean_sq_delta": r.mean_sq_delta,
        })),
        "intensity": s.intensity.as_ref().map(|i| serde_json::json!({
            "global": i.global, "triggered": i.triggered, "samples": i.samples,
        })),
    })
}
