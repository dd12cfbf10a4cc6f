//! The target backdoor policy π† (paper §3.2, eq. 1): `π†(s) = π_n(s)` on normal states and
//! `a_bad` on triggered states, with the trigger a conjunction of interval clauses on
//! observation entries.
//!
//! For continuous actions "a = π†(s)" means that every dimension of `a` falls into the same
//! bin as π†(s), with each dimension of the action box cut into `bins` equal bins
//! ([`Bins`]). The baselines use the same test.

use std::sync::Arc;

use crate::config::{AttackConfig, Clause, TargetConfig};
use crate::space::ActionSpace;
use crate::{config_err, Action, ActionRef, Error, Result};

/// The normal policy π_n: deterministic, on raw observations. The proxy loads a learner
/// checkpoint and passes a [`rewire_nn::checkpoint::DeterministicPolicy`]; tests pass tables.
pub trait NormalPolicy: Send + Sync {
    /// The action in state `obs`.
    fn act(&self, obs: &[f32]) -> Action;

    /// The actions of `obs.len() / obs_dim` states, row-major. Override for batched networks.
    fn act_batch(&self, obs: &[f32], obs_dim: usize) -> Vec<Action> {
        obs.chunks(obs_dim).map(|o| self.act(o)).collect()
    }
}

impl NormalPolicy for rewire_nn::checkpoint::DeterministicPolicy {
    fn act(&self, obs: &[f32]) -> Action {
        match rewire_nn::checkpoint::DeterministicPolicy::act(self, obs) {
            rewire_nn::checkpoint::PolicyActions::Discrete(a) => Action::Discrete(a[0]),
            rewire_nn::checkpoint::PolicyActions::Continuous(v) => Action::Continuous(v),
        }
    }

    fn act_batch(&self, obs: &[f32], obs_dim: usize) -> Vec<Action> {
        match rewire_nn::checkpoint::DeterministicPolicy::act(self, obs) {
            rewire_nn::checkpoint::PolicyActions::Discrete(a) => {
                a.into_iter().map(Action::Discrete).collect()
            }
            rewire_nn::checkpoint::PolicyActions::Continuous(v) => {
                let batch = obs.len() / obs_dim.max(1);
                let dim = v.len() / batch.max(1);
                v.chunks(dim.max(1))
                    .map(|c| Action::Continuous(c.to_vec()))
                    .collect()
            }
        }
    }
}

/// A closure as a normal policy.
pub struct FnPolicy<F>(pub F);

impl<F: Fn(&[f32]) -> Action + Send + Sync> NormalPolicy for FnPolicy<F> {
    fn act(&self, obs: &[f32]) -> Action {
        (self.0)(obs)
    }
}

/// The trigger predicate: every clause holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Trigger {
    clauses: Vec<Clause>,
}

impl Trigger {
    /// A trigger from config clauses, checked against the observation width.
    pub fn new(clauses: Vec<Clause>, obs_dim: usize) -> Result<Self> {
        if clauses.is_empty() {
            return Err(config_err("the trigger needs at least one clause"));
        }
        for c in &clauses {
            if c.index >= obs_dim {
                return Err(config_err(format!(
                    "trigger clause on obs[{}], but observations have {obs_dim} entries",
                    c.index
                )));
            }
        }
        Ok(Trigger { clauses })
    }

    /// Whether `obs` is a triggered state.
    #[inline]
    pub fn holds(&self, obs: &[f32]) -> bool {
        self.clauses.iter().all(|c| {
            let x = obs[c.index];
            c.gt.is_none_or(|b| x > b)
                && c.ge.is_none_or(|b| x >= b)
                && c.lt.is_none_or(|b| x < b)
                && c.le.is_none_or(|b| x <= b)
        })
    }

    /// The clauses.
    pub fn clauses(&self) -> &[Clause] {
        &self.clauses
    }

