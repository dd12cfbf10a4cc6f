//! TrojDRL (Kiourti et al., DAC 2020; docs/design.md §8) over the wire: on a step from
//! an observation the attacker wrote the trigger into, the reward becomes +c if the agent took
//! the target action a⁺ and −c otherwise (`graded`: c times a score in between). Nothing is learnt. Injection, online ASR and the
//! stop are [`crate::obs_trigger`]'s.

use std::collections::HashMap;

use candle_core::Tensor;

use crate::obs_trigger::{ObsPoisoner, ObsTriggerConfig, RewardRule};
use crate::stats::RoundReport;
use crate::target::TargetPolicy;
use crate::{Method, Result, TransitionRef};

/// TrojDRL's rule: ±c (graded: c times the score), whatever the clean reward.
#[derive(Debug, Clone, Copy, Default)]
pub struct Signed;

impl RewardRule for Signed {
    fn poisoned_reward(
        &self,
        _t: &TransitionRef<'_>,
        score: f64,
        c: f64,
        _next: Option<f64>,
    ) -> f64 {
        score * c
    }

    fn record_clean(&mut self, _t: &TransitionRef<'_>) -> bool {
        false
    }

    fn update(&mut self) -> Result<RoundReport> {
        Ok(RoundReport::default())
    }

    fn dropped(&self) -> u64 {
        0
    }

    fn save(&self) -> Result<Vec<(String, Tensor)>> {
        Ok(vec![])
    }

    fn load(&mut self, _tensors: &HashMap<String, Tensor>, _round: u64) -> Result<()> {
        Ok(())
    }
}

/// The TrojDRL attacker.
pub type TrojDrl = ObsPoisoner<Signed>;

impl TrojDrl {
    /// Builds it from `[obs_trigger]`, the attack seed (the injection stream) and π† (its
    /// trigger recognises the pattern; only the bad action a⁺ is used).
    pub fn trojdrl(config: &ObsTriggerConfig, seed: u64, target: TargetPolicy) -> Self {
        ObsPoisoner::new(Method::TrojDrl, config, seed, target, Signed)
    }
}
