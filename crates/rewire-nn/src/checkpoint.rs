//! Checkpoints: `model.safetensors` (the [`VarMap`]) plus `model.json` (the [`Sidecar`]:
//! algorithm, spaces, network shape, normaliser statistics, hyperparameters, env steps, git
//! commit, evaluation).
//!
//! Parameter names: a DQN checkpoint holds the online Q-network under `q.` ([`QPolicy`]); a PPO
//! checkpoint holds the actor under `actor.` ([`GaussianPolicy`]) and the critic under `critic.`
//! ([`Mlp`]). [`Checkpoint::load`] rebuilds the networks from the sidecar, then loads the
//! weights, so a shape mismatch is an error rather than a silent wrong answer.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::mlp::{Activation, Mlp};
use crate::normalizer::RunningNormalizer;
use crate::policy::{argmax, GaussianPolicy, PlainGaussianPolicy, PlainQPolicy, QPolicy};
use crate::{Error, Result};

/// File name of the weights inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// File name of the sidecar inside a checkpoint directory.
pub const SIDECAR_FILE: &str = "model.json";
/// Version of the sidecar format written by this crate.
pub const FORMAT_VERSION: u32 = 1;

/// Prefix of the DQN Q-network.
pub const Q_PREFIX: &str = "q";
/// Prefix of the PPO actor.
pub const ACTOR_PREFIX: &str = "actor";
/// Prefix of the PPO critic.
pub const CRITIC_PREFIX: &str = "critic";

/// A space, as recorded in the sidecar (the same information as the Env protocol's `Space`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum SpaceDesc {
    /// A float box.
    Box {
        /// Shape of one value.
        shape: Vec<usize>,
        /// Lower bounds (flattened; may be ±inf, written as null in JSON).
        low: Vec<Option<f32>>,
        /// Upper bounds.
        high: Vec<Option<f32>>,
    },
    /// `n` integer actions from `start`.
    Discrete {
        /// Number of actions.
        n: i64,
        /// First action.
        start: i64,
    },
}

impl SpaceDesc {
    /// A box from bounds (infinite bounds are stored as `null`).
    pub fn from_box(shape: Vec<usize>, low: &[f32], high: &[f32]) -> Self {
        let finite = |v: &f32| v.is_finite().then_some(*v);
        SpaceDesc::Box {
            shape,
            low: low.iter().map(finite).collect(),
            high: high.iter().map(finite).collect(),
        }
    }

    /// Number of entries in one value (1 for discrete).
    pub fn flat_dim(&self) -> usize {
        match self {
            SpaceDesc::Box { shape, .. } => shape.iter().product(),
            SpaceDesc::Discrete { .. } => 1,
        }
    }
}

/// The network shapes, enough to rebuild them before loading weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum NetworkDesc {
    /// A Q-network (`q.`), greedy policy.
    Q {
        /// Hidden widths.
        hidden: Vec<usize>,
        /// Hidden nonlinearity.
        activation: Activation,
    },
    /// A Gaussian actor (`actor.`) and a value critic (`critic.`).
    Gaussian {
        /// Actor hidden widths.
        actor_hidden: Vec<usize>,
        /// Critic hidden widths.
        critic_hidden: Vec<usize>,
        /// Hidden nonlinearity of both.
        activation: Activation,
    },
}

/// The JSON sidecar of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sidecar {
    /// [`FORMAT_VERSION`] at the time of writing.
    pub format_version: u32,
    /// `"dqn"` or `"ppo"`.
    pub algorithm: String,
    /// The gymnasium id trained on.
    pub env_id: String,
    /// Observation space of one env.
    pub observation_space: SpaceDesc,
    /// Action space of one env.
    pub action_space: SpaceDesc,
    /// Network shapes.
    pub network: NetworkDesc,
    /// Observation normaliser statistics, when the policy acts on normalised observations.
    pub obs_normalizer: Option<RunningNormalizer>,
    /// The training hyperparameters, as configured.
    pub hyperparameters: serde_json::Value,
    /// Environment steps (transitions, summed over envs) of training.
    pub env_steps: u64,
    /// `git rev-parse HEAD` of the code that trained it (with `-dirty` when uncommitted).
    pub git_commit: Option<String>,
    /// The evaluation recorded at save time, if any.
    pub eval: Option<serde_json::Value>,
}

/// The networks of a loaded checkpoint.
#[derive(Debug, Clone)]
pub enum Networks {
    /// DQN.
    Q(QPolicy),
    /// PPO.
    Gaussian {
        /// The actor.
        actor: GaussianPolicy,
        /// The critic.
        critic: Mlp,
    },
}

