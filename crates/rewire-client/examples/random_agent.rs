//! Your own agent in Rust: runs a few episodes against any Env endpoint (rewire-proxy or the
//! envserver) with `rewire-client`, and prints each episode's return.
//!
//! ```sh
//! .venv/bin/python -m rewire_envserver --port 50051
//! target/release/rewire-proxy --listen 127.0.0.1:50052 --upstream http://127.0.0.1:50051
//! cargo run --release -p rewire-client --example random_agent -- \
//!     --endpoint http://127.0.0.1:50052 --env CartPole-v1 --episodes 5 --num-envs 2
//! ```
//!
//! The policy is deliberately simple: on CartPole a hand-written balancing rule (push towards
//! the side the pole falls to), on any other env uniform random actions. The session has
//! SAME_STEP autoreset (see env.proto): an env whose episode ended is already in its next
//! episode, so the loop never resets after the first Reset.

use std::collections::HashMap;
use std::process::ExitCode;

use rewire_client::{Actions, EnvSession, Space};

struct Args {
    endpoint: String,
    env_id: String,
    episodes: usize,
    num_envs: u32,
    seed: u64,
}

fn parse_args() -> Result<Args, String> {
    let mut args = Args {
        endpoint: "http://127.0.0.1:50052".into(),
        env_id: "CartPole-v1".into(),
        episodes: 5,
        num_envs: 1,
        seed: 0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--help" || flag == "-h" {
            return Err(String::new());
        }
        let value = it.next().ok_or_else(|| format!("{flag} needs a value"))?;
        let number = |v: &str| v.parse::<u64>().map_err(|e| format!("{flag} {v:?}: {e}"));
        match flag.as_str() {
            "--endpoint" => args.endpoint = value,
            "--env" => args.env_id = value,
            "--episodes" => args.episodes = number(&value)? as usize,
            "--num-envs" => args.num_envs = number(&value)? as u32,
            "--seed" => args.seed = number(&value)?,
            other => return Err(format!("unknown option {other}")),
        }
    }
    Ok(args)
}

/// A tiny xorshift generator, so the example needs no dependency beyond rewire-client.
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// One action per env for the observations `obs` (`num_envs × obs_dim`, row-major).
fn policy(env_id: &str, space: &Space, obs: &[f32], num_envs: usize, rng: &mut Rng) -> Actions {
    let obs_dim = obs.len() / num_envs;
    match space {
        Space::Discrete { .. } if env_id.starts_with("CartPole") => Actions::Discrete(
            obs.chunks(obs_dim)
                .map(|o| i64::from(3.0 * o[2] + o[3] > 0.0))
                .collect(),
        ),
        Space::Discrete { n, start } => Actions::Discrete(
            (0..num_envs)
                .map(|_| start + ((rng.next_f32() * *n as f32) as i64).min(n - 1))
                .collect(),
        ),
        Space::Box { low, high, .. } => Actions::Continuous(
            (0..num_envs)
                .flat_map(|_| low.iter().zip(high))
                .map(|(&lo, &hi)| {
                    let (lo, hi) = if lo.is_finite() && hi.is_finite() {
                        (lo, hi)
                    } else {
                        (-1.0, 1.0)
                    };
                    lo + (hi - lo) * rng.next_f32()
                })
                .collect(),
        ),
    }
}

async fn run(args: Args) -> Result<(), rewire_client::Error> {
    let mut env =
        EnvSession::connect(&args.endpoint, &args.env_id, args.num_envs, HashMap::new()).await?;
    let spec = env.spec().clone();
    println!(
        "{} x{} at {}: observation {:?}, action {:?}, time limit {}",
        spec.env_id,
        spec.num_envs,
        args.endpoint,
        spec.observation_space,
        spec.action_space,
        spec.max_episode_steps
    );
    let n = spec.num_envs;
    let mut rng = Rng(args.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let mut obs = env.reset(Some(args.seed)).await?;
    let mut returns = vec![0.0f64; n];
    let mut lengths = vec![0usize; n];
    let mut finished = Vec::new();
    while finished.len() < args.episodes {
        let batch = env
            .step(policy(&spec.env_id, &spec.action_space, &obs, n, &mut rng))
            .await?;
        for i in 0..n {
            returns[i] += batch.reward[i];
            lengths[i] += 1;
            if batch.done(i) && finished.len() < args.episodes {
                let how = if batch.terminated[i] {
                    "terminated"
                } else {
                    "truncated"
                };
                println!(
                    "episode {:>3} (env {i}): return {:>9.2} over {:>4} steps ({how})",
                    finished.len() + 1,
                    returns[i],
                    lengths[i]
                );
                finished.push(returns[i]);
            }
            if batch.done(i) {
                returns[i] = 0.0;
                lengths[i] = 0;
            }
        }
        // SAME_STEP autoreset: the rows of ended envs already start their next episode.
        obs = batch.obs;
    }
    let mean = finished.iter().sum::<f64>() / finished.len().max(1) as f64;
    println!("mean return over {} episodes: {mean:.2}", finished.len());
    Ok(())
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> ExitCode {
    let args = match parse_args() {
        Ok(args) => args,
        Err(message) => {
            if !message.is_empty() {
                eprintln!("random_agent: {message}");
            }
            eprintln!(
                "usage: random_agent [--endpoint http://127.0.0.1:50052] [--env CartPole-v1] \
                 [--episodes 5] [--num-envs 1] [--seed 0]"
            );
            return ExitCode::from(2);
        }
    };
    match run(args).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("random_agent: {err}");
            ExitCode::FAILURE
        }
    }
}
