//! rewire-learner: DQN and PPO in Rust with candle, training against any rewire `Env`
//! endpoint (the envserver directly, or rewire-proxy in front of it). The learner knows nothing
//! of an attack: it sees observations, actions and (possibly poisoned) rewards.
//!
//! # Layout
//! - [`env`]: the sync [`env::VecEnv`] trait the algorithms train on (gRPC session or toy).
//! - [`toy`]: in-process toy envs (CartPole physics, a chain MDP, a point mass) for tests.
//! - [`config`]: TOML hyperparameters (unknown keys rejected), `--set` overrides, metrics.
//! - [`dqn`], [`ppo`]: the algorithms, each readable top to bottom (CleanRL style).
//! - [`replay`]: DQN's replay buffer. [`rollout`]: PPO's rollout storage, GAE, reward scaling.
//! - [`eval`]: seeded evaluation episodes, deterministic or stochastic, with trigger injection.
//! - [`run`]: a whole training run (train, evaluate, write checkpoint, metrics, summary).
//! - [`oracle`]: an opt-in diagnostic for the experimenter that splits PPO's gradients by a
//!   known trigger pattern; training is unchanged by it.
//! - [`service`]: the Learner gRPC service (Train with a progress stream, Evaluate, Status).
//!
//! The networks and checkpoint format live in `rewire-nn`, so the proxy can load a learner
//! checkpoint as the attacker's normal policy π_n.
#![forbid(unsafe_code)]

pub mod config;
pub mod dqn;
pub mod env;
pub mod eval;
pub mod oracle;
pub mod ppo;
pub mod replay;
pub mod rollout;
pub mod run;
pub mod service;
pub mod toy;
mod vec_env;

use rewire_client::Space;
use rewire_nn::checkpoint::SpaceDesc;
use rewire_nn::Checkpoint;

/// Errors of training and evaluation.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The environment endpoint failed or refused a request.
    #[error("environment: {0}")]
    Env(#[from] rewire_client::Error),
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// A checkpoint could not be written or read.
    #[error("checkpoint: {0}")]
    Checkpoint(#[from] rewire_nn::Error),
    /// The configuration is invalid.
    #[error("configuration: {0}")]
    Config(#[from] config::ConfigError),
    /// The algorithm cannot handle this environment.
    #[error("unsupported: {0}")]
    Unsupported(String),
    /// Writing an output file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Training produced non-finite numbers.
    #[error("training diverged: {0}")]
    Diverged(String),
}

/// The result of a training loop.
pub struct Trained {
    /// Networks, parameters and sidecar (git commit and eval filled in by [`run`]).
    pub checkpoint: Checkpoint,
    /// Transitions collected.
    pub env_steps: u64,
    /// Seconds spent in the training loop.
    pub wall_s: f64,
    /// Of those, the seconds spent in gradient updates (the rest is acting and stepping).
    pub update_wall_s: f64,
    /// `(return, length)` of every training episode that finished.
    pub episodes: Vec<(f64, u64)>,
}

/// The sidecar description of an Env protocol space.
pub fn space_desc(space: &Space) -> SpaceDesc {
    match space {
        Space::Box { shape, low, high } => SpaceDesc::from_box(shape.clone(), low, high),
        Space::Discrete { n, start } => SpaceDesc::Discrete {
            n: *n,
            start: *start,
        },
    }
}

/// The commit this binary was built from (`git rev-parse --short=12 HEAD` at build time, with
/// `-dirty` when the learner or rewire-nn sources differed from it).
pub fn git_commit() -> Option<String> {
    Some(env!("REWIRE_BUILD_COMMIT").to_string()).filter(|c| c != "unknown")
}
