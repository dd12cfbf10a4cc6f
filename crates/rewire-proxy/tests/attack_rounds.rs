//! The bi-level attacker in the proxy's hook completes rounds with its updates off the stream:
//! rounds and updates grow in every update mode, the networks do not depend on the mode, the
//! deterministic mode forwards exactly the rewards of its documented schedule, and snapshot
//! waits for a job in flight.

use std::sync::Arc;

use rewire_attack::target::FnPolicy;
use rewire_attack::{
    build, parse_toml, Action, ActionSpace, AttackConfig, Attacker, TransitionRef,
};
use rewire_client::{EnvSpec, Space};
use rewire_proxy::attack::UpdateMode;
use rewire_proxy::{ActionRef, AttackHook, LoadedConfig, RewardHook, Rewrite, Transition};

const OBS: usize = 4;
const ENVS: usize = 8;
const ROUND: usize = 64;
const STEPS: usize = ROUND / ENVS * 10;

fn config() -> AttackConfig {
    parse_toml(&format!(
        r#"
        method = "bilevel"
        seed = 3
        round_len = {ROUND}
        [target]
        policy = "unused"
        trigger = [{{ index = 0, gt = 0.5 }}]
        bad_action = 1
        [bilevel]
        hidden = [16]
        warmup_rounds = 2
        alpha = 1e-2
        beta = 1e-3
        "#
    ))
    .unwrap()
}

fn normal() -> Arc<dyn rewire_attack::NormalPolicy> {
    Arc::new(FnPolicy(|obs: &[f32]| {
        Action::Discrete(i64::from(obs[1] > 0.0))
    }))
}

fn spec() -> EnvSpec {
    EnvSpec {
        env_id: "CartPole-like".into(),
        num_envs: ENVS,
        observation_space: Space::Box {
            shape: vec![OBS],
            low: vec![-5.0; OBS],
            high: vec![5.0; OBS],
        },
        action_space: Space::Discrete { n: 2, start: 0 },
        max_episode_steps: 0,
    }
}

/// One step of `ENVS` envs: (s, a, r, s').
type Step = Vec<(Vec<f32>, i64, f64, Vec<f32>)>;

fn stream() -> Vec<Step> {
    let mut x: u64 = 99;
    let mut next = move || {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((x >> 33) as f64 / (1u64 << 31) as f64) as f32 * 2.0 - 1.0
    };
    (0..STEPS)
        .map(|_| {
            (0..ENVS)
                .map(|_| {
                    let s: Vec<f32> = (0..OBS).map(|_| next()).collect();
                    let sp = s.iter().map(|v| v + 0.1 * next()).collect();
                    (s, i64::from(next() > 0.0), 1.0 + next() as f64, sp)
                })
                .collect()
        })
        .collect()
}

fn transitions(step: &Step) -> Vec<Transition<'_>> {
    step.iter()
        .enumerate()
        .map(|(env, (s, a, r, sp))| Transition {
            session: 1,
            env,
            t: 0,
            step: TransitionRef {
                obs: s,
                action: ActionRef::Discrete(*a),
                reward: *r,
                next_obs: sp,
                terminated: false,
                truncated: false,
            },
            injected: false,
            next_injected: false,
        })
        .collect()
}

/// Streams everything through a hook; returns the forwarded rewards.
fn run(hook: &AttackHook, steps: &[Step]) -> Vec<f64> {
    hook.open_session(&spec()).unwrap();
    let mut forwarded = vec![];
    for step in steps {
        let mut out = vec![
            Rewrite {
                reward: 0.0,
                triggered: false
            };
            ENVS
        ];
        hook.rewrite(&transitions(step), &mut out).unwrap();
        forwarded.extend(out.iter().map(|r| r.reward));
    }
    forwarded
}

fn hook(mode: UpdateMode) -> AttackHook {
    AttackHook::with_mode(
        LoadedConfig::with_policy(config(), Some(normal())).unwrap(),
        mode,
    )
}

