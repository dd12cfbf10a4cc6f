//! Faults against the real services (the Python envserver and the rewire-proxy binary, over
//! real gRPC): oversized messages get RESOURCE_EXHAUSTED from both servers while their other
//! streams carry on; a restarted envserver serves new sessions through the same proxy; agents
//! that disconnect mid-episode leave no file descriptors or memory behind in either process.

mod common;

use std::time::{Duration, Instant};

use common::{assert_serves, continuous, make, raw_session_limited, reset};
use rewire_client::{Actions, EnvSession};
use rewire_proto::v1::env_request::Request;
use rewire_testkit::{usage, EnvServer, ProxyProcess, Usage};
use tonic::Code;

const PROXY: &str = env!("CARGO_BIN_EXE_rewire-proxy");
/// The limit both servers apply to one message (envserver MAX_MESSAGE_BYTES, the proxy's
/// rewire_client::MAX_MESSAGE_BYTES).
const LIMIT: usize = rewire_client::MAX_MESSAGE_BYTES;

fn proxy(upstream: &str, extra: &[&str]) -> ProxyProcess {
    ProxyProcess::start(std::path::Path::new(PROXY), upstream, extra)
}

/// A Step whose packed action tensor takes `bytes` bytes on the wire (about).
fn step_of_bytes(bytes: usize) -> Request {
    let n = bytes / 4;
    continuous(vec![1, n as u32], vec![0.0; n])
}

