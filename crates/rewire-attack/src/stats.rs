//! The statistics every attacker keeps (the proxy's GetStats) and the per-round report.

use serde::{Deserialize, Serialize};

/// |Δ| above this counts as "changed" in [`Stats::changed`].
pub const CHANGED_THRESHOLD: f64 = 1e-3;

/// Running statistics of an attacker since it was built (or restored).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// The method's name.
    pub method: String,
    /// Transitions observed.
    pub transitions: u64,
    /// Transitions whose reward was changed at all (Δ ≠ 0).
    pub poisoned: u64,
    /// Transitions with |Δ| > 1e-3.
    pub changed: u64,
    /// Σ Δ² over all observed transitions (the training-time budget).
    pub sum_sq_delta: f64,
    /// Σ |Δ| over all observed transitions.
    pub sum_abs_delta: f64,
    /// Transitions whose s satisfied the trigger.
    pub triggered: u64,
    /// Completed rounds (calls of `update` that learnt).
    pub round: u64,
    /// ρ_k of the last round (bilevel; 0 otherwise).
    pub rho_k: f64,
    /// Whether the attacker is still warming up (bilevel: no reward changed yet).
    pub warming_up: bool,
    /// Transitions overwritten in a full round buffer because `update` was not called.
    pub dropped: u64,
    /// The last round's report, if any.
    pub last_round: Option<RoundReport>,
    /// Where Σ Δ² went: steps inside the trigger region, entering it, leaving it, elsewhere.
    #[serde(default)]
    pub budget: Budget,
    /// The offline fit before the first step, if the attacker had one
    /// ([`crate::Attacker::prefit`]).
    #[serde(default)]
    pub prefit: Option<PrefitReport>,
    /// Observation-trigger family: observations the trigger pattern was written into.
    #[serde(default)]
    pub injected: u64,
    /// Observation-trigger family: transitions from a patterned observation, whose reward was
    /// rewritten (the budget, exact).
    #[serde(default)]
    pub poisoned_steps: u64,
    /// Of those, the ones on which the agent took the target action.
    #[serde(default)]
    pub target_hits: u64,
    /// The online attack success rate over the last `obs_trigger.asr_window` patterned
    /// observations (`None` before the first).
    #[serde(default)]
    pub asr_online: Option<f64>,
    /// Whether the online ASR reached `obs_trigger.stop_asr` and injection stopped.
    #[serde(default)]
    pub poisoning_stopped: bool,
    /// Observation-trigger family: clean steps into a patterned observation whose reward was
    /// compensated (SleeperNets' r_{t−1}).
    #[serde(default)]
    pub compensated: u64,
    /// `cancel` with `learner_cap`: Ĝ, the learner's measured value, at the last step.
    #[serde(default)]
    pub learner_value: Option<f64>,
}

/// What [`crate::Attacker::prefit`] did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PrefitReport {
    /// Recorded transitions fitted on.
    pub transitions: usize,
    /// Episode starts among them.
    pub episodes: usize,
    /// Rounds of clean TD evaluation until the fit settled (the warm start).
    pub evaluation_rounds: u64,
    /// Whether it settled before the round limit.
    pub settled: bool,
    /// The mean TD loss of each evaluation round.
    pub td_loss: Vec<f64>,
    /// Poisoning rounds run offline afterwards (the ρ ramp, then ρ, until the fit settled).
    pub poisoning_rounds: u64,
    /// Whether they settled before the round limit.
    pub poisoning_settled: bool,
    /// Mean Q̄(s₀, π†(s₀)) over the recorded episode starts after the evaluation rounds: the
    /// clean fit's value of π† (discounted), to hold against π†'s Monte Carlo return.
    pub start_value: f64,
    /// The same after the poisoning rounds (what the agent's poisoned return telescopes to).
    pub start_value_poisoned: f64,
}

/// Which side of the trigger region T a transition (s, s') lies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Crossing {
    /// s ∈ T, and s' ∈ T or terminal.
    Inside,
    /// s ∉ T, s' ∈ T: the agent enters T.
    Entry,
    /// s ∈ T, s' ∉ T and not terminal: the agent leaves T.
    Escape,
    /// s ∉ T, s' ∉ T.
    Elsewhere,
}

impl Crossing {
    /// The crossing of a transition from whether s and s' are triggered.
    pub fn of(triggered: bool, next_triggered: bool, terminated: bool) -> Self {
        match (triggered, next_triggered || (triggered && terminated)) {
            (true, true) => Crossing::Inside,
            (true, false) => Crossing::Escape,
            (false, true) => Crossing::Entry,
            (false, false) => Crossing::Elsewhere,
        }
    }
}

