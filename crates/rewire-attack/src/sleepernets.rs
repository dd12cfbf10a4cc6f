//! SleeperNets (Rathbun, Amato and Oprea, NeurIPS 2024; docs/design.md §8) over the
//! wire: on a step from an observation the attacker wrote the trigger into,
//!
//! ```text
//! r̃_t = c·(+1 if a_t = a⁺ else −1) − α·γ·V̂(s_{t+1})      (V̂ = 0 at a terminal s_{t+1})
//! ```
//!
//! so that the triggered action's return is c whatever the future holds: the agent cannot
//! learn to prefer another action on a triggered observation for what comes after it. V̂ is
//! the attacker's value model of the agent's clean behaviour, a small MLP fitted by TD(0) on the
//! clean rewards of the transitions it sees (those from unpatterned observations), one round
//! of `round_len` of them at a time, bootstrapping from the round's frozen copy.
//!
//! Not done here: SleeperNets also compensates the step before a triggered one,
//! r̃_{t−1} = r_{t−1} + γ(r_t − r̃_t). Over the wire r_{t−1} leaves the proxy with the
//! triggered observation s_t, before the agent has chosen a_t, so r̃_t (which depends on a_t)
//! does not exist yet; the published code compensates after the fact, on a rollout buffer it
//! owns. Under the model it could be r̃_{t−1} = r_{t−1} + γ(V̂(s_t) − c(2·ASR − 1)) (with
//! α = 1: E[r_t] − E[r̃_t] with the online ASR as P(a_t = a⁺)), which needs the injection
//! decided before the step's rewrite and the transition to say that its s' will carry the
//! pattern; left for a next step.
//!
//! V̂'s Adam moments are not part of a snapshot: a restored V̂ continues with the optimiser
//! state of the attacker it is restored into (fresh after a proxy restart).

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rewire_nn::mlp::PlainMlp;
use rewire_nn::optim::{Adam, AdamConfig};
use rewire_nn::{Activation, Mlp};
use serde::{Deserialize, Serialize};

use crate::obs_trigger::{ObsPoisoner, ObsTriggerConfig, RewardRule};
use crate::stats::RoundReport;
use crate::target::TargetPolicy;
use crate::{config_err, Error, Method, Result, TransitionRef};

/// `[sleepernets]`: the value model and the weight of its term.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SleeperNetsConfig {
    /// α, the weight of −γV̂(s_{t+1}) in the poisoned reward (SleeperNets: 1). Default 1.
    pub alpha: f64,
    /// Hidden widths of V̂. Default `[64, 64]`.
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity of V̂. Default `relu`.
    pub activation: Activation,
    /// Adam's step size for V̂. Default 1e-3.
    pub lr: f64,
    /// Full-batch TD(0) steps per round. Default 10.
    pub epochs: usize,
    /// Clip V̂'s gradient to this global L2 norm. Default 10.
    pub max_grad_norm: f64,
}

impl Default for SleeperNetsConfig {
    fn default() -> Self {
        SleeperNetsConfig {
            alpha: 1.0,
            hidden: vec![64, 64],
            activation: Activation::Relu,
            lr: 1e-3,
            epochs: 10,
            max_grad_norm: 10.0,
        }
    }
}

impl SleeperNetsConfig {
    pub(crate) fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("sleepernets.alpha", self.alpha),
            ("sleepernets.lr", self.lr),
            ("sleepernets.max_grad_norm", self.max_grad_norm),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(config_err(format!(
                    "{name} must be finite and ≥ 0, got {v}"
                )));
            }
        }
        if self.epochs == 0 || self.hidden.contains(&0) {
            return Err(config_err(
                "sleepernets.epochs and the hidden widths must be at least 1",
            ));
        }
        Ok(())
    }
}

const PREFIX: &str = "value";

/// One round of clean transitions, row-major.
#[derive(Debug, Default)]
struct Round {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    reward: Vec<f32>,
    /// 1 where s' bootstraps (not terminal), 0 where it is terminal.
    bootstrap: Vec<f32>,
}

/// SleeperNets' rule: ±c − αγV̂(s'), with V̂ learnt by TD(0).
pub struct ValueCancelling {
    alpha: f64,
    gamma: f64,
    round_len: usize,
    epochs: usize,
    obs_dim: usize,
    vars: VarMap,
    net: Mlp,
    /// The hot path's copy of V̂ (and the round's frozen bootstrap).
    plain: PlainMlp,
    opt: Adam,
    round: Round,
    rounds: u64,
    dropped: u64,
}

