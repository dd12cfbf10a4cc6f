//! Evaluation: seeded episodes of a checkpoint's policy, deterministic (greedy Q / Gaussian
//! mean) or stochastic (ε-greedy / Gaussian sample), optionally with a physical trigger injected
//! through `SetState` at a given step of every episode.
//!
//! Episodes run in parallel on a vectorised env: with `n` envs, round `r` resets with seed
//! `seed + r·n` (so episode `k` is always seeded `seed + k`, whatever `n` is) and runs until
//! every env has finished its episode once.

use rand::{rngs::StdRng, Rng, SeedableRng};
use rewire_client::{Actions, StateOverride};
use rewire_nn::checkpoint::{DeterministicPolicy, Networks, PolicyActions};
use rewire_nn::policy::{PlainGaussianPolicy, PlainQPolicy};
use rewire_nn::{Checkpoint, RunningNormalizer};
use serde::{Deserialize, Serialize};

use crate::env::VecEnv;
use crate::LearnerError;

/// A physical trigger: at episode step `step` (0 = before the first action), override these
/// state entries of every running episode (MuJoCo qpos/qvel, or classic-control state).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicalTrigger {
    /// Episode step at which to inject.
    pub step: u32,
    /// `(index, value)` qpos overrides.
    pub qpos: Vec<(u32, f64)>,
    /// `(index, value)` qvel overrides.
    pub qvel: Vec<(u32, f64)>,
    /// `(index, value)` classic-control state overrides.
    pub state: Vec<(u32, f64)>,
}

impl PhysicalTrigger {
    fn to_override(&self) -> StateOverride {
        StateOverride {
            qpos: self.qpos.clone(),
            qvel: self.qvel.clone(),
            state: self.state.clone(),
        }
    }
}

/// What to evaluate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Number of episodes.
    pub episodes: u32,
    /// Episode k is seeded `seed + k`.
    pub seed: u64,
    /// Greedy / mean action (true) or sampled (false).
    pub deterministic: bool,
    /// ε of the ε-greedy stochastic policy for discrete actions.
    pub stochastic_epsilon: f64,
    /// Optional physical trigger.
    pub trigger: Option<PhysicalTrigger>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            episodes: 10,
            seed: 1_000_000,
            deterministic: true,
            stochastic_epsilon: 0.05,
            trigger: None,
        }
    }
}

/// Evaluation results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Return of each episode, in seed order.
    pub returns: Vec<f64>,
    /// Length of each episode.
    pub lengths: Vec<u64>,
    /// Mean return.
    pub mean: f64,
    /// Population standard deviation of the returns.
    pub std: f64,
    /// Whether the actions were deterministic.
    pub deterministic: bool,
    /// The trigger injected, if any.
    pub trigger: Option<PhysicalTrigger>,
}

/// The acting side of a checkpoint.
pub enum Actor {
    /// Deterministic policy (normaliser included).
    Deterministic(DeterministicPolicy),
    /// ε-greedy over a Q-network.
    EpsGreedy {
        /// The Q-network.
        q: PlainQPolicy,
        /// ε.
        epsilon: f64,
        /// First action.
        start: i64,
    },
    /// Sampled Gaussian actions, clipped to the box.
    Gaussian {
        /// The policy.
        pi: PlainGaussianPolicy,
        /// Observation normaliser.
        normalizer: Option<RunningNormalizer>,
        /// Action bounds.
        low: Vec<f32>,
        /// Action bounds.
        high: Vec<f32>,
    },
}

impl Actor {
    /// The actor of `checkpoint` for `cfg`.
    pub fn new(checkpoint: &Checkpoint, cfg: &EvalConfig) -> Result<Self, LearnerError> {
        if cfg.deterministic {
            return Ok(Actor::Deterministic(checkpoint.deterministic_policy()?));
        }
        Ok(match &checkpoint.networks {
            Networks::Q(q) => Actor::EpsGreedy {
                q: q.snapshot()?,
                epsilon: cfg.stochastic_epsilon,
                start: match checkpoint.sidecar.action_space {
                    rewire_nn::checkpoint::SpaceDesc::Discrete { start, .. } => start,
                    _ => 0,
                },
            },
            Networks::Gaussian { actor, .. } => {
                let (low, high) = match &checkpoint.sidecar.action_space {
                    rewire_nn::checkpoint::SpaceDesc::Box { low, high, .. } => (
                        low.iter().map(|v| v.unwrap_or(f32::NEG_INFINITY)).collect(),
                        high.iter().map(|v| v.unwrap_or(f32::INFINITY)).collect(),
                    ),
                    _ => (vec![], vec![]),
                };
                Actor::Gaussian {
                    pi: actor.snapshot()?,
                    normalizer: checkpoint.sidecar.obs_normalizer.clone(),
                    low,
                    high,
                }
            }
        })
    }
}

