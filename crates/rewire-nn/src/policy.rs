//! Policies: discrete ([`QPolicy`] greedy over Q-values, DQN's) and continuous
//! ([`GaussianPolicy`]: diagonal Gaussian with a state-independent log-std, PPO's).
//!
//! Each wraps an [`Mlp`] built under the caller's [`VarBuilder`] prefix, so the parameter names
//! (checkpoint keys) are `{prefix}.fc{i}.*`, `{prefix}.out.*` and, for the Gaussian,
//! `{prefix}.log_std`. Every policy has a training path on candle tensors (differentiable) and
//! a `snapshot()` into plain `Vec` math for acting.

use candle_core::{Module, Tensor, D};
use candle_nn::VarBuilder;
use rand::Rng;

use crate::init::standard_normal;
use crate::mlp::{Activation, Mlp, PlainMlp};

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// Index of the largest entry (the first on ties).
pub fn argmax(values: &[f32]) -> usize {
    let mut best = 0;
    for (i, v) in values.iter().enumerate() {
        if *v > values[best] {
            best = i;
        }
    }
    best
}

/// A Q-network `Q(s, ·)` with one output per action; its policy is the greedy action.
/// DQN's network, and the attacker's π_n for discrete actions.
#[derive(Debug, Clone)]
pub struct QPolicy {
    /// The Q-network, `obs_dim → n_actions`.
    pub net: Mlp,
}

impl QPolicy {
    /// Creates (or loads) the Q-network.
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        n_actions: usize,
        activation: Activation,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        Ok(QPolicy {
            net: Mlp::new(obs_dim, hidden, n_actions, activation, vb)?,
        })
    }

    /// Q-values `[batch, n_actions]` of a `[batch, obs_dim]` batch.
    pub fn q_values(&self, obs: &Tensor) -> candle_core::Result<Tensor> {
        self.net.forward(obs)
    }

    /// A frozen copy for acting.
    pub fn snapshot(&self) -> candle_core::Result<PlainQPolicy> {
        Ok(PlainQPolicy {
            net: self.net.snapshot()?,
        })
    }
}

/// A frozen [`QPolicy`] on plain `Vec` math.
#[derive(Debug, Clone)]
pub struct PlainQPolicy {
    /// The Q-network.
    pub net: PlainMlp,
}

impl PlainQPolicy {
    /// Greedy action (0-based index) of each row of `obs` (`batch × obs_dim`).
    pub fn greedy(&self, obs: &[f32]) -> Vec<usize> {
        let q = self.net.forward(obs);
        q.chunks(self.net.out_dim()).map(argmax).collect()
    }
}

/// A diagonal Gaussian policy `N(μ(s), diag(exp(log_std))²)` with a state-independent,
/// trainable `log_std` (initialised to 0). Its deterministic action is the mean μ(s), which is
/// the attacker's π_n for continuous actions. Actions are unbounded; clip them to the action
/// box at the environment boundary (the stored action stays unclipped, as in SB3 and CleanRL).
#[derive(Debug, Clone)]
pub struct GaussianPolicy {
    /// The mean network, `obs_dim → act_dim`.
    pub mean: Mlp,
    /// `[act_dim]` log standard deviations.
    pub log_std: Tensor,
}