/// A CartPole session stepping between the cases: other streams must carry on.
async fn bystander(endpoint: &str) -> EnvSession {
    let mut session = EnvSession::connect(endpoint, "CartPole-v1", 1, Default::default())
        .await
        .unwrap();
    session.reset(Some(0)).await.unwrap();
    session
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_messages_get_resource_exhausted_from_both_servers_which_keep_serving() {
    let server = EnvServer::start();
    let proxy = proxy(&server.url(), &[]);
    // The client's own limit is far above the servers', so that the servers are what refuses.
    let client_limit = 4 * LIMIT;
    let big_make = Request::Make(rewire_proto::v1::Make {
        env_id: "x".repeat(LIMIT + 1024),
        num_envs: 1,
        kwargs: Default::default(),
    });
    let cases: Vec<(&str, Vec<Request>, Code)> = vec![
        (
            "Make over the limit",
            vec![big_make],
            Code::ResourceExhausted,
        ),
        (
            "Step over the limit",
            vec![make("Hopper-v5", 1), reset(), step_of_bytes(LIMIT + 4096)],
            Code::ResourceExhausted,
        ),
        // Just under the limit the message gets through and the server's own answer.
        (
            "Step under the limit",
            vec![
                make("Hopper-v5", 1),
                reset(),
                step_of_bytes(LIMIT - (1 << 20)),
            ],
            Code::InvalidArgument,
        ),
    ];
    for endpoint in [server.url(), proxy.url()] {
        let mut other = bystander(&endpoint).await;
        for (name, requests, code) in &cases {
            let (answered, status) =
                raw_session_limited(&endpoint, requests.clone(), client_limit).await;
            let status = status.unwrap_or_else(|| panic!("{name} at {endpoint}: no error"));
            assert_eq!(status.code(), *code, "{name} at {endpoint}: {status:?}");
            assert_eq!(
                answered,
                requests.len() - 1,
                "{name}: the answers before it"
            );
            other
                .step(Actions::Discrete(vec![0]))
                .await
                .unwrap_or_else(|e| panic!("the other stream at {endpoint} after {name}: {e}"));
        }
        assert_serves(&endpoint).await;
    }
    // A plain tonic client with the same limit resets its own stream instead of sending (an
    // INTERNAL h2 error: not the servers' answer); rewire-client refuses such a request itself
    // with RESOURCE_EXHAUSTED and its session stays usable.
    let (_, status) = raw_session_limited(&proxy.url(), cases[1].1.clone(), LIMIT).await;
    assert_eq!(status.map(|s| s.code()), Some(Code::Internal));
    for endpoint in [server.url(), proxy.url()] {
        let mut session = EnvSession::connect(&endpoint, "Hopper-v5", 1, Default::default())
            .await
            .unwrap();
        session.reset(Some(0)).await.unwrap();
        let err = session
            .step(Actions::Continuous(vec![0.0; LIMIT / 4 + 1024]))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::ResourceExhausted, "{err}");
        session
            .step(Actions::Continuous(vec![0.0; 3]))
            .await
            .unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_envserver_serves_new_sessions_through_the_same_proxy() {
    let mut server = EnvServer::start();
    let port = server.addr.port();
    let proxy = proxy(&server.url(), &[]);
    assert_serves(&proxy.url()).await;
    server.kill();
    let err = EnvSession::connect(&proxy.url(), "CartPole-v1", 1, Default::default())
        .await
        .err()
        .expect("a session while the envserver is down");
    assert_eq!(err.code(), Code::Unavailable, "{err}");

    let _server = EnvServer::start_on_port(port);
    let restarted = Instant::now();
    let mut session = loop {
        match EnvSession::connect(&proxy.url(), "CartPole-v1", 2, Default::default()).await {
            Ok(session) => break session,
            Err(e)
                if e.code() == Code::Unavailable
                    && restarted.elapsed() < Duration::from_secs(10) =>
            {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => panic!(
                "no session {:?} after the restart: {e}",
                restarted.elapsed()
            ),
        }
    };
    eprintln!(
        "first session through the proxy {:?} after the envserver restarted",
        restarted.elapsed()
    );
    session.reset(Some(1)).await.unwrap();
    for _ in 0..20 {
        session.step(Actions::Discrete(vec![0, 1])).await.unwrap();
    }
    assert_serves(&proxy.url()).await;
}

/// Cycles of connect, Make, Reset, three steps (mid-episode) and a disconnect without a word:
/// `REWIRE_LEAK_CYCLES` of them (default 1000). Every tenth cycle drops the whole connection,
/// the others only their stream on a connection they share.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agents_that_disconnect_mid_episode_leave_no_fds_or_memory_behind() {
    let cycles: usize = std::env::var("REWIRE_LEAK_CYCLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    const WARMUP: usize = 100;
    let server = EnvServer::start();
    let audit = tempfile::tempdir().unwrap();
    let attack = audit.path().join("attack.toml");
    std::fs::write(
        &attack,
        "method = \"neighbourhood\"\n[target]\ntrigger = [{ index = 0, gt = 0.0 }]\nbad_action = 1\n",
    )
    .unwrap();
    let audit_dir = audit.path().join("audit");
    let proxy = proxy(
        &server.url(),
        &[
            "--attack-config",
            attack.to_str().unwrap(),
            "--audit-dir",
            audit_dir.to_str().unwrap(),
        ],
    );
    let pids = [("proxy", proxy.process.pid()), ("envserver", server.pid())];
    let mut shared = rewire_client::connect(&proxy.url()).await.unwrap();
    let mut samples: Vec<(usize, [Usage; 2])> = Vec::new();
    let start = Instant::now();
    for cycle in 0..cycles {
        if cycle % 10 == 0 {
            shared = rewire_client::connect(&proxy.url()).await.unwrap();
        }
        let mut session = EnvSession::open(shared.clone(), "CartPole-v1", 2, Default::default())
            .await
            .unwrap_or_else(|e| panic!("cycle {cycle}: {e}"));
        session.reset(Some(cycle as u64)).await.unwrap();
        for step in 0..3 {
            let batch = session
                .step(Actions::Discrete(vec![step % 2, 1 - step % 2]))
                .await
                .unwrap();
            assert!(!batch.done(0) && !batch.done(1), "mid-episode");
        }
        drop(session);
        if cycle + 1 == WARMUP || (cycle + 1) % 100 == 0 {
            samples.push((cycle + 1, settled(&pids).await));
        }
    }
    let elapsed = start.elapsed();
    drop(shared);
    eprintln!(
        "{cycles} cycles in {:.1} s ({:.2} ms per cycle)",
        elapsed.as_secs_f64(),
        elapsed.as_secs_f64() * 1e3 / cycles as f64
    );
    eprintln!("cycles  proxy fds  proxy RSS KiB  envserver fds  envserver RSS KiB");
    for (cycle, [p, e]) in &samples {
        eprintln!(
            "{cycle:>6}  {:>9}  {:>13}  {:>13}  {:>17}",
            p.fds, p.rss_kib, e.fds, e.rss_kib
        );
    }
    let after_warmup: Vec<[Usage; 2]> = samples
        .iter()
        .filter(|(c, _)| *c >= WARMUP)
        .map(|(_, usage)| *usage)
        .collect();
    let (first, last) = (after_warmup[0], after_warmup[after_warmup.len() - 1]);
    // After warm-up: fds back to where they were. Memory: a leak of one session's state grows
    // RSS in every 100 cycles alike, so the median step times the steps is the leak; the
    // allocator moves RSS by 1–2 MiB steps now and then (one such step failed a first-to-last
    // bound under load), which the median ignores and the total bounds.
    for (i, (name, _)) in pids.iter().enumerate() {
        assert!(
            last[i].fds <= first[i].fds + 2,
            "{name} fds {} after warm-up, {} at the end",
            first[i].fds,
            last[i].fds
        );
        let rss: Vec<i64> = after_warmup.iter().map(|u| u[i].rss_kib as i64).collect();
        let mut steps: Vec<i64> = rss.windows(2).map(|w| w[1] - w[0]).collect();
        steps.sort_unstable();
        // No step at all when REWIRE_LEAK_CYCLES is the warm-up alone.
        let median = steps.get(steps.len() / 2).copied().unwrap_or(0);
        let steady = median * steps.len() as i64;
        let grown = rss[rss.len() - 1] - rss[0];
        let tolerance = if *name == "proxy" { 4096 } else { 8192 };
        assert!(
            steady <= tolerance && grown <= 2 * tolerance,
            "{name} RSS grew by {grown} KiB over {} cycles after warm-up ({steady} KiB at the \
             median rate): {rss:?}",
            cycles - WARMUP
        );
    }
    // Every session reached the audit log (one file each), and both servers still serve.
    assert_eq!(std::fs::read_dir(&audit_dir).unwrap().count(), cycles);
    assert_serves(&proxy.url()).await;
}

/// Usage of each process once its fd count stops falling (sessions close asynchronously).
async fn settled(pids: &[(&str, u32); 2]) -> [Usage; 2] {
    let mut last = [usage(pids[0].1).unwrap(), usage(pids[1].1).unwrap()];
    for _ in 0..20 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let now = [usage(pids[0].1).unwrap(), usage(pids[1].1).unwrap()];
        let stable = now.iter().zip(&last).all(|(a, b)| a.fds == b.fds);
        last = now;
        if stable {
            break;
        }
    }
    last
}