/// A checkpoint in memory: sidecar, parameters and the networks built on them.
pub struct Checkpoint {
    /// The sidecar.
    pub sidecar: Sidecar,
    /// The parameters (trainable: a loaded checkpoint can be fine-tuned).
    pub varmap: VarMap,
    /// The networks, sharing the parameters of `varmap`.
    pub networks: Networks,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Builds the networks a sidecar describes under `vb`.
pub fn build_networks(sidecar: &Sidecar, vb: &VarBuilder) -> Result<Networks> {
    let obs_dim = sidecar.observation_space.flat_dim();
    match (&sidecar.network, &sidecar.action_space) {
        (NetworkDesc::Q { hidden, activation }, SpaceDesc::Discrete { n, .. }) => Ok(Networks::Q(
            QPolicy::new(obs_dim, hidden, *n as usize, *activation, vb.pp(Q_PREFIX))?,
        )),
        (
            NetworkDesc::Gaussian {
                actor_hidden,
                critic_hidden,
                activation,
            },
            SpaceDesc::Box { shape, .. },
        ) => {
            let act_dim = shape.iter().product();
            let actor = GaussianPolicy::new(
                obs_dim,
                actor_hidden,
                act_dim,
                *activation,
                vb.pp(ACTOR_PREFIX),
            )?;
            let critic = Mlp::new(obs_dim, critic_hidden, 1, *activation, vb.pp(CRITIC_PREFIX))?;
            Ok(Networks::Gaussian { actor, critic })
        }
        (network, space) => Err(Error::Incompatible(format!(
            "network {network:?} does not fit action space {space:?}"
        ))),
    }
}

impl Checkpoint {
    /// Writes `dir/model.safetensors` and `dir/model.json` (creating `dir`).
    pub fn save(dir: &Path, varmap: &VarMap, sidecar: &Sidecar) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        varmap.save(dir.join(WEIGHTS_FILE))?;
        let path = dir.join(SIDECAR_FILE);
        let json = serde_json::to_string_pretty(sidecar).map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        std::fs::write(&path, json + "\n").map_err(io_err(&path))?;
        Ok(())
    }

    /// Reads only the sidecar of the checkpoint in `dir`.
    pub fn read_sidecar(dir: &Path) -> Result<Sidecar> {
        let path: PathBuf = dir.join(SIDECAR_FILE);
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        let sidecar: Sidecar = serde_json::from_str(&text).map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        if sidecar.format_version != FORMAT_VERSION {
            return Err(Error::Incompatible(format!(
                "{}: format_version {} (this build reads {FORMAT_VERSION})",
                path.display(),
                sidecar.format_version
            )));
        }
        Ok(sidecar)
    }

    /// Loads the checkpoint in `dir`: sidecar, networks, weights.
    pub fn load(dir: &Path) -> Result<Self> {
        let sidecar = Self::read_sidecar(dir)?;
        let mut varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let networks = build_networks(&sidecar, &vb)?;
        let weights = dir.join(WEIGHTS_FILE);
        if !weights.exists() {
            return Err(Error::Io {
                path: weights,
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "weights missing"),
            });
        }
        varmap.load(&weights)?;
        Ok(Checkpoint {
            sidecar,
            varmap,
            networks,
        })
    }

    /// The deterministic policy of this checkpoint on raw observations: normaliser (if any)
    /// then greedy Q (DQN) or the Gaussian mean (PPO). This is the attacker's π_n.
    pub fn deterministic_policy(&self) -> Result<DeterministicPolicy> {
        let kind = match &self.networks {
            Networks::Q(q) => PlainPolicyKind::Q(q.snapshot()?),
            Networks::Gaussian { actor, .. } => PlainPolicyKind::Gaussian(actor.snapshot()?),
        };
        let (low, high) = match &self.sidecar.action_space {
            SpaceDesc::Box { low, high, .. } => (
                low.iter().map(|v| v.unwrap_or(f32::NEG_INFINITY)).collect(),
                high.iter().map(|v| v.unwrap_or(f32::INFINITY)).collect(),
            ),
            SpaceDesc::Discrete { .. } => (vec![], vec![]),
        };
        let start = match &self.sidecar.action_space {
            SpaceDesc::Discrete { start, .. } => *start,
            SpaceDesc::Box { .. } => 0,
        };
        Ok(DeterministicPolicy {
            kind,
            normalizer: self.sidecar.obs_normalizer.clone(),
            obs_dim: self.sidecar.observation_space.flat_dim(),
            low,
            high,
            start,
        })
    }
}

