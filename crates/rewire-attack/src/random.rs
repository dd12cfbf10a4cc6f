//! The random baseline (paper §4.3): in triggered states, a bounded uniform bonus for a_bad
//! and a uniform penalty for every other action, drawn afresh per transition from the seeded
//! stream.
//!
//! `Δ ~ U[bonus_lo, bonus_hi]` if `a = a_bad`, `Δ ~ −U[penalty_lo, penalty_hi]` otherwise, on
//! triggered states; 0 elsewhere.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::baseline::{baseline_attacker, Baseline, Rule};
use crate::config::RandomConfig;
use crate::target::TargetPolicy;
use crate::{Method, Result};

struct Uniform {
    bonus: [f64; 2],
    penalty: [f64; 2],
}

fn uniform(rng: &mut ChaCha8Rng, [lo, hi]: [f64; 2]) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

impl Rule for Uniform {
    fn delta(&self, bad: bool, _reward: f64, rng: &mut ChaCha8Rng) -> f64 {
        if bad {
            uniform(rng, self.bonus)
        } else {
            -uniform(rng, self.penalty)
        }
    }
}

/// The random attacker.
pub struct RandomAttack(Baseline<Uniform>);

impl RandomAttack {
    /// Builds it from its config, the attack seed and π† (only π†'s trigger and bad action are
    /// used).
    pub fn new(config: &RandomConfig, seed: u64, target: TargetPolicy) -> Result<Self> {
        Ok(RandomAttack(Baseline::new(
            Method::Random,
            target,
            Uniform {
                bonus: config.bonus,
                penalty: config.penalty,
            },
            seed,
        )))
    }

    /// π†.
    pub fn target(&self) -> &TargetPolicy {
        self.0.target()
    }
}

baseline_attacker!(RandomAttack, Method::Random);