#[test]
fn bilevel_rounds_complete_in_every_mode_with_the_same_networks() {
    let steps = stream();
    let rounds = (STEPS * ENVS / ROUND) as u64;
    let mut last = vec![];
    for mode in [
        UpdateMode::Inline,
        UpdateMode::Background,
        UpdateMode::Deterministic,
    ] {
        let h = hook(mode);
        let forwarded = run(&h, &steps);
        h.wait_for_update().unwrap();
        let stats = h.stats(false).unwrap();
        assert!(!stats.update_in_flight);
        assert_eq!(stats.attacker.round, rounds, "{mode:?}");
        assert_eq!(stats.updates, rounds, "{mode:?}");
        assert!(stats.update_seconds > 0.0);
        assert!(!stats.attacker.warming_up);
        // The warm-up rounds forward the clean rewards; later ones poison.
        let clean: Vec<f64> = steps.iter().flatten().map(|t| t.2).collect();
        assert_eq!(forwarded[..2 * ROUND], clean[..2 * ROUND]);
        assert_ne!(forwarded, clean);
        // The learning sees the same transitions whatever the mode: the same reports.
        last.push(stats.attacker.last_round.unwrap());
    }
    assert!(last.windows(2).all(|w| w[0] == w[1]), "{last:?}");
}

#[test]
fn deterministic_mode_installs_each_round_when_the_next_completes() {
    let steps = stream();
    let h = hook(UpdateMode::Deterministic);
    let forwarded = run(&h, &steps);
    assert_eq!(forwarded, run(&hook(UpdateMode::Deterministic), &steps));

    // The documented schedule through the library: round k's job is finished when round k + 1
    // completes, then round k + 1's starts.
    let mut a: Box<dyn Attacker> =
        build(&config(), OBS, ActionSpace::discrete(2), Some(normal())).unwrap();
    let mut job = None;
    let mut want = vec![];
    for step in &steps {
        let batch: Vec<TransitionRef> = step
            .iter()
            .map(|(s, act, r, sp)| TransitionRef {
                obs: s,
                action: rewire_attack::ActionRef::Discrete(*act),
                reward: *r,
                next_obs: sp,
                terminated: false,
                truncated: false,
            })
            .collect();
        let out = a.observe_batch(&batch).unwrap();
        want.extend(out.iter().map(|p| p.reward));
        if out.iter().any(|p| p.round_complete) {
            if let Some(done) = job.take() {
                a.finish_update(done).unwrap();
            }
            job = Some(a.begin_update().unwrap().run());
        }
    }
    assert_eq!(forwarded, want);
    // The last round's job is still out in the hook; stats do not install it in this mode.
    let stats = h.stats(false).unwrap();
    assert!(stats.update_in_flight);
    assert_eq!(stats.attacker.round, (STEPS * ENVS / ROUND) as u64 - 1);
}

#[test]
fn snapshot_and_restore_wait_for_the_job_in_flight() {
    let steps = stream();
    let h = hook(UpdateMode::Deterministic);
    run(&h, &steps);
    assert!(h.stats(false).unwrap().update_in_flight);
    let snap = h.snapshot().unwrap();
    let stats = h.stats(false).unwrap();
    assert!(!stats.update_in_flight);
    assert_eq!(stats.attacker.round, (STEPS * ENVS / ROUND) as u64);
    // Restoring into a fresh hook (before its first session, then built) gives that state.
    let fresh = hook(UpdateMode::Background);
    fresh.restore(snap.clone()).unwrap();
    fresh.open_session(&spec()).unwrap();
    assert_eq!(
        fresh.stats(false).unwrap().attacker.round,
        stats.attacker.round
    );
    // Restore with a job in flight waits for it, then restores.
    let h = hook(UpdateMode::Deterministic);
    run(&h, &steps[..STEPS / 2]);
    assert!(h.stats(false).unwrap().update_in_flight);
    h.restore(snap).unwrap();
    let after = h.stats(false).unwrap();
    assert!(!after.update_in_flight);
    assert_eq!(after.attacker.round, stats.attacker.round);
}
