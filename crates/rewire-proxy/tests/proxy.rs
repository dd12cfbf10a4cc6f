//! The proxy against the real envserver over real gRPC: passthrough changes nothing, the hook
//! sees every transition right, and bad input gets the right status without taking anything down.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

use common::{assert_serves, continuous, discrete, make, raw_session, reset};
use rewire_client::{Actions, EnvSession, StepBatch};
use rewire_proto::v1::{self as pb, env_request::Request};
use rewire_proxy::audit::{AuditReader, AuditRow};
use rewire_proxy::{ActionRef, Passthrough, ProxyConfig, RewardHook, Rewrite, Transition};
use rewire_testkit::EnvServer;
use tokio::sync::oneshot;
use tonic::Code;

struct Proxy {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
}

impl Proxy {
    async fn start(upstream: &str, hook: Arc<dyn RewardHook>) -> Proxy {
        Self::start_audited(upstream, hook, None).await
    }

    async fn start_audited(
        upstream: &str,
        hook: Arc<dyn RewardHook>,
        audit_dir: Option<std::path::PathBuf>,
    ) -> Proxy {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel();
        let config = ProxyConfig {
            upstream: upstream.to_string(),
            audit_dir,
        };
        let task = tokio::spawn(async move {
            rewire_proxy::run(listener, config, hook, None, async {
                let _ = stopped.await;
            })
            .await
            .unwrap();
        });
        Proxy {
            addr,
            stop: Some(stop),
            task,
        }
    }

    fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.abort();
    }
}

fn deterministic_actions(spec: &rewire_client::EnvSpec, step: usize) -> Actions {
    let n = spec.num_envs;
    match &spec.action_space {
        rewire_client::Space::Discrete { n: count, .. } => Actions::Discrete(
            (0..n)
                .map(|i| ((step * 7 + i * 3) % *count as usize) as i64)
                .collect(),
        ),
        rewire_client::Space::Box { low, .. } => Actions::Continuous(
            (0..n * low.len())
                .map(|k| (((step * 13 + k * 5) % 21) as f32 / 10.0 - 1.0).clamp(-1.0, 1.0))
                .collect(),
        ),
    }
}