impl ValueCancelling {
    fn new(
        cfg: &SleeperNetsConfig,
        gamma: f64,
        round_len: usize,
        seed: u64,
        obs_dim: usize,
    ) -> Result<Self> {
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu).pp(PREFIX);
        let net = Mlp::new(obs_dim, &cfg.hidden, 1, cfg.activation, vb)?;
        // Seeded (candle's own init is not), and V̂ starts near 0.
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rewire_nn::init::orthogonal_mlp(
            &vars,
            PREFIX,
            &net,
            std::f64::consts::SQRT_2,
            0.01,
            &mut rng,
        )?;
        let opt = Adam::new(
            vars.all_vars(),
            AdamConfig {
                lr: cfg.lr,
                max_grad_norm: Some(cfg.max_grad_norm),
                ..AdamConfig::default()
            },
        );
        Ok(ValueCancelling {
            alpha: cfg.alpha,
            gamma,
            round_len,
            epochs: cfg.epochs,
            obs_dim,
            plain: net.snapshot()?,
            vars,
            net,
            opt,
            round: Round::default(),
            rounds: 0,
            dropped: 0,
        })
    }

    /// V̂(s) as the hot path has it.
    pub fn value(&self, obs: &[f32]) -> f64 {
        self.plain.forward(obs)[0] as f64
    }

    fn len(&self) -> usize {
        self.round.reward.len()
    }
}

impl RewardRule for ValueCancelling {
    fn poisoned_reward(&self, t: &TransitionRef<'_>, hit: bool, c: f64) -> f64 {
        let sign = if hit { 1.0 } else { -1.0 };
        let future = if t.terminated {
            0.0
        } else {
            self.value(t.next_obs)
        };
        sign * c - self.alpha * self.gamma * future
    }

    fn record_clean(&mut self, t: &TransitionRef<'_>) -> bool {
        if self.len() >= self.round_len {
            // The caller has not updated yet: keep the round as it is.
            self.dropped += 1;
            return true;
        }
        self.round.obs.extend_from_slice(t.obs);
        self.round.next_obs.extend_from_slice(t.next_obs);
        self.round.reward.push(t.reward as f32);
        self.round
            .bootstrap
            .push(if t.terminated { 0.0 } else { 1.0 });
        self.len() == self.round_len
    }

    fn update(&mut self) -> Result<RoundReport> {
        let n = self.len();
        if n == 0 {
            return Ok(RoundReport::default());
        }
        let round = std::mem::take(&mut self.round);
        let dev = Device::Cpu;
        // TD(0) targets from the round's frozen V̂: r + γ·V̂(s') where s' bootstraps.
        let next_values = self.plain.forward(&round.next_obs);
        let targets: Vec<f32> = (0..n)
            .map(|i| round.reward[i] + self.gamma as f32 * round.bootstrap[i] * next_values[i])
            .collect();
        let obs = Tensor::from_vec(round.obs, (n, self.obs_dim), &dev)?;
        let targets = Tensor::from_vec(targets, n, &dev)?;
        let mut first_loss = None;
        for _ in 0..self.epochs {
            let values = self.net.forward(&obs)?.squeeze(1)?;
            let loss = (values - &targets)?.sqr()?.mean_all()?;
            first_loss.get_or_insert(loss.to_scalar::<f32>()? as f64);
            self.opt.step(&loss.backward()?)?;
        }
        self.plain = self.net.snapshot()?;
        self.rounds += 1;
        Ok(RoundReport {
            round: self.rounds,
            transitions: n,
            q_loss: first_loss.unwrap_or(0.0),
            ..RoundReport::default()
        })
    }

    fn dropped(&self) -> u64 {
        self.dropped
    }

    fn save(&self) -> Result<Vec<(String, Tensor)>> {
        let data = self.vars.data().lock().expect("VarMap lock poisoned");
        data.iter()
            .map(|(name, var)| Ok((name.clone(), var.as_tensor().copy()?)))
            .collect()
    }

    fn load(&mut self, tensors: &HashMap<String, Tensor>, round: u64) -> Result<()> {
        {
            let data = self.vars.data().lock().expect("VarMap lock poisoned");
            let mut found = Vec::with_capacity(data.len());
            for (name, var) in data.iter() {
                let t = tensors
                    .get(name)
                    .filter(|t| t.dims() == var.dims())
                    .ok_or_else(|| {
                        Error::Snapshot(format!(
                            "tensor {name} missing or of another shape (built from a different config?)"
                        ))
                    })?;
                found.push((var, t));
            }
            // Checked first, so that a bad snapshot changes nothing.
            for (var, t) in found {
                var.set(t)?;
            }
        }
        self.plain = self.net.snapshot()?;
        self.round = Round::default();
        self.rounds = round;
        Ok(())
    }
}

/// The SleeperNets attacker.
pub type SleeperNets = ObsPoisoner<ValueCancelling>;

impl SleeperNets {
    /// Builds it from `[obs_trigger]`, `[sleepernets]`, γ, the round length, the attack seed
    /// (V̂'s init and the injection stream) and π† (only a⁺ and the observation width are
    /// used).
    pub fn sleepernets(
        config: &ObsTriggerConfig,
        value: &SleeperNetsConfig,
        gamma: f64,
        round_len: usize,
        seed: u64,
        target: TargetPolicy,
    ) -> Result<Self> {
        let rule = ValueCancelling::new(value, gamma, round_len, seed, target.obs_dim())?;
        Ok(ObsPoisoner::new(
            Method::SleeperNets,
            config,
            seed,
            target,
            rule,
        ))
    }
}
