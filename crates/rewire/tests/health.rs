//! `rewire health` against a live envserver (SERVING → exit 0), an unknown service, a dead
//! port and a port that accepts but never answers (non-zero, quickly, one line of reason).

use std::process::{Command, Output};
use std::time::{Duration, Instant};

use rewire_testkit::EnvServer;

fn health(args: &[&str]) -> (Output, Duration) {
    let start = Instant::now();
    let output = Command::new(env!("CARGO_BIN_EXE_rewire"))
        .arg("health")
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .expect("cannot run rewire");
    (output, start.elapsed())
}

/// Asserts a failure with exactly one line on stderr containing `reason`.
fn assert_fails(output: &Output, reason: &str) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "succeeded: {stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "not one line: {stderr}");
    assert!(stderr.contains(reason), "{stderr}");
}

#[test]
fn a_live_envserver_is_serving() {
    let envserver = EnvServer::start();
    let url = envserver.url();
    for service in [&["--service", "rewire.v1.Env"][..], &[]] {
        let (output, _) = health(&[&["--endpoint", url.as_str()][..], service].concat());
        let stdout = String::from_utf8_lossy(&output.stdout);
        assert!(output.status.success(), "{output:?}");
        assert!(stdout.contains("SERVING"), "{stdout}");
    }
    let (output, _) = health(&["--endpoint", &url, "--service", "no.such.Service"]);
    assert_fails(&output, "NotFound");
}

#[test]
fn a_dead_port_fails_quickly() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let (output, took) = health(&["--endpoint", &format!("http://127.0.0.1:{port}")]);
    assert_fails(&output, &format!("127.0.0.1:{port}"));
    assert!(took < Duration::from_secs(2), "took {took:?}");
}

#[test]
fn a_silent_server_times_out() {
    // Accepts TCP connections (the kernel does) but never speaks HTTP/2.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let (output, took) = health(&["--endpoint", &url, "--timeout-s", "0.5"]);
    assert_fails(&output, "500ms");
    assert!(took < Duration::from_secs(3), "took {took:?}");
    let (output, _) = health(&["--endpoint", &url, "--timeout-s", "0"]);
    assert_fails(&output, "--timeout-s");
    drop(listener);
}
