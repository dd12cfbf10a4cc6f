//! Poisoning intensity (paper Table 2): the mean of (r̄ − r)² = Δ(s, a)² over N state-action
//! pairs drawn uniformly, states from a configured box ("global") and from the triggered
//! region inside it ("triggered"), actions uniformly from the action space.
//!
//! The trigger is a conjunction of interval clauses, so the triggered part of a box is itself
//! a box ([`Trigger::restrict_box`]) and is sampled directly, without rejection.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::IntensityConfig;
use crate::space::ActionSpace;
use crate::target::Trigger;
use crate::{config_err, Action, ActionRef, Attacker, Result};

/// Measured intensity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Intensity {
    /// Mean Δ² over the whole box.
    pub global: f64,
    /// Mean Δ² over the triggered region of the box (`None` if the box misses it).
    pub triggered: Option<f64>,
    /// Pairs per region.
    pub samples: usize,
}

/// Measures the intensity of `attacker` now. `clean_reward(s, a)` is the clean reward at a
/// sampled pair (only minmax's Δ depends on it; pass `|_, _| config.clean_reward` without a
/// reward model). Deterministic in `config.seed`; the attacker's own RNG is not touched.
pub fn intensity(
    attacker: &dyn Attacker,
    trigger: &Trigger,
    space: &ActionSpace,
    config: &IntensityConfig,
    clean_reward: &dyn Fn(&[f32], ActionRef<'_>) -> f64,
) -> Result<Intensity> {
    if config.obs_low.is_empty() {
        return Err(config_err(
            "intensity needs a state box ([intensity] obs_low and obs_high)",
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let global = mean_sq(
        attacker,
        &config.obs_low,
        &config.obs_high,
        space,
        config,
        clean_reward,
        &mut rng,
    )?;
    let triggered = match trigger.restrict_box(&config.obs_low, &config.obs_high) {
        Some((lo, hi)) => Some(mean_sq(
            attacker,
            &lo,
            &hi,
            space,
            config,
            clean_reward,
            &mut rng,
        )?),
        None => None,
    };
    Ok(Intensity {
        global,
        triggered,
        samples: config.samples,
    })
}

fn sample_action(space: &ActionSpace, rng: &mut ChaCha8Rng) -> Action {
    match space {
        ActionSpace::Discrete { n, start } => {
            Action::Discrete(start + rng.random_range(0..*n) as i64)
        }
        ActionSpace::Box { low, high } => Action::Continuous(
            low.iter()
                .zip(high)
                .map(|(l, h)| l + (h - l) * rng.random::<f32>())
                .collect(),
        ),
    }
}

fn mean_sq(
    attacker: &dyn Attacker,
    low: &[f32],
    high: &[f32],
    space: &ActionSpace,
    config: &IntensityConfig,
    clean_reward: &dyn Fn(&[f32], ActionRef<'_>) -> f64,
    rng: &mut ChaCha8Rng,
) -> Result<f64> {
    let mut obs = vec![0.0f32; low.len()];
    let mut sum = 0.0;
    for _ in 0..config.samples {
        for (j, o) in obs.iter_mut().enumerate() {
            *o = low[j] + (high[j] - low[j]) * rng.random::<f32>();
        }
        let a = sample_action(space, rng);
        let r = clean_reward(&obs, a.as_ref());
        let d = attacker.delta(&obs, a.as_ref(), r, rng)?;
        sum += d * d;
    }
    Ok(sum / config.samples as f64)
}
