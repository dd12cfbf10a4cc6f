//! The real `rewire-learner serve` with a --service-config file: the file applies, the
//! environment beats it, a flag beats both, an unknown key is refused by name. Each layer names
//! its own 127.0.0.N (all of 127/8 is loopback on Linux); serve logs the address it bound.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};

use rewire_settings::startup;

/// Runs serve until it logs its address (then kills it) or exits; the address or the output.
fn serve(file: &str, envs: &[(&str, &str)], args: &[&str]) -> Result<String, String> {
    let mut child = serve_command(args)
        .envs(envs.iter().copied())
        .env("REWIRE_LEARNER_SERVICE_CONFIG", file)
        .spawn()
        .unwrap();
    let mut output = String::new();
    let mut found = None;
    for line in BufReader::new(child.stderr.take().unwrap()).lines() {
        let line = line.unwrap();
        if let Some(addr) = startup::announced(&line, startup::LISTENING) {
            found = Some(addr.split_whitespace().next().unwrap_or("").to_string());
            break;
        }
        output.push_str(&line);
        output.push('\n');
    }
    let _ = child.kill();
    let _ = child.wait();
    found.ok_or(output)
}

/// `rewire-learner serve ARGS` with none of the caller's REWIRE_ variables, logging to a pipe.
fn serve_command(args: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_rewire-learner"));
    for (key, _) in std::env::vars_os() {
        if key.to_string_lossy().starts_with("REWIRE_") {
            cmd.env_remove(key);
        }
    }
    cmd.arg("serve")
        .args(args)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    cmd
}

fn config(name: &str, text: &str) -> PathBuf {
    let path =
        std::env::temp_dir().join(format!("rewire-serve-{}-{name}.toml", std::process::id()));
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn flags_beat_the_environment_which_beats_the_service_config() {
    let file = config("layers", "listen = \"127.0.0.2:0\"\n");
    let file = file.to_str().unwrap();
    let ip = |addr: String| addr.rsplit_once(':').unwrap().0.to_string();
    assert_eq!(ip(serve(file, &[], &[]).unwrap()), "127.0.0.2");
    let env = [("REWIRE_LEARNER_LISTEN", "127.0.0.3:0")];
    assert_eq!(ip(serve(file, &env, &[]).unwrap()), "127.0.0.3");
    let flag = ["--listen", "127.0.0.4:0"];
    assert_eq!(ip(serve(file, &env, &flag).unwrap()), "127.0.0.4");

    let bad = config("bad", "listen = \"127.0.0.2:0\"\nsteps = 5\n");
    let output = serve(bad.to_str().unwrap(), &[], &[]).unwrap_err();
    assert!(output.contains("unknown key `steps`"), "{output}");
    let _ = std::fs::remove_file(file);
    let _ = std::fs::remove_file(bad);
}

/// `docker stop` sends SIGTERM: serve stops on it, cleanly and at once (not by the SIGKILL
/// that follows after the grace period).
#[test]
fn serve_stops_on_sigterm() {
    let mut child = serve_command(&["--listen", "127.0.0.1:0"]).spawn().unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    assert!(
        lines
            .by_ref()
            .any(|l| l.unwrap().contains(startup::LISTENING)),
        "serve did not come up"
    );
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let start = std::time::Instant::now();
    let exit = loop {
        if let Some(exit) = child.try_wait().unwrap() {
            break exit;
        }
        if start.elapsed() > std::time::Duration::from_secs(5) {
            let _ = child.kill();
            panic!("serve ignored SIGTERM for 5 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    assert!(exit.success(), "serve exited with {exit:?}");
}