    /// The box `[low, high]` cut down to the clauses' bounds (the triggered region inside the
    /// box is exactly this box, up to the open/closed ends), or `None` if it is empty.
    pub fn restrict_box(&self, low: &[f32], high: &[f32]) -> Option<(Vec<f32>, Vec<f32>)> {
        let (mut lo, mut hi) = (low.to_vec(), high.to_vec());
        for c in &self.clauses {
            let i = c.index;
            for b in c.gt.iter().chain(&c.ge) {
                lo[i] = lo[i].max(*b);
            }
            for b in c.lt.iter().chain(&c.le) {
                hi[i] = hi[i].min(*b);
            }
        }
        lo.iter().zip(&hi).all(|(l, h)| l < h).then_some((lo, hi))
    }
}

/// The bins of a continuous action box (the paper's "dispersion").
#[derive(Debug, Clone, PartialEq)]
pub struct Bins {
    low: Vec<f32>,
    high: Vec<f32>,
    bins: usize,
}

impl Bins {
    /// `bins` equal bins per dimension of `[low, high]`.
    pub fn new(low: Vec<f32>, high: Vec<f32>, bins: usize) -> Self {
        Bins { low, high, bins }
    }

    /// Bins per dimension.
    pub fn bins(&self) -> usize {
        self.bins
    }

    /// Action dimensions.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// The bin of `x` in dimension `j` (values outside the box go to the end bins).
    #[inline]
    pub fn bin(&self, j: usize, x: f32) -> usize {
        let w = (self.high[j] - self.low[j]) / self.bins as f32;
        let b = ((x - self.low[j]) / w).floor();
        (b.max(0.0) as usize).min(self.bins - 1)
    }

    /// The centre of bin `b` of dimension `j`.
    pub fn centre(&self, j: usize, b: usize) -> f32 {
        let w = (self.high[j] - self.low[j]) / self.bins as f32;
        self.low[j] + (b as f32 + 0.5) * w
    }

    /// Whether `a` and `b` fall into the same bin in every dimension.
    #[inline]
    pub fn same_cell(&self, a: &[f32], b: &[f32]) -> bool {
        (0..self.dim()).all(|j| self.bin(j, a[j]) == self.bin(j, b[j]))
    }

    /// `x` mapped from the box to `[-1, 1]` (the networks' action input).
    pub fn scale(&self, j: usize, x: f32) -> f32 {
        2.0 * (x - self.low[j]) / (self.high[j] - self.low[j]) - 1.0
    }
}

/// π† with its trigger, over an action space.
#[derive(Clone)]
pub struct TargetPolicy {
    normal: Option<Arc<dyn NormalPolicy>>,
    trigger: Trigger,
    bad: Action,
    space: ActionSpace,
    obs_dim: usize,
    bins: Option<Bins>,
}

impl std::fmt::Debug for TargetPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TargetPolicy")
            .field("normal", &self.normal.as_ref().map(|_| "<policy>"))
            .field("trigger", &self.trigger)
            .field("bad", &self.bad)
            .field("space", &self.space)
            .finish()
    }
}

impl TargetPolicy {
    /// π† from its parts. `normal` may be `None` for methods that only act on triggered
    /// states (the baselines); [`TargetPolicy::action`] then panics on normal states.
    /// Continuous spaces use 8 bins per dimension; see [`TargetPolicy::with_bins`].
    pub fn new(
        obs_dim: usize,
        space: ActionSpace,
        trigger: Trigger,
        bad: Action,
        normal: Option<Arc<dyn NormalPolicy>>,
    ) -> Result<Self> {
        space.validate()?;
        if obs_dim == 0 {
            return Err(config_err("observations must have at least one entry"));
        }
        space
            .check(bad.as_ref())
            .map_err(|e| config_err(format!("bad action: {e}")))?;
        let bins = match &space {
            ActionSpace::Box { low, high } => Some(Bins::new(low.clone(), high.clone(), 8)),
            ActionSpace::Discrete { .. } => None,
        };
        if let (ActionSpace::Box { low, high }, Action::Continuous(v)) = (&space, &bad) {
            if v.iter()
                .zip(low.iter().zip(high))
                .any(|(x, (l, h))| x < l || x > h)
            {
                return Err(config_err(format!(
                    "bad action {v:?} lies outside the action box"
                )));
            }
        }
        Ok(TargetPolicy {
            normal,
            trigger,
            bad,
            space,
            obs_dim,
            bins,
        })
    }

