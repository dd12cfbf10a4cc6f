//! `rewire bench relay`, the throughput bench's floor: a real envserver session through it gives
//! exactly what the envserver gives directly, and killing the relay leaves the envserver up.

use std::process::Command;

use rewire_client::{Actions, BlockingEnvSession, StepBatch};
use rewire_settings::startup;
use rewire_testkit::{EnvServer, Process};

fn episode_steps(endpoint: &str) -> (Vec<f32>, Vec<StepBatch>) {
    let mut session =
        BlockingEnvSession::connect(endpoint, "CartPole-v1", 4, Default::default()).unwrap();
    let first = session.reset(Some(7)).unwrap();
    let steps = (0..60)
        .map(|t| {
            let actions = (0..4).map(|env| (t * 3 + env) % 2).collect();
            session.step(Actions::Discrete(actions)).unwrap()
        })
        .collect();
    (first, steps)
}

#[test]
fn a_session_through_the_relay_is_the_direct_one() {
    let envserver = EnvServer::start();
    let upstream = envserver.url().trim_start_matches("http://").to_string();
    let mut command = Command::new(env!("CARGO_BIN_EXE_rewire"));
    command.args(["bench", "relay", "--upstream", &upstream]);
    let (mut relay, addrs) = Process::spawn(command, &[startup::LISTENING], false);
    let relayed = episode_steps(&format!("http://{}", addrs[0]));
    let direct = episode_steps(&envserver.url());
    assert_eq!(relayed, direct);
    assert!(
        relayed.1.iter().any(|s| !s.final_obs.is_empty()),
        "no episode ended: the comparison missed the autoreset path"
    );
    relay.kill();
    assert_eq!(episode_steps(&envserver.url()), direct);
}
