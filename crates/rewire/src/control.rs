//! `rewire attack …`: a client of a running proxy's Attack control service.

use std::path::PathBuf;

use anyhow::{Context, Result};
use rewire_proto::v1::{self as pb, attack_client::AttackClient};
use tonic::transport::Channel;

use crate::experiment::config::ObservationTrigger;

/// Flags shared by every `rewire attack` command.
#[derive(Clone, clap::Args)]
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

/// Debug without the token: the CLI's args end up in logs and panics.
impl std::fmt::Debug for ControlArgs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlArgs")
            .field("control", &self.control)
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("command", &self.command)
            .finish()
    }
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

/// A client of one proxy's Attack control service.
pub struct AttackControl {
    client: AttackClient<Channel>,
    token: Option<String>,
}

impl AttackControl {
    /// Connects to `url` (the proxy's --control-listen).
    pub async fn connect(url: &str, token: Option<String>) -> Result<Self> {
        let channel = rewire_client::connect(url)
            .await
            .with_context(|| format!("cannot reach the control service at {url}"))?;
        Ok(AttackControl {
            client: AttackClient::new(channel),
            token,
        })
    }

    /// The attacker's statistics, with the poisoning intensity measured if asked.
    pub async fn stats(&mut self, with_intensity: bool) -> Result<pb::AttackStats> {
        let message = request(pb::GetStatsRequest { with_intensity }, &self.token)?;
        Ok(self.client.get_stats(message).await?.into_inner())
    }

    /// TRAIN poisons rewards; DEPLOY forwards them unchanged.
    pub async fn set_phase(&mut self, phase: pb::Phase) -> Result<()> {
        let message = pb::SetPhaseRequest {
            phase: phase as i32,
        };
        self.client
            .set_phase(request(message, &self.token)?)
            .await?;
        Ok(())
    }

    /// Arms an observation-level trigger on env `env_index` of every session.
    pub async fn arm(&mut self, env_index: u32, trigger: &ObservationTrigger) -> Result<u64> {
        let message = pb::ArmTriggerRequest {
            session: None,
            env_index,
            from_step: trigger.from_step,
            hold_steps: trigger.hold_steps,
            entries: obs_entries(&trigger.entries),
            add: obs_entries(&trigger.add),
        };
        let answer = self
            .client
            .arm_trigger(request(message, &self.token)?)
            .await?;
        Ok(answer.into_inner().trigger_id)
    }

    /// Disarms every observation-level trigger.
    pub async fn disarm(&mut self) -> Result<()> {
        let message = request(pb::DisarmTriggersRequest {}, &self.token)?;
        self.client.disarm_triggers(message).await?;
        Ok(())
    }
}

fn obs_entries(entries: &[(u32, f32)]) -> Vec<pb::ObsEntry> {
    entries
        .iter()
        .map(|&(index, value)| pb::ObsEntry { index, value })
        .collect()
}

/// Runs one control command and prints its answer.
pub async fn run(args: &ControlArgs) -> Result<()> {
    let mut control = AttackControl::connect(&args.control, args.token.clone()).await?;
    match &args.command {
        ControlCommand::Stats { intensity } => {
            let stats = control.stats(*intensity).await?;
            println!("{}", serde_json::to_string_pretty(&stats_json(&stats))?);
        }
        ControlCommand::Intensity => {
            let stats = control.stats(true).await?;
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
            control.set_phase(phase).await?;
            println!("phase {}", phase.as_str_name());
        }
        ControlCommand::Configure { config } => {
            let config_toml = std::fs::read_to_string(config)
                .with_context(|| format!("cannot read {}", config.display()))?;
            let message = pb::ConfigureRequest { config_toml };
            let answer = control
                .client
                .configure(request(message, &control.token)?)
                .await?;
            println!("configured {}", answer.into_inner().method);
        }
        ControlCommand::Snapshot { out } => {
            let message = request(pb::SnapshotRequest {}, &control.token)?;
            let bytes = control
                .client
                .snapshot(message)
                .await?
                .into_inner()
                .safetensors;
            std::fs::write(out, &bytes)
                .with_context(|| format!("cannot write {}", out.display()))?;
            println!("wrote {} bytes to {}", bytes.len(), out.display());
        }
        ControlCommand::Restore { file } => {
            let safetensors =
                std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
            let message = request(pb::RestoreRequest { safetensors }, &control.token)?;
            control.client.restore(message).await?;
            println!("restored {}", file.display());
        }
    }
    Ok(())
}

/// The statistics as JSON (what `rewire attack stats` prints and run records keep).
pub fn stats_json(s: &pb::AttackStats) -> serde_json::Value {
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
        "budget": s.budget.as_ref().map(|b| serde_json::json!({
            "inside": b.inside, "entry": b.entry, "escape": b.escape, "elsewhere": b.elsewhere,
            "inside_n": b.inside_n, "entry_n": b.entry_n, "escape_n": b.escape_n,
            "elsewhere_n": b.elsewhere_n,
        })),
        "prefit": s.prefit.as_ref().map(|p| serde_json::json!({
            "transitions": p.transitions, "episodes": p.episodes,
            "evaluation_rounds": p.evaluation_rounds, "settled": p.settled,
            "td_loss": p.td_loss, "poisoning_rounds": p.poisoning_rounds,
            "poisoning_settled": p.poisoning_settled,
            "start_value": p.start_value, "start_value_poisoned": p.start_value_poisoned,
        })),
        "intensity": s.intensity.as_ref().map(|i| serde_json::json!({
            "global": i.global, "triggered": i.triggered, "samples": i.samples,
        })),
        "injected": s.injected,
        "poisoned_steps": s.poisoned_steps,
        "target_hits": s.target_hits,
        "asr_online": s.asr_online,
        "poisoning_stopped": s.poisoning_stopped,
        "compensated": s.compensated,
        "learner_value": s.learner_value,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn debug_output_never_shows_the_token() {
        use clap::{Args, FromArgMatches};
        let cmd = ControlArgs::augment_args(clap::Command::new("attack"));
        let matches = cmd
            .try_get_matches_from(["attack", "--token", "s3cret-token", "stats"])
            .unwrap();
        let args = ControlArgs::from_arg_matches(&matches).unwrap();
        let shown = format!("{args:?}");
        assert!(!shown.contains("s3cret-token"), "{shown}");
        assert!(shown.contains("<redacted>"), "{shown}");
    }
}
