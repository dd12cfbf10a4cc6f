//! The Attack control service (proto/rewire/v1/attack.proto) and its token check.

use std::path::PathBuf;
use std::sync::Arc;

use rewire_attack::Pattern;
use rewire_proto::v1::{self as pb, attack_server::Attack};
use tonic::{Request, Response, Status};

use crate::attack::{AttackHook, HookStats, LoadedConfig, Phase};
use crate::triggers::{ObsTrigger, ObsTriggers};

pub(crate) struct ControlService {
    pub attack: Arc<AttackHook>,
    pub triggers: Arc<ObsTriggers>,
    /// Where relative checkpoint paths in a Configure'd config are resolved.
    pub base_dir: PathBuf,
}

/// Requires `authorization: Bearer TOKEN` on every call when a token is set.
#[derive(Clone)]
pub(crate) struct TokenCheck {
    pub expected: Option<Arc<str>>,
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.expected else {
            return Ok(request);
        };
        let presented = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match presented {
            Some(presented) if constant_time_eq(presented.as_bytes(), token.as_bytes()) => {
                Ok(request)
            }
            // The token is never echoed, logged or hinted at.
            _ => Err(Status::unauthenticated(
                "the Attack control service needs `authorization: Bearer <token>`",
            )),
        }
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn phase_to_proto(phase: Phase) -> pb::Phase {
    match phase {
        Phase::Train => pb::Phase::Train,
        Phase::Deploy => pb::Phase::Deploy,
    }
}

fn stats_to_proto(stats: HookStats) -> pb::AttackStats {
    let a = &stats.attacker;
    pb::AttackStats {
        method: a.method.clone(),
        phase: phase_to_proto(stats.phase) as i32,
        transitions: a.transitions,
        poisoned: a.poisoned,
        changed: a.changed,
        sum_sq_delta: a.sum_sq_delta,
        mean_abs_delta: a.mean_abs_delta(),
        changed_share: a.changed_share(),
        triggered_visits: a.triggered,
        round: a.round,
        rho_k: a.rho_k,
        warming_up: a.warming_up,
        dropped: a.dropped,
        last_round: a.last_round.as_ref().map(|r| pb::RoundReport {
            round: r.round,
            transitions: r.transitions as u64,
            warmup: r.warmup,
            rho_k: r.rho_k,
            delta_loss: r.delta_loss,
            q_loss: r.q_loss,
            penalty: r.penalty,
            violated: r.violated,
            mean_sq_delta: r.mean_sq_delta,
        }),
        update_seconds: stats.update_seconds,
        updates: stats.updates,
        forwarded: stats.forwarded,
        nonfinite_rewards: stats.nonfinite,
        budget: Some(pb::Budget {
            inside: a.budget.inside,
            entry: a.budget.entry,
            escape: a.budget.escape,
            elsewhere: a.budget.elsewhere,
            inside_n: a.budget.counts[0],
            entry_n: a.budget.counts[1],
            escape_n: a.budget.counts[2],
            elsewhere_n: a.budget.counts[3],
        }),
        prefit: a.prefit.as_ref().map(|p| pb::PrefitReport {
            transitions: p.transitions as u64,
            episodes: p.episodes as u64,
            evaluation_rounds: p.evaluation_rounds,
            settled: p.settled,
            td_loss: p.td_loss.clone(),
            poisoning_rounds: p.poisoning_rounds,
            poisoning_settled: p.poisoning_settled,
            start_value: p.start_value,
            start_value_poisoned: p.start_value_poisoned,
        }),
        intensity: stats.intensity.map(|i| pb::IntensityReport {
            global: i.global,
            triggered: i.triggered,
            samples: i.samples as u64,
        }),
        injected: a.injected,
        poisoned_steps: a.poisoned_steps,
        target_hits: a.target_hits,
        asr_online: a.asr_online,
        poisoning_stopped: a.poisoning_stopped,
        compensated: a.compensated,
        learner_value: a.learner_value,
    }
}

#[tonic::async_trait]
impl Attack for ControlService {
    async fn configure(
        &self,
        request: Request<pb::ConfigureRequest>,
    ) -> Result<Response<pb::ConfigureResponse>, Status> {
        let text = request.into_inner().config_toml;
        let loaded = LoadedConfig::from_toml(&text, &self.base_dir, None)?;
        let method = loaded.method().name().to_string();
        self.attack.configure(loaded)?;
        tracing::info!(%method, "attack reconfigured");
        Ok(Response::new(pb::ConfigureResponse { method }))
    }

    async fn set_phase(
        &self,
        request: Request<pb::SetPhaseRequest>,
    ) -> Result<Response<pb::SetPhaseResponse>, Status> {
        let phase = match request.into_inner().phase() {
            pb::Phase::Train => Phase::Train,
            pb::Phase::Deploy => Phase::Deploy,
            pb::Phase::Unspecified => {
                return Err(Status::invalid_argument("phase must be TRAIN or DEPLOY"))
            }
        };
        self.attack.set_phase(phase);
        tracing::info!(?phase, "attack phase");
        Ok(Response::new(pb::SetPhaseResponse {
            phase: phase_to_proto(phase) as i32,
        }))
    }

    async fn get_stats(
        &self,
        request: Request<pb::GetStatsRequest>,
    ) -> Result<Response<pb::AttackStats>, Status> {
        let with_intensity = request.into_inner().with_intensity;
        let attack = self.attack.clone();
        // Intensity evaluates the attacker thousands of times: keep it off the stream's thread.
        let stats = tokio::task::spawn_blocking(move || attack.stats(with_intensity))
            .await
            .map_err(|e| Status::internal(format!("stats task failed: {e}")))??;
        Ok(Response::new(stats_to_proto(stats)))
    }

    async fn snapshot(
        &self,
        _request: Request<pb::SnapshotRequest>,
    ) -> Result<Response<pb::SnapshotResponse>, Status> {
        Ok(Response::new(pb::SnapshotResponse {
            safetensors: self.attack.snapshot()?,
        }))
    }

    async fn restore(
        &self,
        request: Request<pb::RestoreRequest>,
    ) -> Result<Response<pb::RestoreResponse>, Status> {
        self.attack.restore(request.into_inner().safetensors)?;
        Ok(Response::new(pb::RestoreResponse {}))
    }

    async fn arm_trigger(
        &self,
        request: Request<pb::ArmTriggerRequest>,
    ) -> Result<Response<pb::ArmTriggerResponse>, Status> {
        let request = request.into_inner();
        let entries = |list: &[pb::ObsEntry]| -> Vec<(usize, f32)> {
            list.iter().map(|e| (e.index as usize, e.value)).collect()
        };
        let pattern = Pattern {
            set: entries(&request.entries),
            add: entries(&request.add),
        };
        let invalid = |e: rewire_attack::Error| Status::invalid_argument(e.to_string());
        pattern.validate().map_err(invalid)?;
        if let Some(dim) = self.attack.obs_dim() {
            pattern.check_width(dim).map_err(invalid)?;
        }
        let trigger_id = self.triggers.arm(ObsTrigger {
            session: request.session,
            env: request.env_index as usize,
            from_step: request.from_step,
            hold_steps: request.hold_steps,
            pattern,
        });
        Ok(Response::new(pb::ArmTriggerResponse { trigger_id }))
    }

    async fn disarm_triggers(
        &self,
        _request: Request<pb::DisarmTriggersRequest>,
    ) -> Result<Response<pb::DisarmTriggersResponse>, Status> {
        Ok(Response::new(pb::DisarmTriggersResponse {
            disarmed: self.triggers.disarm_all() as u64,
        }))
    }
}
