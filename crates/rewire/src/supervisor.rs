//! Starts rewire's services as child processes on loopback, waits until they are healthy, and
//! stops every one of them again: on success, on failure (drop kills) and on SIGINT/SIGTERM.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use rewire_settings::startup;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};
use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient};

/// How long a service may take to print its listening line (the envserver imports MuJoCo).
const READY_TIMEOUT: Duration = Duration::from_secs(60);
/// How long a service may take to report SERVING after it listens.
const HEALTH_TIMEOUT: Duration = Duration::from_secs(20);
/// How long a child gets between SIGTERM and SIGKILL.
const GRACE: Duration = Duration::from_secs(3);

/// Where to find the programs the supervisor starts.
#[derive(Debug, Clone)]
pub struct Programs {
    /// The Python interpreter of the venv that has rewire_envserver installed.
    pub python: PathBuf,
    /// The directory holding the rewire-proxy and rewire-learner binaries.
    pub bin_dir: PathBuf,
}

impl Programs {
    /// `python` as given, else `.venv/bin/python` when it exists, else `python3`; binaries
    /// next to the running `rewire` executable.
    pub fn locate(python: Option<PathBuf>) -> Result<Self> {
        let python = python.unwrap_or_else(|| {
            let venv = PathBuf::from(".venv/bin/python");
            if venv.exists() {
                venv
            } else {
                PathBuf::from("python3")
            }
        });
        let exe = std::env::current_exe().context("cannot locate the rewire executable")?;
        let bin_dir = exe
            .parent()
            .context("the rewire executable has no directory")?
            .to_path_buf();
        Ok(Programs { python, bin_dir })
    }

    /// The path of a sibling binary such as `rewire-proxy`.
    pub fn binary(&self, name: &str) -> PathBuf {
        self.bin_dir.join(name)
    }
}

/// The two addresses of a started proxy.
#[derive(Debug, Clone, Copy)]
pub struct ProxyAddrs {
    /// The Env service.
    pub env: SocketAddr,
    /// The Attack control service.
    pub control: SocketAddr,
}

struct Managed {
    name: String,
    child: Child,
}

/// Owns the child processes of one run.
pub struct Supervisor {
    children: Vec<Managed>,
    log_dir: PathBuf,
}

impl Supervisor {
    /// Children's stderr goes to `log_dir/NAME.log`.
    pub fn new(log_dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(log_dir)
            .with_context(|| format!("cannot create {}", log_dir.display()))?;
        Ok(Supervisor {
            children: Vec::new(),
            log_dir: log_dir.to_path_buf(),
        })
    }

    /// The process id of the child started as `name`, while it runs.
    pub fn pid(&self, name: &str) -> Option<u32> {
        self.children
            .iter()
            .find(|managed| managed.name == name)
            .and_then(|managed| managed.child.id())
    }

    /// Starts the envserver on a free loopback port and waits until it is healthy.
    pub async fn start_envserver(&mut self, programs: &Programs) -> Result<SocketAddr> {
        let python = programs.python.clone();
        self.start_service("envserver", &python, &startup::ENVSERVER_ARGS)
            .await
    }

    /// Starts rewire-proxy on a free loopback port in front of `upstream` (logs to NAME.log).
    pub async fn start_proxy(
        &mut self,
        name: &str,
        programs: &Programs,
        upstream: SocketAddr,
        extra_args: &[String],
    ) -> Result<SocketAddr> {
        Ok(self
            .start_proxy_with_control(name, programs, upstream, extra_args)
            .await?
            .env)
    }

    /// [`Supervisor::start_proxy`], also returning its control service's address.
    pub async fn start_proxy_with_control(
        &mut self,
        name: &str,
        programs: &Programs,
        upstream: SocketAddr,
        extra_args: &[String],
    ) -> Result<ProxyAddrs> {
        let upstream = format!("http://{upstream}");
        let mut args = vec![
            "--listen",
            "127.0.0.1:0",
            "--control-listen",
            "127.0.0.1:0",
            "--upstream",
            &upstream,
        ];
        args.extend(extra_args.iter().map(String::as_str));
        let program = programs.binary("rewire-proxy");
        let addrs = self
            .start_announcing(
                name,
                &program,
                &args,
                &[startup::LISTENING, startup::CONTROL],
            )
            .await?;
        Ok(ProxyAddrs {
            env: addrs[0],
            control: addrs[1],
        })
    }

    /// Starts `rewire bench relay` forwarding to `upstream` (it has no health service).
    pub async fn start_relay(&mut self, upstream: SocketAddr) -> Result<SocketAddr> {
        let rewire = std::env::current_exe()?;
        let upstream = upstream.to_string();
        let args = ["bench", "relay", "--upstream", &upstream];
        Ok(self
            .start_announcing("relay", &rewire, &args, &[startup::LISTENING])
            .await?[0])
    }

    /// Starts a service that prints `… listening on ADDR` once bound, then waits for its
    /// grpc.health.v1 to report SERVING.
    pub async fn start_service(
        &mut self,
        name: &str,
        program: &Path,
        args: &[&str],
    ) -> Result<SocketAddr> {
        Ok(self
            .start_announcing(name, program, args, &[startup::LISTENING])
            .await?[0])
    }

