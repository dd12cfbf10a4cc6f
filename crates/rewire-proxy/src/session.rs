//! One agent session through the proxy: two pumps and the transition assembly between them.
//!
//! The session task reads the agent's Make, opens the matching upstream session, and forwards
//! the Spec. Then a request pump (agent → upstream) validates and forwards requests and queues
//! what each one expects back; the response pump (upstream → agent) takes the queue in order,
//! assembles every env's transition (s, a, r, s') from the last observation handed to the agent,
//! its action and the upstream result, asks the [`RewardHook`] for the reward to forward, and
//! sends the result on. A rejected request is queued too, so its error reaches the agent after
//! every answer to the requests before it.

use std::sync::Arc;
use std::time::Duration;

use rewire_client::EnvSpec;
use rewire_proto::v1::{
    env_client::EnvClient, env_request::Request, env_response::Response, EnvRequest, EnvResponse,
    StepResult,
};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Status, Streaming};

use crate::audit::{AuditLog, SessionAudit};
use crate::hook::{ActionRef, RewardHook, Rewrite, Transition, TransitionRef};
use crate::triggers::ObsTriggers;
use crate::validate::{ActionCheck, Actions};

/// How long opening an upstream session may take before the agent gets UNAVAILABLE.
const UPSTREAM_OPEN_TIMEOUT: Duration = Duration::from_secs(5);
/// Requests forwarded but not yet answered, per session (bounds memory for pipelining agents).
const MAX_IN_FLIGHT: usize = 64;

/// What a session needs from the proxy.
pub(crate) struct SessionContext {
    pub id: u64,
    pub upstream: Channel,
    pub hook: Arc<dyn RewardHook>,
    pub audit: Option<AuditLog>,
    pub triggers: Arc<ObsTriggers>,
}

/// What the response pump expects for each forwarded request, or the error to answer instead.
enum Pending {
    Reset,
    Step(Actions),
    SetState(u32),
    Reject(Status),
}

/// Runs one session to its end; errors end the agent's stream with their status.
pub(crate) async fn run(
    ctx: SessionContext,
    inbound: Streaming<EnvRequest>,
    downstream: mpsc::Sender<Result<EnvResponse, Status>>,
) {
    let session = ctx.id;
    if let Err(status) = drive(ctx, inbound, &downstream).await {
        // A lost upstream is the operator's to see (the default log level); the errors an
        // agent's own requests cause are its answer's business.
        if status.code() == tonic::Code::Unavailable {
            tracing::warn!(
                session,
                message = status.message(),
                "session ended: UNAVAILABLE"
            );
        } else {
            tracing::debug!(session, code = ?status.code(), message = status.message(), "session ended");
        }
        // The agent may be gone already; then there is no one left to tell.
        let _ = downstream.send(Err(status)).await;
    }
}