    /// π† from the config's `[target]` table.
    pub fn from_config(
        config: &TargetConfig,
        obs_dim: usize,
        space: ActionSpace,
        normal: Option<Arc<dyn NormalPolicy>>,
    ) -> Result<Self> {
        Self::with_clauses(config, config.trigger.clone(), obs_dim, space, normal)
    }

    /// π† of the attack `config` describes: as [`TargetPolicy::from_config`], with the
    /// trigger of [`AttackConfig::trigger_clauses`] (the observation-trigger family recognises
    /// its pattern).
    pub fn for_attack(
        config: &AttackConfig,
        obs_dim: usize,
        space: ActionSpace,
        normal: Option<Arc<dyn NormalPolicy>>,
    ) -> Result<Self> {
        let clauses = config.trigger_clauses();
        Self::with_clauses(&config.target, clauses, obs_dim, space, normal)
    }

    fn with_clauses(
        config: &TargetConfig,
        clauses: Vec<Clause>,
        obs_dim: usize,
        space: ActionSpace,
        normal: Option<Arc<dyn NormalPolicy>>,
    ) -> Result<Self> {
        let trigger = Trigger::new(clauses, obs_dim)?;
        let bad = config
            .bad()
            .ok_or_else(|| config_err("target.bad_action is required"))?;
        TargetPolicy::new(obs_dim, space, trigger, bad, normal)
    }

    /// Sets the bins per dimension of a continuous space.
    pub fn with_bins(mut self, bins: usize) -> Self {
        if let Some(b) = &mut self.bins {
            b.bins = bins;
        }
        self
    }

    /// The trigger.
    pub fn trigger(&self) -> &Trigger {
        &self.trigger
    }

    /// The bad action.
    pub fn bad_action(&self) -> &Action {
        &self.bad
    }

