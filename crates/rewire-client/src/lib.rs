//! A typed client of the rewire `Env` service.
//!
//! One [`EnvSession`] is one bidirectional `Session` stream, i.e. one vectorised environment of
//! `num_envs` copies on the server (the envserver, or rewire-proxy in front of it: the two are
//! indistinguishable). [`BlockingEnvSession`] wraps it for synchronous callers such as the
//! learners, whose training loops are plain CPU code.
#![forbid(unsafe_code)]

use std::collections::HashMap;
use std::time::Duration;

use prost::Message as _;
use rewire_proto::v1::{
    self as pb, env_client::EnvClient, env_request::Request, env_response::Response,
};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};

pub use pb::KwargValue;

/// Largest gRPC message either side accepts (tonic's default of 4 MiB is too small for big
/// batches of MuJoCo observations).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;
/// HTTP/2 keepalive, set to the same values on every rewire client and server.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(20);
/// How long a keepalive ping may go unanswered before the connection counts as dead.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(10);
/// How long connecting to a server may take before the caller gets UNAVAILABLE.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);

/// Errors of the Env client.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The endpoint address does not parse.
    #[error("invalid endpoint {endpoint:?}: {source}")]
    Endpoint {
        /// The address given.
        endpoint: String,
        /// Why it was refused.
        source: tonic::transport::Error,
    },
    /// The server could not be reached.
    #[error("cannot connect to {endpoint}: {source}")]
    Connect {
        /// The address given.
        endpoint: String,
        /// The transport error.
        source: tonic::transport::Error,
    },
    /// The server ended the stream with an error status.
    #[error("{}: {}", .0.code(), .0.message())]
    Status(#[from] tonic::Status),
    /// The server answered something the protocol does not allow here.
    #[error("protocol violation: {0}")]
    Protocol(String),
}