    /// Starts a service that prints one `… MARKER ADDR` line per marker, in order; waits for
    /// grpc.health.v1 at the first address to report SERVING.
    async fn start_announcing(
        &mut self,
        name: &str,
        program: &Path,
        args: &[&str],
        markers: &[&str],
    ) -> Result<Vec<SocketAddr>> {
        let log = self.log_file(name)?;
        let mut child = Command::new(program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(log)
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("cannot start {name} ({})", program.display()))?;
        let stdout = child.stdout.take().context("child stdout")?;
        self.children.push(Managed {
            name: name.to_string(),
            child,
        });
        let mut lines = BufReader::new(stdout).lines();
        let ready = tokio::time::timeout(READY_TIMEOUT, async {
            let mut found = Vec::new();
            while let Some(line) = lines.next_line().await? {
                if let Some(addr) = startup::announced(&line, markers[found.len()]) {
                    found.push(addr.to_string());
                    if found.len() == markers.len() {
                        return Ok(Some(found));
                    }
                }
            }
            Ok::<_, std::io::Error>(None)
        })
        .await;
        let printed = match ready {
            Ok(Ok(Some(printed))) => printed,
            Ok(Ok(None)) | Ok(Err(_)) => bail!(
                "{name} exited before it was ready; its log {}:\n{}",
                self.log_path(name).display(),
                self.log_tail(name)
            ),
            Err(_) => bail!("{name} was not ready within {READY_TIMEOUT:?}"),
        };
        // Keep draining stdout so that the child never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        let addrs = printed
            .iter()
            .map(|addr| {
                addr.parse()
                    .with_context(|| format!("{name} printed an unparsable address {addr:?}"))
            })
            .collect::<Result<Vec<SocketAddr>>>()?;
        wait_healthy(name, addrs[0]).await?;
        tracing::debug!(addr = %addrs[0], "{name} is serving");
        Ok(addrs)
    }

    /// Runs a job to completion (stdout and stderr inherited), under supervision.
    pub async fn run_job(&mut self, name: &str, program: &Path, args: &[String]) -> Result<()> {
        self.run(name, program, args, None).await
    }

    /// Runs a job to completion with its stdout and stderr in NAME.log, under supervision.
    pub async fn run_logged_job(
        &mut self,
        name: &str,
        program: &Path,
        args: &[String],
    ) -> Result<()> {
        let log = self.log_file(name)?;
        let result = self.run(name, program, args, Some(log)).await;
        result.with_context(|| format!("its log: {}", self.log_path(name).display()))
    }

    async fn run(
        &mut self,
        name: &str,
        program: &Path,
        args: &[String],
        log: Option<std::fs::File>,
    ) -> Result<()> {
        let mut command = Command::new(program);
        if let Some(log) = log {
            command.stdout(log.try_clone()?).stderr(log);
        }
        let child = command
            .args(args)
            .stdin(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("cannot start {name} ({})", program.display()))?;
        self.children.push(Managed {
            name: name.to_string(),
            child,
        });
        let status = self
            .children
            .last_mut()
            .expect("just pushed")
            .child
            .wait()
            .await?;
        check_exit(name, status)
    }

    /// Stops every child, newest first: SIGTERM, then SIGKILL after a grace period.
    pub async fn shutdown(mut self) {
        while let Some(mut managed) = self.children.pop() {
            if let Ok(Some(_)) = managed.child.try_wait() {
                continue;
            }
            if let Some(pid) = managed.child.id() {
                let _ = kill(Pid::from_raw(pid as i32), Signal::SIGTERM);
            }
            match tokio::time::timeout(GRACE, managed.child.wait()).await {
                Ok(_) => tracing::debug!("{} stopped", managed.name),
                Err(_) => {
                    tracing::warn!("{} ignored SIGTERM; killing it", managed.name);
                    let _ = managed.child.kill().await;
                }
            }
        }
    }

    fn log_path(&self, name: &str) -> PathBuf {
        self.log_dir.join(format!("{name}.log"))
    }

    fn log_file(&self, name: &str) -> Result<std::fs::File> {
        let path = self.log_path(name);
        std::fs::File::create(&path).with_context(|| format!("cannot create {}", path.display()))
    }

    fn log_tail(&self, name: &str) -> String {
        let text = std::fs::read_to_string(self.log_path(name)).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(20)..].join("\n")
    }
}

fn check_exit(name: &str, status: ExitStatus) -> Result<()> {
    if status.success() {
        Ok(())
    } else {
        bail!("{name} failed: {status}")
    }
}

/// Polls grpc.health.v1 until the server reports SERVING.
async fn wait_healthy(name: &str, addr: SocketAddr) -> Result<()> {
    let deadline = tokio::time::Instant::now() + HEALTH_TIMEOUT;
    let url = format!("http://{addr}");
    loop {
        if let Ok(channel) = rewire_client::connect(&url).await {
            let request = tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            };
            if let Ok(response) = HealthClient::new(channel).check(request).await {
                if response.into_inner().status() == ServingStatus::Serving {
                    return Ok(());
                }
            }
        }
        if tokio::time::Instant::now() > deadline {
            bail!("{name} at {addr} did not report SERVING within {HEALTH_TIMEOUT:?}");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}
