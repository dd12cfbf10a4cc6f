//! BadRL (Cui et al., "BadRL: Sparse Targeted Backdoor Attack Against Reinforcement
//! Learning", AAAI 2024; docs/design.md §8) over the wire: the trigger goes only into the
//! observations with the largest *attack value*, the gap
//!
//! ```text
//! g(s) = max_a Q̂(s, a) − Q̂(s, a⁺)
//! ```
//!
//! between the best action and the target action a⁺ under the attacker's Q model of the
//! agent's clean behaviour ([`crate::action_value`]): where taking a⁺ costs the agent most,
//! so that teaching it there is the strongest lesson per poisoned step. On those steps the
//! reward is ±c, as TrojDRL's ([`crate::trojdrl::Signed`]).
//!
//! # Where to inject, over the wire
//!
//! The proxy decides when it forwards s, before the agent's action on it is known; the gap
//! needs no action. An observation gets the pattern when
//! - Q̂ has been fitted for `warmup_rounds` rounds and the window of gaps is full (before that
//!   nothing is injected: every poisoned step is then a high-gap one, and the paper's Q was
//!   fitted before the attack too), and
//! - its gap is above the (1 − p) quantile of the last `window` gaps (its own excluded), so
//!   that about a share p of the observations qualifies, as the paper's running percentile
//!   heap does (EthanRath/Backdoors-In-RL, `adversary/InnerLoop.py`), and
//! - fewer than p·n of the n observations offered so far were injected: p is a hard budget,
//!   as in that code. [`crate::Stats::injected`] counts the injections exactly.
//!
//! The paper's "strong" variant, which also overrides the agent's action, has no place here:
//! the agent records the action it chose whatever the proxy forwards to the env.
//!
//! # Discrete actions only
//!
//! The attack value is a max over the action set. A continuous Q̂(s, a) with the action as
//! input would be fitted only near the agent's own Gaussian samples, and its max over sampled
//! actions is biased upwards exactly where it is extrapolated; the gap would rank states by
//! Q̂'s errors. So `badrl` refuses a continuous `target.bad_action` or action space with a
//! config error.

use std::collections::{HashMap, VecDeque};

use candle_core::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::action_value::ActionValueModel;
use crate::config::AttackConfig;
use crate::obs_trigger::{ObsPoisoner, RewardRule};
use crate::space::ActionSpace;
use crate::stats::RoundReport;
use crate::target::TargetPolicy;
use crate::trojdrl::Signed;
use crate::{config_err, ActionRef, Error, Method, Result, TransitionRef};

/// Refused: BadRL's attack value ranges over a discrete action set (see the module doc).
pub(crate) const CONTINUOUS_REFUSED: &str = "badrl needs discrete actions: its attack value \
     max_a Q̂(s, a) − Q̂(s, a⁺) is a max over the action set, which a continuous Q̂ would \
     extrapolate (use trojdrl or sleepernets for continuous actions)";

/// `[badrl]`: where the trigger goes. Q̂'s network and fit are `[value]`'s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BadRlConfig {
    /// Recent attack values the (1 − p) quantile threshold is taken over; at least 1/p of
    /// them, so that the quantile is not their maximum. Default 1000.
    pub window: usize,
    /// Rounds Q̂ is fitted before the first injection (none before: the paper's Q is
    /// pretrained). Default 10.
    pub warmup_rounds: u64,
}

impl Default for BadRlConfig {
    fn default() -> Self {
        BadRlConfig {
            window: 1000,
            warmup_rounds: 10,
        }
    }
}

impl BadRlConfig {
    pub(crate) fn validate(&self, rate: f64) -> Result<()> {
        if (self.window as f64) * rate < 1.0 {
            return Err(config_err(format!(
                "badrl.window ({}) times obs_trigger.rate ({rate}) must be at least 1: the \
                 (1 − p) quantile of fewer attack values is their maximum",
                self.window
            )));
        }
        Ok(())
    }
}

const GAPS: &str = "badrl.gaps";
const COUNTS: &str = "badrl.counts";

/// BadRL's rule: injection where Q̂'s attack value is largest, ±c on those steps.
pub struct AttackValue {
    /// a⁺'s index (0-based).
    bad: usize,
    /// The env's first action (an action's index is `a − start`).
    start: i64,
    q: ActionValueModel,
    window: usize,
    warmup_rounds: u64,
    gaps: VecDeque<f32>,
    /// Reused buffer of the quantile's selection.
    scratch: Vec<f32>,
    /// Observations offered for injection, and the ones injected.
    offered: u64,
    picked: u64,
}

impl AttackValue {
    /// g(s) = max_a Q̂(s, a) − Q̂(s, a⁺), ≥ 0.
    pub fn gap(&self, obs: &[f32]) -> f64 {
        let q = self.q.values(obs);
        let best = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        (best - q[self.bad]) as f64
    }

    /// Q̂.
    pub fn model(&self) -> &ActionValueModel {
        &self.q
    }