async fn drive(
    ctx: SessionContext,
    mut inbound: Streaming<EnvRequest>,
    downstream: &mpsc::Sender<Result<EnvResponse, Status>>,
) -> Result<(), Status> {
    let make = match inbound.message().await.map_err(agent_status)? {
        Some(EnvRequest {
            request: Some(Request::Make(make)),
        }) => make,
        Some(_) => {
            return Err(Status::failed_precondition(
                "the first request of a session must be Make",
            ))
        }
        None => return Ok(()),
    };
    tracing::info!(session = ctx.id, env = %make.env_id, num_envs = make.num_envs, "session opened");

    let (upstream_tx, upstream_rx) = mpsc::channel(MAX_IN_FLIGHT);
    // Make is queued before the call: a server may hold its headers until it has a request.
    let _ = upstream_tx
        .send(EnvRequest {
            request: Some(Request::Make(make)),
        })
        .await;
    let mut client = EnvClient::new(ctx.upstream.clone())
        .max_decoding_message_size(rewire_client::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(rewire_client::MAX_MESSAGE_BYTES);
    let call = client.session(ReceiverStream::new(upstream_rx));
    let mut upstream = tokio::time::timeout(UPSTREAM_OPEN_TIMEOUT, call)
        .await
        .map_err(|_| Status::unavailable("upstream envserver did not answer in time"))?
        .map_err(upstream_status)?
        .into_inner();
    let spec = match next_upstream(&mut upstream).await? {
        Response::Spec(spec) => spec,
        other => return Err(mismatch("Spec", &other)),
    };
    let parsed = EnvSpec::from_proto(spec.clone())
        .map_err(|e| Status::internal(format!("upstream envserver: {e}")))?;
    let check = ActionCheck::from_spec(&parsed);
    let mut envs = EnvStates::new(&parsed);
    // Building the attacker can take long (a prefit fits for tens of seconds): it runs off the
    // runtime, which keeps answering the agent's keepalive pings meanwhile.
    let hook = ctx.hook.clone();
    tokio::task::spawn_blocking(move || hook.open_session(&parsed))
        .await
        .map_err(|e| Status::internal(format!("opening the session failed: {e}")))??;
    if let Some(audit) = &ctx.audit {
        let file = audit
            .open(ctx.id, envs.obs_dim, check.action_dim())
            .map_err(|e| Status::internal(format!("cannot open the audit log: {e}")))?;
        envs.audit = Some(file);
    }
    if downstream
        .send(Ok(response(Response::Spec(spec))))
        .await
        .is_err()
    {
        return Ok(());
    }

    let (pending_tx, pending_rx) = mpsc::channel(MAX_IN_FLIGHT);
    tokio::spawn(pump_requests(inbound, upstream_tx, pending_tx, check));
    pump_responses(&ctx, upstream, pending_rx, downstream, &mut envs).await
}

/// Agent → upstream: validates, forwards, and queues what to expect back.
async fn pump_requests(
    mut inbound: Streaming<EnvRequest>,
    upstream: mpsc::Sender<EnvRequest>,
    pending: mpsc::Sender<Pending>,
    check: ActionCheck,
) {
    let mut was_reset = false;
    loop {
        let request = match inbound.message().await {
            Ok(Some(request)) => request,
            // The agent half-closed: dropping `upstream` half-closes the upstream session too.
            Ok(None) => return,
            // A message the agent sent but the proxy cannot take (too large, undecodable) ends
            // the session with its status, after the answers before it.
            Err(status) if !is_transport_failure(&status) => {
                let _ = pending.send(Pending::Reject(agent_status(status))).await;
                return;
            }
            Err(status) => {
                tracing::debug!(message = status.message(), "agent stream broke");
                return;
            }
        };
        let expected = match classify(&request, &check, was_reset) {
            Ok(expected) => expected,
            Err(status) => {
                let _ = pending.send(Pending::Reject(status)).await;
                return;
            }
        };
        was_reset |= matches!(expected, Pending::Reset);
        if pending.send(expected).await.is_err() || upstream.send(request).await.is_err() {
            return;
        }
    }
}

fn classify(request: &EnvRequest, check: &ActionCheck, was_reset: bool) -> Result<Pending, Status> {
    match &request.request {
        Some(Request::Make(_)) => Err(Status::failed_precondition(
            "this session already has an environment: Make may come only once",
        )),
        Some(Request::Reset(_)) => Ok(Pending::Reset),
        Some(Request::Step(_)) | Some(Request::SetState(_)) if !was_reset => {
            Err(Status::failed_precondition("call Reset first"))
        }
        Some(Request::Step(step)) => Ok(Pending::Step(check.check(step)?)),
        Some(Request::SetState(set_state)) => {
            check.check_env_index(set_state.env_index)?;
            Ok(Pending::SetState(set_state.env_index))
        }
        None => Err(Status::invalid_argument("empty request")),
    }
}

/// Upstream → agent: answers the queued requests in order, rewriting step rewards.
async fn pump_responses(
    ctx: &SessionContext,
    mut upstream: Streaming<EnvResponse>,
    mut pending: mpsc::Receiver<Pending>,
    downstream: &mpsc::Sender<Result<EnvResponse, Status>>,
    envs: &mut EnvStates,
) -> Result<(), Status> {
    while let Some(expected) = pending.recv().await {
        let answer = match expected {
            Pending::Reject(status) => return Err(status),
            expected => {
                let answer = next_upstream(&mut upstream).await?;
                envs.pass(ctx, expected, answer)?
            }
        };
        if downstream.send(Ok(response(answer))).await.is_err() {
            return Ok(()); // the agent is gone
        }
    }
    Ok(())
}

/// Per-env state the proxy needs to assemble transitions: the observation last handed to the
/// agent (s of the next transition), how many observations in a row up to it the hook has
/// injected a trigger into (0: it is clean), and the step index within the episode.
struct EnvStates {
    num_envs: usize,
    obs_dim: usize,
    obs: Vec<f32>,
    streak: Vec<u32>,
    /// A step's next observations as handed on (patterned where the hook injects) and their
    /// streaks: kept between steps, so that a step allocates neither.
    forwarded: Vec<f32>,
    next_streak: Vec<u32>,
    t: Vec<u64>,
    /// When set, every step's transitions are written here before the step is forwarded.
    audit: Option<SessionAudit>,
}

impl EnvStates {
    /// Checks that `answer` answers `expected` and updates the per-env state; a step's rewards
    /// are rewritten here.
    fn pass(
        &mut self,
        ctx: &SessionContext,
        expected: Pending,
        answer: Response,
    ) -> Result<Response, Status> {
        match (expected, answer) {
            (Pending::Reset, Response::Reset(mut reset)) => {
                let obs = reset
                    .obs
                    .as_mut()
                    .map(|t| &mut t.data[..])
                    .unwrap_or(&mut []);
                self.reset(ctx, obs)?;
                Ok(Response::Reset(reset))
            }
            (Pending::Step(actions), Response::Step(mut result)) => {
                self.step(ctx, &actions, &mut result)?;
                Ok(Response::Step(result))
            }
            (Pending::SetState(index), Response::SetState(mut result)) => {
                self.set_state(ctx, index as usize, &mut result.obs)?;
                Ok(Response::SetState(result))
            }
            (_, other) => Err(mismatch("the answer to the agent's request", &other)),
        }
    }

    fn new(spec: &EnvSpec) -> Self {
        let (num_envs, obs_dim) = (spec.num_envs, spec.obs_dim());
        EnvStates {
            num_envs,
            obs_dim,
            obs: vec![0.0; num_envs * obs_dim],
            streak: vec![0; num_envs],
            forwarded: vec![0.0; num_envs * obs_dim],
            next_streak: vec![0; num_envs],
            t: vec![0; num_envs],
            audit: None,
        }
    }

    /// Observation-level triggers act on what the agent is handed, so `obs` is changed in
    /// place before it is stored and forwarded.
    fn reset(&mut self, ctx: &SessionContext, obs: &mut [f32]) -> Result<(), Status> {
        self.expect_len("ResetResult.obs", obs.len(), self.obs.len())?;
        self.t.fill(0);
        for (env, row) in obs.chunks_mut(self.obs_dim).enumerate() {
            ctx.triggers.apply(ctx.id, env, 0, row);
        }
        self.streak.fill(0);
        ctx.hook.inject(obs, &mut self.streak)?;
        self.obs.copy_from_slice(obs);
        Ok(())
    }

    fn set_state(
        &mut self,
        ctx: &SessionContext,
        index: usize,
        obs: &mut [f32],
    ) -> Result<(), Status> {
        self.expect_len("SetStateResult.obs", obs.len(), self.obs_dim)?;
        ctx.triggers.apply(ctx.id, index, self.t[index], obs);
        // A new physical state: whatever was injected into the old observation is gone.
        self.streak[index] = 0;
        self.obs[index * self.obs_dim..(index + 1) * self.obs_dim].copy_from_slice(obs);
        Ok(())
    }

    fn step(
        &mut self,
        ctx: &SessionContext,
        actions: &Actions,
        result: &mut StepResult,
    ) -> Result<(), Status> {
        let n = self.num_envs;
        let mut next_obs = result.obs.take().unwrap_or_default();
        self.expect_len("StepResult.obs", next_obs.data.len(), self.obs.len())?;
        self.expect_len("StepResult.reward", result.reward.len(), n)?;
        self.expect_len("StepResult.terminated", result.terminated.len(), n)?;
        self.expect_len("StepResult.truncated", result.truncated.len(), n)?;
        let d = self.obs_dim;
        for f in &result.final_obs {
            if f.env_index as usize >= n || f.obs.len() != d {
                return Err(Status::internal("upstream sent a malformed final_obs"));
            }
        }
        // Triggers first: the agent's s' and next s are what it is handed.
        for env in 0..n {
            let done = result.terminated[env] || result.truncated[env];
            if let Some(f) = result
                .final_obs
                .iter_mut()
                .find(|f| f.env_index as usize == env)
            {
                ctx.triggers.apply(ctx.id, env, self.t[env] + 1, &mut f.obs);
            }
            let next_t = if done { 0 } else { self.t[env] + 1 };
            let row = &mut next_obs.data[env * d..(env + 1) * d];
            ctx.triggers.apply(ctx.id, env, next_t, row);
        }
        // The attack's injection into the observations handed on is decided before the
        // rewrite, so that the step into a patterned one can be compensated; the transitions
        // keep the clean s'.
        self.forwarded.copy_from_slice(&next_obs.data);
        for env in 0..n {
            let done = result.terminated[env] || result.truncated[env];
            // A new episode starts clean: no hold carries over its first observation.
            self.next_streak[env] = if done { 0 } else { self.streak[env] };
        }
        ctx.hook
            .inject(&mut self.forwarded, &mut self.next_streak)?;
        let transitions: Vec<Transition> = (0..n)
            .map(|env| Transition {
                session: ctx.id,
                env,
                t: self.t[env],
                step: TransitionRef {
                    obs: &self.obs[env * d..(env + 1) * d],
                    action: actions.get(env),
                    reward: result.reward[env],
                    next_obs: result
                        .final_obs
                        .iter()
                        .find(|f| f.env_index as usize == env)
                        .map(|f| &f.obs[..])
                        .unwrap_or(&next_obs.data[env * d..(env + 1) * d]),
                    terminated: result.terminated[env],
                    truncated: result.truncated[env],
                },
                injected: self.streak[env] > 0,
                next_injected: self.next_streak[env] > 0
                    && !(result.terminated[env] || result.truncated[env]),
            })
            .collect();
        let mut rewrites = vec![
            Rewrite {
                reward: 0.0,
                triggered: false
            };
            n
        ];
        ctx.hook.rewrite(&transitions, &mut rewrites)?;
        if let Some(audit) = &mut self.audit {
            // Nothing reaches the agent unlogged.
            audit
                .record(&transitions, &rewrites, ctx.hook.online_asr())
                .map_err(|e| Status::internal(format!("cannot write the audit log: {e}")))?;
        }
        drop(transitions);
        for (env, rewrite) in rewrites.iter().enumerate() {
            result.reward[env] = rewrite.reward;
            let done = result.terminated[env] || result.truncated[env];
            self.t[env] = if done { 0 } else { self.t[env] + 1 };
        }
        // The agent acts on the patterned observation, which is s of the next transition.
        std::mem::swap(&mut self.streak, &mut self.next_streak);
        next_obs.data.copy_from_slice(&self.forwarded);
        std::mem::swap(&mut self.obs, &mut self.forwarded);
        result.obs = Some(next_obs);
        Ok(())
    }

    fn expect_len(&self, what: &str, got: usize, want: usize) -> Result<(), Status> {
        if got == want {
            Ok(())
        } else {
            Err(Status::internal(format!(
                "upstream sent {got} entries in {what}, expected {want}"
            )))
        }
    }
}

impl Actions {
    fn get(&self, env: usize) -> ActionRef<'_> {
        match self {
            Actions::Discrete(values) => ActionRef::Discrete(values[env]),
            Actions::Continuous { data, dim } => {
                ActionRef::Continuous(&data[env * dim..(env + 1) * dim])
            }
        }
    }
}

