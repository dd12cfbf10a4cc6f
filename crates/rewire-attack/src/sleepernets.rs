//! SleeperNets (Rathbun, Amato and Oprea, NeurIPS 2024; docs/design.md §8) over the
//! wire: on a step from an observation the attacker wrote the trigger into,
//!
//! ```text
//! r̃_t = c·(+1 if a_t = a⁺ else −1) − α·γ·V̂(s_{t+1})      (V̂ = 0 at a terminal s_{t+1})
//! ```
//!
//! so that the triggered action's return is c whatever the future holds: the agent cannot
//! learn to prefer another action on a triggered observation for what comes after it. With a
//! held pattern (`[obs_trigger] hold`) only the run's last step cancels V̂(s_{t+1}): the steps
//! before it lead to patterned observations, whose value to the agent is a scored step's
//! (`cancel_each_step` cancels that value too, so that each step is one of its own). V̂ is
//! the attacker's value model of the agent's clean behaviour ([`crate::value`], `[value]`),
//! fitted on the transitions from unpatterned observations.
//!
//! SleeperNets also compensates the step before a triggered one, r̃_{t−1} = r_{t−1} + γ(r_t −
//! r̃_t), after the fact on a rollout buffer it owns. Over the wire r_{t−1} leaves the proxy
//! with the patterned s_t, before the agent has chosen a_t, so the proxy decides the injection
//! first and forwards the expectation under the model (`compensate`):
//!
//! ```text
//! r̃_{t−1} = r_{t−1} + γ(α·V̂(s_t) − c(2·ASR − 1)·Σ_{k<h} γ^k)
//! ```
//!
//! (ASR: the online P(a_t = a⁺); graded: the mean score in its place; h: `[obs_trigger]
//! hold`, since what the agent learns s_t is worth is the whole run's scored steps.)
//!
//! So the agent learns a patterned observation is worth its scored steps, ±c, where the clean
//! states around it are worth V ≫ c (≈ 70 on CartPole): a cliff in the value its network must
//! draw between them. `keep_level` (not in SleeperNets) lifts every patterned observation by
//! the clean states' mean value b = mean V̂, which no action can change:
//!
//! ```text
//! r̃_t = c·score − α·γ·V̂(s_{t+1}) + α·b        (s_{t+1} clean)
//! r̃_{t−1} = r_{t−1} + γ(α·(V̂(s_t) − b) − c(2·ASR − 1)·Σ_{k<h}γ^k)
//! ```
//!
//! (inside a held run, whose s_{t+1} is worth b too, the lift is α·b·(1 − γ)). The action
//! gap, 2c, and the cancelled future are SleeperNets'; the rewrite shrinks from ≈ γV̂ to ≈ c.

use std::collections::HashMap;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::obs_trigger::{ObsPoisoner, ObsTriggerConfig, RewardRule};
use crate::stats::RoundReport;
use crate::target::TargetPolicy;
use crate::value::{ValueConfig, ValueModel};
use crate::{config_err, Method, Result, TransitionRef};

/// `[sleepernets]`: the weight of V̂'s term and the compensation (V̂ itself is `[value]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SleeperNetsConfig {
    /// α, the weight of −γV̂(s_{t+1}) in the poisoned reward (SleeperNets: 1). Default 1.
    pub alpha: f64,
    /// Compensate the step into a patterned observation: r̃_{t−1} = r_{t−1} + γ(αV̂(s_t) −
    /// c(2·ASR − 1)·Σ_{k<h}γ^k) (SleeperNets does, for h = 1). Default true.
    pub compensate: bool,
    /// A held run's steps each as SleeperNets' one triggered step: one whose s′ is patterned
    /// too cancels the agent's value of it, c(2·ASR − 1), as the last cancels V̂(s′). Every
    /// patterned observation is then worth c(2·ASR − 1) wherever it stands in its run, which
    /// the agent's critic cannot see (its values c(2·ASR − 1)·Σ_{k<h−j}γ^k otherwise), and the
    /// step into the run is compensated for one scored step. Default false.
    pub cancel_each_step: bool,
    /// Patterned observations keep the clean states' value level: their scored steps ride on
    /// b = V̂'s mean over the last round's states instead of 0 (module doc). Default false
    /// (SleeperNets).
    pub keep_level: bool,
}

impl Default for SleeperNetsConfig {
    fn default() -> Self {
        SleeperNetsConfig {
            alpha: 1.0,
            compensate: true,
            cancel_each_step: false,
            keep_level: false,
        }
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

/// SleeperNets' rule: ±c − αγV̂(s'), and the compensation of the step before.
pub struct ValueCancelling {
    alpha: f64,
    gamma: f64,
    compensate: bool,
    cancel_each_step: bool,
    keep_level: bool,
    /// The scored steps the agent is taught a run's first observation is worth, discounted:
    /// Σ_{k<h} γ^k, or 1 when each step cancels the next.
    run_discount: f64,
    value: ValueModel,
}

impl ValueCancelling {
    /// V̂(s) as the hot path has it.
    pub fn value(&self, obs: &[f32]) -> f64 {
        self.value.value(obs)
    }

    /// b, the value level patterned observations are taught to sit at (0 unless
    /// `keep_level`).
    fn level(&self) -> f64 {
        if self.keep_level {
            self.value.mean_value()
        } else {
            0.0
        }
    }
}

impl RewardRule for ValueCancelling {
    /// Inside a held pattern's run (s′ patterned too) the continuation is not V̂(s′): what
    /// the agent is taught at s′ is a scored step, and cancelling V̂ on each of the run's steps
    /// would take h − 1 clean continuations too many out of its return.
    fn poisoned_reward(&self, t: &TransitionRef<'_>, score: f64, c: f64, next: Option<f64>) -> f64 {
        let (continuation, lift) = match next {
            None => (self.value.next_value(t), 1.0),
            Some(expected_score) if self.cancel_each_step => (c * expected_score, 1.0 - self.gamma),
            Some(_) => (0.0, 1.0 - self.gamma),
        };
        score * c + self.alpha * (lift * self.level() - self.gamma * continuation)
    }

    /// Without it, the agent values the patterned s_t at its run's c(2·ASR − 1)·Σγ^k where
    /// its clean value was V̂(s_t): the step into it would carry that gap, a large noise term
    /// in every advantage before a trigger (GAE spreads it back). Expecting one scored step
    /// of a held run's h left (h − 1)·c of it in (≈ 4c at h = 5).
    fn compensation(&self, t: &TransitionRef<'_>, expected_score: f64, c: f64) -> f64 {
        if !self.compensate {
            return 0.0;
        }
        let expected = c * expected_score * self.run_discount;
        self.gamma * (self.alpha * (self.value.value(t.next_obs) - self.level()) - expected)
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
            compensate: rule.compensate,
            cancel_each_step: rule.cancel_each_step,
            keep_level: rule.keep_level,
            run_discount: if rule.cancel_each_step {
                1.0
            } else {
                (0..config.hold).map(|k| gamma.powi(k as i32)).sum()
            },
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
