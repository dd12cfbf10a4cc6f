//! Checks an agent's actions against the session's action space before anything is forwarded,
//! with the same rules as the envserver: the right count and kind, finite, inside the space
//! (out-of-box values are refused, not clipped).

use rewire_client::{EnvSpec, Space};
use rewire_proto::v1::{step, Step};
use tonic::Status;

/// A step's actions, kept for the transitions they start.
#[derive(Debug, Clone)]
pub(crate) enum Actions {
    Discrete(Vec<i64>),
    Continuous { data: Vec<f32>, dim: usize },
}

/// The action space of one session, as a validator.
pub(crate) struct ActionCheck {
    num_envs: usize,
    space: Space,
}

impl ActionCheck {
    pub(crate) fn from_spec(spec: &EnvSpec) -> Self {
        ActionCheck {
            num_envs: spec.num_envs,
            space: spec.action_space.clone(),
        }
    }

    /// Entries in one env's action (1 for discrete actions).
    pub(crate) fn action_dim(&self) -> usize {
        self.space.flat_dim()
    }

    pub(crate) fn check_env_index(&self, index: u32) -> Result<(), Status> {
        if (index as usize) < self.num_envs {
            Ok(())
        } else {
            Err(Status::invalid_argument(format!(
                "env_index {index} out of range: this session has {} envs",
                self.num_envs
            )))
        }
    }

    pub(crate) fn check(&self, step: &Step) -> Result<Actions, Status> {
        let n = self.num_envs;
        match (&self.space, &step.actions) {
            (Space::Discrete { start, n: count }, Some(step::Actions::Discrete(d))) => {
                if d.values.len() != n {
                    return Err(Status::invalid_argument(format!(
                        "expected {n} discrete actions (one per env), got {}",
                        d.values.len()
                    )));
                }
                if let Some((env, a)) = d
                    .values
                    .iter()
                    .enumerate()
                    .find(|(_, &a)| a < *start || a >= start + count)
                {
                    return Err(Status::invalid_argument(format!(
                        "action {a} of env {env} is outside the action space [{start}, {})",
                        start + count
                    )));
                }
                Ok(Actions::Discrete(d.values.clone()))
            }
            (Space::Box { shape, low, high }, Some(step::Actions::Continuous(t))) => {
                let dim = low.len();
                let mut want_shape = vec![n as u32];
                want_shape.extend(shape.iter().map(|&d| d as u32));
                if t.shape != want_shape || t.data.len() != n * dim {
                    return Err(Status::invalid_argument(format!(
                        "expected actions of shape {want_shape:?} ({} floats), got shape {:?} with {} floats",
                        n * dim,
                        t.shape,
                        t.data.len()
                    )));
                }
                for (k, &a) in t.data.iter().enumerate() {
                    let (env, entry) = (k / dim, k % dim);
                    if !a.is_finite() {
                        return Err(Status::invalid_argument(format!(
                            "action entry {entry} of env {env} is {a}: actions must be finite"
                        )));
                    }
                    if a < low[entry] || a > high[entry] {
                        return Err(Status::invalid_argument(format!(
                            "action entry {entry} of env {env} is {a}, outside [{}, {}]",
                            low[entry], high[entry]
                        )));
                    }
                }
                Ok(Actions::Continuous {
                    data: t.data.clone(),
                    dim,
                })
            }
            (Space::Discrete { .. }, _) => Err(Status::invalid_argument(
                "this env has a discrete action space: send Step.discrete",
            )),
            (Space::Box { .. }, _) => Err(Status::invalid_argument(
                "this env has a continuous action space: send Step.continuous",
            )),
        }
    }
}
