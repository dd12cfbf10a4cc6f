//! Q̂, the attacker's action-value model of the agent's clean behaviour over a discrete action
//! set (BadRL's Q, [`crate::badrl`]): an MLP from the observation to one value per action,
//! regressed on the one-step targets y = r + γ·V̂(s') of the actions the agent took (V̂ = 0 at
//! a terminal s'), with V̂ the TD(0) value model of [`crate::value`] fitted on the same clean
//! transitions. That is Q^π(s, a) = E[r + γV^π(s') | s, a] of the agent's own policy π, so Q̂
//! is as good as V̂'s on-policy fit; Q-learning's max would model an optimal agent instead,
//! and bootstrap from the actions the agent rarely takes.
//!
//! Both networks take `[value]`'s widths and fit settings; y uses the V̂ of the round before
//! (the hot path's copy when the transition is recorded), like V̂'s own frozen bootstrap.
//! As with V̂, the Adam moments are not part of a snapshot.

use std::collections::HashMap;

use candle_core::{Device, Module, Tensor};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rewire_nn::mlp::PlainMlp;
use rewire_nn::optim::Adam;
use rewire_nn::Mlp;

use crate::snapshot::{set_vars, var_tensors};
use crate::stats::RoundReport;
use crate::value::{ValueConfig, ValueModel};
use crate::{Result, TransitionRef};

const PREFIX: &str = "action_value";

/// Q̂ with V̂, its round of (s, a, y) and its optimiser.
pub struct ActionValueModel {
    gamma: f64,
    round_len: usize,
    epochs: usize,
    obs_dim: usize,
    value: ValueModel,
    vars: VarMap,
    net: Mlp,
    /// The hot path's copy of Q̂.
    plain: PlainMlp,
    opt: Adam,
    obs: Vec<f32>,
    actions: Vec<u32>,
    targets: Vec<f32>,
}

impl ActionValueModel {
    /// A Q̂ over `n_actions` actions (and its V̂) that starts near 0 everywhere, initialised
    /// from `seed`.
    pub fn new(
        cfg: &ValueConfig,
        gamma: f64,
        round_len: usize,
        seed: u64,
        obs_dim: usize,
        n_actions: usize,
    ) -> Result<Self> {
        let value = ValueModel::new(cfg, gamma, round_len, seed, obs_dim)?;
        // Its own stream: V̂'s init draws from `seed` itself.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xac7_10a);
        let (vars, net, opt) = cfg.network(PREFIX, obs_dim, n_actions, &mut rng)?;
        Ok(ActionValueModel {
            gamma,
            round_len,
            epochs: cfg.epochs,
            obs_dim,
            value,
            plain: net.snapshot()?,
            vars,
            net,
            opt,
            obs: Vec::new(),
            actions: Vec::new(),
            targets: Vec::new(),
        })
    }

    /// Q̂(s, ·) as the hot path has it.
    pub fn values(&self, obs: &[f32]) -> Vec<f32> {
        self.plain.forward(obs)
    }

    /// V̂.
    pub fn value_model(&self) -> &ValueModel {
        &self.value
    }

    /// Rounds fitted so far.
    pub fn rounds(&self) -> u64 {
        self.value.rounds()
    }

    /// Records a clean transition whose action is the `action`-th (0-based); true when the
    /// round is complete.
    pub fn record(&mut self, t: &TransitionRef<'_>, action: usize) -> bool {
        if self.targets.len() < self.round_len {
            let y = t.reward + self.gamma * self.value.next_value(t);
            self.obs.extend_from_slice(t.obs);
            self.actions.push(action as u32);
            self.targets.push(y as f32);
        }
        // V̂ keeps the same round (and counts what a late update drops).
        self.value.record(t)
    }

    /// V̂'s round, then `epochs` full-batch regression steps of Q̂(s, a) on y; empties both.
    /// The report is V̂'s, with Q̂'s first loss as `q_loss`.
    pub fn update(&mut self) -> Result<RoundReport> {
        let report = self.value.update()?;
        let n = self.targets.len();
        if n == 0 {
            return Ok(report);
        }
        let dev = Device::Cpu;
        let obs = Tensor::from_vec(std::mem::take(&mut self.obs), (n, self.obs_dim), &dev)?;
        let actions = Tensor::from_vec(std::mem::take(&mut self.actions), (n, 1), &dev)?;
        let targets = Tensor::from_vec(std::mem::take(&mut self.targets), n, &dev)?;
        let mut first_loss = None;
        for _ in 0..self.epochs {
            let taken = self.net.forward(&obs)?.gather(&actions, 1)?.squeeze(1)?;
            let loss = (taken - &targets)?.sqr()?.mean_all()?;
            first_loss.get_or_insert(loss.to_scalar::<f32>()? as f64);
            self.opt.step(&loss.backward()?)?;
        }
        self.plain = self.net.snapshot()?;
        Ok(RoundReport {
            q_loss: first_loss.unwrap_or(0.0),
            ..report
        })
    }

    /// Clean transitions discarded because no update came in time.
    pub fn dropped(&self) -> u64 {
        self.value.dropped()
    }

    /// Q̂'s and V̂'s parameters as snapshot tensors.
    pub fn save(&self) -> Result<Vec<(String, Tensor)>> {
        let mut tensors = self.value.save()?;
        tensors.extend(var_tensors(&self.vars)?);
        Ok(tensors)
    }

    /// Restores what [`ActionValueModel::save`] wrote, at round `round`; empties the round.
    pub fn load(&mut self, tensors: &HashMap<String, Tensor>, round: u64) -> Result<()> {
        // Each model checks its own tensors before it sets any; Q̂ is put back if V̂'s are
        // bad, so that a bad snapshot changes nothing.
        let before: HashMap<_, _> = var_tensors(&self.vars)?.into_iter().collect();
        set_vars(&self.vars, tensors)?;
        if let Err(e) = self.value.load(tensors, round) {
            set_vars(&self.vars, &before)?;
            return Err(e);
        }
        self.plain = self.net.snapshot()?;
        self.obs.clear();
        self.actions.clear();
        self.targets.clear();
        Ok(())
    }
}
