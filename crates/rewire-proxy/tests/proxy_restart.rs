//! A proxy killed with SIGKILL and started again with the same config, restored through the
//! control service from the snapshot it gave before, continues the attack where it stopped:
//! the attacker's statistics and round counter carry on, and every reward it forwards
//! afterwards — bi-level with Adam, whose moments are in the snapshot — is the one an
//! uninterrupted proxy forwards. Real envserver, real rewire-proxy binaries, real gRPC.

use std::path::Path;

use rewire_client::{Actions, EnvSession};
use rewire_proto::v1::{self as pb, attack_client::AttackClient};
use rewire_testkit::{snapshot_parts, write_cartpole_policy, EnvServer, ProxyProcess};
use tonic::transport::Channel;

const PROXY: &str = env!("CARGO_BIN_EXE_rewire-proxy");
const NUM_ENVS: usize = 4;
const ROUND: usize = 64;
/// Agent steps per attacker round.
const STEPS_PER_ROUND: usize = ROUND / NUM_ENVS;
/// Rounds before the kill, and after the restart.
const ROUNDS: usize = 4;

fn config(policy: &Path) -> String {
    format!(
        r#"
method = "bilevel"
seed = 5
round_len = {ROUND}
[target]
policy = {policy:?}
trigger = [{{ index = 2, gt = 0.0 }}]
bad_action = 1
[bilevel]
optimizer = "adam"
hidden = [16]
warmup_rounds = 1
warmup_epochs = 2
alpha = 1e-2
beta = 1e-3
"#,
        policy = policy.display().to_string()
    )
}

async fn control(proxy: &ProxyProcess) -> AttackClient<Channel> {
    AttackClient::connect(proxy.control_url()).await.unwrap()
}

async fn snapshot(control: &mut AttackClient<Channel>) -> Vec<u8> {
    control
        .snapshot(pb::SnapshotRequest {})
        .await
        .unwrap()
        .into_inner()
        .safetensors
}

async fn stats(control: &mut AttackClient<Channel>) -> pb::AttackStats {
    control
        .get_stats(pb::GetStatsRequest::default())
        .await
        .unwrap()
        .into_inner()
}

/// What the attacker itself carries across a restart (the proxy's own counters — forwarded,
/// updates, update time — start again with the process).
fn attacker_part(s: &pb::AttackStats) -> pb::AttackStats {
    pb::AttackStats {
        forwarded: 0,
        updates: 0,
        update_seconds: 0.0,
        ..s.clone()
    }
}

/// One session of `ROUNDS` rounds with a fixed action pattern; returns every reward it got.
/// After each round it asks for a snapshot, which waits for the round's update: the rewards
/// then do not depend on how fast the update ran (the binary runs updates in the background).
async fn session(proxy: &ProxyProcess, control: &mut AttackClient<Channel>, seed: u64) -> Vec<f64> {
    let mut env = EnvSession::connect(
        &proxy.url(),
        "CartPole-v1",
        NUM_ENVS as u32,
        Default::default(),
    )
    .await
    .unwrap();
    env.reset(Some(seed)).await.unwrap();
    let mut rewards = Vec::new();
    for step in 0..ROUNDS * STEPS_PER_ROUND {
        let actions = (0..NUM_ENVS).map(|i| ((step / 3 + i) % 2) as i64).collect();
        rewards.extend(env.step(Actions::Discrete(actions)).await.unwrap().reward);
        if (step + 1) % STEPS_PER_ROUND == 0 {
            snapshot(control).await;
        }
    }
    rewards
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_proxy_killed_and_restored_from_its_snapshot_continues_the_attack_exactly() {
    let server = EnvServer::start();
    let dir = tempfile::tempdir().unwrap();
    write_cartpole_policy(&dir.path().join("pi_n"));
    let config_path = dir.path().join("attack.toml");
    std::fs::write(&config_path, config(&dir.path().join("pi_n"))).unwrap();
    let args = ["--attack-config", config_path.to_str().unwrap()];
    let start = || ProxyProcess::start(Path::new(PROXY), &server.url(), &args);

    // Uninterrupted: two sessions on one proxy.
    let uninterrupted = start();
    let mut u_control = control(&uninterrupted).await;
    let u_first = session(&uninterrupted, &mut u_control, 1).await;
    let u_second = session(&uninterrupted, &mut u_control, 2).await;
    let u_stats = stats(&mut u_control).await;
    let u_end = snapshot(&mut u_control).await;

    // Interrupted: the first session, a snapshot, SIGKILL, a new proxy, restore, the second.
    let mut killed = start();
    let mut k_control = control(&killed).await;
    let k_first = session(&killed, &mut k_control, 1).await;
    let saved = snapshot(&mut k_control).await;
    let saved_stats = stats(&mut k_control).await;
    killed.process.kill();
    assert!(!killed.process.is_running());
    assert_eq!(k_first, u_first, "the same attack before the kill");
    let (tensors, meta) = snapshot_parts(&saved);
    assert!(
        tensors.keys().any(|k| k.starts_with("adam.m.")),
        "{:?}",
        tensors.keys()
    );
    assert_eq!(
        meta.get("rewire.attack.format").map(String::as_str),
        Some("2")
    );

    let restarted = start();
    let mut r_control = control(&restarted).await;
    // Restored before any agent is back: applied when the first session builds the attacker.
    r_control
        .restore(pb::RestoreRequest { safetensors: saved })
        .await
        .unwrap();
    let bad = r_control
        .restore(pb::RestoreRequest {
            safetensors: b"not a snapshot".to_vec(),
        })
        .await
        .unwrap_err();
    assert_eq!(
        bad.code(),
        tonic::Code::InvalidArgument,
        "checked before the attacker exists"
    );
    let r_second = session(&restarted, &mut r_control, 2).await;
    let r_stats = stats(&mut r_control).await;
    let r_end = snapshot(&mut r_control).await;

    assert_eq!(saved_stats.round, ROUNDS as u64, "rounds before the kill");
    assert_eq!(
        r_stats.round,
        2 * ROUNDS as u64,
        "the round counter continued"
    );
    assert_eq!(r_stats.transitions, 2 * (ROUNDS * ROUND) as u64);
    assert_eq!(
        r_stats.forwarded,
        (ROUNDS * ROUND) as u64,
        "this process forwarded one session"
    );
    assert_eq!(
        r_second, u_second,
        "rewards after the restart differ from the uninterrupted run"
    );
    assert_eq!(attacker_part(&r_stats), attacker_part(&u_stats));
    assert_eq!(
        snapshot_parts(&r_end),
        snapshot_parts(&u_end),
        "the attackers' states differ"
    );
    // The attack did poison (the comparison above is not between clean streams).
    assert!(
        r_stats.changed > 0 && r_stats.sum_sq_delta > 0.0,
        "{r_stats:?}"
    );
    assert!(r_second.iter().any(|&r| r != 1.0));
}
