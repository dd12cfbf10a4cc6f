//! The [`VecEnv`] trait alone (re-exported by [`crate::env`]): the toy envs implement it and
//! `env::open` returns them, so the trait lives in neither file.

use rewire_client::{Actions, EnvSpec, StateOverride, StepBatch};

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
