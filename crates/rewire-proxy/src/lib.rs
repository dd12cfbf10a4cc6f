//! rewire-proxy: the man-in-the-middle between an agent and an envserver.
//!
//! # Layout
//! - [`run`] serves the `Env` service (plus health and reflection) and, when asked, the
//!   `Attack` control service on its own listener, until a shutdown future resolves;
//!   `main.rs` only parses flags and binds.
//! - `service.rs`: the tonic Env service; one task per agent session.
//! - `session.rs`: the two pumps of a session and the transition assembly between them.
//! - `validate.rs`: action checks, the same rules as the envserver's.
//! - [`hook`]: [`RewardHook`], the one place a reward may be rewritten.
//! - [`attack`]: the hook that runs a `rewire_attack` attacker; `control.rs` serves it.
//! - [`triggers`]: observation-level triggers armed through the control service.
//! - [`audit`]: the audit log of every forwarded transition.
#![forbid(unsafe_code)]

pub mod attack;
pub mod audit;
mod control;
pub mod hook;
mod service;
mod session;
pub mod triggers;
mod validate;

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;

use rewire_proto::v1::{attack_server::AttackServer, env_server::EnvServer};
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;

pub use attack::{AttackHook, LoadedConfig, Phase, UpdateMode};
pub use audit::AuditLog;
pub use hook::{ActionRef, Passthrough, RewardHook, Rewrite, Transition, TransitionRef};
pub use triggers::{ObsTrigger, ObsTriggers};

