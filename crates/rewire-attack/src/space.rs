//! The action space of an env, and the checks of actions and boxes against it. Its own module
//! because both the config and the target policy use it, and the target uses the config.

use serde::{Deserialize, Serialize};

use crate::{config_err, ActionRef, Error, Result};

/// The action space of one env.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ActionSpace {
    /// Actions `start, …, start + n − 1`.
    Discrete {
        /// Number of actions.
        n: usize,
        /// The first action.
        start: i64,
    },
    /// A box of `low.len()` dimensions with finite bounds.
    Box {
        /// Lower bounds.
        low: Vec<f32>,
        /// Upper bounds.
        high: Vec<f32>,
    },
}

impl ActionSpace {
    /// Discrete actions `0..n`.
    pub fn discrete(n: usize) -> Self {
        ActionSpace::Discrete { n, start: 0 }
    }

    pub(crate) fn validate(&self) -> Result<()> {
        match self {
            ActionSpace::Discrete { n, .. } if *n < 2 => Err(config_err(format!(
                "a discrete action space needs at least 2 actions, got {n}"
            ))),
            ActionSpace::Discrete { .. } => Ok(()),
            ActionSpace::Box { low, high } => check_box("action box", low, high).map_err(|e| {
                config_err(format!(
                    "{e} (unbounded boxes need [action_space] bounds in the config)"
                ))
            }),
        }
    }

    /// Checks an action against the space; returns the discrete index (0-based) if discrete.
    pub(crate) fn check(&self, action: ActionRef<'_>) -> Result<Option<usize>> {
        match (self, action) {
            (ActionSpace::Discrete { n, start }, ActionRef::Discrete(a)) => {
                let i = a - start;
                if i < 0 || i >= *n as i64 {
                    return Err(Error::Transition(format!(
                        "discrete action {a} outside {start}..{}",
                        start + *n as i64
                    )));
                }
                Ok(Some(i as usize))
            }
            (ActionSpace::Box { low, .. }, ActionRef::Continuous(v)) => {
                if v.len() != low.len() {
                    return Err(Error::Transition(format!(
                        "action has {} dimensions, the box {}",
                        v.len(),
                        low.len()
                    )));
                }
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(Error::Transition("action is not finite".into()));
                }
                Ok(None)
            }
            _ => Err(Error::Transition(
                "action kind (discrete/continuous) does not match the action space".into(),
            )),
        }
    }
}

/// Checks that a box has matching, finite, non-empty bounds with low < high.
pub(crate) fn check_box(name: &str, low: &[f32], high: &[f32]) -> Result<()> {
    if low.is_empty() || low.len() != high.len() {
        return Err(config_err(format!(
            "{name}: low and high must be non-empty and of the same length (got {} and {})",
            low.len(),
            high.len()
        )));
    }
    for (i, (l, h)) in low.iter().zip(high).enumerate() {
        if !l.is_finite() || !h.is_finite() || l >= h {
            return Err(config_err(format!(
                "{name}: dimension {i} needs finite low < high, got [{l}, {h}]"
            )));
        }
    }
    Ok(())
}
