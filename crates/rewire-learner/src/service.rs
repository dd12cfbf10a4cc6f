//! The Learner gRPC service (proto/rewire/v1/learner.proto): `Train` with a progress stream,
//! `Evaluate`, `Status`; plus health and reflection.
//!
//! Training and evaluation are plain CPU loops: each runs on a blocking thread, and `Train`
//! forwards the loop's updates into the response stream. A client that closes the stream
//! cancels its training (the loop polls [`Observer::should_stop`] between updates).

use std::collections::BTreeMap;
use std::future::Future;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use rewire_proto::v1::{
    self as pb,
    learner_server::{Learner, LearnerServer},
};
use rewire_settings::startup;
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status};

use crate::config::{ConfigError, Observer, UpdateMetrics};
use crate::eval::{evaluate, EvalConfig, PhysicalTrigger};
use crate::run::{run, AlgoConfig, RunSpec};
use crate::LearnerError;

/// The one place that picks gRPC codes for learner errors.
impl From<LearnerError> for Status {
    fn from(e: LearnerError) -> Self {
        match &e {
            LearnerError::Env(inner) => Status::new(inner.code(), e.to_string()),
            LearnerError::Config(_) | LearnerError::Unsupported(_) => {
                Status::invalid_argument(e.to_string())
            }
            LearnerError::Checkpoint(rewire_nn::Error::Io { source, .. })
                if source.kind() == std::io::ErrorKind::NotFound =>
            {
                Status::not_found(e.to_string())
            }
            LearnerError::Checkpoint(_) => Status::failed_precondition(e.to_string()),
            _ => Status::internal(e.to_string()),
        }
    }
}

impl From<ConfigError> for Status {
    fn from(e: ConfigError) -> Self {
        Status::invalid_argument(e.to_string())
    }
}

#[derive(Default)]
struct Jobs {
    next_id: u64,
    jobs: BTreeMap<u64, pb::Job>,
}

/// The Learner service.
#[derive(Clone, Default)]
pub struct LearnerService {
    jobs: Arc<Mutex<Jobs>>,
}

impl LearnerService {
    fn update_job(&self, id: u64, f: impl FnOnce(&mut pb::Job)) {
        if let Some(job) = self
            .jobs
            .lock()
            .expect("jobs lock poisoned")
            .jobs
            .get_mut(&id)
        {
            f(job);
        }
    }
}

/// Forwards training updates to the response stream and the job table.
struct StreamObserver {
    job_id: u64,
    tx: mpsc::Sender<Result<pb::TrainProgress, Status>>,
    service: LearnerService,
}

impl Observer for StreamObserver {
    fn on_update(&mut self, m: &UpdateMetrics) {
        let update = pb::TrainUpdate {
            job_id: self.job_id,
            env_steps: m.env_steps,
            wall_s: m.wall_s,
            metrics: m
                .values
                .iter()
                .map(|(name, value)| pb::Metric {
                    name: name.to_string(),
                    value: *value,
                })
                .collect(),
        };
        // A full channel means a slow client: drop the update rather than stall training.
        let _ = self.tx.try_send(Ok(pb::TrainProgress {
            event: Some(pb::train_progress::Event::Update(update)),
        }));
        self.service.update_job(self.job_id, |job| {
            job.env_steps = m.env_steps;
            job.sps = m.get("charts/SPS").unwrap_or(f64::NAN);
            job.recent_return = m.get("charts/episodic_return").unwrap_or(f64::NAN);
        });
    }

    fn should_stop(&self) -> bool {
        self.tx.is_closed()
    }
}

#[tonic::async_trait]
impl Learner for LearnerService {
    type TrainStream = ReceiverStream<Result<pb::TrainProgress, Status>>;

