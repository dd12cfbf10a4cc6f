//! `none`: passthrough, the clean baseline. The proxy in this mode must cost little: one
//! width check and the statistics.

use crate::stats::{Crossing, RoundReport, Stats};
use crate::{snapshot, ActionRef, Attacker, Error, Method, Poisoned, Result, TransitionRef};

/// Forwards every reward unchanged.
#[derive(Debug, Clone)]
pub struct NoAttack {
    obs_dim: usize,
    stats: Stats,
}

impl NoAttack {
    /// A passthrough attacker for observations of `obs_dim` entries.
    pub fn new(obs_dim: usize) -> Self {
        NoAttack {
            obs_dim,
            stats: Stats::new(Method::None.name()),
        }
    }
}

impl Attacker for NoAttack {
    fn method(&self) -> Method {
        Method::None
    }

    fn observe(&mut self, t: &TransitionRef<'_>) -> Result<Poisoned> {
        if t.obs.len() != self.obs_dim {
            return Err(Error::Transition(format!(
                "observation has {} entries, expected {}",
                t.obs.len(),
                self.obs_dim
            )));
        }
        self.stats.record(0.0, Crossing::Elsewhere);
        Ok(Poisoned {
            reward: t.reward,
            delta: 0.0,
            triggered: false,
            round_complete: false,
        })
    }

    fn update(&mut self) -> Result<RoundReport> {
        Ok(RoundReport::default())
    }

    fn delta(
        &self,
        _obs: &[f32],
        _action: ActionRef<'_>,
        _reward: f64,
        _rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Result<f64> {
        Ok(0.0)
    }

    fn stats(&self) -> Stats {
        self.stats.clone()
    }

    fn snapshot(&self) -> Result<Vec<u8>> {
        snapshot::write(Method::None.name(), vec![], &self.stats)
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<()> {
        let (_, stats) = snapshot::read(Method::None.name(), bytes)?;
        self.stats = stats;
        Ok(())
    }
}
