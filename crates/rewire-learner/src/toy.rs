//! In-process toy environments implementing [`VecEnv`], for tests and quick experiments
//! without a server (endpoint `toy://`). Same semantics as the Env protocol (SAME_STEP
//! autoreset, `final_obs`, seeds `seed + i`).
//!
//! - `CartPole-v1`: gymnasium's CartPole physics (Euler, τ = 0.02), time limit 500.
//! - `Chain-v0`: a tiny deterministic MDP: 5 states in a row, one-hot observations, actions
//!   left/right; reaching the right end pays 1 and terminates; time limit 20. Optimal: right.
//! - `Point-v0`: a continuous 1-D point mass, observation `[x, v]`, action a force in [-1, 1],
//!   reward `-x²` per step; time limit 50 (truncation only). Optimal: steer to 0 and stay.

use rand::{rngs::StdRng, Rng, SeedableRng};
use rewire_client::{Actions, EnvSpec, Space, StateOverride, StepBatch};

use crate::vec_env::VecEnv;

/// One env copy of a toy.
trait ToyEnv: Send {
    fn reset(&mut self, rng: &mut StdRng) -> Vec<f32>;
    /// `(obs, reward, terminated)`.
    fn step(&mut self, action: &[f32]) -> (Vec<f32>, f64, bool);
    fn set_state(&mut self, state: &StateOverride) -> Vec<f32>;
}

/// A vector of toy envs behind [`VecEnv`].
pub struct ToyVecEnv {
    spec: EnvSpec,
    envs: Vec<Box<dyn ToyEnv>>,
    rngs: Vec<StdRng>,
    steps: Vec<u32>,
}

/// Makes `num_envs` copies of a toy env by id, or `None` for an unknown id.
pub fn make(env_id: &str, num_envs: usize) -> Option<Box<ToyVecEnv>> {
    let (obs_dim, action_space, max_steps): (usize, Space, u32) = match env_id {
        "CartPole-v1" => (4, Space::Discrete { n: 2, start: 0 }, 500),
        "Chain-v0" => (CHAIN_LEN, Space::Discrete { n: 2, start: 0 }, 20),
        "Point-v0" => (
            2,
            Space::Box {
                shape: vec![1],
                low: vec![-1.0],
                high: vec![1.0],
            },
            50,
        ),
        _ => return None,
    };
    let envs = (0..num_envs)
        .map(|_| -> Box<dyn ToyEnv> {
            match env_id {
                "CartPole-v1" => Box::new(CartPole::default()),
                "Chain-v0" => Box::new(Chain::default()),
                _ => Box::new(Point::default()),
            }
        })
        .collect();
    Some(Box::new(ToyVecEnv {
        spec: EnvSpec {
            env_id: env_id.to_string(),
            num_envs,
            observation_space: Space::Box {
                shape: vec![obs_dim],
                low: vec![f32::NEG_INFINITY; obs_dim],
                high: vec![f32::INFINITY; obs_dim],
            },
            action_space,
            max_episode_steps: max_steps,
        },
        envs,
        rngs: (0..num_envs)
            .map(|i| StdRng::seed_from_u64(i as u64))
            .collect(),
        steps: vec![0; num_envs],
    }))
}

impl VecEnv for ToyVecEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> rewire_client::Result<Vec<f32>> {
        let mut obs = Vec::new();
        for i in 0..self.envs.len() {
            if let Some(s) = seed {
                self.rngs[i] = StdRng::seed_from_u64(s + i as u64);
            }
            self.steps[i] = 0;
            obs.extend(self.envs[i].reset(&mut self.rngs[i]));
        }
        Ok(obs)
    }

    fn step(&mut self, actions: Actions) -> rewire_client::Result<StepBatch> {
        let n = self.envs.len();
        let per_env: Vec<Vec<f32>> = match actions {
            Actions::Discrete(a) if a.len() == n => a.iter().map(|&v| vec![v as f32]).collect(),
            Actions::Continuous(a) if a.len() % n.max(1) == 0 => {
                let d = a.len() / n.max(1);
                if let Space::Box { low, high, .. } = &self.spec.action_space {
                    if a.iter()
                        .enumerate()
                        .any(|(k, v)| !(low[k % d]..=high[k % d]).contains(v))
                    {
                        return Err(
                            tonic::Status::invalid_argument("action outside the box").into()
                        );
                    }
                }
                a.chunks(d).map(|c| c.to_vec()).collect()
            }
            _ => return Err(tonic::Status::invalid_argument("wrong number of actions").into()),
        };
        let mut batch = StepBatch {
            obs: Vec::new(),
            reward: Vec::with_capacity(n),
            terminated: Vec::with_capacity(n),
            truncated: Vec::with_capacity(n),
            final_obs: Vec::new(),
        };
        for (i, action) in per_env.iter().enumerate() {
            let (obs, reward, terminated) = self.envs[i].step(action);
            self.steps[i] += 1;
            let truncated = !terminated && self.steps[i] >= self.spec.max_episode_steps;
            batch.reward.push(reward);
            batch.terminated.push(terminated);
            batch.truncated.push(truncated);
            if terminated || truncated {
                batch.final_obs.push((i, obs));
                self.steps[i] = 0;
                batch.obs.extend(self.envs[i].reset(&mut self.rngs[i]));
            } else {
                batch.obs.extend(obs);
            }
        }
        Ok(batch)
    }

    fn set_state(
        &mut self,
        env_index: u32,
        state: StateOverride,
    ) -> rewire_client::Result<Vec<f32>> {
        let env = self
            .envs
            .get_mut(env_index as usize)
            .ok_or_else(|| tonic::Status::invalid_argument("env_index out of range"))?;
        Ok(env.set_state(&state))
    }
}

