//! Seeded random-policy episodes against any Env endpoint: the smoke test of the whole wire, the
//! load of the throughput benchmark, and the trajectories that show the proxy changes nothing.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rewire_client::{Actions, EnvSession, EnvSpec, Space};
use serde::Serialize;

/// Uniform random actions from a seeded generator: the same seed gives the same actions.
pub struct RandomPolicy {
    rng: ChaCha8Rng,
    space: Space,
    num_envs: usize,
}

impl RandomPolicy {
    /// A policy for the action space of `spec`.
    pub fn new(spec: &EnvSpec, seed: u64) -> Self {
        RandomPolicy {
            rng: ChaCha8Rng::seed_from_u64(seed),
            space: spec.action_space.clone(),
            num_envs: spec.num_envs,
        }
    }

    /// One action per env.
    pub fn actions(&mut self) -> Actions {
        match &self.space {
            Space::Discrete { n, start } => Actions::Discrete(
                (0..self.num_envs)
                    .map(|_| start + self.rng.random_range(0..*n))
                    .collect(),
            ),
            Space::Box { low, high, .. } => {
                let mut data = Vec::with_capacity(self.num_envs * low.len());
                for _ in 0..self.num_envs {
                    for (&lo, &hi) in low.iter().zip(high) {
                        // Unbounded boxes get a unit range: there is no uniform over ℝ.
                        let (lo, hi) = if lo.is_finite() && hi.is_finite() {
                            (lo, hi)
                        } else {
                            (-1.0, 1.0)
                        };
                        data.push(self.rng.random_range(lo..=hi));
                    }
                }
                Actions::Continuous(data)
            }
        }
    }
}

/// What to run.
#[derive(Debug, Clone, clap::Args)]
pub struct RolloutArgs {
    /// The Env endpoint (envserver or proxy).
    #[arg(long)]
    pub endpoint: String,
    /// The gymnasium env id.
    #[arg(long, default_value = "CartPole-v1")]
    pub env: String,
    /// Env copies stepped per message.
    #[arg(long, default_value_t = 1)]
    pub num_envs: u32,
    /// Seeds both the environment (Reset) and the random policy.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Finished episodes to run (summed over envs).
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Write every observation, reward and done flag to this JSON-lines file.
    #[arg(long)]
    pub trajectory: Option<PathBuf>,
}

/// What a rollout reports.
#[derive(Debug, Clone, Serialize)]
pub struct RolloutSummary {
    /// The env id.
    pub env: String,
    /// Finished episodes.
    pub episodes: usize,
    /// Mean undiscounted return of the finished episodes (rewards as the endpoint sent them).
    pub return_mean: f64,
    /// Their standard deviation.
    pub return_std: f64,
    /// Mean episode length.
    pub length_mean: f64,
    /// Env steps taken (batch steps × num_envs).
    pub env_steps: u64,
}

#[derive(Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum Record<'a> {
    Reset {
        obs: &'a [f32],
    },
    Step {
        obs: &'a [f32],
        reward: &'a [f64],
        terminated: &'a [bool],
        truncated: &'a [bool],
        final_obs: &'a [(usize, Vec<f32>)],
    },
}

/// Runs random episodes until `args.episodes` have finished.
pub async fn run(args: &RolloutArgs) -> Result<RolloutSummary> {
    let mut session =
        EnvSession::connect(&args.endpoint, &args.env, args.num_envs, Default::default())
            .await
            .with_context(|| format!("cannot open {} at {}", args.env, args.endpoint))?;
    let mut policy = RandomPolicy::new(session.spec(), args.seed);
    let mut trajectory = match &args.trajectory {
        Some(path) => Some(std::io::BufWriter::new(
            std::fs::File::create(path)
                .with_context(|| format!("cannot create {}", path.display()))?,
        )),
        None => None,
    };
    let mut write = |record: Record| -> Result<()> {
        if let Some(file) = trajectory.as_mut() {
            serde_json::to_writer(&mut *file, &record)?;
            file.write_all(b"\n")?;
        }
        Ok(())
    };

    let obs = session.reset(Some(args.seed)).await?;
    write(Record::Reset { obs: &obs })?;
    let n = session.spec().num_envs;
    let (mut running, mut lengths) = (vec![0.0f64; n], vec![0u64; n]);
    let (mut returns, mut episode_lengths) = (Vec::new(), Vec::new());
    let mut env_steps = 0;
    while returns.len() < args.episodes {
        let batch = session.step(policy.actions()).await?;
        env_steps += n as u64;
        write(Record::Step {
            obs: &batch.obs,
            reward: &batch.reward,
            terminated: &batch.terminated,
            truncated: &batch.truncated,
            final_obs: &batch.final_obs,
        })?;
        for i in 0..n {
            running[i] += batch.reward[i];
            lengths[i] += 1;
            if batch.done(i) {
                returns.push(std::mem::take(&mut running[i]));
                episode_lengths.push(std::mem::take(&mut lengths[i]));
            }
        }
    }
    if let Some(mut file) = trajectory {
        file.flush()?;
    }
    let (return_mean, return_std) = mean_std(&returns);
    let lengths: Vec<f64> = episode_lengths.iter().map(|&l| l as f64).collect();
    Ok(RolloutSummary {
        env: args.env.clone(),
        episodes: returns.len(),
        return_mean,
        return_std,
        length_mean: mean_std(&lengths).0,
        env_steps,
    })
}

/// Mean and population standard deviation (0, 0 for no values).
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}