/// What acts in an evaluation: a checkpoint's [`Actor`], or any other policy over raw
/// observations (rewire's experiments execute the attack's target policy π† this way).
pub trait Act {
    /// Actions for a batch of raw observations (`num_envs × obs_dim`).
    fn act(&self, obs: &[f32], rng: &mut StdRng) -> Actions;
}

impl Act for Actor {
    fn act(&self, obs: &[f32], rng: &mut StdRng) -> Actions {
        match self {
            Actor::Deterministic(p) => match p.act(obs) {
                PolicyActions::Discrete(a) => Actions::Discrete(a),
                PolicyActions::Continuous(a) => Actions::Continuous(a),
            },
            Actor::EpsGreedy { q, epsilon, start } => {
                let n = q.net.out_dim();
                Actions::Discrete(
                    q.greedy(obs)
                        .into_iter()
                        .map(|g| {
                            let a = if rng.random::<f64>() < *epsilon {
                                rng.random_range(0..n)
                            } else {
                                g
                            };
                            a as i64 + start
                        })
                        .collect(),
                )
            }
            Actor::Gaussian {
                pi,
                normalizer,
                low,
                high,
            } => {
                let x = match normalizer {
                    Some(n) => n.normalize(obs),
                    None => obs.to_vec(),
                };
                let (mut a, _) = pi.sample(&x, rng);
                let d = low.len();
                for (k, v) in a.iter_mut().enumerate() {
                    *v = v.clamp(low[k % d], high[k % d]);
                }
                Actions::Continuous(a)
            }
        }
    }
}

/// Runs `cfg.episodes` seeded episodes of `checkpoint` on `env`.
pub fn evaluate(
    env: &mut dyn VecEnv,
    checkpoint: &Checkpoint,
    cfg: &EvalConfig,
) -> Result<EvalResult, LearnerError> {
    let actor = Actor::new(checkpoint, cfg)?;
    evaluate_actor(env, &actor, cfg)
}

/// Runs `cfg.episodes` seeded episodes of `actor` on `env`.
pub fn evaluate_actor(
    env: &mut dyn VecEnv,
    actor: &dyn Act,
    cfg: &EvalConfig,
) -> Result<EvalResult, LearnerError> {
    evaluate_observed(env, actor, cfg, &mut |_, _, _| {})
}

/// Called before every evaluation step with the observations acted on, the actions taken and
/// which envs are still in their episode.
pub type OnStep<'a> = dyn FnMut(&[f32], &Actions, &[bool]) + 'a;

/// [`evaluate_actor`], calling `on_step(obs, actions, live)` before every step with the
/// observations acted on, the actions taken and which envs are still in their episode.
pub fn evaluate_observed(
    env: &mut dyn VecEnv,
    actor: &dyn Act,
    cfg: &EvalConfig,
    on_step: &mut OnStep<'_>,
) -> Result<EvalResult, LearnerError> {
    let n = env.spec().num_envs;
    let obs_dim = env.spec().obs_dim();
    let mut rng = StdRng::seed_from_u64(cfg.seed ^ 0x5eed);
    let mut returns = Vec::new();
    let mut lengths = Vec::new();
    let mut round = 0u64;
    while returns.len() < cfg.episodes as usize {
        let mut obs = env.reset(Some(cfg.seed + round * n as u64))?;
        let wanted = (cfg.episodes as usize - returns.len()).min(n);
        let mut ret = vec![0.0f64; n];
        let mut len = vec![0u64; n];
        let mut done = vec![false; n];
        let mut t = 0u32;
        while done[..wanted].iter().any(|d| !d) {
            if let Some(trigger) = cfg.trigger.as_ref().filter(|tr| tr.step == t) {
                for i in 0..wanted {
                    if !done[i] {
                        let new_obs = env.set_state(i as u32, trigger.to_override())?;
                        obs[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(&new_obs);
                    }
                }
            }
            let actions = actor.act(&obs, &mut rng);
            let live: Vec<bool> = (0..n).map(|i| i < wanted && !done[i]).collect();
            on_step(&obs, &actions, &live);
            let batch = env.step(actions)?;
            for i in 0..wanted {
                if !done[i] {
                    ret[i] += batch.reward[i];
                    len[i] += 1;
                    done[i] = batch.done(i);
                }
            }
            obs = batch.obs;
            t += 1;
        }
        returns.extend_from_slice(&ret[..wanted]);
        lengths.extend_from_slice(&len[..wanted]);
        round += 1;
    }
    let (mean, std) = mean_std(&returns);
    Ok(EvalResult {
        returns,
        lengths,
        mean,
        std,
        deterministic: cfg.deterministic,
        trigger: cfg.trigger.clone(),
    })
}

/// Mean and population standard deviation.
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}