impl Error {
    /// The gRPC status code behind this error (UNAVAILABLE for connection failures).
    pub fn code(&self) -> tonic::Code {
        match self {
            Error::Status(status) => status.code(),
            Error::Connect { .. } => tonic::Code::Unavailable,
            Error::Endpoint { .. } => tonic::Code::InvalidArgument,
            Error::Protocol(_) => tonic::Code::Internal,
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An observation or action space of one env.
#[derive(Debug, Clone, PartialEq)]
pub enum Space {
    /// A box of floats with per-entry bounds (flattened).
    Box {
        /// The shape of one value.
        shape: Vec<usize>,
        /// Lower bounds, one per entry.
        low: Vec<f32>,
        /// Upper bounds, one per entry.
        high: Vec<f32>,
    },
    /// `n` integer actions `start, start + 1, …`.
    Discrete {
        /// Number of actions.
        n: i64,
        /// The first action.
        start: i64,
    },
}

impl Space {
    /// Number of floats (Box) or integers (Discrete: 1) in one value.
    pub fn flat_dim(&self) -> usize {
        match self {
            Space::Box { shape, .. } => shape.iter().product(),
            Space::Discrete { .. } => 1,
        }
    }

    /// `what`: which space this is, for the error.
    fn from_proto(space: Option<pb::Space>, what: &str) -> Result<Self> {
        match space.and_then(|s| s.kind) {
            Some(pb::space::Kind::Box(b)) => Ok(Space::Box {
                shape: b.shape.iter().map(|&d| d as usize).collect(),
                low: b.low,
                high: b.high,
            }),
            Some(pb::space::Kind::Discrete(d)) => Ok(Space::Discrete {
                n: d.n,
                start: d.start,
            }),
            None => Err(Error::Protocol(format!("Spec without an {what} space"))),
        }
    }
}

/// What Make answered: the spaces of one env and the number of copies.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    /// The gymnasium id.
    pub env_id: String,
    /// Number of env copies in this session.
    pub num_envs: usize,
    /// The observation space of one env.
    pub observation_space: Space,
    /// The action space of one env.
    pub action_space: Space,
    /// The time limit, 0 when there is none.
    pub max_episode_steps: u32,
}

impl EnvSpec {
    /// Floats in one env's observation.
    pub fn obs_dim(&self) -> usize {
        self.observation_space.flat_dim()
    }

    /// Entries in one env's action (1 for discrete actions).
    pub fn action_dim(&self) -> usize {
        self.action_space.flat_dim()
    }

    /// Parses the Spec a server answered Make with (the one place a Spec is parsed: the
    /// proxy reads the envserver's with it too).
    pub fn from_proto(spec: pb::Spec) -> Result<Self> {
        Ok(EnvSpec {
            env_id: spec.env_id,
            num_envs: spec.num_envs as usize,
            observation_space: Space::from_proto(spec.observation_space, "observation")?,
            action_space: Space::from_proto(spec.action_space, "action")?,
            max_episode_steps: spec.max_episode_steps,
        })
    }
}

/// One action per env.
#[derive(Debug, Clone, PartialEq)]
pub enum Actions {
    /// For Discrete action spaces: `num_envs` integers.
    Discrete(Vec<i64>),
    /// For Box action spaces: `num_envs × action_dim` floats, row-major.
    Continuous(Vec<f32>),
}

impl Actions {
    /// The Step message; continuous actions get the shape `[num_envs, *action_shape]`.
    fn into_proto(self, spec: &EnvSpec) -> pb::Step {
        let actions = match self {
            Actions::Discrete(values) => {
                pb::step::Actions::Discrete(pb::DiscreteActions { values })
            }
            Actions::Continuous(data) => {
                let mut shape = vec![spec.num_envs as u32];
                match &spec.action_space {
                    Space::Box { shape: one, .. } => shape.extend(one.iter().map(|&d| d as u32)),
                    // Wrong kind for this env: let the server say so.
                    Space::Discrete { .. } => shape.push(1),
                }
                pb::step::Actions::Continuous(pb::Tensor { shape, data })
            }
        };
        pb::Step {
            actions: Some(actions),
        }
    }
}

/// The result of one batched step (gymnasium SAME_STEP autoreset: see env.proto).
#[derive(Debug, Clone, PartialEq)]
pub struct StepBatch {
    /// `num_envs × obs_dim` observations to act on next.
    pub obs: Vec<f32>,
    /// Reward of each env's transition.
    pub reward: Vec<f64>,
    /// Whether each env's episode reached a terminal state.
    pub terminated: Vec<bool>,
    /// Whether each env's episode hit its time limit.
    pub truncated: Vec<bool>,
    /// `(env_index, s')` for the envs whose episode ended in this step.
    pub final_obs: Vec<(usize, Vec<f32>)>,
}

impl StepBatch {
    /// Whether env `i`'s episode ended (terminated or truncated) in this step.
    pub fn done(&self, i: usize) -> bool {
        self.terminated[i] || self.truncated[i]
    }

    /// The true next observation s' of env `i`'s transition: `final_obs` when its episode
    /// ended, its row of `obs` otherwise.
    pub fn next_obs(&self, i: usize, obs_dim: usize) -> &[f32] {
        self.final_obs
            .iter()
            .find(|(index, _)| *index == i)
            .map(|(_, obs)| obs.as_slice())
            .unwrap_or(&self.obs[i * obs_dim..(i + 1) * obs_dim])
    }

    fn from_proto(result: pb::StepResult) -> Self {
        StepBatch {
            obs: result.obs.map(|t| t.data).unwrap_or_default(),
            reward: result.reward,
            terminated: result.terminated,
            truncated: result.truncated,
            final_obs: result
                .final_obs
                .into_iter()
                .map(|f| (f.env_index as usize, f.obs))
                .collect(),
        }
    }
}

/// A physical state override of one env (the paper's deployment trigger).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StateOverride {
    /// MuJoCo qpos entries `(index, value)`.
    pub qpos: Vec<(u32, f64)>,
    /// MuJoCo qvel entries `(index, value)`.
    pub qvel: Vec<(u32, f64)>,
    /// Classic-control state entries `(index, value)` (CartPole: x, ẋ, θ, θ̇).
    pub state: Vec<(u32, f64)>,
}

fn entries(pairs: Vec<(u32, f64)>) -> Vec<pb::StateEntry> {
    pairs
        .into_iter()
        .map(|(index, value)| pb::StateEntry { index, value })
        .collect()
}

/// An endpoint to an Env server with rewire's transport settings (timeouts, keepalive, no Nagle).
/// `HOST:PORT` without a scheme means `http://HOST:PORT`: tonic would take the host for a
/// scheme and fail every call later with a bare "transport error".
pub fn endpoint(endpoint: &str) -> Result<Endpoint> {
    let uri = if endpoint.contains("://") {
        endpoint.to_string()
    } else {
        format!("http://{endpoint}")
    };
    let endpoint = Endpoint::from_shared(uri).map_err(|source| Error::Endpoint {
        endpoint: endpoint.to_string(),
        source,
    })?;
    Ok(endpoint
        .connect_timeout(CONNECT_TIMEOUT)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true))
}

