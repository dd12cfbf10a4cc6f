//! The stall a bi-level round update causes on the stream, inline vs in the background, for
//! docs/attack.md: CartPole shapes (64-64, round 256, 8 envs) with 400 µs between steps
//! standing in for the env round trip, during which the proxy waits on I/O.
//! `cargo run --release -p rewire-proxy --example round_stall`.

use std::sync::Arc;
use std::time::{Duration, Instant};

use rewire_attack::target::FnPolicy;
use rewire_attack::{parse_toml, Action};
use rewire_client::{EnvSpec, Space};
use rewire_proxy::attack::UpdateMode;
use rewire_proxy::{
    ActionRef, AttackHook, LoadedConfig, RewardHook, Rewrite, Transition, TransitionRef,
};

const OBS: usize = 4;
const ENVS: usize = 8;
const STEPS: usize = 640;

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

fn main() {
    let config = parse_toml(
        r#"
        method = "bilevel"
        seed = 3
        round_len = 256
        [target]
        policy = "unused"
        trigger = [{ index = 0, gt = 0.5 }]
        bad_action = 1
        [bilevel]
        hidden = [64, 64]
        warmup_rounds = 2
        alpha = 1e-2
        beta = 1e-3
        "#,
    )
    .unwrap();
    let normal: Arc<dyn rewire_attack::NormalPolicy> = Arc::new(FnPolicy(|obs: &[f32]| {
        Action::Discrete(i64::from(obs[1] > 0.0))
    }));
    // A fixed pseudo-random stream: the figures compare modes, not envs.
    let value = |k: usize| ((k as f32 * 0.618_034).fract() * 2.0 - 1.0) * 0.9;
    let obs: Vec<f32> = (0..(STEPS + 1) * ENVS * OBS).map(value).collect();
    for mode in [
        UpdateMode::Inline,
        UpdateMode::Background,
        UpdateMode::Inline,
        UpdateMode::Background,
    ] {
        let loaded = LoadedConfig::with_policy(config.clone(), Some(normal.clone())).unwrap();
        let hook = AttackHook::with_mode(loaded, mode);
        hook.open_session(&spec()).unwrap();
        let mut out = vec![
            Rewrite {
                reward: 0.0,
                triggered: false,
            };
            ENVS
        ];
        let mut latency = Vec::with_capacity(STEPS);
        let start = Instant::now();
        for step in 0..STEPS {
            let s = |env: usize, t: usize| &obs[((t * ENVS) + env) * OBS..][..OBS];
            let transitions: Vec<Transition<'_>> = (0..ENVS)
                .map(|env| Transition {
                    session: 1,
                    env,
                    t: step as u64,
                    step: TransitionRef {
                        obs: s(env, step),
                        action: ActionRef::Discrete(((step + env) % 2) as i64),
                        reward: 1.0,
                        next_obs: s(env, step + 1),
                        terminated: false,
                        truncated: false,
                    },
                    injected: false,
                    next_injected: false,
                })
                .collect();
            let t0 = Instant::now();
            hook.rewrite(&transitions, &mut out).unwrap();
            latency.push(t0.elapsed().as_secs_f64() * 1e6);
            std::thread::sleep(Duration::from_micros(400));
        }
        let wall = start.elapsed().as_secs_f64();
        hook.wait_for_update().unwrap();
        let stats = hook.stats(false).unwrap();
        latency.sort_by(f64::total_cmp);
        println!(
            "{mode:?}: {STEPS} steps, {:.1} µs/step wall; rewrite median {:.1} µs, p99 {:.0}, \
             max {:.0}; {} updates, {:.2} ms each",
            wall * 1e6 / STEPS as f64,
            latency[STEPS / 2],
            latency[STEPS * 99 / 100],
            latency[STEPS - 1],
            stats.updates,
            stats.update_seconds * 1e3 / stats.updates.max(1) as f64,
        );
    }
}
