//! The real rewire-proxy binary with a --config file: a file value applies, an environment
//! variable beats the file, a flag beats both, unknown keys are refused by name, relative paths
//! start from the file's folder, and a control token in the file is used but never printed.
//!
//! The listen address tells the layers apart: Linux routes all of 127.0.0.0/8 to loopback, so
//! each layer names its own 127.0.0.N and the proxy prints the address it bound.

use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use rewire_client::{Actions, EnvSession};
use rewire_proto::v1::{attack_client::AttackClient, GetStatsRequest};
use rewire_testkit::EnvServer;

/// A running rewire-proxy, killed on drop.
struct Proxy {
    child: Child,
    env: SocketAddr,
    control: SocketAddr,
    output: Arc<Mutex<String>>,
    readers: Vec<JoinHandle<()>>,
}

impl Proxy {
    /// Kills it and returns everything it printed (stdout and stderr).
    fn stop(mut self) -> String {
        let _ = self.child.kill();
        let _ = self.child.wait();
        for reader in self.readers.drain(..) {
            let _ = reader.join();
        }
        self.output.lock().unwrap().clone()
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// rewire-proxy run in `cwd`, with none of the test process's REWIRE_* variables.
fn proxy_command(cwd: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_rewire-proxy"));
    for (key, _) in std::env::vars_os() {
        if key.to_string_lossy().starts_with("REWIRE_") {
            cmd.env_remove(key);
        }
    }
    cmd.current_dir(cwd)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd
}

/// Starts the proxy and waits for both of its address lines; Err(its output) if it exits first.
fn start(mut cmd: Command) -> Result<Proxy, String> {
    let mut child = cmd.spawn().expect("cannot start rewire-proxy");
    let output = Arc::new(Mutex::new(String::new()));
    let mut stderr = child.stderr.take().unwrap();
    let err_output = output.clone();
    let mut readers = vec![std::thread::spawn(move || {
        let mut text = String::new();
        let _ = stderr.read_to_string(&mut text);
        err_output.lock().unwrap().push_str(&text);
    })];
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut addr = |prefix: &str| -> Option<SocketAddr> {
        let line = lines.next()?.ok()?;
        output.lock().unwrap().push_str(&format!("{line}\n"));
        line.strip_prefix(prefix)?.trim().parse().ok()
    };
    let env = addr("rewire-proxy listening on ");
    let control = addr("rewire-proxy control on ");
    let (Some(env), Some(control)) = (env, control) else {
        let _ = child.kill();
        let _ = child.wait();
        for reader in readers {
            let _ = reader.join();
        }
        let printed = output.lock().unwrap().clone();
        return Err(printed);
    };
    let out_output = output.clone();
    readers.push(std::thread::spawn(move || {
        for line in lines.map_while(Result::ok) {
            out_output.lock().unwrap().push_str(&format!("{line}\n"));
        }
    }));
    Ok(Proxy {
        child,
        env,
        control,
        output,
        readers,
    })
}

/// A folder with `proxy.toml` holding `text`, and another folder to run the proxy in.
fn setup(text: &str) -> (tempfile::TempDir, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("proxy.toml"), text).unwrap();
    (dir, tempfile::tempdir().unwrap())
}

const BASE: &str = "listen = \"127.0.0.2:0\"\ncontrol_listen = \"127.0.0.1:0\"\n";

#[tokio::test]
async fn file_values_apply_and_relative_paths_start_from_the_files_folder_and_host_port_is_http() {
    let envserver = EnvServer::start();
    // HOST:PORT without a scheme, on both sides of the proxy: http is meant.
    let text = format!(
        "{BASE}upstream = \"{}\"\naudit_dir = \"audit\"\n",
        envserver.url().trim_start_matches("http://")
    );
    let (dir, cwd) = setup(&text);
    let mut cmd = proxy_command(cwd.path());
    cmd.arg("--config").arg(dir.path().join("proxy.toml"));
    let proxy = start(cmd).expect("rewire-proxy refused the file");
    assert_eq!(proxy.env.ip().to_string(), "127.0.0.2");
    // The upstream of the file: a session through the proxy reaches the envserver.
    let url = proxy.env.to_string();
    let mut session = EnvSession::connect(&url, "CartPole-v1", 2, Default::default())
        .await
        .unwrap();
    session.reset(Some(0)).await.unwrap();
    let batch = session.step(Actions::Discrete(vec![0, 1])).await.unwrap();
    assert_eq!(batch.reward, vec![1.0, 1.0]);
    drop(session);
    // audit_dir = "audit" is the file's folder's audit/, not the working directory's.
    assert!(dir.path().join("audit").is_dir());
    assert!(!cwd.path().join("audit").exists());
    let audits = std::fs::read_dir(dir.path().join("audit")).unwrap().count();
    assert_eq!(audits, 1, "one audit CSV for the one session");
    proxy.stop();
}

#[test]
fn an_environment_variable_beats_the_file_and_a_flag_beats_both() {
    let (dir, cwd) = setup(BASE);
    let file = dir.path().join("proxy.toml");
    // The file alone, found through REWIRE_PROXY_CONFIG.
    let mut cmd = proxy_command(cwd.path());
    cmd.env("REWIRE_PROXY_CONFIG", &file);
    assert_eq!(start(cmd).unwrap().env.ip().to_string(), "127.0.0.2");
    // The environment variable beats the file.
    let mut cmd = proxy_command(cwd.path());
    cmd.env("REWIRE_PROXY_CONFIG", &file)
        .env("REWIRE_PROXY_LISTEN", "127.0.0.3:0");
    let proxy = start(cmd).unwrap();
    assert_eq!(proxy.env.ip().to_string(), "127.0.0.3");
    // The file still applies where the environment is silent.
    assert_eq!(proxy.control.ip().to_string(), "127.0.0.1");
    drop(proxy);
    // The flag beats both.
    let mut cmd = proxy_command(cwd.path());
    cmd.env("REWIRE_PROXY_CONFIG", &file)
        .env("REWIRE_PROXY_LISTEN", "127.0.0.3:0")
        .args(["--listen", "127.0.0.4:0"]);
    assert_eq!(start(cmd).unwrap().env.ip().to_string(), "127.0.0.4");
}

#[test]
fn bad_files_are_refused_naming_the_key() {
    for (text, expected) in [
        ("bogus_key = 1\n", "unknown key `bogus_key`"),
        ("audit-dir = \"a\"\n", "`audit_dir`"),
        ("upstream = 50051\n", "key `upstream`"),
        ("attack = \"bilevl\"\n", "key `attack`"),
        ("config = \"other.toml\"\n", "unknown key `config`"),
    ] {
        let (dir, cwd) = setup(&format!("{BASE}{text}"));
        let mut cmd = proxy_command(cwd.path());
        cmd.arg("--config").arg(dir.path().join("proxy.toml"));
        let output = start(cmd)
            .err()
            .unwrap_or_else(|| panic!("accepted {text:?}"));
        assert!(
            output.contains(expected) && output.contains("proxy.toml"),
            "{text:?}: {output}"
        );
    }
    // A missing file is named too.
    let cwd = tempfile::tempdir().unwrap();
    let mut cmd = proxy_command(cwd.path());
    cmd.args(["--config", "missing.toml"]);
    assert!(start(cmd).err().unwrap().contains("missing.toml"));
}

#[tokio::test]
async fn the_control_token_of_the_file_is_used_and_never_printed() {
    const TOKEN: &str = "file-token-7f3a9c";
    let (dir, cwd) = setup(&format!("{BASE}control_token = \"{TOKEN}\"\n"));
    let mut cmd = proxy_command(cwd.path());
    cmd.arg("--config")
        .arg(dir.path().join("proxy.toml"))
        .env("RUST_LOG", "trace");
    let proxy = start(cmd).unwrap();
    let mut client = AttackClient::connect(format!("http://{}", proxy.control))
        .await
        .unwrap();
    let refused = client.get_stats(GetStatsRequest::default()).await;
    assert_eq!(refused.unwrap_err().code(), tonic::Code::Unauthenticated);
    let mut request = tonic::Request::new(GetStatsRequest::default());
    request
        .metadata_mut()
        .insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
    client.get_stats(request).await.expect("the file's token");
    let output = proxy.stop();
    assert!(output.contains("rewire-proxy up"), "{output}");
    assert!(!output.contains(TOKEN), "the token was printed: {output}");

    // Nor in errors: a token of the wrong type, or one not quoted (a syntax error).
    for text in [
        "control_token = 7310925843\n",
        "control_token = file-token-7f3a9c\n",
    ] {
        let (dir, cwd) = setup(&format!("{BASE}{text}"));
        let mut cmd = proxy_command(cwd.path());
        cmd.arg("--config").arg(dir.path().join("proxy.toml"));
        let output = start(cmd).err().unwrap();
        assert!(output.contains("proxy.toml"), "{output}");
        assert!(
            !output.contains(TOKEN) && !output.contains("7310925843"),
            "{output}"
        );
    }
}
