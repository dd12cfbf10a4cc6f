//! The tonic `Env` service of the proxy: each agent stream becomes one session task.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use rewire_proto::v1::{env_server::Env, EnvRequest, EnvResponse};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Request, Response, Status, Streaming};

use crate::audit::AuditLog;
use crate::hook::RewardHook;
use crate::session::{self, SessionContext};
use crate::triggers::ObsTriggers;

pub(crate) struct EnvService {
    upstream: Channel,
    hook: Arc<dyn RewardHook>,
    audit: Option<AuditLog>,
    triggers: Arc<ObsTriggers>,
    /// Session ids are proxy-wide so that the hook can tell concurrent agents apart; with an
    /// audit log they continue its directory's numbering (a restarted proxy).
    next_session: AtomicU64,
}

impl EnvService {
    pub(crate) fn new(
        upstream: Channel,
        hook: Arc<dyn RewardHook>,
        audit: Option<AuditLog>,
        triggers: Arc<ObsTriggers>,
        first_session: u64,
    ) -> Self {
        EnvService {
            upstream,
            hook,
            audit,
            triggers,
            next_session: AtomicU64::new(first_session),
        }
    }
}

#[tonic::async_trait]
impl Env for EnvService {
    type SessionStream = ReceiverStream<Result<EnvResponse, Status>>;

    async fn session(
        &self,
        request: Request<Streaming<EnvRequest>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        let ctx = SessionContext {
            id: self.next_session.fetch_add(1, Ordering::Relaxed),
            upstream: self.upstream.clone(),
            hook: self.hook.clone(),
            audit: self.audit.clone(),
            triggers: self.triggers.clone(),
        };
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(session::run(ctx, request.into_inner(), tx));
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}
