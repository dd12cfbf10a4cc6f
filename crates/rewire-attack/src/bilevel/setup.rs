//! What the attacker and its learner share, and how a state and an action enter the networks.

use crate::config::BilevelConfig;
use crate::target::{Bins, TargetPolicy, Trigger};
use crate::{Action, ActionRef};

/// What [`super::Bilevel`] and its [`super::learner::Learner`] both read: the config, γ, π† and the
/// networks' shapes.
#[derive(Debug, Clone)]
pub(super) struct Setup {
    pub(super) cfg: BilevelConfig,
    pub(super) gamma: f64,
    pub(super) target: TargetPolicy,
    pub(super) obs_dim: usize,
    pub(super) act_dim: usize,
    pub(super) kind: Kind,
    pub(super) features: Features,
}

/// The action side of the networks.
#[derive(Debug, Clone)]
pub(super) enum Kind {
    /// `n` actions from `start`; networks have `n` outputs.
    Discrete { n: usize, start: i64 },
    /// A box; networks take the scaled action as input.
    Continuous { bins: Bins },
}

/// How a state enters the networks: its observation, then, with `trigger_feature`, 1 if it
/// satisfies the trigger and 0 if not.
#[derive(Debug, Clone)]
pub(super) struct Features(Option<Trigger>);

impl Features {
    pub(super) fn new(cfg: &BilevelConfig, target: &TargetPolicy) -> Self {
        Features(cfg.trigger_feature.then(|| target.trigger().clone()))
    }

    pub(super) fn width(&self, obs_dim: usize) -> usize {
        obs_dim + usize::from(self.0.is_some())
    }

    pub(super) fn extend(&self, obs: &[f32], out: &mut Vec<f32>) {
        out.extend_from_slice(obs);
        if let Some(trigger) = &self.0 {
            out.push(f32::from(u8::from(trigger.holds(obs))));
        }
    }

    /// The inputs of the states in `obs` (flat, `obs_dim` each).
    pub(super) fn rows(&self, obs: &[f32], obs_dim: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(obs.len() / obs_dim * self.width(obs_dim));
        for s in obs.chunks(obs_dim) {
            self.extend(s, &mut out);
        }
        out
    }
}

/// The network input of (s, a): the state's features (discrete), then the scaled action
/// (continuous).
pub(super) fn input(
    kind: &Kind,
    features: &Features,
    obs: &[f32],
    action: ActionRef<'_>,
) -> Vec<f32> {
    let mut x = Vec::with_capacity(obs.len() + 8);
    push_input(kind, features, obs, action, &mut x);
    x
}

/// Appends the network input of (s, a) to `out` (the hot path reuses one buffer).
pub(super) fn push_input(
    kind: &Kind,
    features: &Features,
    obs: &[f32],
    action: ActionRef<'_>,
    out: &mut Vec<f32>,
) {
    features.extend(obs, out);
    if let (Kind::Continuous { bins }, ActionRef::Continuous(a)) = (kind, action) {
        out.extend(a.iter().enumerate().map(|(j, v)| bins.scale(j, *v)));
    }
}

/// The output index of a discrete action (0 for continuous ones: one output).
pub(super) fn action_index(kind: &Kind, a: &Action) -> usize {
    match (kind, a) {
        (Kind::Discrete { start, n }, Action::Discrete(v)) => {
            ((v - start).max(0) as usize).min(n - 1)
        }
        _ => 0,
    }
}
