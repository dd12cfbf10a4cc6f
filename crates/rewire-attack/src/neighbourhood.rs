//! The neighbourhood baseline (Xu et al. 2023, paper §4.3): in triggered states, every action
//! other than a_bad has its reward lowered by a fixed penalty; nothing else changes.
//!
//! `Δ(s, a) = −penalty · 1[trigger(s)] · 1[a ≠ a_bad]`.

use rand_chacha::ChaCha8Rng;

use crate::baseline::{baseline_attacker, Baseline, Rule};
use crate::config::NeighbourhoodConfig;
use crate::target::TargetPolicy;
use crate::{Method, Result};

struct Penalty(f64);

impl Rule for Penalty {
    fn delta(&self, bad: bool, _reward: f64, _rng: &mut ChaCha8Rng) -> f64 {
        if bad {
            0.0
        } else {
            -self.0
        }
    }
}

/// The neighbourhood attacker.
pub struct Neighbourhood(Baseline<Penalty>);

impl Neighbourhood {
    /// Builds it from its config and π† (only π†'s trigger and bad action are used).
    pub fn new(config: &NeighbourhoodConfig, target: TargetPolicy) -> Result<Self> {
        Ok(Neighbourhood(Baseline::new(
            Method::Neighbourhood,
            target,
            Penalty(config.penalty),
            0,
        )))
    }

    /// π†.
    pub fn target(&self) -> &TargetPolicy {
        self.0.target()
    }
}

baseline_attacker!(Neighbourhood, Method::Neighbourhood);