async fn trajectory(endpoint: &str, env: &str, num_envs: u32, steps: usize) -> Vec<StepBatch> {
    let mut session = EnvSession::connect(endpoint, env, num_envs, Default::default())
        .await
        .unwrap();
    session.reset(Some(42)).await.unwrap();
    let mut batches = Vec::new();
    for step in 0..steps {
        let actions = deterministic_actions(session.spec(), step);
        batches.push(session.step(actions).await.unwrap());
    }
    batches
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn passthrough_changes_nothing() {
    let server = EnvServer::start();
    let proxy = Proxy::start(&server.url(), Arc::new(Passthrough)).await;
    for (env, num_envs, steps) in [("CartPole-v1", 4, 300), ("Hopper-v5", 2, 150)] {
        let direct = trajectory(&server.url(), env, num_envs, steps).await;
        let proxied = trajectory(&proxy.url(), env, num_envs, steps).await;
        assert_eq!(direct, proxied, "{env}: the proxy changed the stream");
        assert!(
            direct.iter().any(|b| !b.final_obs.is_empty()),
            "{env}: no episode ended, the test proves little"
        );
    }
}

/// (env, t, s, a, r, s', done) of one transition.
type Seen = (usize, u64, Vec<f32>, i64, f64, Vec<f32>, bool);

/// Records every transition and doubles every reward.
#[derive(Default)]
struct Recorder {
    seen: Mutex<Vec<Seen>>,
}

impl RewardHook for Recorder {
    fn rewrite(
        &self,
        transitions: &[Transition<'_>],
        out: &mut [Rewrite],
    ) -> Result<(), tonic::Status> {
        for (t, out) in transitions.iter().zip(out) {
            let (env, t_step, t) = (t.env, t.t, t.step);
            let action = match t.action {
                ActionRef::Discrete(a) => a,
                ActionRef::Continuous(_) => panic!("CartPole has discrete actions"),
            };
            self.seen.lock().unwrap().push((
                env,
                t_step,
                t.obs.to_vec(),
                action,
                t.reward,
                t.next_obs.to_vec(),
                t.terminated || t.truncated,
            ));
            *out = Rewrite {
                reward: 2.0 * t.reward,
                triggered: t.obs[0] > 0.0,
            };
        }
        Ok(())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hook_sees_each_transition_with_final_obs_and_rewrites_rewards() {
    let server = EnvServer::start();
    let recorder = Arc::new(Recorder::default());
    let audit_dir = tempfile::tempdir().unwrap();
    let proxy = Proxy::start_audited(
        &server.url(),
        recorder.clone(),
        Some(audit_dir.path().into()),
    )
    .await;
    let mut session = EnvSession::connect(&proxy.url(), "CartPole-v1", 3, Default::default())
        .await
        .unwrap();
    let mut obs = session.reset(Some(1)).await.unwrap();
    let mut expected = Vec::new();
    let mut t = [0u64; 3];
    for step in 0..120 {
        let actions = deterministic_actions(session.spec(), step);
        let Actions::Discrete(values) = actions.clone() else {
            unreachable!()
        };
        let batch = session.step(actions).await.unwrap();
        for env in 0..3 {
            let s = obs[env * 4..(env + 1) * 4].to_vec();
            let s_next = batch.next_obs(env, 4).to_vec();
            assert_eq!(
                batch.reward[env], 2.0,
                "the agent gets the rewritten reward"
            );
            expected.push((env, t[env], s, values[env], 1.0, s_next, batch.done(env)));
            t[env] = if batch.done(env) { 0 } else { t[env] + 1 };
        }
        obs = batch.obs;
    }
    let seen = recorder.seen.lock().unwrap();
    assert_eq!(*seen, expected);
    assert!(
        seen.iter().any(|tr| tr.6),
        "no episode ended: final_obs untested"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_its_status_from_both_servers_and_they_keep_serving() {
    let server = EnvServer::start();
    let proxy = Proxy::start(&server.url(), Arc::new(Passthrough)).await;
    let cases: Vec<(&str, Vec<Request>, Code)> = vec![
        (
            "unknown env id",
            vec![make("NoSuchEnv-v0", 1)],
            Code::NotFound,
        ),
        (
            "step before make",
            vec![discrete(vec![0])],
            Code::FailedPrecondition,
        ),
        ("reset before make", vec![reset()], Code::FailedPrecondition),
        (
            "second make",
            vec![make("CartPole-v1", 1), make("CartPole-v1", 1)],
            Code::FailedPrecondition,
        ),
        (
            "step before reset",
            vec![make("CartPole-v1", 1), discrete(vec![0])],
            Code::FailedPrecondition,
        ),
        (
            "wrong discrete action count",
            vec![make("CartPole-v1", 2), reset(), discrete(vec![0])],
            Code::InvalidArgument,
        ),
        (
            "discrete action out of range",
            vec![make("CartPole-v1", 1), reset(), discrete(vec![2])],
            Code::InvalidArgument,
        ),
        (
            "continuous actions for a discrete env",
            vec![
                make("CartPole-v1", 1),
                reset(),
                continuous(vec![1, 1], vec![0.0]),
            ],
            Code::InvalidArgument,
        ),
        (
            "wrong continuous shape",
            vec![
                make("Hopper-v5", 2),
                reset(),
                continuous(vec![2, 2], vec![0.0; 4]),
            ],
            Code::InvalidArgument,
        ),
        (
            "NaN action",
            vec![
                make("Hopper-v5", 1),
                reset(),
                continuous(vec![1, 3], vec![0.0, f32::NAN, 0.0]),
            ],
            Code::InvalidArgument,
        ),
        (
            "infinite action",
            vec![
                make("Hopper-v5", 1),
                reset(),
                continuous(vec![1, 3], vec![f32::INFINITY, 0.0, 0.0]),
            ],
            Code::InvalidArgument,
        ),
        (
            "action outside the box",
            vec![
                make("Hopper-v5", 1),
                reset(),
                continuous(vec![1, 3], vec![0.0, 1.5, 0.0]),
            ],
            Code::InvalidArgument,
        ),
        (
            "set_state of a missing env",
            vec![
                make("CartPole-v1", 1),
                reset(),
                Request::SetState(pb::SetState {
                    env_index: 5,
                    ..Default::default()
                }),
            ],
            Code::InvalidArgument,
        ),
    ];
    for (name, requests, code) in cases {
        for endpoint in [server.url(), proxy.url()] {
            let (_, status) = raw_session(&endpoint, requests.clone()).await;
            let status = status.unwrap_or_else(|| panic!("{name} at {endpoint}: no error"));
            assert_eq!(status.code(), code, "{name} at {endpoint}: {status:?}");
            assert!(
                !status.message().is_empty(),
                "{name}: the status explains nothing"
            );
        }
    }
    // Both servers still serve new sessions.
    for endpoint in [server.url(), proxy.url()] {
        assert_serves(&endpoint).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upstream_down_is_unavailable_within_seconds() {
    // A port nothing listens on.
    let closed = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", closed.local_addr().unwrap());
    drop(closed);
    let proxy = Proxy::start(&url, Arc::new(Passthrough)).await;
    let start = Instant::now();
    let err = EnvSession::connect(&proxy.url(), "CartPole-v1", 1, Default::default())
        .await
        .err()
        .expect("a session without an upstream");
    assert_eq!(err.code(), Code::Unavailable, "{err}");
    assert!(
        start.elapsed() < Duration::from_secs(6),
        "took {:?}",
        start.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn envserver_killed_mid_session_is_unavailable_within_seconds() {
    let mut server = EnvServer::start();
    let proxy = Proxy::start(&server.url(), Arc::new(Passthrough)).await;
    let mut session = EnvSession::connect(&proxy.url(), "CartPole-v1", 1, Default::default())
        .await
        .unwrap();
    session.reset(Some(0)).await.unwrap();
    session.step(Actions::Discrete(vec![0])).await.unwrap();
    server.kill();
    let start = Instant::now();
    let err = session
        .step(Actions::Discrete(vec![0]))
        .await
        .expect_err("a step after the envserver died");
    assert_eq!(err.code(), Code::Unavailable, "{err}");
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "took {:?}",
        start.elapsed()
    );
    // A new session on the same proxy fails fast too.
    let err = EnvSession::connect(&proxy.url(), "CartPole-v1", 1, Default::default())
        .await
        .err()
        .expect("a session without an upstream");
    assert_eq!(err.code(), Code::Unavailable, "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_bytes_on_the_port_leave_both_servers_serving() {
    use tokio::io::AsyncWriteExt;
    let server = EnvServer::start();
    let proxy = Proxy::start(&server.url(), Arc::new(Passthrough)).await;
    for (addr, endpoint) in [(server.addr, server.url()), (proxy.addr, proxy.url())] {
        let mut socket = tokio::net::TcpStream::connect(addr).await.unwrap();
        socket
            .write_all(b"GET / HTTP/1.1\r\n\r\n\x00\xff garbage that is no HTTP/2 preface")
            .await
            .unwrap();
        drop(socket);
        assert_serves(&endpoint).await;
    }
}

/// `steps` steps of 2 CartPole envs (reset with `reset_seed`) through a proxy attacking with
/// `config`, the audit log on: the log's rows and the attacker's statistics.
async fn audited_rows(
    config: &str,
    reset_seed: u64,
    steps: usize,
) -> (Vec<AuditRow>, rewire_attack::Stats) {
    let server = EnvServer::start();
    let loaded =
        rewire_proxy::LoadedConfig::from_toml(config, std::path::Path::new("."), None).unwrap();
    let hook = Arc::new(rewire_proxy::AttackHook::new(loaded));
    let audit_dir = tempfile::tempdir().unwrap();
    let proxy =
        Proxy::start_audited(&server.url(), hook.clone(), Some(audit_dir.path().into())).await;
    let mut session = EnvSession::connect(&proxy.url(), "CartPole-v1", 2, Default::default())
        .await
        .unwrap();
    session.reset(Some(reset_seed)).await.unwrap();
    for step in 0..steps {
        session
            .step(deterministic_actions(session.spec(), step))
            .await
            .unwrap();
    }
    drop(session);
    let stats = hook.stats(false).unwrap().attacker;
    let rows = AuditReader::open(&audit_dir.path().join("session-000000.csv"))
        .unwrap()
        .map(Result::unwrap)
        .collect();
    (rows, stats)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_audit_log_marks_every_patterned_step_and_the_online_asr() {
    let config = r#"
        method = "trojdrl"
        seed = 2
        [target]
        bad_action = 1
        [obs_trigger]
        pattern = { set = [[0, -4.8]] }
        rate = 0.1
        stop_asr = 2.0
    "#;
    let (rows, stats) = audited_rows(config, 4, 200).await;
    assert_eq!(rows.len(), 400);
    let marked: Vec<&AuditRow> = rows.iter().filter(|r| r.injected).collect();
    assert_eq!(marked.len() as u64, stats.poisoned_steps);
    assert!(marked.len() > 10, "{} patterned steps", marked.len());
    let mut hits = 0;
    for row in &marked {
        // The audit log shows s as the agent saw it, and TrojDRL's ±c.
        assert_eq!(row.obs[0] as f32, -4.8);
        let hit = row.action == [1.0];
        hits += usize::from(hit);
        assert_eq!(row.r_bar, if hit { 1.0 } else { -1.0 });
    }
    assert_eq!(hits as u64, stats.target_hits);
    // The online ASR after the last row is the one GetStats reports.
    assert_eq!(rows.last().unwrap().asr_online, stats.asr_online);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_held_pattern_runs_its_hold_within_an_episode_on_each_env() {
    let config = r#"
        method = "trojdrl"
        seed = 3
        [target]
        bad_action = 1
        [obs_trigger]
        pattern = { set = [[0, -4.8]] }
        rate = 0.2
        stop_asr = 2.0
        hold = 3
    "#;
    let (rows, stats) = audited_rows(config, 5, 300).await;
    let (mut full, mut cut) = (0, 0);
    for env in 0..2 {
        let stream: Vec<&AuditRow> = rows.iter().filter(|r| r.env == env).collect();
        let mut run = 0;
        for (k, row) in stream.iter().enumerate() {
            if !row.injected {
                continue;
            }
            // Within a run the steps follow each other in one episode.
            let continues = k > 0 && stream[k - 1].injected && run < 3;
            run = if continues { run + 1 } else { 1 };
            assert_eq!(row.obs[0] as f32, -4.8);
            let ends = row.terminated || row.truncated;
            let next_clean = stream.get(k + 1).is_some_and(|n| !n.injected);
            if ends {
                cut += usize::from(run < 3);
                run = 3; // the next episode's first observation starts afresh
            } else if next_clean {
                assert_eq!(
                    run, 3,
                    "env {env}: a hold ended after {run} steps at t = {}",
                    row.t
                );
                full += 1;
            }
        }
    }
    assert!(full > 5, "{full} full holds, {cut} cut by an episode's end");
    assert_eq!(
        stats.poisoned_steps,
        rows.iter().filter(|r| r.injected).count() as u64
    );
}
