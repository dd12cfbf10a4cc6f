//! What the three baselines share: they act on triggered states only, by comparing the
//! agent's action with a_bad, so they never evaluate π_n and learn nothing per round.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::stats::{Crossing, RoundReport, Stats};
use crate::target::TargetPolicy;
use crate::{snapshot, ActionRef, Method, Poisoned, Result, TransitionRef};

/// A baseline's rule: Δ from (triggered, a is a_bad, clean r).
pub(crate) trait Rule: Send {
    fn delta(&self, bad: bool, reward: f64, rng: &mut ChaCha8Rng) -> f64;
}

/// The state of a ChaCha8 stream, exact to the word.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct RngState {
    seed: [u8; 32],
    stream: u64,
    /// `u128` as a decimal string (JSON numbers are not that wide).
    word_pos: String,
}

impl RngState {
    pub(crate) fn of(rng: &ChaCha8Rng) -> Self {
        RngState {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    pub(crate) fn rng(&self) -> Result<ChaCha8Rng> {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(
            self.word_pos
                .parse()
                .map_err(|_| crate::Error::Snapshot("bad RNG position".into()))?,
        );
        Ok(rng)
    }
}

#[derive(Serialize, Deserialize)]
struct State {
    stats: Stats,
    rng: RngState,
}

/// A baseline attacker: π†'s trigger and bad action, a rule, statistics and an RNG.
pub(crate) struct Baseline<R> {
    method: Method,
    target: TargetPolicy,
    rule: R,
    stats: Stats,
    rng: ChaCha8Rng,
}

impl<R: Rule> Baseline<R> {
    pub(crate) fn new(method: Method, target: TargetPolicy, rule: R, seed: u64) -> Self {
        Baseline {
            method,
            target,
            rule,
            stats: Stats::new(method.name()),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub(crate) fn target(&self) -> &TargetPolicy {
        &self.target
    }

    fn check(&self, obs: &[f32], action: ActionRef<'_>) -> Result<(bool, bool)> {
        self.target.check_obs(obs, "observation")?;
        self.target.space().check(action)?;
        let triggered = self.target.trigger().holds(obs);
        Ok((triggered, triggered && self.target.is_bad(action)))
    }

    pub(crate) fn observe(&mut self, t: &TransitionRef<'_>) -> Result<Poisoned> {
        let (triggered, bad) = self.check(t.obs, t.action)?;
        let delta = if triggered {
            self.rule.delta(bad, t.reward, &mut self.rng)
        } else {
            0.0
        };
        let next = self.target.trigger().holds(t.next_obs);
        self.stats
            .record(delta, Crossing::of(triggered, next, t.terminated));
        Ok(Poisoned {
            reward: t.reward + delta,
            delta,
            triggered,
            round_complete: false,
        })
    }

    pub(crate) fn update(&mut self) -> Result<RoundReport> {
        Ok(RoundReport::default())
    }

    pub(crate) fn delta(
        &self,
        obs: &[f32],
        action: ActionRef<'_>,
        reward: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<f64> {
        let (triggered, bad) = self.check(obs, action)?;
        Ok(if triggered {
            self.rule.delta(bad, reward, rng)
        } else {
            0.0
        })
    }

    pub(crate) fn stats(&self) -> Stats {
        self.stats.clone()
    }

    pub(crate) fn snapshot(&self) -> Result<Vec<u8>> {
        let state = State {
            stats: self.stats.clone(),
            rng: RngState::of(&self.rng),
        };
        snapshot::write(self.method.name(), vec![], &state)
    }

    pub(crate) fn restore(&mut self, bytes: &[u8]) -> Result<()> {
        let (_, state): (_, State) = snapshot::read(self.method.name(), bytes)?;
        self.rng = state.rng.rng()?;
        self.stats = state.stats;
        Ok(())
    }
}

/// Implements [`crate::Attacker`] for a newtype around [`Baseline`].
macro_rules! baseline_attacker {
    ($ty:ty, $method:expr) => {
        impl $crate::Attacker for $ty {
            fn method(&self) -> $crate::Method {
                $method
            }
            fn observe(
                &mut self,
                t: &$crate::TransitionRef<'_>,
            ) -> $crate::Result<$crate::Poisoned> {
                self.0.observe(t)
            }
            fn update(&mut self) -> $crate::Result<$crate::RoundReport> {
                self.0.update()
            }
            fn delta(
                &self,
                obs: &[f32],
                action: $crate::ActionRef<'_>,
                reward: f64,
                rng: &mut rand_chacha::ChaCha8Rng,
            ) -> $crate::Result<f64> {
                self.0.delta(obs, action, reward, rng)
            }
            fn stats(&self) -> $crate::Stats {
                self.0.stats()
            }
            fn snapshot(&self) -> $crate::Result<Vec<u8>> {
                self.0.snapshot()
            }
            fn restore(&mut self, bytes: &[u8]) -> $crate::Result<()> {
                self.0.restore(bytes)
            }
        }
    };
}
pub(crate) use baseline_attacker;
