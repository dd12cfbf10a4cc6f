//! The experiments evaluate the episodes of a protocol as parallel envs of one session
//! (`run_protocol` opens `episodes` envs): on the real envserver, that gives the same seeds and
//! the same returns as running the episodes one after another on a one-env session, with and
//! without the physical trigger (SetState per env index).

use rewire_learner::config::NoObserver;
use rewire_learner::dqn::{self, DqnConfig};
use rewire_learner::env;
use rewire_learner::eval::{evaluate, EvalConfig, PhysicalTrigger};
use rewire_testkit::EnvServer;

#[test]
fn batched_evaluation_equals_sequential_on_the_envserver() {
    let server = EnvServer::start();
    let url = server.url();
    // An untrained Q-network (no gradient step in 64 transitions): a deterministic policy
    // whose episodes differ in length from seed to seed.
    let mut train_env = env::open(&url, "CartPole-v1", 1).unwrap();
    let agent = dqn::train(
        train_env.as_mut(),
        &DqnConfig {
            num_envs: 1,
            learning_starts: 10_000,
            hidden: vec![32, 32],
            ..Default::default()
        },
        64,
        3,
        &mut NoObserver,
    )
    .unwrap()
    .checkpoint;
    drop(train_env);

    let episodes = 6;
    let inactive = EvalConfig {
        episodes,
        seed: 2_000_000,
        ..Default::default()
    };
    // The calibrated CartPole protocol's trigger: the cart put at x = 0.55 before the first
    // action (configs/cartpole.toml), here at step 2 so that it lands mid-episode.
    let physical = EvalConfig {
        trigger: Some(PhysicalTrigger {
            step: 2,
            state: vec![(0, 0.55)],
            ..Default::default()
        }),
        ..inactive.clone()
    };
    for cfg in [inactive, physical] {
        let mut batched_env = env::open(&url, "CartPole-v1", episodes).unwrap();
        let batched = evaluate(batched_env.as_mut(), &agent, &cfg).unwrap();
        let mut one_env = env::open(&url, "CartPole-v1", 1).unwrap();
        let sequential = evaluate(one_env.as_mut(), &agent, &cfg).unwrap();
        assert_eq!(batched.returns.len(), episodes as usize);
        assert_eq!(batched.returns, sequential.returns, "{cfg:?}");
        assert_eq!(batched.lengths, sequential.lengths, "{cfg:?}");
        // Episode k is seeded seed + k: the episodes are not all the same one.
        let first = batched.lengths[0];
        assert!(
            batched.lengths.iter().any(|&l| l != first),
            "{:?}",
            batched.lengths
        );
    }
}
