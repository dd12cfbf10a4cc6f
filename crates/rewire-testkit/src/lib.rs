//! Starts the real Python envserver on a free loopback port for a test, and kills it when the
//! handle drops, so that no test leaves a process behind even when it panics.
#![forbid(unsafe_code)]

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

/// The venv interpreter: `REWIRE_PYTHON`, else the workspace's `.venv/bin/python`.
pub fn python() -> PathBuf {
    std::env::var_os("REWIRE_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python"))
}

/// A running envserver, killed on drop.
pub struct EnvServer {
    child: Child,
    /// Where it listens.
    pub addr: SocketAddr,
}

impl EnvServer {
    /// Starts `python -m rewire_envserver --port 0` and waits for its listening line.
    pub fn start() -> Self {
        Self::start_with(&[])
    }

    /// Like [`EnvServer::start`], with extra flags.
    pub fn start_with(args: &[&str]) -> Self {
        let python = python();
        let mut child = Command::new(&python)
            .args([
                "-m",
                "rewire_envserver",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
            ])
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| {
                panic!("cannot start the envserver with {}: {e}", python.display())
            });
        let stdout = child.stdout.take().expect("piped stdout");
        let mut lines = BufReader::new(stdout).lines();
        let addr = loop {
            match lines.next() {
                Some(Ok(line)) => {
                    if let Some((_, addr)) = line.split_once("listening on ") {
                        break addr
                            .trim()
                            .parse()
                            .expect("envserver printed a bad address");
                    }
                }
                _ => {
                    let _ = child.kill();
                    panic!("the envserver exited before it listened");
                }
            }
        };
        // Drain stdout so that the server never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        EnvServer { child, addr }
    }

    /// `http://ADDR`, for clients.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Kills the server now (to test what clients see when it dies).
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for EnvServer {
    fn drop(&mut self) {
        self.kill();
    }
}
