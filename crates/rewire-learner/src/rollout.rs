//! PPO's rollout machinery: generalised advantage estimation with time-limit bootstrapping, and
//! reward scaling by the running standard deviation of the discounted return.

use rewire_nn::normalizer::RunningMeanStd;
use serde::{Deserialize, Serialize};

/// Normalises advantages in place to zero mean and unit (unbiased, as torch's `.std()`) standard
/// deviation; a single advantage is left as it is.
pub fn normalize_advantages(advantages: &mut [f32]) {
    let n = advantages.len();
    if n < 2 {
        return;
    }
    let mean = advantages.iter().sum::<f32>() / n as f32;
    let var = advantages
        .iter()
        .map(|a| (a - mean) * (a - mean))
        .sum::<f32>()
        / (n - 1) as f32;
    let std = var.sqrt() + 1e-8;
    for a in advantages {
        *a = (*a - mean) / std;
    }
}

/// Generalised advantage estimation (Schulman et al. 2016) over a `[T][n_envs]` rollout, laid
/// out row-major (`t * n_envs + env`).
///
/// For the transition at step t of an env:
/// - `terminated[t]`: s' is terminal, no bootstrap: δ = r − V(s).
/// - `truncated[t]` (time limit, not terminal): bootstrap from the true s', whose value the
///   caller computed into `final_values[t]`: δ = r + γ·V(s'_final) − V(s). Truncation is not
///   termination.
/// - otherwise δ = r + γ·V(s_{t+1}) − V(s), with `values[t+1]` (or `last_values` after the
///   last step).
///
/// The advantage recursion `A_t = δ_t + γλ·A_{t+1}` stops at every episode end (terminated or
/// truncated), since s_{t+1} belongs to the next episode there. Returns `(advantages,
/// returns)` with `returns = advantages + values` (the value targets).
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    final_values: &[f32],
    last_values: &[f32],
    gamma: f32,
    lambda: f32,
    n_envs: usize,
) -> (Vec<f32>, Vec<f32>) {
    let len = rewards.len();
    assert!(n_envs > 0 && len.is_multiple_of(n_envs));
    assert!(
        values.len() == len
            && terminated.len() == len
            && truncated.len() == len
            && final_values.len() == len
    );
    assert_eq!(last_values.len(), n_envs);
    let steps = len / n_envs;
    let mut adv = vec![0.0f32; len];
    for (e, &last_value) in last_values.iter().enumerate() {
        let mut next_adv = 0.0f32;
        for t in (0..steps).rev() {
            let k = t * n_envs + e;
            let next_value = if t + 1 < steps {
                values[k + n_envs]
            } else {
                last_value
            };
            let (bootstrap, continues) = if terminated[k] {
                (0.0, 0.0)
            } else if truncated[k] {
                (final_values[k], 0.0)
            } else {
                (next_value, 1.0)
            };
            let delta = rewards[k] + gamma * bootstrap - values[k];
            next_adv = delta + gamma * lambda * continues * next_adv;
            adv[k] = next_adv;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// Reward scaling as SB3's `VecNormalize(norm_reward=True)` and CleanRL's `NormalizeReward`:
/// divide each reward by the running standard deviation of the discounted return (no mean
/// subtraction), then clip. The discounted return restarts at every episode end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardScaler {
    /// Running statistics of the discounted return.
    pub stats: RunningMeanStd,
    returns: Vec<f64>,
    gamma: f64,
    clip: f64,
    epsilon: f64,
}

impl RewardScaler {
    /// A scaler for `n_envs` envs.
    pub fn new(n_envs: usize, gamma: f64, clip: f64) -> Self {
        RewardScaler {
            stats: RunningMeanStd::new(1),
            returns: vec![0.0; n_envs],
            gamma,
            clip,
            epsilon: 1e-8,
        }
    }

    /// The divisor: the running standard deviation of the discounted return.
    pub fn std(&self) -> f64 {
        (self.stats.var[0] + self.epsilon).sqrt()
    }

    /// Updates with one batched step of all envs and returns the scaled rewards.
    pub fn scale(&mut self, rewards: &[f64], episode_end: &[bool]) -> Vec<f32> {
        self.scale_at(0, rewards, episode_end)
    }

    /// Updates with one batched step of the envs `offset .. offset + rewards.len()`.
    pub fn scale_at(&mut self, offset: usize, rewards: &[f64], episode_end: &[bool]) -> Vec<f32> {
        let returns = &mut self.returns[offset..offset + rewards.len()];
        let mut batch = Vec::with_capacity(rewards.len());
        for (ret, r) in returns.iter_mut().zip(rewards) {
            *ret = *ret * self.gamma + r;
            batch.push(*ret as f32);
        }
        self.stats.update(&batch);
        let std = self.std();
        let returns = &mut self.returns[offset..offset + rewards.len()];
        for (ret, end) in returns.iter_mut().zip(episode_end) {
            if *end {
                *ret = 0.0;
            }
        }
        rewards
            .iter()
            .map(|r| (r / std).clamp(-self.clip, self.clip) as f32)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn advantages_normalise_to_zero_mean_and_unbiased_unit_std() {
        // Mean 2.5, unbiased variance 5/3.
        let mut adv = [1.0, 2.0, 3.0, 4.0];
        normalize_advantages(&mut adv);
        let s = (5.0f32 / 3.0).sqrt();
        close(&adv, &[-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s]);
        let mut one = [7.0];
        normalize_advantages(&mut one);
        assert_eq!(one, [7.0]);
    }

    #[test]
    fn gae_single_env_no_ends_is_discounted_td_sum() {
        // γ = 0.5, λ = 0.5, V = 0 everywhere except last_value = 4.
        let r = [1.0, 2.0, 3.0];
        let v = [0.0; 3];
        let f = [false; 3];
        let (adv, ret) = gae(&r, &v, &f, &f, &[0.0; 3], &[4.0], 0.5, 0.5, 1);
        // δ = [1, 2, 3 + 0.5·4 = 5]; A2 = 5, A1 = 2 + 0.25·5 = 3.25, A0 = 1 + 0.25·3.25 = 1.8125.
        close(&adv, &[1.8125, 3.25, 5.0]);
        close(&ret, &[1.8125, 3.25, 5.0]);
    }

    #[test]
    fn gae_termination_truncation_and_two_envs() {
        // Layout [t][env], 3 steps × 2 envs, γ = 0.9, λ = 0.8.
        // env 0: terminates at t = 1 (no bootstrap), continues at t = 2 into last_value.
        // env 1: truncated at t = 0 (bootstrap from final value 10), then runs on.
        let rewards = [1.0, 1.0, 1.0, 2.0, 1.0, 3.0];
        let values = [0.5, 1.0, 0.4, 2.0, 0.3, 1.5];
        let terminated = [false, false, true, false, false, false];
        let truncated = [false, true, false, false, false, false];
        let final_values = [0.0, 10.0, 0.0, 0.0, 0.0, 0.0];
        let last = [0.7, 0.2];
        let (g, l) = (0.9f32, 0.8f32);
        let (adv, ret) = gae(
            &rewards,
            &values,
            &terminated,
            &truncated,
            &final_values,
            &last,
            g,
            l,
            2,
        );
        // env 0: δ2 = 1 + 0.9·0.7 − 0.3 = 1.33; A2 = 1.33.
        //        δ1 = 1 − 0.4 = 0.6 (terminal); A1 = 0.6 (recursion cut).
        //        δ0 = 1 + 0.9·0.4 − 0.5 = 0.86; A0 = 0.86 + 0.72·0.6 = 1.292.
        // env 1: δ2 = 3 + 0.9·0.2 − 1.5 = 1.68; A2 = 1.68.
        //        δ1 = 2 + 0.9·1.5 − 2.0 = 1.35; A1 = 1.35 + 0.72·1.68 = 2.5596.
        //        δ0 = 1 + 0.9·10 − 1.0 = 9.0 (truncated: bootstrap from the final obs); A0 = 9.0.
        close(&adv, &[1.292, 9.0, 0.6, 2.5596, 1.33, 1.68]);
        let want_ret: Vec<f32> = [1.292, 9.0, 0.6, 2.5596, 1.33, 1.68]
            .iter()
            .zip(&values)
            .map(|(a, v)| a + v)
            .collect();
        close(&ret, &want_ret);
    }

    #[test]
    fn reward_scaler_divides_by_return_std_and_resets() {
        let mut s = RewardScaler::new(1, 0.0, 10.0);
        // γ = 0: the "return" is the reward itself; after many rewards of ±1 the std → 1.
        for k in 0..2000 {
            s.scale(&[if k % 2 == 0 { 1.0 } else { -1.0 }], &[false]);
        }
        let out = s.scale(&[2.0], &[true]);
        assert!((out[0] - 2.0).abs() < 0.05, "{out:?}");
        assert!((s.std() - 1.0).abs() < 0.05, "{}", s.std());
        assert_eq!(s.returns[0], 0.0);
    }
}
