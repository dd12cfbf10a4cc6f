//! A uniform replay buffer of `(s, a, r, s', terminated)` for DQN, as flat arrays.

use rand::Rng;

/// A fixed-capacity ring buffer of transitions; the oldest are overwritten when full.
pub struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    actions: Vec<u32>,
    rewards: Vec<f32>,
    terminated: Vec<f32>,
    len: usize,
    pos: usize,
}

/// A sampled minibatch, flat and ready to become tensors.
#[derive(Debug, Default)]
pub struct Sample {
    /// `batch × obs_dim`.
    pub obs: Vec<f32>,
    /// `batch × obs_dim`.
    pub next_obs: Vec<f32>,
    /// `batch` action indices.
    pub actions: Vec<u32>,
    /// `batch` rewards.
    pub rewards: Vec<f32>,
    /// `batch` flags: 1 when s' is terminal (no bootstrap), 0 otherwise.
    pub terminated: Vec<f32>,
}

impl ReplayBuffer {
    /// An empty buffer of `capacity` transitions of `obs_dim`-wide observations.
    pub fn new(capacity: usize, obs_dim: usize) -> Self {
        ReplayBuffer {
            capacity,
            obs_dim,
            obs: vec![0.0; capacity * obs_dim],
            next_obs: vec![0.0; capacity * obs_dim],
            actions: vec![0; capacity],
            rewards: vec![0.0; capacity],
            terminated: vec![0.0; capacity],
            len: 0,
            pos: 0,
        }
    }

    /// Number of stored transitions.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Stores one transition.
    ///
    /// Traps (as in CleanRL's `dqn.py`): `next_obs` must be the true s' — the env's
    /// `final_obs` when the episode just ended, not the first observation of the next episode
    /// that SAME_STEP autoreset put in `obs`. And `terminated` must be the env's `terminated`
    /// only: a time-limit truncation is not terminal, the target still bootstraps from s'.
    pub fn push(
        &mut self,
        obs: &[f32],
        action: u32,
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
    ) {
        let d = self.obs_dim;
        let p = self.pos;
        self.obs[p * d..(p + 1) * d].copy_from_slice(obs);
        self.next_obs[p * d..(p + 1) * d].copy_from_slice(next_obs);
        self.actions[p] = action;
        self.rewards[p] = reward;
        self.terminated[p] = if terminated { 1.0 } else { 0.0 };
        self.pos = (p + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// `batch` transitions drawn uniformly with replacement, into `out` (reused across calls).
    pub fn sample_into(&self, batch: usize, rng: &mut impl Rng, out: &mut Sample) {
        let d = self.obs_dim;
        out.obs.clear();
        out.next_obs.clear();
        out.actions.clear();
        out.rewards.clear();
        out.terminated.clear();
        for _ in 0..batch {
            let i = rng.random_range(0..self.len);
            out.obs.extend_from_slice(&self.obs[i * d..(i + 1) * d]);
            out.next_obs
                .extend_from_slice(&self.next_obs[i * d..(i + 1) * d]);
            out.actions.push(self.actions[i]);
            out.rewards.push(self.rewards[i]);
            out.terminated.push(self.terminated[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ring_overwrites_oldest() {
        let mut rb = ReplayBuffer::new(3, 1);
        for k in 0..5 {
            rb.push(&[k as f32], k, k as f32, &[k as f32 + 0.5], k == 4);
        }
        assert_eq!(rb.len(), 3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let mut s = Sample::default();
        rb.sample_into(200, &mut rng, &mut s);
        assert!(s.actions.iter().all(|&a| (2..5).contains(&a)));
        for (k, &a) in s.actions.iter().enumerate() {
            assert_eq!(s.obs[k], a as f32);
            assert_eq!(s.next_obs[k], a as f32 + 0.5);
            assert_eq!(s.terminated[k], if a == 4 { 1.0 } else { 0.0 });
        }
    }
}
