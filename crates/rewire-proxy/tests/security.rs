//! Nobody gets in, and nothing a client sends is run: the control token never appears in the
//! proxy's output (at any log level, with right and wrong tokens, as a flag or from the
//! environment), and Make payloads that would do something if they were evaluated or
//! unpickled get a clean status from the envserver and the proxy binary, with no side effect.

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use common::{assert_serves, make_with, raw_session};
use rewire_proto::v1::{self as pb, attack_client::AttackClient};
use rewire_settings::startup;
use rewire_testkit::{EnvServer, ProxyProcess};
use tonic::Code;

const PROXY: &str = env!("CARGO_BIN_EXE_rewire-proxy");
/// Make's keyword arguments.
type Kwargs = HashMap<String, pb::KwargValue>;

const TOKEN: &str = "tok-7f3a9c1e5b2d4068-secret";

fn with_authorization<T>(message: T, value: &str) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    request
        .metadata_mut()
        .insert("authorization", value.parse().unwrap());
    request
}

/// Calls that present `value` as the authorization: the Unauthenticated count.
async fn calls(control: &str, value: Option<&str>) -> usize {
    let mut client = AttackClient::connect(control.to_string()).await.unwrap();
    let mut refused = 0;
    for _ in 0..3 {
        let request = match value {
            Some(v) => with_authorization(pb::GetStatsRequest::default(), v),
            None => tonic::Request::new(pb::GetStatsRequest::default()),
        };
        match client.get_stats(request).await {
            Ok(_) => {}
            Err(status) => {
                assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
                assert!(!status.message().contains(TOKEN));
                refused += 1;
            }
        }
    }
    refused
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_control_token_never_reaches_the_logs() {
    let server = EnvServer::start();
    let binary = Path::new(PROXY);
    // As a flag and from the environment, at the chattiest log level (h2 and tonic included).
    for from_env in [false, true] {
        let mut command = ProxyProcess::command(binary, &server.url(), "0.0.0.0:0");
        command.env("RUST_LOG", "trace");
        if from_env {
            command.env("REWIRE_CONTROL_TOKEN", TOKEN);
        } else {
            command.args(["--control-token", TOKEN]);
        }
        let proxy = ProxyProcess::spawn(command);
        let control = proxy.control_url();
        assert_eq!(calls(&control, Some(&format!("Bearer {TOKEN}"))).await, 0);
        assert_eq!(calls(&control, Some("Bearer wrong")).await, 3);
        assert_eq!(calls(&control, Some(&format!("Bearer {TOKEN}x"))).await, 3);
        assert_eq!(
            calls(&control, Some(TOKEN)).await,
            3,
            "without the Bearer scheme"
        );
        assert_eq!(calls(&control, None).await, 3);
        assert_serves(&proxy.url()).await;
        let output = proxy.process.output();
        assert!(
            output.contains(&format!("{}0.0.0.0:", startup::CONTROL)),
            "{output}"
        );
        assert!(
            output.lines().count() > 20,
            "trace logging was not on:\n{output}"
        );
        assert!(
            !output.contains(TOKEN),
            "the token is in the proxy's output (env {from_env})"
        );
        assert!(
            !output.contains(&TOKEN[..12]),
            "a part of the token is in the output"
        );
    }
    // Neither --help nor a startup error prints it.
    for args in [
        vec!["--help"],
        vec!["--control-token", TOKEN, "--no-such-flag"],
    ] {
        let out = Command::new(binary)
            .args(&args)
            .env("REWIRE_CONTROL_TOKEN", TOKEN)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(!text.contains(TOKEN), "{args:?} printed the token:\n{text}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nothing_a_client_sends_is_evaluated() {
    let server = EnvServer::start();
    let proxy = ProxyProcess::start(Path::new(PROXY), &server.url(), &[]);
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("pwned");
    let m = marker.display();
    let code = format!("__import__('os').system('touch {m}')");
    // A pickle (protocol 0) whose loading would run os.system('touch MARKER').
    let pickle = format!("cos\nsystem\n(S'touch {m}'\ntR.");
    let text = |s: &str| pb::KwargValue {
        kind: Some(pb::kwarg_value::Kind::Text(s.to_string())),
    };
    let kwargs = |pairs: &[(&str, &str)]| -> Kwargs {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), text(v)))
            .collect()
    };
    let invalid = Some(Code::InvalidArgument);
    let cases: Vec<(&str, &str, Kwargs, Option<Code>)> = vec![
        (
            "code as an unknown kwarg",
            "CartPole-v1",
            kwargs(&[("x", &code)]),
            invalid,
        ),
        (
            "code as an int kwarg",
            "CartPole-v1",
            kwargs(&[("max_episode_steps", &code)]),
            invalid,
        ),
        (
            "a pickle as a kwarg",
            "CartPole-v1",
            kwargs(&[("x", &pickle)]),
            invalid,
        ),
        (
            "a pickle as an int kwarg",
            "CartPole-v1",
            kwargs(&[("max_episode_steps", &pickle)]),
            invalid,
        ),
        (
            "code as a kwarg name",
            "CartPole-v1",
            kwargs(&[(&code, "1")]),
            invalid,
        ),
        (
            "code as the env id",
            &code,
            HashMap::new(),
            Some(Code::NotFound),
        ),
        (
            "a pickle as the env id",
            &pickle,
            HashMap::new(),
            Some(Code::NotFound),
        ),
        (
            "a module to import",
            "os:system",
            HashMap::new(),
            Some(Code::NotFound),
        ),
        // CartPole does not check this flag's type: the text arrives as a plain str (truthy),
        // is accepted, and runs nothing.
        (
            "a pickle as a flag kwarg",
            "CartPole-v1",
            kwargs(&[("sutton_barto_reward", &pickle)]),
            None,
        ),
    ];
    for (name, env_id, kwargs, code) in cases {
        for endpoint in [server.url(), proxy.url()] {
            let (answered, status) =
                raw_session(&endpoint, vec![make_with(env_id, 1, kwargs.clone())]).await;
            assert_eq!(
                status.as_ref().map(|s| s.code()),
                code,
                "{name} at {endpoint}: {status:?}"
            );
            assert_eq!(
                answered,
                usize::from(code.is_none()),
                "{name} at {endpoint}"
            );
            assert!(
                !marker.exists(),
                "{name} at {endpoint} ran: {marker:?} exists"
            );
        }
    }
    for endpoint in [server.url(), proxy.url()] {
        assert_serves(&endpoint).await;
    }
    assert!(!marker.exists());
}