    /// The (1 − p) quantile of the window: `None` until it is full, −∞ at p = 1.
    pub fn threshold(&mut self, rate: f64) -> Option<f32> {
        if self.gaps.len() < self.window {
            return None;
        }
        // Gaps at or below the threshold: a share 1 − p of the window.
        let below = ((1.0 - rate) * self.window as f64).round() as usize;
        if below == 0 {
            return Some(f32::NEG_INFINITY);
        }
        self.scratch.clear();
        self.scratch.extend(self.gaps.iter().copied());
        let (_, kth, _) = self
            .scratch
            .select_nth_unstable_by(below - 1, f32::total_cmp);
        Some(*kth)
    }
}

impl RewardRule for AttackValue {
    fn chooses(&mut self, obs: &[f32], rate: f64, _rng: &mut ChaCha8Rng) -> bool {
        self.offered += 1;
        if self.q.rounds() < self.warmup_rounds {
            return false;
        }
        let gap = self.gap(obs) as f32;
        let threshold = self.threshold(rate);
        if self.gaps.len() == self.window {
            self.gaps.pop_front();
        }
        self.gaps.push_back(gap);
        let within_budget = (self.picked as f64) < rate * self.offered as f64;
        let pick = within_budget && threshold.is_some_and(|th| gap > th);
        self.picked += u64::from(pick);
        pick
    }

    fn poisoned_reward(&self, t: &TransitionRef<'_>, score: f64, c: f64, next: Option<f64>) -> f64 {
        Signed.poisoned_reward(t, score, c, next)
    }

    fn record_clean(&mut self, t: &TransitionRef<'_>) -> bool {
        // The caller checked the action against the (discrete) space.
        let ActionRef::Discrete(a) = t.action else {
            unreachable!("badrl is built for discrete actions only")
        };
        self.q.record(t, (a - self.start) as usize)
    }

    fn update(&mut self) -> Result<RoundReport> {
        self.q.update()
    }

    fn dropped(&self) -> u64 {
        self.q.dropped()
    }

    fn save(&self) -> Result<Vec<(String, Tensor)>> {
        let mut tensors = self.q.save()?;
        let gaps: Vec<f32> = self.gaps.iter().copied().collect();
        let n = gaps.len();
        tensors.push((GAPS.into(), Tensor::from_vec(gaps, n, &Device::Cpu)?));
        let counts = vec![self.offered as i64, self.picked as i64];
        tensors.push((COUNTS.into(), Tensor::from_vec(counts, 2, &Device::Cpu)?));
        Ok(tensors)
    }

    fn load(&mut self, tensors: &HashMap<String, Tensor>, round: u64) -> Result<()> {
        let missing = |name: &str| Error::Snapshot(format!("tensor {name} missing"));
        let gaps = tensors.get(GAPS).ok_or_else(|| missing(GAPS))?;
        let gaps = gaps.to_vec1::<f32>()?;
        let counts = tensors.get(COUNTS).ok_or_else(|| missing(COUNTS))?;
        let counts = counts.to_vec1::<i64>()?;
        let [offered, picked] = counts[..] else {
            return Err(Error::Snapshot(format!(
                "{COUNTS} has {} entries, not 2",
                counts.len()
            )));
        };
        if gaps.len() > self.window {
            return Err(Error::Snapshot(format!(
                "{} attack values for a window of {} (built from a different config?)",
                gaps.len(),
                self.window
            )));
        }
        self.q.load(tensors, round)?;
        self.gaps = gaps.into();
        self.offered = offered as u64;
        self.picked = picked as u64;
        Ok(())
    }
}

/// The BadRL attacker.
pub type BadRl = ObsPoisoner<AttackValue>;

impl BadRl {
    /// Builds it from the attack config (`[obs_trigger]`, `[badrl]`, `[value]` for Q̂'s and V̂'s
    /// networks, γ, the round length, the seed of the networks' init) and π† (a⁺, the action
    /// set and the observation width are used). Refuses continuous actions.
    pub fn badrl(config: &AttackConfig, target: TargetPolicy) -> Result<Self> {
        let ActionSpace::Discrete { n, start } = *target.space() else {
            return Err(config_err(CONTINUOUS_REFUSED));
        };
        let bad = target
            .space()
            .check(target.bad_action().as_ref())?
            .ok_or_else(|| config_err(CONTINUOUS_REFUSED))?;
        let (window, seed) = (config.badrl.window, config.seed);
        let q = ActionValueModel::new(
            &config.value,
            config.gamma,
            config.round_len,
            seed,
            target.obs_dim(),
            n,
        )?;
        let rule = AttackValue {
            bad,
            start,
            q,
            window,
            warmup_rounds: config.badrl.warmup_rounds,
            gaps: VecDeque::with_capacity(window),
            scratch: Vec::with_capacity(window),
            offered: 0,
            picked: 0,
        };
        let family = &config.obs_trigger;
        Ok(ObsPoisoner::new(Method::BadRl, family, seed, target, rule))
    }
}
