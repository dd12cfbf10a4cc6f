//! Starts the real services for a test — the Python envserver, a rewire-proxy binary — on
//! loopback, and kills them when their handles drop (by pid, never by name), so that no test
//! leaves a process behind even when it panics. Also re-exports [`usage`] (a process's open file
//! descriptors and resident memory, from `/proc`), for leak tests.
#![forbid(unsafe_code)]

use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};

pub use rewire_settings::process::{usage, Usage};
use rewire_settings::startup;

/// The venv interpreter: `REWIRE_PYTHON`, else the workspace's `.venv/bin/python`.
pub fn python() -> PathBuf {
    std::env::var_os("REWIRE_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python"))
}

/// A child process, killed (SIGKILL) on drop, whose output is kept.
pub struct Process {
    child: Child,
    output: Arc<Mutex<String>>,
}

impl Process {
    /// Spawns `command` and waits until its stdout has printed a line containing each of
    /// `markers` (in order); returns the process and the text after each marker on its line.
    /// With `capture_stderr`, stderr is kept with stdout (see [`Process::output`]); otherwise it
    /// goes to the test's stderr.
    pub fn spawn(
        mut command: Command,
        markers: &[&str],
        capture_stderr: bool,
    ) -> (Self, Vec<String>) {
        let program = format!("{:?}", command.get_program());
        command
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(if capture_stderr {
                Stdio::piped()
            } else {
                Stdio::inherit()
            });
        let mut child = command
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {program}: {e}"));
        let output = Arc::new(Mutex::new(String::new()));
        if let Some(stderr) = child.stderr.take() {
            keep(stderr, output.clone());
        }
        let stdout = child.stdout.take().expect("piped stdout");
        let mut lines = BufReader::new(stdout).lines();
        let mut found = Vec::new();
        for marker in markers {
            loop {
                match lines.next() {
                    Some(Ok(line)) => {
                        push_line(&output, &line);
                        if let Some(addr) = startup::announced(&line, marker) {
                            found.push(addr.to_string());
                            break;
                        }
                    }
                    _ => {
                        let _ = child.kill();
                        let _ = child.wait();
                        panic!(
                            "{program} exited before it printed {marker:?}; its output:\n{}",
                            output.lock().unwrap()
                        );
                    }
                }
            }
        }
        // Keep draining stdout so that the child never blocks on a full pipe.
        let kept = output.clone();
        std::thread::spawn(move || {
            for line in lines.map_while(Result::ok) {
                push_line(&kept, &line);
            }
        });
        (Process { child, output }, found)
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Everything it printed so far (stdout, and stderr when captured).
    pub fn output(&self) -> String {
        self.output.lock().unwrap().clone()
    }

    /// Kills it with SIGKILL now (no chance to clean up) and reaps it.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Whether it is still running.
    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.kill();
    }
}

fn push_line(output: &Mutex<String>, line: &str) {
    let mut output = output.lock().unwrap();
    output.push_str(line);
    output.push('\n');
}

fn keep(mut pipe: impl Read + Send + 'static, output: Arc<Mutex<String>>) {
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        while let Ok(n) = pipe.read(&mut buf) {
            if n == 0 {
                break;
            }
            output
                .lock()
                .unwrap()
                .push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    });
}

/// A running envserver, killed on drop.
pub struct EnvServer {
    process: Process,
    /// Where it listens.
    pub addr: SocketAddr,
}

impl EnvServer {
    /// Starts `python -m rewire_envserver --port 0` and waits for its listening line.
    pub fn start() -> Self {
        Self::start_with(&[])
    }

    /// Starts it on `port` (e.g. the port of one that was killed).
    pub fn start_on_port(port: u16) -> Self {
        Self::start_with(&["--port", &port.to_string()])
    }

    /// Like [`EnvServer::start`], with extra flags (a later `--port` wins).
    pub fn start_with(args: &[&str]) -> Self {
        let mut command = Command::new(python());
        command.args(startup::ENVSERVER_ARGS).args(args);
        let (process, found) = Process::spawn(command, &[startup::LISTENING], false);
        let addr = found[0].parse().expect("envserver printed a bad address");
        EnvServer { process, addr }
    }

    /// `http://ADDR`, for clients.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Its process id.
    pub fn pid(&self) -> u32 {
        self.process.pid()
    }