impl GaussianPolicy {
    /// Creates (or loads) the mean network under `vb` and `log_std` as `{prefix}.log_std`.
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        act_dim: usize,
        activation: Activation,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let mean = Mlp::new(obs_dim, hidden, act_dim, activation, vb.clone())?;
        let log_std = vb.get_with_hints(act_dim, "log_std", candle_nn::Init::Const(0.0))?;
        Ok(GaussianPolicy { mean, log_std })
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.mean.out_dim()
    }

    /// Mean actions `[batch, act_dim]`.
    pub fn mean_action(&self, obs: &Tensor) -> candle_core::Result<Tensor> {
        self.mean.forward(obs)
    }

    /// Log-densities `[batch]` of `actions` `[batch, act_dim]` in states `obs`.
    pub fn log_prob(&self, obs: &Tensor, actions: &Tensor) -> candle_core::Result<Tensor> {
        let mu = self.mean.forward(obs)?;
        let inv_std = self.log_std.neg()?.exp()?;
        let z = actions.sub(&mu)?.broadcast_mul(&inv_std)?;
        let per_dim = (z.sqr()? * -0.5)?.broadcast_sub(&self.log_std)?;
        let n = self.act_dim() as f64;
        per_dim.sum(D::Minus1)? - 0.5 * LN_2PI * n
    }

    /// Entropy of the distribution (the same in every state): a scalar tensor.
    pub fn entropy(&self) -> candle_core::Result<Tensor> {
        let n = self.act_dim() as f64;
        self.log_std.sum_all()? + 0.5 * (1.0 + LN_2PI) * n
    }

    /// A frozen copy for acting.
    pub fn snapshot(&self) -> candle_core::Result<PlainGaussianPolicy> {
        Ok(PlainGaussianPolicy {
            mean: self.mean.snapshot()?,
            log_std: self.log_std.to_vec1::<f32>()?,
        })
    }
}

/// A frozen [`GaussianPolicy`] on plain `Vec` math.
#[derive(Debug, Clone)]
pub struct PlainGaussianPolicy {
    /// The mean network.
    pub mean: PlainMlp,
    /// Log standard deviations.
    pub log_std: Vec<f32>,
}

impl PlainGaussianPolicy {
    /// Mean actions (`batch × act_dim`) of the rows of `obs`.
    pub fn mean_action(&self, obs: &[f32]) -> Vec<f32> {
        self.mean.forward(obs)
    }

    /// Sampled actions (`batch × act_dim`) and their log-densities (`batch`).
    pub fn sample(&self, obs: &[f32], rng: &mut impl Rng) -> (Vec<f32>, Vec<f32>) {
        let mut actions = self.mean.forward(obs);
        let dim = self.log_std.len();
        let batch = actions.len() / dim;
        let mut logp = vec![0.0f32; batch];
        let const_term = -0.5 * LN_2PI as f32 * dim as f32 - self.log_std.iter().sum::<f32>();
        for b in 0..batch {
            let mut quad = 0.0f32;
            for j in 0..dim {
                let eps = standard_normal(rng) as f32;
                actions[b * dim + j] += self.log_std[j].exp() * eps;
                quad += eps * eps;
            }
            logp[b] = const_term - 0.5 * quad;
        }
        (actions, logp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use rand::SeedableRng;

    #[test]
    fn gaussian_log_prob_matches_plain_sampling() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let pi = GaussianPolicy::new(4, &[16], 3, Activation::Tanh, vb.pp("actor")).unwrap();
        varmap
            .data()
            .lock()
            .unwrap()
            .get("actor.log_std")
            .unwrap()
            .set(&Tensor::new(&[-0.5f32, 0.0, 0.3], &Device::Cpu).unwrap())
            .unwrap();
        let plain = pi.snapshot().unwrap();
        let obs = [0.1f32, 0.2, -0.3, 0.4, 1.0, -1.0, 0.5, 0.0];
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let (actions, logp) = plain.sample(&obs, &mut rng);
        let t_obs = Tensor::from_slice(&obs, (2, 4), &Device::Cpu).unwrap();
        let t_act = Tensor::from_slice(&actions, (2, 3), &Device::Cpu).unwrap();
        let want = pi
            .log_prob(&t_obs, &t_act)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (a, b) in want.iter().zip(&logp) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        // Entropy of N(0, σ²) per dim: ½ ln(2πe) + ln σ.
        let h = pi.entropy().unwrap().to_scalar::<f32>().unwrap();
        let want_h = 3.0 * 0.5 * (1.0 + LN_2PI as f32) + (-0.5 + 0.0 + 0.3);
        assert!((h - want_h).abs() < 1e-5);
    }

    #[test]
    fn argmax_takes_the_first_on_ties() {
        assert_eq!(argmax(&[0.1, 0.7, 0.7, -1.0]), 1);
    }
}
