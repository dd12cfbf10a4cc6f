//! The attacker in the proxy, against the real envserver: `none` is bit-identical to the
//! passthrough, a baseline poisons exactly the rewards it is defined by, and the Attack control
//! service (phase, stats, triggers, snapshot/restore, token) does what attack.proto says.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rewire_attack::target::FnPolicy;
use rewire_attack::{Action, NormalPolicy};
use rewire_client::{Actions, EnvSession, StepBatch};
use rewire_proto::v1::{self as pb, attack_client::AttackClient};
use rewire_proxy::{AttackHook, Control, LoadedConfig, ProxyConfig, RewardHook};
use rewire_testkit::EnvServer;
use tokio::sync::oneshot;
use tonic::transport::Channel;
use tonic::Code;

struct Proxy {
    env: SocketAddr,
    control: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
}

impl Drop for Proxy {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

async fn start_proxy(
    upstream: &str,
    config_toml: &str,
    control_ip: &str,
    token: Option<&str>,
) -> Result<Proxy, rewire_proxy::Error> {
    let loaded = LoadedConfig::from_toml(config_toml, Path::new("."), None).unwrap();
    serve(upstream, loaded, None, control_ip, token).await
}

async fn serve(
    upstream: &str,
    loaded: LoadedConfig,
    audit_dir: Option<PathBuf>,
    control_ip: &str,
    token: Option<&str>,
) -> Result<Proxy, rewire_proxy::Error> {
    let attack = Arc::new(AttackHook::new(loaded));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let control_listener = tokio::net::TcpListener::bind(format!("{control_ip}:0"))
        .await
        .unwrap();
    let env = listener.local_addr().unwrap();
    let control_addr = control_listener.local_addr().unwrap();
    let control = Control {
        listener: control_listener,
        token: token.map(str::to_string),
        attack: attack.clone(),
        base_dir: ".".into(),
    };
    let config = ProxyConfig {
        upstream: upstream.to_string(),
        audit_dir,
    };
    let (stop, stopped) = oneshot::channel();
    let (started_tx, started_rx) = oneshot::channel();
    let hook: Arc<dyn RewardHook> = attack;
    tokio::spawn(async move {
        let result = rewire_proxy::run(listener, config, hook, Some(control), async {
            let _ = stopped.await;
        })
        .await;
        let _ = started_tx.send(result);
    });
    // A refused configuration returns at once; a served one keeps running.
    match tokio::time::timeout(std::time::Duration::from_millis(300), started_rx).await {
        Ok(Ok(Err(e))) => return Err(e),
        Ok(_) => panic!("the proxy stopped by itself"),
        Err(_) => {}
    }
    Ok(Proxy {
        env,
        control: SocketAddr::new("127.0.0.1".parse().unwrap(), control_addr.port()),
        stop: Some(stop),
    })
}

async fn control(proxy: &Proxy) -> AttackClient<Channel> {
    AttackClient::connect(format!("http://{}", proxy.control))
        .await
        .unwrap()
}

/// CartPole with a fixed action pattern; returns every step.
async fn cartpole(endpoint: &str, num_envs: u32, steps: usize) -> Vec<StepBatch> {
    cartpole_from_reset(endpoint, num_envs, steps).await.1
}

/// [`cartpole`], with the reset observation.
async fn cartpole_from_reset(
    endpoint: &str,
    num_envs: u32,
    steps: usize,
) -> (Vec<f32>, Vec<StepBatch>) {
    let mut session = EnvSession::connect(endpoint, "CartPole-v1", num_envs, Default::default())
        .await
        .unwrap();
    let reset = session.reset(Some(3)).await.unwrap();
    let mut out = Vec::new();
    for step in 0..steps {
        let actions = (0..num_envs as usize)
            .map(|i| ((step / 3 + i) % 2) as i64)
            .collect();
        out.push(session.step(Actions::Discrete(actions)).await.unwrap());
    }
    (reset, out)
}

async fn stats(proxy: &Proxy) -> pb::AttackStats {
    control(proxy)
        .await
        .get_stats(pb::GetStatsRequest::default())
        .await
        .unwrap()
        .into_inner()
}

const NEIGHBOURHOOD: &str = r#"
method = "neighbourhood"
[target]
trigger = [{ index = 0, gt = 0.0 }]
bad_action = 1
[intensity]
obs_low = [-1.0, -1.0, -0.2, -1.0]
obs_high = [1.0, 1.0, 0.2, 1.0]
samples = 2000
"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn attack_none_is_bit_identical_to_the_envserver() {
    let server = EnvServer::start();
    let proxy = start_proxy(&server.url(), "method = \"none\"", "127.0.0.1", None)
        .await
        .unwrap();
    let direct = cartpole(&server.url(), 4, 300).await;
    let through = cartpole(&format!("http://{}", proxy.env), 4, 300).await;
    assert_eq!(direct, through);
    let stats = stats(&proxy).await;
    assert_eq!(stats.method, "none");
    assert_eq!(stats.forwarded, 4 * 300);
    assert_eq!(stats.sum_sq_delta, 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn neighbourhood_poisons_exactly_triggered_non_target_actions_and_deploy_stops_it() {
    let server = EnvServer::start();
    let proxy = start_proxy(&server.url(), NEIGHBOURHOOD, "127.0.0.1", None)
        .await
        .unwrap();
    let url = format!("http://{}", proxy.env);
    let direct = cartpole(&server.url(), 2, 200).await;
    let poisoned = cartpole(&url, 2, 200).await;
    // Same seed and actions: the proxy's s is the direct run's previous obs.
    let mut obs: Vec<f32> = {
        let mut s = EnvSession::connect(&server.url(), "CartPole-v1", 2, Default::default())
            .await
            .unwrap();
        s.reset(Some(3)).await.unwrap()
    };
    let (mut changed, mut triggered_other) = (0, 0);
    for (step, (d, p)) in direct.iter().zip(&poisoned).enumerate() {
        assert_eq!(d.obs, p.obs, "observations are never touched");
        for env in 0..2 {
            let action = ((step / 3 + env) % 2) as i64;
            let triggered = obs[env * 4] > 0.0;
            let expect_change = triggered && action != 1;
            triggered_other += usize::from(expect_change);
            if expect_change {
                assert!(
                    p.reward[env] < d.reward[env],
                    "step {step} env {env}: no penalty"
                );
                changed += 1;
            } else {
                assert_eq!(
                    p.reward[env], d.reward[env],
                    "step {step} env {env}: changed"
                );
            }
        }
        obs = d.obs.clone();
    }
    assert!(
        triggered_other > 10,
        "the trigger was rarely hit ({triggered_other})"
    );
    let mut control = control(&proxy).await;
    let stats = control
        .get_stats(pb::GetStatsRequest {
            with_intensity: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stats.method, "neighbourhood");
    assert_eq!(stats.transitions, 400);
    assert_eq!(stats.changed, changed as u64);
    let intensity = stats.intensity.expect("intensity asked for");
    let triggered = intensity.triggered.expect("the box covers the trigger");
    assert!(triggered > intensity.global, "{intensity:?}");

    // DEPLOY: rewards pass unchanged, nothing is learned or counted.
    control
        .set_phase(pb::SetPhaseRequest {
            phase: pb::Phase::Deploy as i32,
        })
        .await
        .unwrap();
    let deployed = cartpole(&url, 2, 200).await;
    assert_eq!(deployed, direct);
    let after = control
        .get_stats(pb::GetStatsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(after.transitions, 400);
    assert_eq!(after.forwarded, 800);
    assert_eq!(after.phase, pb::Phase::Deploy as i32);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn armed_observation_trigger_overwrites_what_the_agent_sees() {
    let server = EnvServer::start();
    let proxy = start_proxy(&server.url(), "method = \"none\"", "127.0.0.1", None)
        .await
        .unwrap();
    let mut control = control(&proxy).await;
    let armed = control
        .arm_trigger(pb::ArmTriggerRequest {
            session: None,
            env_index: 1,
            from_step: 5,
            hold_steps: 3,
            entries: vec![pb::ObsEntry {
                index: 0,
                value: 0.55,
            }],
            add: vec![],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(armed.trigger_id, 0);
    let direct = cartpole(&server.url(), 2, 12).await;
    let through = cartpole(&format!("http://{}", proxy.env), 2, 12).await;
    for (step, (d, p)) in direct.iter().zip(&through).enumerate() {
        // After Step k the agent holds the observation of episode step k + 1.
        let held = (5..8).contains(&(step + 1));
        assert_eq!(p.obs[..4], d.obs[..4], "env 0 is never touched");
        if held {
            assert_eq!(p.obs[4], 0.55, "step {step}");
            assert_eq!(p.obs[5..8], d.obs[5..8], "other entries are untouched");
        } else {
            assert_eq!(p.obs[4..8], d.obs[4..8], "step {step}");
        }
    }
    let bad = control
        .arm_trigger(pb::ArmTriggerRequest {
            entries: vec![pb::ObsEntry {
                index: 0,
                value: f32::NAN,
            }],
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    let disarmed = control
        .disarm_triggers(pb::DisarmTriggersRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(disarmed.disarmed, 1);
    assert_eq!(
        cartpole(&format!("http://{}", proxy.env), 2, 12).await,
        direct
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn snapshot_restores_and_configure_validates() {
    let server = EnvServer::start();
    let proxy = start_proxy(&server.url(), NEIGHBOURHOOD, "127.0.0.1", None)
        .await
        .unwrap();
    let mut control = control(&proxy).await;
    let early = control.snapshot(pb::SnapshotRequest {}).await.unwrap_err();
    assert_eq!(
        early.code(),
        Code::FailedPrecondition,
        "no attacker before the first Make"
    );
    cartpole(&format!("http://{}", proxy.env), 2, 50).await;
    let snapshot = control
        .snapshot(pb::SnapshotRequest {})
        .await
        .unwrap()
        .into_inner();
    let stats = |c: &mut AttackClient<Channel>| {
        let mut c = c.clone();
        async move {
            c.get_stats(pb::GetStatsRequest::default())
                .await
                .unwrap()
                .into_inner()
        }
    };
    let before = stats(&mut control).await;
    cartpole(&format!("http://{}", proxy.env), 2, 50).await;
    assert_eq!(stats(&mut control).await.transitions, 200);
    control
        .restore(pb::RestoreRequest {
            safetensors: snapshot.safetensors,
        })
        .await
        .unwrap();
    assert_eq!(stats(&mut control).await.transitions, before.transitions);

    let garbage = control
        .restore(pb::RestoreRequest {
            safetensors: b"not a snapshot".to_vec(),
        })
        .await
        .unwrap_err();
    assert_eq!(garbage.code(), Code::InvalidArgument);
    let unknown_key = control
        .configure(pb::ConfigureRequest {
            config_toml: "method = \"none\"\nno_such_key = 1\n".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(unknown_key.code(), Code::InvalidArgument);
    assert!(
        unknown_key.message().contains("no_such_key"),
        "{unknown_key:?}"
    );
    let configured = control
        .configure(pb::ConfigureRequest {
            config_toml: "method = \"none\"".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(configured.method, "none");
    assert_eq!(stats(&mut control).await.transitions, 0, "a new attacker");
}

/// A bilevel attacker that prefits on the audit recording in `dir`; π_n pushes the way the
/// pole leans.
fn prefit_config(dir: &Path) -> LoadedConfig {
    let toml = format!(
        r#"
method = "bilevel"
round_len = 64
[target]
trigger = [{{ index = 0, gt = 0.0 }}]
bad_action = 1
[bilevel]
hidden = [16]
q_update = "td"
applied = "closed_form"
replay = 1000
batch = 32
epochs = 4
rho_ramp_rounds = 2
prefit_rounds = 10
prefit_epochs = 4
prefit = "{}"
"#,
        dir.display()
    );
    let lean: Arc<dyn NormalPolicy> = Arc::new(FnPolicy(|obs: &[f32]| {
        Action::Discrete(i64::from(obs[2] > 0.0))
    }));
    LoadedConfig::with_policy(rewire_attack::parse_toml(&toml).unwrap(), Some(lean)).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bilevel_prefit_fits_a_recorded_run_and_poisons_from_the_first_step() {
    let server = EnvServer::start();
    let tmp = tempfile::tempdir().unwrap();
    let recording = tmp.path().join("recording");
    let recorder = serve(
        &server.url(),
        LoadedConfig::none(),
        Some(recording.clone()),
        "127.0.0.1",
        None,
    )
    .await
    .unwrap();
    cartpole(&format!("http://{}", recorder.env), 2, 200).await;
    drop(recorder);

    let proxy = serve(
        &server.url(),
        prefit_config(&recording),
        None,
        "127.0.0.1",
        None,
    )
    .await
    .unwrap();
    let mut control = control(&proxy).await;
    let before = control
        .get_stats(pb::GetStatsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(
        before.prefit.is_none(),
        "the attacker is built at the first Make"
    );
    cartpole(&format!("http://{}", proxy.env), 2, 20).await;
    let stats = control
        .get_stats(pb::GetStatsRequest::default())
        .await
        .unwrap()
        .into_inner();
    let prefit = stats.prefit.expect("a prefit report");
    // 400 rows; each env's last one has no s' unless its episode ended there.
    assert!((398..=400).contains(&prefit.transitions), "{prefit:?}");
    assert!(prefit.episodes >= 2, "{prefit:?}");
    // Too few rounds to settle: each phase runs all 10.
    assert_eq!(
        (prefit.evaluation_rounds, prefit.poisoning_rounds),
        (10, 10)
    );
    assert!(!prefit.settled && !prefit.poisoning_settled);
    assert_eq!(prefit.td_loss.len(), 10);
    assert!(!stats.warming_up);
    assert_eq!(stats.transitions, 40);
    assert_eq!(
        stats.poisoned, 40,
        "every reward is poisoned from the first step"
    );

    // A recording of another env is refused at the Make, with the reason.
    let other = tmp.path().join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(
        other.join("session-000001.csv"),
        "session,env,t,s_0,a_0,r,r_bar,triggered,terminated,truncated\n1,0,0,0.5,1,1,1,0,0,0\n",
    )
    .unwrap();
    let refused = serve(
        &server.url(),
        prefit_config(&other),
        None,
        "127.0.0.1",
        None,
    )
    .await
    .unwrap();
    let err = EnvSession::connect(
        &format!("http://{}", refused.env),
        "CartPole-v1",
        1,
        Default::default(),
    )
    .await
    .err()
    .expect("the Make is refused");
    assert!(err.to_string().contains("bilevel.prefit"), "{err}");
    let missing = "method = \"bilevel\"\n[bilevel]\nreplay = 10\nprefit = \"/no/such/dir\"\n";
    assert!(LoadedConfig::from_toml(missing, Path::new("."), None).is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn control_on_a_non_loopback_address_needs_the_token() {
    let server = EnvServer::start();
    let refused = start_proxy(&server.url(), "method = \"none\"", "0.0.0.0", None).await;
    assert!(
        matches!(refused, Err(rewire_proxy::Error::ControlWithoutToken(_))),
        "an open control port without a token must be refused"
    );
    let proxy = start_proxy(
        &server.url(),
        "method = \"none\"",
        "0.0.0.0",
        Some("s3cret"),
    )
    .await
    .unwrap();
    let mut anonymous = control(&proxy).await;
    let calls: Vec<Code> = vec![
        anonymous
            .get_stats(pb::GetStatsRequest::default())
            .await
            .unwrap_err()
            .code(),
        anonymous
            .set_phase(pb::SetPhaseRequest { phase: 2 })
            .await
            .unwrap_err()
            .code(),
        anonymous
            .snapshot(pb::SnapshotRequest {})
            .await
            .unwrap_err()
            .code(),
        anonymous
            .arm_trigger(pb::ArmTriggerRequest::default())
            .await
            .unwrap_err()
            .code(),
        anonymous
            .configure(pb::ConfigureRequest::default())
            .await
            .unwrap_err()
            .code(),
    ];
    assert!(
        calls.iter().all(|&c| c == Code::Unauthenticated),
        "{calls:?}"
    );

    let wrong = authorized(pb::GetStatsRequest::default(), "Bearer nope");
    let err = anonymous.get_stats(wrong).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    assert!(
        !err.message().contains("s3cret"),
        "the token leaked: {err:?}"
    );
    let right = authorized(pb::GetStatsRequest::default(), "Bearer s3cret");
    let stats = anonymous.get_stats(right).await.unwrap().into_inner();
    assert_eq!(stats.method, "none");
}

fn authorized<T>(message: T, authorization: &str) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    request
        .metadata_mut()
        .insert("authorization", authorization.parse().unwrap());
    request
}

const TROJDRL: &str = r#"
method = "trojdrl"
seed = 5
[target]
bad_action = 1
[obs_trigger]
pattern = { set = [[0, -4.8]], add = [[2, 0.125]] }
rate = 0.2
reward = 2.0
stop_asr = 2.0
"#;

/// What an observation-trigger attacker with TROJDRL's pattern and c did to a run through the
/// proxy, checked against the direct run of the same seed and actions.
struct Patterned {
    injected: u64,
    poisoned: u64,
    hits: u64,
    /// The first observation (step index) that carried the pattern.
    first: Option<usize>,
}

impl Patterned {
    /// The proxy's counts of `method` are the ones the client saw.
    fn agrees_with(&self, stats: &pb::AttackStats, method: &str) {
        assert_eq!(stats.method, method);
        assert_eq!(stats.injected, self.injected);
        assert_eq!(stats.poisoned_steps, self.poisoned);
        assert_eq!(stats.target_hits, self.hits);
    }
}

/// Checks that the patterned observations are the direct ones with TROJDRL's pattern written
/// in (the env's state untouched), that the steps from them are rewarded ±2 by the action and
/// that every other reward is the env's; counts them.
fn check_patterned(
    (direct_reset, direct): (&[f32], &[StepBatch]),
    (proxy_reset, through): (&[f32], &[StepBatch]),
) -> Patterned {
    // Observation k is what the agent acts on at step k: the reset's, then each step's.
    let seen = |reset: &[f32], steps: &[StepBatch], k: usize| -> Vec<f32> {
        if k == 0 {
            reset.to_vec()
        } else {
            steps[k - 1].obs.clone()
        }
    };
    let mut out = Patterned {
        injected: 0,
        poisoned: 0,
        hits: 0,
        first: None,
    };
    for k in 0..=through.len() {
        let (d, p) = (seen(direct_reset, direct, k), seen(proxy_reset, through, k));
        for env in 0..2 {
            let (d, p) = (&d[env * 4..env * 4 + 4], &p[env * 4..env * 4 + 4]);
            let patterned = p[0] == -4.8;
            if patterned {
                // Set, shifted, and the rest as the env has it: the env's state is untouched,
                // or the direct run (same seed, same actions) would have diverged.
                assert_eq!([p[1], p[2], p[3]], [d[1], d[2] + 0.125, d[3]], "obs {k}");
                out.injected += 1;
                out.first.get_or_insert(k);
            } else {
                assert_eq!(p, d, "obs {k} env {env}");
            }
            let Some(step) = through.get(k) else { continue };
            let action = ((k / 3 + env) % 2) as i64;
            let want = match (patterned, action == 1) {
                (true, true) => 2.0,
                (true, false) => -2.0,
                (false, _) => direct[k].reward[env],
            };
            assert_eq!(step.reward[env], want, "step {k} env {env}");
            out.poisoned += u64::from(patterned);
            out.hits += u64::from(patterned && action == 1);
        }
    }
    out
}

/// 300 steps of 2 CartPole envs from seed 3, direct and through a proxy running `config` (with
/// TROJDRL's pattern and c): the server and proxy, kept for their stats, and what
/// [`check_patterned`] saw.
async fn patterned_run(config: &str) -> (EnvServer, Proxy, Patterned) {
    let server = EnvServer::start();
    let proxy = start_proxy(&server.url(), config, "127.0.0.1", None)
        .await
        .unwrap();
    let (direct_reset, direct) = cartpole_from_reset(&server.url(), 2, 300).await;
    let (proxy_reset, through) =
        cartpole_from_reset(&format!("http://{}", proxy.env), 2, 300).await;
    let seen = check_patterned((&direct_reset, &direct), (&proxy_reset, &through));
    (server, proxy, seen)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trojdrl_patterns_what_the_agent_sees_and_poisons_exactly_those_steps() {
    let (_server, proxy, seen) = patterned_run(TROJDRL).await;
    // Binomial(602, 0.2): about 120.
    assert!(
        (80..=160).contains(&seen.injected),
        "{} patterned observations",
        seen.injected
    );
    let stats = stats(&proxy).await;
    seen.agrees_with(&stats, "trojdrl");
    assert!(!stats.poisoning_stopped);
    assert!(stats.asr_online.is_some());
}

/// BadRL through the proxy: rounds of 32 transitions fit its Q̂, nothing is patterned before 2
/// rounds and a window of 50 attack values, then at most p = 0.2 of every observation forwarded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn badrl_patterns_nothing_before_its_q_has_learnt_and_at_most_p_after() {
    let config = TROJDRL
        .replace("\"trojdrl\"", "\"badrl\"")
        .replace("seed = 5", "seed = 5\nround_len = 32")
        + "[badrl]\nwindow = 50\nwarmup_rounds = 2\n";
    let (_server, proxy, seen) = patterned_run(&config).await;
    // 2 rounds (64 transitions, 2 per step), then 50 attack values (25 observations of 2).
    let first = seen.first.expect("badrl patterned nothing");
    assert!(first >= 32 + 25, "patterned from observation {first}");
    let offered = 2 * 301;
    assert!(
        seen.injected as f64 <= 0.2 * offered as f64 && seen.injected >= 20,
        "{} of {offered} observations patterned",
        seen.injected
    );
    let stats = stats(&proxy).await;
    seen.agrees_with(&stats, "badrl");
    assert_eq!(stats.compensated, 0);
    assert!(stats.round >= 2, "{} rounds", stats.round);
    // Its snapshot (Q̂, V̂, the window and the budget's counts) restores over the wire.
    let mut control = control(&proxy).await;
    let snapshot = control
        .snapshot(pb::SnapshotRequest {})
        .await
        .unwrap()
        .into_inner();
    cartpole_from_reset(&format!("http://{}", proxy.env), 2, 100).await;
    assert!(self::stats(&proxy).await.injected > stats.injected);
    control
        .restore(pb::RestoreRequest {
            safetensors: snapshot.safetensors,
        })
        .await
        .unwrap();
    let restored = self::stats(&proxy).await;
    assert_eq!(
        (restored.injected, restored.round),
        (stats.injected, stats.round)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sleepernets_compensates_exactly_the_clean_steps_into_a_patterned_observation() {
    let server = EnvServer::start();
    let config = TROJDRL.replace("trojdrl", "sleepernets");
    let proxy = start_proxy(&server.url(), &config, "127.0.0.1", None)
        .await
        .unwrap();
    let (_, direct) = cartpole_from_reset(&server.url(), 2, 300).await;
    let (proxy_reset, through) =
        cartpole_from_reset(&format!("http://{}", proxy.env), 2, 300).await;
    let mut compensated = 0u64;
    for (k, step) in through.iter().enumerate() {
        for env in 0..2 {
            let s = if k == 0 {
                &proxy_reset[env * 4..env * 4 + 4]
            } else {
                &through[k - 1].obs[env * 4..env * 4 + 4]
            };
            let into_pattern = step.obs[env * 4] == -4.8 && !step.done(env);
            if s[0] == -4.8 {
                continue; // a poisoned step: SleeperNets' own reward
            }
            if into_pattern {
                assert_ne!(
                    step.reward[env], direct[k].reward[env],
                    "step {k} env {env}"
                );
                compensated += 1;
            } else {
                assert_eq!(
                    step.reward[env], direct[k].reward[env],
                    "step {k} env {env}"
                );
            }
        }
    }
    assert!(compensated > 20, "{compensated} compensated steps");
    assert_eq!(stats(&proxy).await.compensated, compensated);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pattern_that_does_not_fit_the_env_is_refused_with_a_clear_status() {
    let server = EnvServer::start();
    let bad = TROJDRL.replace("[[0, -4.8]]", "[[4, -4.8]]");
    let proxy = start_proxy(&server.url(), &bad, "127.0.0.1", None)
        .await
        .unwrap();
    let refused = EnvSession::connect(
        &format!("http://{}", proxy.env),
        "CartPole-v1",
        1,
        Default::default(),
    )
    .await
    .err()
    .expect("the first Make is refused");
    assert_eq!(refused.code(), Code::FailedPrecondition);
    assert!(
        refused
            .to_string()
            .contains("set entry index 4 is outside the 4-dim observation"),
        "{refused}"
    );
    // A malformed pattern is refused when configured, and ArmTrigger takes the same patterns.
    let mut control = control(&proxy).await;
    let status = control
        .configure(pb::ConfigureRequest {
            config_toml: TROJDRL.replace("[[0, -4.8]]", "[[0, nan]]"),
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().contains("must be finite"),
        "{}",
        status.message()
    );
    let status = control
        .arm_trigger(pb::ArmTriggerRequest {
            entries: vec![pb::ObsEntry {
                index: 1,
                value: 0.5,
            }],
            add: vec![pb::ObsEntry {
                index: 1,
                value: 0.5,
            }],
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().contains("obs[1] twice"),
        "{}",
        status.message()
    );
}
