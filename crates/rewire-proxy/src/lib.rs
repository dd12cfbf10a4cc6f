//! rewire-proxy: the man-in-the-middle between an agent and an envserver.
//!
//! # Layout
//! - [`run`] serves the `Env` service (plus health and reflection) on a bound listener until a
//!   shutdown future resolves; `main.rs` only parses flags and binds.
//! - `service.rs`: the tonic service; one task per agent session.
//! - `session.rs`: the two pumps of a session and the transition assembly between them.
//! - `validate.rs`: action checks, the same rules as the envserver's.
//! - [`hook`]: [`RewardHook`], the one place a reward may be rewritten.
//! - [`audit`]: the audit log of every forwarded transition.
#![forbid(unsafe_code)]

pub mod audit;
pub mod hook;
mod service;
mod session;
mod validate;

use std::future::Future;
use std::sync::Arc;

use rewire_proto::v1::env_server::EnvServer;
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;

pub use audit::AuditLog;
pub use hook::{ActionRef, Passthrough, RewardHook, Rewrite, Transition};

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
}

/// What the proxy forwards to.
#[derive(Debug, Clone)]
pub struct ProxyConfig {
    /// The envserver's address, e.g. `http://127.0.0.1:50051`.
    pub upstream: String,
    /// Write every forwarded transition to CSV files in this directory.
    pub audit_dir: Option<std::path::PathBuf>,
}

/// Serves the proxy on `listener` until `shutdown` resolves.
pub async fn run(
    listener: TcpListener,
    config: ProxyConfig,
    hook: Arc<dyn RewardHook>,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), Error> {
    // Lazy: the proxy comes up even when the envserver is down; sessions then get UNAVAILABLE.
    let upstream = rewire_client::endpoint(&config.upstream)?.connect_lazy();
    let audit = match &config.audit_dir {
        Some(dir) => Some(AuditLog::create(dir).map_err(Error::Audit)?),
        None => None,
    };
    let env = EnvServer::new(service::EnvService::new(upstream, hook, audit))
        .max_decoding_message_size(rewire_client::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(rewire_client::MAX_MESSAGE_BYTES);
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<EnvServer<service::EnvService>>()
        .await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(rewire_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(rewire_client::KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(rewire_client::KEEPALIVE_TIMEOUT))
        .add_service(health)
        .add_service(reflection)
        .add_service(env)
        // Nagle's algorithm would hold back the small step messages of lockstep agents.
        .serve_with_incoming_shutdown(
            TcpIncoming::from(listener).with_nodelay(Some(true)),
            shutdown,
        )
        .await?;
    Ok(())
}
