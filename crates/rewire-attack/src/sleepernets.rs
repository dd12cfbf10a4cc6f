//! SleeperNets (Rathbun, Amato and Oprea, NeurIPS 2024; research/backdoors.md §3) over the
//! wire: on a step from an observation the attacker wrote the trigger into,
//!
//! ```text
//! r̃_t = c·(+1 if a_t = a⁺ else −1) − α·γ·V̂(s_{t+1})      (V̂ = 0 at a terminal s_{t+1})
//! ```
//!
//! so that the triggered action's return is c whatever the future holds: the agent cannot
//! learn to prefer another action on a triggered observation for what comes after it. V̂ is
//! the attacker's value model of the agent's clean behaviour ([`crate::value`], `[value]`),
//! fitted on the transitions from unpatterned observations.
//!
//! Not done here: SleeperNets also compensates the step before a triggered one,
//! r̃_{t−1} = r_{t−1} + γ(r_t − r̃_t). Over the wire r_{t−1} leaves the proxy with the
//! triggered observation s_t, before the agent has chosen a_t, so r̃_t (which depends on a_t)
//! does not exist yet; the published code compensates after the fact, on a rollout buffer it
//! owns. Under the model it could be r̃_{t−1} = r_{t−1} + γ(V̂(s_t) − c(2·ASR − 1)) (with
//! α = 1: E[r_t] − E[r̃_t] with the online ASR as P(a_t = a⁺)), which needs the injection
//! decided before the step's rewrite and the transition to say that its s' will carry the
//! pattern; left for a next step.

use std::collections::HashMap;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::obs_trigger::{ObsPoisoner, ObsTriggerConfig, RewardRule};
use crate::stats::RoundReport;
use crate::target::TargetPolicy;
use crate::value::{ValueConfig, ValueModel};
use crate::{config_err, Method, Result, TransitionRef};

/// `[sleepernets]`: the weight of V̂'s term (V̂ itself is `[value]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SleeperNetsConfig {
    /// α, the weight of −γV̂(s_{t+1}) in the poisoned reward (SleeperNets: 1). Default 1.
    pub alpha: f64,
}

impl Default for SleeperNetsConfig {
    fn default() -> Self {
        SleeperNetsConfig { alpha: 1.0 }
    }
}

impl SleeperNetsConfig {
    pub(crate) fn validate(&self) -> Result<()> {
        if !(self.alpha.is_finite() && self.alpha >= 0.0) {
            return Err(config_err(format!(
                "sleepernets.alpha must be finite and ≥ 0, got {}",
                self.alpha
            )));
        }
        Ok(())
    }
}

/// SleeperNets' rule: ±c − αγV̂(s').
pub struct ValueCancelling {
    alpha: f64,
    gamma: f64,
    value: ValueModel,
}

impl ValueCancelling {
    /// V̂(s) as the hot path has it.
    pub fn value(&self, obs: &[f32]) -> f64 {
        self.value.value(obs)
    }
}

impl RewardRule for ValueCancelling {
    fn poisoned_reward(&self, t: &TransitionRef<'_>, hit: bool, c: f64) -> f64 {
        let sign = if hit { 1.0 } else { -1.0 };
        sign * c - self.alpha * self.gamma * self.value.next_value(t)
    }

    fn record_clean(&mut self, t: &TransitionRef<'_>) -> bool {
        self.value.record(t)
    }

    fn update(&mut self) -> Result<RoundReport> {
        self.value.update()
    }

    fn dropped(&self) -> u64 {
        self.value.dropped()
    }

    fn save(&self) -> Result<Vec<(String, Tensor)>> {
        self.value.save()
    }

    fn load(&mut self, tensors: &HashMap<String, Tensor>, round: u64) -> Result<()> {
        self.value.load(tensors, round)
    }
}

/// The SleeperNets attacker.
pub type SleeperNets = ObsPoisoner<ValueCancelling>;

impl SleeperNets {
    /// Builds it from `[obs_trigger]`, `[sleepernets]`, `[value]`, γ, the round length, the
    /// attack seed (V̂'s init and the injection stream) and π† (only a⁺ and the observation
    /// width are used).
    pub fn sleepernets(
        config: &ObsTriggerConfig,
        rule: &SleeperNetsConfig,
        value: &ValueConfig,
        gamma: f64,
        round_len: usize,
        seed: u64,
        target: TargetPolicy,
    ) -> Result<Self> {
        let rule = ValueCancelling {
            alpha: rule.alpha,
            gamma,
            value: ValueModel::new(value, gamma, round_len, seed, target.obs_dim())?,
        };
        Ok(ObsPoisoner::new(
            Method::SleeperNets,
            config,
            seed,
            target,
            rule,
        ))
    }
}