/// Opens a gRPC channel to an Env server with rewire's transport settings.
pub async fn connect(address: &str) -> Result<Channel> {
    endpoint(address)?
        .connect()
        .await
        .map_err(|source| Error::Connect {
            endpoint: address.to_string(),
            source,
        })
}

/// One open Env session: a vectorised environment on the server.
pub struct EnvSession {
    requests: mpsc::Sender<pb::EnvRequest>,
    responses: tonic::Streaming<pb::EnvResponse>,
    spec: EnvSpec,
}

impl EnvSession {
    /// Connects to `endpoint` (e.g. `http://127.0.0.1:50051`) and makes `num_envs` copies of
    /// `env_id`.
    pub async fn connect(
        endpoint: &str,
        env_id: &str,
        num_envs: u32,
        kwargs: HashMap<String, KwargValue>,
    ) -> Result<Self> {
        let channel = connect(endpoint).await?;
        Self::open(channel, env_id, num_envs, kwargs).await
    }

    /// Makes an environment on an already open channel (several sessions may share one).
    pub async fn open(
        channel: Channel,
        env_id: &str,
        num_envs: u32,
        kwargs: HashMap<String, KwargValue>,
    ) -> Result<Self> {
        let mut client = EnvClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let (requests, outbound) = mpsc::channel(16);
        // Make goes in first: a server may hold its response headers until it has a request.
        let make = Request::Make(pb::Make {
            env_id: env_id.to_string(),
            num_envs,
            kwargs,
        });
        requests
            .send(pb::EnvRequest {
                request: Some(make),
            })
            .await
            .map_err(|_| Error::Protocol("request channel closed".into()))?;
        let responses = client
            .session(ReceiverStream::new(outbound))
            .await?
            .into_inner();
        let mut session = EnvSession {
            requests,
            responses,
            spec: EnvSpec {
                env_id: String::new(),
                num_envs: 0,
                observation_space: Space::Discrete { n: 0, start: 0 },
                action_space: Space::Discrete { n: 0, start: 0 },
                max_episode_steps: 0,
            },
        };
        match session.receive().await? {
            Response::Spec(spec) => session.spec = EnvSpec::from_proto(spec)?,
            other => return Err(unexpected("Spec", &other)),
        }
        Ok(session)
    }