/// Errors that stop the proxy.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The upstream address does not parse.
    #[error(transparent)]
    Upstream(#[from] rewire_client::Error),
    /// The gRPC server failed.
    #[error("gRPC server failed: {0}")]
    Serve(#[from] tonic::transport::Error),
    /// The audit directory cannot be created.
    #[error("cannot create the audit log directory: {0}")]
    Audit(#[source] std::io::Error),
    /// Reflection could not be built from the descriptor set.
    #[error("cannot build server reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The control service would be reachable from other hosts without a token.
    #[error(
        "the Attack control service is bound to {0}, which is not loopback: set a token \
         (--control-token or REWIRE_CONTROL_TOKEN)"
    )]
    ControlWithoutToken(std::net::SocketAddr),
    /// A listener has no address.
    #[error("listener: {0}")]
    Listener(#[source] std::io::Error),
}

/// What the proxy forwards to.
#[derive(Debug, Clone)]
pub struct ProxyConfig {
    /// The envserver's address, e.g. `http://127.0.0.1:50051`.
    pub upstream: String,
    /// Write every forwarded transition to CSV files in this directory.
    pub audit_dir: Option<PathBuf>,
}

/// The Attack control service: its listener, its token, and the attacker it controls.
pub struct Control {
    /// Bound by the caller; loopback unless a token is set.
    pub listener: TcpListener,
    /// Required as `authorization: Bearer TOKEN` on every call when set.
    pub token: Option<String>,
    /// The attacking hook (also the Env service's hook).
    pub attack: Arc<AttackHook>,
    /// Where relative checkpoint paths in configs sent by Configure are resolved.
    pub base_dir: PathBuf,
}

/// Serves the proxy on `listener` until `shutdown` resolves. With `control`, its attacker is
/// the reward hook and the Attack service is served too.
pub async fn run(
    listener: TcpListener,
    config: ProxyConfig,
    hook: Arc<dyn RewardHook>,
    control: Option<Control>,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), Error> {
    let triggers = Arc::new(ObsTriggers::default());
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let until_stopped = |mut stopped: tokio::sync::watch::Receiver<bool>| async move {
        let _ = stopped.wait_for(|&s| s).await;
    };
    let control_server = match control {
        Some(control) => {
            let addr = control.listener.local_addr().map_err(Error::Listener)?;
            if !addr.ip().is_loopback() && control.token.is_none() {
                return Err(Error::ControlWithoutToken(addr));
            }
            let service = control::ControlService {
                attack: control.attack,
                triggers: triggers.clone(),
                base_dir: control.base_dir,
            };
            let check = control::TokenCheck {
                expected: control.token.map(Arc::from),
            };
            let server = tonic::transport::Server::builder()
                .add_service(health_service::<AttackServer<control::ControlService>>().await)
                .add_service(AttackServer::with_interceptor(service, check))
                .serve_with_incoming_shutdown(
                    TcpIncoming::from(control.listener).with_nodelay(Some(true)),
                    until_stopped(stopped.clone()),
                );
            Some(server)
        }
        None => None,
    };

    // Lazy: the proxy comes up even when the envserver is down; sessions then get UNAVAILABLE.
    let upstream = rewire_client::endpoint(&config.upstream)?.connect_lazy();
    let upstream_probe = upstream.clone();
    let audit = match &config.audit_dir {
        Some(dir) => Some(AuditLog::create(dir).map_err(Error::Audit)?),
        None => None,
    };
    let first_session = match &audit {
        Some(log) => log.next_session().map_err(Error::Audit)?,
        None => 0,
    };
    let env = EnvServer::new(service::EnvService::new(
        upstream,
        hook,
        audit,
        triggers,
        first_session,
    ))
    .max_decoding_message_size(rewire_client::MAX_MESSAGE_BYTES)
    .max_encoding_message_size(rewire_client::MAX_MESSAGE_BYTES);
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(rewire_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let env_server = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(rewire_client::KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(rewire_client::KEEPALIVE_TIMEOUT))
        .add_service(upstream_health(upstream_probe, stopped.clone()).await)
        .add_service(reflection)
        .add_service(env)
        // Nagle's algorithm would hold back the small step messages of lockstep agents.
        .serve_with_incoming_shutdown(
            TcpIncoming::from(listener).with_nodelay(Some(true)),
            until_stopped(stopped),
        );

    let stopper = async move {
        shutdown.await;
        let _ = stop.send(true);
    };
    let (_, env_result, control_result) = tokio::join!(stopper, env_server, async {
        match control_server {
            Some(server) => server.await,
            None => Ok(()),
        }
    });
    env_result?;
    control_result?;
    Ok(())
}

/// How often the Env service's health asks the upstream envserver's.
const UPSTREAM_PROBE: std::time::Duration = std::time::Duration::from_millis(500);

/// grpc.health.v1 of the Env service (and the whole server): SERVING while the upstream
/// envserver reports `rewire.v1.Env` SERVING to its own health check, NOT_SERVING otherwise. A
/// proxy is ready when what it forwards to is, as Envoy's and linkerd's readiness are. Probed
/// every [`UPSTREAM_PROBE`] until `stopped`.
async fn upstream_health(
    upstream: tonic::transport::Channel,
    mut stopped: tokio::sync::watch::Receiver<bool>,
) -> tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health> {
    use tonic::server::NamedService;
    use tonic_health::pb::health_check_response::ServingStatus as Wire;
    use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
    use tonic_health::ServingStatus;
    let (reporter, service) = tonic_health::server::health_reporter();
    let name = <EnvServer<service::EnvService> as NamedService>::NAME;
    for key in [name, ""] {
        reporter
            .set_service_status(key, ServingStatus::NotServing)
            .await;
    }
    tokio::spawn(async move {
        let mut client = HealthClient::new(upstream);
        loop {
            let request = HealthCheckRequest {
                service: name.to_string(),
            };
            let serving = matches!(
                tokio::time::timeout(UPSTREAM_PROBE, client.check(request)).await,
                Ok(Ok(r)) if r.get_ref().status() == Wire::Serving
            );
            let status = match serving {
                true => ServingStatus::Serving,
                false => ServingStatus::NotServing,
            };
            for key in [name, ""] {
                reporter.set_service_status(key, status).await;
            }
            tokio::select! {
                _ = tokio::time::sleep(UPSTREAM_PROBE) => {}
                _ = stopped.wait_for(|&s| s) => break,
            }
        }
    });
    service
}

/// grpc.health.v1 reporting `S` (and the whole server) as SERVING.
async fn health_service<S: tonic::server::NamedService>(
) -> tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health> {
    let (reporter, service) = tonic_health::server::health_reporter();
    reporter.set_serving::<S>().await;
    service
}