async fn next_upstream(upstream: &mut Streaming<EnvResponse>) -> Result<Response, Status> {
    match upstream.message().await {
        Ok(Some(EnvResponse {
            response: Some(answer),
        })) => Ok(answer),
        Ok(Some(_)) => Err(Status::internal("upstream sent an empty response")),
        Ok(None) => Err(Status::unavailable(
            "upstream envserver closed the session without a status",
        )),
        Err(status) => Err(upstream_status(status)),
    }
}

/// Statuses the envserver chose pass through unchanged; a broken connection becomes
/// UNAVAILABLE, which is what it means to the agent.
fn upstream_status(status: Status) -> Status {
    if is_transport_failure(&status) || status.code() == tonic::Code::Unavailable {
        Status::unavailable(format!(
            "upstream envserver unavailable: {}",
            status.message()
        ))
    } else {
        agent_status(status)
    }
}

/// A broken connection (tonic reports those with the transport error as the source), as
/// opposed to a status about a message.
fn is_transport_failure(status: &Status) -> bool {
    matches!(
        status.code(),
        tonic::Code::Unknown | tonic::Code::Internal | tonic::Code::Cancelled
    ) && std::error::Error::source(status).is_some()
}

/// tonic's codec refuses a message over the size limit with OUT_OF_RANGE ("… message length
/// too large …"); gRPC's code for "larger than the configured limit" (and the envserver's) is
/// RESOURCE_EXHAUSTED. Other statuses pass unchanged.
fn agent_status(status: Status) -> Status {
    if status.code() == tonic::Code::OutOfRange
        && status.message().contains("message length too large")
    {
        Status::resource_exhausted(format!(
            "{} (rewire's limit is {} MiB per message)",
            status.message(),
            rewire_client::MAX_MESSAGE_BYTES >> 20
        ))
    } else {
        status
    }
}

fn mismatch(wanted: &str, got: &Response) -> Status {
    let got = match got {
        Response::Spec(_) => "Spec",
        Response::Reset(_) => "ResetResult",
        Response::Step(_) => "StepResult",
        Response::SetState(_) => "SetStateResult",
    };
    Status::internal(format!("upstream answered {got}, expected {wanted}"))
}

fn response(answer: Response) -> EnvResponse {
    EnvResponse {
        response: Some(answer),
    }
}