    /// The spec the server answered Make with.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Resets every env; with a seed, env i is seeded `seed + i`. Returns the observations.
    pub async fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        match self.call(Request::Reset(pb::Reset { seed })).await? {
            Response::Reset(reset) => Ok(reset.obs.map(|t| t.data).unwrap_or_default()),
            other => Err(unexpected("ResetResult", &other)),
        }
    }

    /// Steps every env with its action.
    pub async fn step(&mut self, actions: Actions) -> Result<StepBatch> {
        let step = actions.into_proto(&self.spec);
        match self.call(Request::Step(step)).await? {
            Response::Step(result) => Ok(StepBatch::from_proto(result)),
            other => Err(unexpected("StepResult", &other)),
        }
    }

    /// Overrides physical state entries of env `env_index`; returns its new observation.
    pub async fn set_state(&mut self, env_index: u32, state: StateOverride) -> Result<Vec<f32>> {
        let request = Request::SetState(pb::SetState {
            env_index,
            qpos: entries(state.qpos),
            qvel: entries(state.qvel),
            state: entries(state.state),
        });
        match self.call(request).await? {
            Response::SetState(result) => Ok(result.obs),
            other => Err(unexpected("SetStateResult", &other)),
        }
    }

    async fn call(&mut self, request: Request) -> Result<Response> {
        let request = pb::EnvRequest {
            request: Some(request),
        };
        // Refused here, with the status a server gives (tonic's encoder would reset the stream
        // instead, which reads as an INTERNAL h2 error); the session stays usable.
        let size = request.encoded_len();
        if size > MAX_MESSAGE_BYTES {
            return Err(Error::Status(tonic::Status::resource_exhausted(format!(
                "a request of {size} bytes exceeds the {} MiB message limit",
                MAX_MESSAGE_BYTES >> 20
            ))));
        }
        if self.requests.send(request).await.is_err() {
            // The stream is gone; its status (if any) is the real answer.
            return self
                .receive()
                .await
                .and(Err(Error::Protocol("server closed the session".into())));
        }
        self.receive().await
    }

    async fn receive(&mut self) -> Result<Response> {
        match self.responses.message().await? {
            Some(pb::EnvResponse {
                response: Some(response),
            }) => Ok(response),
            Some(_) => Err(Error::Protocol("empty response".into())),
            None => Err(Error::Protocol(
                "server ended the session without a status".into(),
            )),
        }
    }
}

fn unexpected(wanted: &str, got: &Response) -> Error {
    let got = match got {
        Response::Spec(_) => "Spec",
        Response::Reset(_) => "ResetResult",
        Response::Step(_) => "StepResult",
        Response::SetState(_) => "SetStateResult",
    };
    Error::Protocol(format!("expected {wanted}, got {got}"))
}

/// [`EnvSession`] for synchronous code: owns a small tokio runtime whose one worker thread
/// keeps the HTTP/2 connection alive (answers keepalive pings) while the caller computes.
pub struct BlockingEnvSession {
    runtime: tokio::runtime::Runtime,
    session: EnvSession,
}

impl BlockingEnvSession {
    /// See [`EnvSession::connect`].
    pub fn connect(
        endpoint: &str,
        env_id: &str,
        num_envs: u32,
        kwargs: HashMap<String, KwargValue>,
    ) -> Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(|e| Error::Protocol(format!("cannot start the client runtime: {e}")))?;
        let session = runtime.block_on(EnvSession::connect(endpoint, env_id, num_envs, kwargs))?;
        Ok(BlockingEnvSession { runtime, session })
    }

    /// See [`EnvSession::spec`].
    pub fn spec(&self) -> &EnvSpec {
        self.session.spec()
    }

    /// See [`EnvSession::reset`].
    pub fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        self.runtime.block_on(self.session.reset(seed))
    }

    /// See [`EnvSession::step`].
    pub fn step(&mut self, actions: Actions) -> Result<StepBatch> {
        self.runtime.block_on(self.session.step(actions))
    }

    /// See [`EnvSession::set_state`].
    pub fn set_state(&mut self, env_index: u32, state: StateOverride) -> Result<Vec<f32>> {
        self.runtime
            .block_on(self.session.set_state(env_index, state))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_address_without_a_scheme_is_http() {
        assert_eq!(
            endpoint("127.0.0.1:50051").unwrap().uri().to_string(),
            "http://127.0.0.1:50051/"
        );
        assert_eq!(
            endpoint("https://envserver:443").unwrap().uri().to_string(),
            "https://envserver:443/"
        );
        assert!(matches!(
            endpoint("http://bad host:1"),
            Err(Error::Endpoint { .. })
        ));
    }
}