    /// Kills the server now (to test what clients see when it dies).
    pub fn kill(&mut self) {
        self.process.kill();
    }
}

/// A running rewire-proxy binary (stdout and stderr captured), killed on drop.
pub struct ProxyProcess {
    /// The process; [`Process::output`] is everything it logged.
    pub process: Process,
    /// Where its Env service listens.
    pub addr: SocketAddr,
    /// Where its Attack control service listens.
    pub control: SocketAddr,
}

impl ProxyProcess {
    /// Starts `binary` (tests get it as `env!("CARGO_BIN_EXE_rewire-proxy")`) on free loopback
    /// ports in front of `upstream`, with `extra` flags; waits for both listening lines.
    pub fn start(binary: &Path, upstream: &str, extra: &[&str]) -> Self {
        let mut command = Self::command(binary, upstream, "127.0.0.1:0");
        command.args(extra);
        Self::spawn(command)
    }

    /// The command [`ProxyProcess::start`] runs, with the control service on `control_listen`:
    /// add flags and environment, then [`ProxyProcess::spawn`] it.
    pub fn command(binary: &Path, upstream: &str, control_listen: &str) -> Command {
        let mut command = Command::new(binary);
        command
            .args([
                "--listen",
                "127.0.0.1:0",
                "--control-listen",
                control_listen,
            ])
            .args(["--upstream", upstream]);
        command
    }

    /// Spawns a proxy command and waits for both listening lines.
    pub fn spawn(command: Command) -> Self {
        let (process, found) =
            Process::spawn(command, &[startup::LISTENING, startup::CONTROL], true);
        let addr = found[0].parse().expect("proxy printed a bad address");
        let control: SocketAddr = found[1].parse().expect("proxy printed a bad address");
        // A wildcard bind (0.0.0.0) is reached on loopback.
        let control = if control.ip().is_unspecified() {
            SocketAddr::from(([127, 0, 0, 1], control.port()))
        } else {
            control
        };
        ProxyProcess {
            process,
            addr,
            control,
        }
    }

    /// `http://ADDR` of the Env service.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// `http://ADDR` of the control service.
    pub fn control_url(&self) -> String {
        format!("http://{}", self.control)
    }
}

/// Writes a rewire-learner checkpoint of an untrained CartPole-v1 DQN (Q-network with one
/// hidden layer of 16, seeded by candle's default init) to `dir`: a π_n for attack configs.
pub fn write_cartpole_policy(dir: &Path) {
    use rewire_nn::checkpoint::{build_networks, NetworkDesc, SpaceDesc, FORMAT_VERSION};
    let inf = f32::INFINITY;
    let sidecar = rewire_nn::Sidecar {
        format_version: FORMAT_VERSION,
        algorithm: "dqn".into(),
        env_id: "CartPole-v1".into(),
        observation_space: SpaceDesc::from_box(
            vec![4],
            &[-4.8, -inf, -0.42, -inf],
            &[4.8, inf, 0.42, inf],
        ),
        action_space: SpaceDesc::Discrete { n: 2, start: 0 },
        network: NetworkDesc::Q {
            hidden: vec![16],
            activation: rewire_nn::Activation::Relu,
        },
        obs_normalizer: None,
        hyperparameters: serde_json::json!({}),
        env_steps: 0,
        git_commit: None,
        eval: None,
    };
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(
        &varmap,
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    );
    build_networks(&sidecar, &vb).expect("the networks of the sidecar");
    rewire_nn::Checkpoint::save(dir, &varmap, &sidecar).expect("cannot write the checkpoint");
}

/// The contents of attacker snapshot bytes (safetensors): each tensor's raw bytes by name,
/// and the metadata. Two snapshots are equal when these are (the bytes themselves are not
/// comparable: the metadata map is written in arbitrary order).
pub type SnapshotParts = (
    std::collections::BTreeMap<String, Vec<u8>>,
    std::collections::BTreeMap<String, String>,
);

/// Parses snapshot bytes into [`SnapshotParts`].
pub fn snapshot_parts(bytes: &[u8]) -> SnapshotParts {
    let st = safetensors::SafeTensors::deserialize(bytes).expect("not safetensors");
    let tensors = st
        .tensors()
        .into_iter()
        .map(|(name, view)| (name, view.data().to_vec()))
        .collect();
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes).expect("no header");
    let meta = header
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    (tensors, meta)
}
