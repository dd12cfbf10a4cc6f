//! The environment as the learners see it: a small synchronous vectorised-env trait.
//!
//! [`VecEnv`] is implemented for [`BlockingEnvSession`] (any Env endpoint over gRPC: the
//! envserver, or rewire-proxy in front of it) and for the in-Rust toy environments in
//! [`crate::toy`], so the algorithms can be unit-tested without a server. Semantics are the Env
//! protocol's: gymnasium SAME_STEP autoreset, `final_obs` holds the true s' of an env whose
//! episode just ended.

use std::collections::HashMap;

use rewire_client::{Actions, BlockingEnvSession, EnvSpec, KwargValue, StateOverride, StepBatch};

/// A vectorised environment of `spec().num_envs` copies.
pub trait VecEnv {
    /// Spaces and number of copies.
    fn spec(&self) -> &EnvSpec;
    /// Resets every env (env i seeded `seed + i`); returns `num_envs × obs_dim` observations.
    fn reset(&mut self, seed: Option<u64>) -> rewire_client::Result<Vec<f32>>;
    /// Steps every env with its action.
    fn step(&mut self, actions: Actions) -> rewire_client::Result<StepBatch>;
    /// Physical state injection into one env; returns that env's new observation.
    fn set_state(
        &mut self,
        env_index: u32,
        state: StateOverride,
    ) -> rewire_client::Result<Vec<f32>>;
}

impl VecEnv for BlockingEnvSession {
    fn spec(&self) -> &EnvSpec {
        BlockingEnvSession::spec(self)
    }
    fn reset(&mut self, seed: Option<u64>) -> rewire_client::Result<Vec<f32>> {
        BlockingEnvSession::reset(self, seed)
    }
    fn step(&mut self, actions: Actions) -> rewire_client::Result<StepBatch> {
        BlockingEnvSession::step(self, actions)
    }
    fn set_state(
        &mut self,
        env_index: u32,
        state: StateOverride,
    ) -> rewire_client::Result<Vec<f32>> {
        BlockingEnvSession::set_state(self, env_index, state)
    }
}

impl<E: VecEnv + ?Sized> VecEnv for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: Option<u64>) -> rewire_client::Result<Vec<f32>> {
        (**self).reset(seed)
    }
    fn step(&mut self, actions: Actions) -> rewire_client::Result<StepBatch> {
        (**self).step(actions)
    }
    fn set_state(
        &mut self,
        env_index: u32,
        state: StateOverride,
    ) -> rewire_client::Result<Vec<f32>> {
        (**self).set_state(env_index, state)
    }
}

/// Opens a vectorised env: `toy://NAME` gives an in-process toy env (see [`crate::toy::make`]),
/// anything else is a gRPC endpoint such as `http://127.0.0.1:50051`.
pub fn open(
    endpoint: &str,
    env_id: &str,
    num_envs: u32,
) -> rewire_client::Result<Box<dyn VecEnv + Send>> {
    if endpoint.starts_with("toy://") {
        return crate::toy::make(env_id, num_envs as usize)
            .map(|e| e as Box<dyn VecEnv + Send>)
            .ok_or_else(|| {
                rewire_client::Error::Status(tonic::Status::not_found(format!(
                    "no toy env {env_id:?}"
                )))
            });
    }
    let kwargs: HashMap<String, KwargValue> = HashMap::new();
    Ok(Box::new(BlockingEnvSession::connect(
        endpoint, env_id, num_envs, kwargs,
    )?))
}

/// Per-env episode bookkeeping shared by the learners: running return and length, and the
/// returns of the episodes finished so far.
#[derive(Debug, Clone)]
pub struct EpisodeTracker {
    returns: Vec<f64>,
    lengths: Vec<u64>,
    /// `(return, length)` of finished episodes, oldest first.
    pub finished: Vec<(f64, u64)>,
}

impl EpisodeTracker {
    /// A tracker for `num_envs` envs.
    pub fn new(num_envs: usize) -> Self {
        EpisodeTracker {
            returns: vec![0.0; num_envs],
            lengths: vec![0; num_envs],
            finished: Vec::new(),
        }
    }

    /// Records one batched step (clean env rewards, as the env reported them).
    pub fn record(&mut self, batch: &StepBatch) {
        for i in 0..self.returns.len() {
            self.returns[i] += batch.reward[i];
            self.lengths[i] += 1;
            if batch.done(i) {
                self.finished.push((self.returns[i], self.lengths[i]));
                self.returns[i] = 0.0;
                self.lengths[i] = 0;
            }
        }
    }

    /// Mean return of the last `n` finished episodes, if any.
    pub fn recent_mean(&self, n: usize) -> Option<f64> {
        if self.finished.is_empty() {
            return None;
        }
        let tail = &self.finished[self.finished.len().saturating_sub(n)..];
        Some(tail.iter().map(|(r, _)| r).sum::<f64>() / tail.len() as f64)
    }
}