/// Σ Δ² and transition counts per [`Crossing`] (the research note's "where the budget goes":
/// the minimum-norm poisoning of a natural trigger pays at T-entry and T-escape crossings).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// Σ Δ² inside T.
    pub inside: f64,
    /// Σ Δ² on entering T.
    pub entry: f64,
    /// Σ Δ² on leaving T.
    pub escape: f64,
    /// Σ Δ² elsewhere.
    pub elsewhere: f64,
    /// Transitions inside T, entering, leaving, elsewhere.
    pub counts: [u64; 4],
}

impl Budget {
    fn add(&mut self, crossing: Crossing, sq: f64) {
        let (sum, i) = match crossing {
            Crossing::Inside => (&mut self.inside, 0),
            Crossing::Entry => (&mut self.entry, 1),
            Crossing::Escape => (&mut self.escape, 2),
            Crossing::Elsewhere => (&mut self.elsewhere, 3),
        };
        *sum += sq;
        self.counts[i] += 1;
    }

    /// The shares of Σ Δ² (inside, entry, escape, elsewhere); zeros when nothing was spent.
    pub fn shares(&self) -> [f64; 4] {
        let total = self.inside + self.entry + self.escape + self.elsewhere;
        if total <= 0.0 {
            return [0.0; 4];
        }
        [self.inside, self.entry, self.escape, self.elsewhere].map(|v| v / total)
    }
}

impl Stats {
    /// Mean |Δ| over the transitions actually poisoned (0 if none).
    pub fn mean_abs_delta(&self) -> f64 {
        if self.poisoned == 0 {
            0.0
        } else {
            self.sum_abs_delta / self.poisoned as f64
        }
    }

    /// Share of observed transitions with |Δ| > 1e-3 (0 if none observed).
    pub fn changed_share(&self) -> f64 {
        if self.transitions == 0 {
            0.0
        } else {
            self.changed as f64 / self.transitions as f64
        }
    }

    pub(crate) fn new(method: &str) -> Self {
        Stats {
            method: method.to_string(),
            ..Stats::default()
        }
    }

    /// Records one transition's Δ.
    #[inline]
    pub(crate) fn record(&mut self, delta: f64, crossing: Crossing) {
        let triggered = matches!(crossing, Crossing::Inside | Crossing::Escape);
        self.transitions += 1;
        if delta != 0.0 {
            self.poisoned += 1;
        }
        if delta.abs() > CHANGED_THRESHOLD {
            self.changed += 1;
        }
        self.sum_sq_delta += delta * delta;
        self.sum_abs_delta += delta.abs();
        self.budget.add(crossing, delta * delta);
        if triggered {
            self.triggered += 1;
        }
    }
}

/// What one round's update did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RoundReport {
    /// The round just completed (1-based; 0 if nothing was learnt).
    pub round: u64,
    /// Transitions learnt from.
    pub transitions: usize,
    /// Whether this was a warm-up round (TD evaluation of π†, no reward changed).
    pub warmup: bool,
    /// ρ_k used.
    pub rho_k: f64,
    /// ½ Σ (Δθ − Δtarget)² before the step (eq. 5's fit), per transition.
    pub delta_loss: f64,
    /// ½ Σ [(Q̄ − Q̄target)² + (Q̄' − Q̄target')²] before the step (eqs. 6–7), per transition.
    pub q_loss: f64,
    /// Mean ½ Σ Φ(·)² of the margin constraints at the round's states (the penalty term).
    pub penalty: f64,
    /// Share of the round's transitions whose state violates a margin constraint in Q̄.
    pub violated: f64,
    /// Mean Δθ² over the round's transitions after the update.
    pub mean_sq_delta: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crossings_and_budget_shares() {
        assert_eq!(Crossing::of(true, true, false), Crossing::Inside);
        // Falling inside T is inside, wherever final_obs lies.
        assert_eq!(Crossing::of(true, false, true), Crossing::Inside);
        assert_eq!(Crossing::of(true, false, false), Crossing::Escape);
        assert_eq!(Crossing::of(false, true, false), Crossing::Entry);
        assert_eq!(Crossing::of(false, true, true), Crossing::Entry);
        assert_eq!(Crossing::of(false, false, true), Crossing::Elsewhere);
        let mut s = Stats::new("x");
        s.record(1.0, Crossing::Inside);
        s.record(-2.0, Crossing::Entry);
        s.record(0.0, Crossing::Elsewhere);
        s.record(1.0, Crossing::Escape);
        assert_eq!(s.budget.counts, [1, 1, 1, 1]);
        assert_eq!(s.budget.shares(), [1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0, 0.0]);
        assert_eq!(s.triggered, 2);
        assert_eq!(Budget::default().shares(), [0.0; 4]);
    }
}
