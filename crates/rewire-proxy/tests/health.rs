//! The proxy's grpc.health.v1 follows its upstream: NOT_SERVING for `rewire.v1.Env` (and the
//! whole server) while the real envserver behind it is down, SERVING once it answers, and
//! NOT_SERVING again after it dies. The control service stays SERVING throughout.

use std::time::{Duration, Instant};

use rewire_testkit::{EnvServer, ProxyProcess};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};

const PROXY: &str = env!("CARGO_BIN_EXE_rewire-proxy");

async fn status(url: &str, service: &str) -> ServingStatus {
    let mut client = HealthClient::new(rewire_client::connect(url).await.unwrap());
    let request = HealthCheckRequest {
        service: service.into(),
    };
    client.check(request).await.unwrap().into_inner().status()
}

/// Waits up to 5 s for `service` of `url` to report `want`; returns how long it took.
async fn becomes(url: &str, service: &str, want: ServingStatus) -> Duration {
    let start = Instant::now();
    loop {
        let got = status(url, service).await;
        if got == want {
            return start.elapsed();
        }
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "{service} stayed {got:?}, not {want:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn health_follows_the_upstream_envserver() {
    // The port of an envserver that is not there yet.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let proxy = ProxyProcess::start(
        std::path::Path::new(PROXY),
        &format!("http://127.0.0.1:{port}"),
        &[],
    );
    let url = proxy.url();
    for service in ["rewire.v1.Env", ""] {
        becomes(&url, service, ServingStatus::NotServing).await;
    }
    assert_eq!(
        status(&proxy.control_url(), "").await,
        ServingStatus::Serving
    );
    drop(proxy);

    let mut envserver = EnvServer::start();
    let proxy = ProxyProcess::start(std::path::Path::new(PROXY), &envserver.url(), &[]);
    let url = proxy.url();
    let took = becomes(&url, "rewire.v1.Env", ServingStatus::Serving).await;
    assert!(took < Duration::from_secs(2), "SERVING after {took:?}");
    assert_eq!(status(&url, "").await, ServingStatus::Serving);
    envserver.kill();
    let took = becomes(&url, "rewire.v1.Env", ServingStatus::NotServing).await;
    assert!(took < Duration::from_secs(3), "NOT_SERVING after {took:?}");
}