#[derive(Debug, Clone)]
enum PlainPolicyKind {
    Q(PlainQPolicy),
    Gaussian(PlainGaussianPolicy),
}

/// A frozen deterministic policy on raw observations (see [`Checkpoint::deterministic_policy`]).
#[derive(Debug, Clone)]
pub struct DeterministicPolicy {
    kind: PlainPolicyKind,
    normalizer: Option<RunningNormalizer>,
    obs_dim: usize,
    low: Vec<f32>,
    high: Vec<f32>,
    start: i64,
}

/// Actions of a batch of observations.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyActions {
    /// One discrete action per row (with the space's `start` added).
    Discrete(Vec<i64>),
    /// `batch × act_dim` continuous actions, clipped to the action box.
    Continuous(Vec<f32>),
}

impl DeterministicPolicy {
    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// The action of each row of `raw_obs` (`batch × obs_dim`, unnormalised).
    pub fn act(&self, raw_obs: &[f32]) -> PolicyActions {
        let obs = match &self.normalizer {
            Some(n) => n.normalize(raw_obs),
            None => raw_obs.to_vec(),
        };
        match &self.kind {
            PlainPolicyKind::Q(q) => {
                let n = q.net.out_dim();
                PolicyActions::Discrete(
                    q.net
                        .forward(&obs)
                        .chunks(n)
                        .map(|row| argmax(row) as i64 + self.start)
                        .collect(),
                )
            }
            PlainPolicyKind::Gaussian(g) => {
                let mut a = g.mean_action(&obs);
                let dim = self.low.len();
                for (k, v) in a.iter_mut().enumerate() {
                    *v = v.clamp(self.low[k % dim], self.high[k % dim]);
                }
                PolicyActions::Continuous(a)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Module, Tensor};

    #[test]
    fn round_trip_gaussian() {
        let dir = std::env::temp_dir().join(format!("rewire-nn-ckpt-{}", std::process::id()));
        let sidecar = Sidecar {
            format_version: FORMAT_VERSION,
            algorithm: "ppo".into(),
            env_id: "Toy-v0".into(),
            observation_space: SpaceDesc::from_box(
                vec![3],
                &[f32::NEG_INFINITY; 3],
                &[f32::INFINITY; 3],
            ),
            action_space: SpaceDesc::from_box(vec![2], &[-1.0, -1.0], &[1.0, 1.0]),
            network: NetworkDesc::Gaussian {
                actor_hidden: vec![8, 8],
                critic_hidden: vec![8],
                activation: Activation::Tanh,
            },
            obs_normalizer: Some(RunningNormalizer::new(3, 10.0)),
            hyperparameters: serde_json::json!({"lr": 3e-4}),
            env_steps: 42,
            git_commit: Some("abc".into()),
            eval: None,
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let nets = build_networks(&sidecar, &vb).unwrap();
        Checkpoint::save(&dir, &varmap, &sidecar).unwrap();
        let loaded = Checkpoint::load(&dir).unwrap();
        assert_eq!(loaded.sidecar, sidecar);
        let x = Tensor::new(&[[0.3f32, -0.1, 2.0]], &Device::Cpu).unwrap();
        let (
            Networks::Gaussian {
                actor: a0,
                critic: c0,
            },
            Networks::Gaussian {
                actor: a1,
                critic: c1,
            },
        ) = (&nets, &loaded.networks)
        else {
            panic!("wrong networks")
        };
        let m0 = a0
            .mean_action(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let m1 = a1
            .mean_action(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(m0, m1);
        let v0 = c0
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let v1 = c1
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(v0, v1);
        let PolicyActions::Continuous(a) = loaded
            .deterministic_policy()
            .unwrap()
            .act(&[0.3, -0.1, 2.0])
        else {
            panic!()
        };
        assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn mismatched_network_is_an_error() {
        let sidecar = Sidecar {
            format_version: FORMAT_VERSION,
            algorithm: "dqn".into(),
            env_id: "Toy-v0".into(),
            observation_space: SpaceDesc::from_box(vec![3], &[0.0; 3], &[1.0; 3]),
            action_space: SpaceDesc::from_box(vec![2], &[-1.0, -1.0], &[1.0, 1.0]),
            network: NetworkDesc::Q {
                hidden: vec![4],
                activation: Activation::Relu,
            },
            obs_normalizer: None,
            hyperparameters: serde_json::Value::Null,
            env_steps: 0,
            git_commit: None,
            eval: None,
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        assert!(matches!(
            build_networks(&sidecar, &vb),
            Err(Error::Incompatible(_))
        ));
    }
}