    async fn train(
        &self,
        request: Request<pb::TrainRequest>,
    ) -> Result<Response<Self::TrainStream>, Status> {
        let req = request.into_inner();
        if req.steps == 0 {
            return Err(Status::invalid_argument("steps must be positive"));
        }
        if req.out_dir.is_empty() {
            return Err(Status::invalid_argument("out_dir is required"));
        }
        // Parse and validate the configuration before starting anything.
        let dir = tempdir_file(&req.config_toml)?;
        let algo = AlgoConfig::load(&req.algo, dir.as_deref(), &[]);
        if let Some(path) = &dir {
            let _ = std::fs::remove_file(path);
        }
        let algo = algo?;
        let spec = RunSpec {
            endpoint: req.endpoint.clone(),
            env_id: req.env_id.clone(),
            algo,
            steps: req.steps,
            seed: req.seed,
            out: PathBuf::from(&req.out_dir),
        };
        let job_id = {
            let mut jobs = self.jobs.lock().expect("jobs lock poisoned");
            jobs.next_id += 1;
            let id = jobs.next_id;
            jobs.jobs.insert(
                id,
                pb::Job {
                    id,
                    state: pb::job::State::Running as i32,
                    algo: req.algo.clone(),
                    env_id: req.env_id.clone(),
                    total_steps: req.steps,
                    out_dir: req.out_dir.clone(),
                    recent_return: f64::NAN,
                    ..Default::default()
                },
            );
            id
        };
        let (tx, rx) = mpsc::channel(256);
        let service = self.clone();
        tokio::task::spawn_blocking(move || {
            let mut observer = StreamObserver {
                job_id,
                tx: tx.clone(),
                service: service.clone(),
            };
            let result = run(&spec, &mut observer);
            let cancelled = tx.is_closed();
            match result {
                Ok((summary, _)) => {
                    service.update_job(job_id, |job| {
                        job.state = if cancelled {
                            pb::job::State::Cancelled as i32
                        } else {
                            pb::job::State::Done as i32
                        };
                        job.env_steps = summary.env_steps;
                        job.eval_return_mean = summary.eval_return_mean;
                    });
                    let done = pb::TrainDone {
                        job_id,
                        eval_return_mean: summary.eval_return_mean,
                        eval_return_std: summary.eval_return_std,
                        env_steps: summary.env_steps,
                        wall_s: summary.wall_s,
                        sps: summary.sps,
                        checkpoint_dir: spec.out.join("checkpoint").display().to_string(),
                        summary_json: serde_json::to_string_pretty(&summary).unwrap_or_default(),
                    };
                    let _ = tx.blocking_send(Ok(pb::TrainProgress {
                        event: Some(pb::train_progress::Event::Done(done)),
                    }));
                }
                Err(e) => {
                    tracing::warn!(job_id, error = %e, "training failed");
                    service.update_job(job_id, |job| {
                        job.state = pb::job::State::Failed as i32;
                        job.error = e.to_string();
                    });
                    let _ = tx.blocking_send(Err(Status::from(e)));
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn evaluate(
        &self,
        request: Request<pb::EvaluateRequest>,
    ) -> Result<Response<pb::EvaluateResult>, Status> {
        let req = request.into_inner();
        if req.episodes == 0 {
            return Err(Status::invalid_argument("episodes must be positive"));
        }
        let result =
            tokio::task::spawn_blocking(move || -> Result<pb::EvaluateResult, LearnerError> {
                let ckpt = rewire_nn::Checkpoint::load(std::path::Path::new(&req.checkpoint_dir))?;
                let env_id = if req.env_id.is_empty() {
                    ckpt.sidecar.env_id.clone()
                } else {
                    req.env_id.clone()
                };
                let entries = |v: &[pb::StateEntry]| v.iter().map(|e| (e.index, e.value)).collect();
                let cfg = EvalConfig {
                    episodes: req.episodes,
                    seed: req.seed,
                    deterministic: !req.stochastic,
                    trigger: req.trigger.as_ref().map(|t| PhysicalTrigger {
                        step: t.step,
                        qpos: entries(&t.qpos),
                        qvel: entries(&t.qvel),
                        state: entries(&t.state),
                    }),
                    ..Default::default()
                };
                let mut env = crate::env::open(&req.endpoint, &env_id, req.episodes)?;
                let r = evaluate(env.as_mut(), &ckpt, &cfg)?;
                Ok(pb::EvaluateResult {
                    returns: r.returns,
                    lengths: r.lengths,
                    mean: r.mean,
                    std: r.std,
                })
            })
            .await
            .map_err(|e| Status::internal(format!("evaluation task: {e}")))??;
        Ok(Response::new(result))
    }

    async fn status(
        &self,
        _: Request<pb::StatusRequest>,
    ) -> Result<Response<pb::StatusResponse>, Status> {
        let jobs = self.jobs.lock().expect("jobs lock poisoned");
        Ok(Response::new(pb::StatusResponse {
            jobs: jobs.jobs.values().cloned().collect(),
        }))
    }
}

/// Writes inline TOML to a temporary file for [`AlgoConfig::load`] (None when empty).
fn tempdir_file(toml_text: &str) -> Result<Option<PathBuf>, Status> {
    if toml_text.trim().is_empty() {
        return Ok(None);
    }
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let path = std::env::temp_dir().join(format!("rewire-learner-{}-{n}.toml", std::process::id()));
    std::fs::write(&path, toml_text)
        .map_err(|e| Status::internal(format!("cannot stage the config: {e}")))?;
    Ok(Some(path))
}

/// Serves the Learner service (with health and reflection) on a bound listener until
/// `shutdown` resolves.
pub async fn run_server(
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    let learner = LearnerServer::new(LearnerService::default());
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<LearnerServer<LearnerService>>()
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
        .add_service(learner)
        .serve_with_incoming_shutdown(
            TcpIncoming::from(listener).with_nodelay(Some(true)),
            shutdown,
        )
        .await?;
    Ok(())
}

/// Binds `listen` and serves until SIGINT or SIGTERM.
pub async fn serve(listen: &str) -> anyhow::Result<()> {
    let listener = TcpListener::bind(listen).await?;
    // Before the announcement: whoever reads it may send SIGTERM at once.
    let stop = rewire_settings::shutdown_signal();
    let addr = listener.local_addr()?;
    let line = startup::line("rewire-learner", startup::LISTENING, addr);
    tracing::info!("{line}");
    run_server(listener, stop).await
}