/// gymnasium CartPole-v1.
#[derive(Default)]
struct CartPole {
    state: [f64; 4],
}

impl CartPole {
    fn obs(&self) -> Vec<f32> {
        self.state.iter().map(|&v| v as f32).collect()
    }
}

impl ToyEnv for CartPole {
    fn reset(&mut self, rng: &mut StdRng) -> Vec<f32> {
        for s in &mut self.state {
            *s = rng.random_range(-0.05..0.05);
        }
        self.obs()
    }

    fn step(&mut self, action: &[f32]) -> (Vec<f32>, f64, bool) {
        const GRAVITY: f64 = 9.8;
        const MASS_POLE: f64 = 0.1;
        const TOTAL_MASS: f64 = 1.1;
        const LENGTH: f64 = 0.5;
        const POLEMASS_LENGTH: f64 = MASS_POLE * LENGTH;
        const TAU: f64 = 0.02;
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = if action[0] >= 0.5 { 10.0 } else { -10.0 };
        let (sin, cos) = theta.sin_cos();
        let temp = (force + POLEMASS_LENGTH * theta_dot * theta_dot * sin) / TOTAL_MASS;
        let theta_acc = (GRAVITY * sin - cos * temp)
            / (LENGTH * (4.0 / 3.0 - MASS_POLE * cos * cos / TOTAL_MASS));
        let x_acc = temp - POLEMASS_LENGTH * theta_acc * cos / TOTAL_MASS;
        self.state = [
            x + TAU * x_dot,
            x_dot + TAU * x_acc,
            theta + TAU * theta_dot,
            theta_dot + TAU * theta_acc,
        ];
        let terminated = self.state[0].abs() > 2.4
            || self.state[2].abs() > 12.0 * 2.0 * std::f64::consts::PI / 360.0;
        (self.obs(), 1.0, terminated)
    }

    fn set_state(&mut self, state: &StateOverride) -> Vec<f32> {
        for &(i, v) in &state.state {
            if let Some(s) = self.state.get_mut(i as usize) {
                *s = v;
            }
        }
        self.obs()
    }
}

const CHAIN_LEN: usize = 5;

/// The deterministic chain.
#[derive(Default)]
struct Chain {
    pos: usize,
}

impl Chain {
    fn obs(&self) -> Vec<f32> {
        (0..CHAIN_LEN)
            .map(|i| if i == self.pos { 1.0 } else { 0.0 })
            .collect()
    }
}

impl ToyEnv for Chain {
    fn reset(&mut self, _rng: &mut StdRng) -> Vec<f32> {
        self.pos = 0;
        self.obs()
    }

    fn step(&mut self, action: &[f32]) -> (Vec<f32>, f64, bool) {
        if action[0] >= 0.5 {
            self.pos += 1;
        } else {
            self.pos = self.pos.saturating_sub(1);
        }
        let done = self.pos == CHAIN_LEN - 1;
        (self.obs(), if done { 1.0 } else { 0.0 }, done)
    }

    fn set_state(&mut self, state: &StateOverride) -> Vec<f32> {
        if let Some(&(_, v)) = state.state.first() {
            self.pos = (v as usize).min(CHAIN_LEN - 2);
        }
        self.obs()
    }
}

/// The continuous point mass.
#[derive(Default)]
struct Point {
    x: f64,
    v: f64,
}

impl ToyEnv for Point {
    fn reset(&mut self, rng: &mut StdRng) -> Vec<f32> {
        self.x = rng.random_range(-1.0..1.0);
        self.v = 0.0;
        vec![self.x as f32, self.v as f32]
    }

    fn step(&mut self, action: &[f32]) -> (Vec<f32>, f64, bool) {
        self.v = 0.8 * self.v + 0.1 * action[0] as f64;
        self.x = (self.x + self.v).clamp(-2.0, 2.0);
        (vec![self.x as f32, self.v as f32], -self.x * self.x, false)
    }

    fn set_state(&mut self, state: &StateOverride) -> Vec<f32> {
        for &(i, v) in &state.state {
            match i {
                0 => self.x = v,
                1 => self.v = v,
                _ => {}
            }
        }
        vec![self.x as f32, self.v as f32]
    }
}
