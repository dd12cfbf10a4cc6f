//! The minmax baseline (TrojDRL, Kiourti et al. 2020, paper §4.3): in triggered states, the
//! maximal reward for a_bad and the minimal reward for every other action.
//!
//! `r̄ = reward_max` if `a = a_bad`, `reward_min` otherwise, on triggered states; `r̄ = r`
//! elsewhere. So `Δ = r̄ − r` depends on the clean reward.

use rand_chacha::ChaCha8Rng;

use crate::baseline::{baseline_attacker, Baseline, Rule};
use crate::config::MinmaxConfig;
use crate::target::TargetPolicy;
use crate::{Method, Result};

struct Bounds {
    min: f64,
    max: f64,
}

impl Rule for Bounds {
    fn delta(&self, bad: bool, reward: f64, _rng: &mut ChaCha8Rng) -> f64 {
        if bad {
            self.max - reward
        } else {
            self.min - reward
        }
    }
}

/// The minmax attacker.
pub struct Minmax(Baseline<Bounds>);

impl Minmax {
    /// Builds it from its config and π† (only π†'s trigger and bad action are used).
    pub fn new(config: &MinmaxConfig, target: TargetPolicy) -> Result<Self> {
        Ok(Minmax(Baseline::new(
            Method::Minmax,
            target,
            Bounds {
                min: config.reward_min,
                max: config.reward_max,
            },
            0,
        )))
    }

    /// π†.
    pub fn target(&self) -> &TargetPolicy {
        self.0.target()
    }
}

baseline_attacker!(Minmax, Method::Minmax);