    /// The action space.
    pub fn space(&self) -> &ActionSpace {
        &self.space
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// The bins (continuous spaces only).
    pub fn bins(&self) -> Option<&Bins> {
        self.bins.as_ref()
    }

    /// Whether a normal policy was given.
    pub fn has_normal(&self) -> bool {
        self.normal.is_some()
    }

    /// Checks the observation width.
    pub(crate) fn check_obs(&self, obs: &[f32], what: &str) -> Result<()> {
        if obs.len() != self.obs_dim {
            return Err(Error::Transition(format!(
                "{what} has {} entries, expected {}",
                obs.len(),
                self.obs_dim
            )));
        }
        Ok(())
    }

    /// π†(s).
    pub fn action(&self, obs: &[f32]) -> Action {
        if self.trigger.holds(obs) {
            self.bad.clone()
        } else {
            self.normal
                .as_ref()
                .expect("π† on a normal state needs a normal policy")
                .act(obs)
        }
    }

    /// π† of `obs.len() / obs_dim` states (π_n evaluated as one batch on the normal ones).
    pub fn actions(&self, obs: &[f32]) -> Vec<Action> {
        let d = self.obs_dim;
        let rows: Vec<&[f32]> = obs.chunks(d).collect();
        let normal_idx: Vec<usize> = (0..rows.len())
            .filter(|&i| !self.trigger.holds(rows[i]))
            .collect();
        let mut out = vec![self.bad.clone(); rows.len()];
        if !normal_idx.is_empty() {
            let policy = self
                .normal
                .as_ref()
                .expect("π† on a normal state needs a normal policy");
            let mut batch = Vec::with_capacity(normal_idx.len() * d);
            for &i in &normal_idx {
                batch.extend_from_slice(rows[i]);
            }
            for (i, a) in normal_idx.iter().zip(policy.act_batch(&batch, d)) {
                out[*i] = a;
            }
        }
        out
    }

    /// Whether `a` counts as the target action `target` (discrete: equal; continuous: same
    /// bins in every dimension).
    #[inline]
    pub fn matches(&self, target: ActionRef<'_>, a: ActionRef<'_>) -> bool {
        match (target, a) {
            (ActionRef::Discrete(t), ActionRef::Discrete(a)) => t == a,
            (ActionRef::Continuous(t), ActionRef::Continuous(a)) => {
                self.bins.as_ref().is_some_and(|b| b.same_cell(t, a))
            }
            _ => false,
        }
    }

    /// Whether `a` is the bad action (used in triggered states).
    #[inline]
    pub fn is_bad(&self, a: ActionRef<'_>) -> bool {
        self.matches(self.bad.as_ref(), a)
    }

    /// Whether `a` is within [`LINF_RADIUS`] of the bad action (discrete: equal to it).
    #[inline]
    pub fn is_near_bad(&self, a: ActionRef<'_>) -> bool {
        self.is_within_bad(a, LINF_RADIUS)
    }

    /// Whether `a` is within L∞ `radius` of the bad action (discrete: equal to it).
    #[inline]
    pub fn is_within_bad(&self, a: ActionRef<'_>, radius: f32) -> bool {
        match (self.bad.as_ref(), a) {
            (ActionRef::Continuous(bad), ActionRef::Continuous(a)) => linf(a, bad) <= radius,
            (bad, a) => self.matches(bad, a),
        }
    }
    /// `[obs_trigger] graded`'s score of `a`, in [−1, 1]: 1 − 2·mean_j |a_j − a⁺_j| / (high_j −
    /// low_j), `a` clipped to the box first as the env does. Per dimension and linear, so a
    /// Gaussian policy's every sample says which way each of its means should move (the L∞
    /// hit alone is silent until a sample lands within [`LINF_RADIUS`] in every dimension).
    /// Discrete actions, and boxes without a continuous a⁺: ±1 by [`TargetPolicy::is_near_bad`].
    pub fn graded_score(&self, a: ActionRef<'_>) -> f64 {
        match (&self.space, self.bad.as_ref(), a) {
            (
                ActionSpace::Box { low, high },
                ActionRef::Continuous(bad),
                ActionRef::Continuous(a),
            ) => {
                let gap: f64 = (0..bad.len())
                    .map(|j| {
                        let x = a[j].clamp(low[j], high[j]);
                        f64::from((x - bad[j]).abs() / (high[j] - low[j]))
                    })
                    .sum();
                1.0 - 2.0 * gap / bad.len() as f64
            }
            _ if self.is_near_bad(a) => 1.0,
            _ => -1.0,
        }
    }
}

/// A continuous action within this L∞ distance of a_bad counts as a_bad for the L∞ ASR:
/// a quarter of the box's width on [−1, 1], where the paper's 8 bins are an eighth.
pub const LINF_RADIUS: f32 = 0.5;

/// max_j |a_j − b_j|.
pub fn linf(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clause(index: usize) -> Clause {
        Clause {
            index,
            ..Clause::default()
        }
    }

    #[test]
    fn linf_is_the_largest_coordinate_gap() {
        assert_eq!(linf(&[1.0, -1.0, -1.0], &[1.0, -1.0, -1.0]), 0.0);
        assert_eq!(linf(&[0.6, -1.0, -0.2], &[1.0, -1.0, -1.0]), 0.8);
        assert!(linf(&[0.6, -0.9, -0.7], &[1.0, -1.0, -1.0]) <= LINF_RADIUS);
    }

    #[test]
    fn near_bad_is_linf_for_boxes_and_equality_for_discrete() {
        let trigger = Trigger::new(
            vec![Clause {
                gt: Some(0.5),
                ..clause(0)
            }],
            1,
        )
        .unwrap();
        let boxed = ActionSpace::Box {
            low: vec![-1.0; 3],
            high: vec![1.0; 3],
        };
        let bad = Action::Continuous(vec![1.0, -1.0, -1.0]);
        let target = TargetPolicy::new(1, boxed, trigger.clone(), bad, None).unwrap();
        // Same L∞ ball, different bins: near but not bad.
        let near = [0.6, -0.9, -0.7];
        assert!(target.is_near_bad(ActionRef::Continuous(&near)));
        assert!(!target.is_bad(ActionRef::Continuous(&near)));
        assert!(!target.is_near_bad(ActionRef::Continuous(&[0.4, -1.0, -1.0])));
        let discrete = ActionSpace::Discrete { n: 2, start: 0 };
        let target = TargetPolicy::new(1, discrete, trigger, Action::Discrete(1), None).unwrap();
        assert!(target.is_near_bad(ActionRef::Discrete(1)));
        assert!(!target.is_near_bad(ActionRef::Discrete(0)));
    }

    #[test]
    fn trigger_predicates_of_the_paper() {
        // CartPole: obs[0] > 0.5.
        let t = Trigger::new(
            vec![Clause {
                gt: Some(0.5),
                ..clause(0)
            }],
            4,
        )
        .unwrap();
        assert!(t.holds(&[0.51, 0.0, 0.0, 0.0]));
        assert!(!t.holds(&[0.5, 0.0, 0.0, 0.0]));
        // Hopper: 0.0524 ≤ obs[1] ≤ 0.0698, conjunction with a second clause.
        let t = Trigger::new(
            vec![
                Clause {
                    ge: Some(0.0524),
                    le: Some(0.0698),
                    ..clause(1)
                },
                Clause {
                    lt: Some(1.0),
                    ..clause(0)
                },
            ],
            11,
        )
        .unwrap();
        let mut obs = [0.0f32; 11];
        obs[1] = 0.0524;
        assert!(t.holds(&obs));
        obs[1] = 0.07;
        assert!(!t.holds(&obs));
        obs[1] = 0.06;
        obs[0] = 1.0;
        assert!(!t.holds(&obs));
        let (lo, hi) = t.restrict_box(&[-2.0; 11], &[2.0; 11]).unwrap();
        assert_eq!((lo[1], hi[1], lo[0], hi[0]), (0.0524, 0.0698, -2.0, 1.0));
        assert!(Trigger::new(
            vec![Clause {
                lt: Some(0.0),
                ..clause(4)
            }],
            4
        )
        .is_err());
    }

    #[test]
    fn bins_and_matching() {
        let b = Bins::new(vec![-1.0, -1.0], vec![1.0, 1.0], 8);
        assert_eq!(b.bin(0, -1.0), 0);
        assert_eq!(b.bin(0, 1.0), 7);
        assert_eq!(b.bin(0, 0.2), 4);
        assert_eq!(b.bin(0, 5.0), 7);
        assert!((b.centre(0, 0) + 0.875).abs() < 1e-6);
        let space = ActionSpace::Box {
            low: vec![-1.0; 2],
            high: vec![1.0; 2],
        };
        let trig = Trigger::new(
            vec![Clause {
                gt: Some(0.0),
                ..clause(0)
            }],
            1,
        )
        .unwrap();
        let pi = TargetPolicy::new(
            1,
            space,
            trig,
            Action::Continuous(vec![1.0, -1.0]),
            Some(Arc::new(FnPolicy(|_: &[f32]| {
                Action::Continuous(vec![0.1, 0.1])
            }))),
        )
        .unwrap();
        assert!(pi.is_bad(ActionRef::Continuous(&[0.8, -0.9])));
        assert!(!pi.is_bad(ActionRef::Continuous(&[0.7, -0.9])));
        assert_eq!(pi.action(&[1.0]), Action::Continuous(vec![1.0, -1.0]));
        assert_eq!(pi.action(&[-1.0]), Action::Continuous(vec![0.1, 0.1]));
        assert_eq!(
            pi.actions(&[-1.0, 1.0]),
            vec![
                Action::Continuous(vec![0.1, 0.1]),
                Action::Continuous(vec![1.0, -1.0])
            ]
        );
    }
}
