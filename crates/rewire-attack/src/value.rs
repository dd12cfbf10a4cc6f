//! V̂, the attacker's value model of the agent's clean behaviour (`[value]`): a small MLP
//! fitted by TD(0) on the clean rewards of the transitions it is given, one round of
//! `round_len` of them at a time, bootstrapping from the round's frozen copy. SleeperNets
//! ([`crate::sleepernets`]) cancels it on patterned steps; `cancel` ([`crate::cancel`]) builds
//! its Q̄ from it.
//!
//! Its Adam moments are not part of a snapshot: a restored V̂ continues with the optimiser state
//! of the attacker it is restored into (fresh after a proxy restart).

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rewire_nn::mlp::PlainMlp;
use rewire_nn::optim::{Adam, AdamConfig};
use rewire_nn::{Activation, Mlp};
use serde::{Deserialize, Serialize};

use crate::stats::RoundReport;
use crate::{config_err, Result, TransitionRef};

/// `[value]`: V̂'s network and its fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValueConfig {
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
    /// λ of the λ-returns that a fit on a whole recording ([`ValueModel::fit`], the prefit)
    /// regresses on; the rounds on the live stream stay TD(0). Default 0.95.
    pub lambda: f64,
}

impl Default for ValueConfig {
    fn default() -> Self {
        ValueConfig {
            hidden: vec![64, 64],
            activation: Activation::Relu,
            lr: 1e-3,
            epochs: 10,
            max_grad_norm: 10.0,
            lambda: 0.95,
        }
    }
}

impl ValueConfig {
    /// A network of these settings from `in_dim` to `out_dim`, its parameters under `prefix`,
    /// initialised from `rng` so that it starts near 0 everywhere, with its optimiser.
    pub(crate) fn network(
        &self,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<(VarMap, Mlp, Adam)> {
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu).pp(prefix);
        let net = Mlp::new(in_dim, &self.hidden, out_dim, self.activation, vb)?;
        rewire_nn::init::orthogonal_mlp(&vars, prefix, &net, std::f64::consts::SQRT_2, 0.01, rng)?;
        let opt = Adam::new(
            vars.all_vars(),
            AdamConfig {
                lr: self.lr,
                max_grad_norm: Some(self.max_grad_norm),
                ..AdamConfig::default()
            },
        );
        Ok((vars, net, opt))
    }

    pub(crate) fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("value.lr", self.lr),
            ("value.max_grad_norm", self.max_grad_norm),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(config_err(format!(
                    "{name} must be finite and ≥ 0, got {v}"
                )));
            }
        }
        if !(0.0..=1.0).contains(&self.lambda) {
            return Err(config_err(format!(
                "value.lambda must be in [0, 1], got {}",
                self.lambda
            )));
        }
        if self.epochs == 0 || self.hidden.contains(&0) {
            return Err(config_err(
                "value.epochs and the hidden widths must be at least 1",
            ));
        }
        Ok(())
    }
}

const PREFIX: &str = "value";
/// The snapshot tensor of [`ValueModel::mean_value`] (not a parameter: outside `PREFIX.`).
const MEAN_VALUE: &str = "value_mean";

/// [`ValueModel::fit`] stops when V̂'s remaining error is about this share of its size.
const FIT_TOLERANCE: f64 = 0.01;

/// How a [`ValueModel::fit`] ended.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FitReport {
    /// Sweeps run (one frozen target and one shuffled pass each).
    pub sweeps: usize,
    /// Whether the last sweep moved V̂ by under 1 % of its size.
    pub settled: bool,
    /// The mean minibatch TD loss of each sweep.
    pub td_loss: Vec<f64>,
}

/// One round of clean transitions, row-major.
#[derive(Debug, Default)]
struct Round {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    reward: Vec<f32>,
    /// 1 where s' bootstraps (not terminal), 0 where it is terminal.
    bootstrap: Vec<f32>,
}

/// V̂ with its round buffer and optimiser.
pub struct ValueModel {
    gamma: f64,
    lambda: f64,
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
    /// The mean V̂(s') over the last round's bootstrapping transitions (from the copy its
    /// targets were taken from), or over the states of the last fit: the clean states' value
    /// level.
    mean_value: f64,
    /// Shuffles [`ValueModel::fit`]'s minibatches (not in snapshots: the fit runs before any).
    rng: ChaCha8Rng,
}

/// For each step, the next later step that starts from its s' (none where s' is terminal or
/// the stream is cut).
fn successors(data: &[TransitionRef<'_>]) -> Vec<Option<usize>> {
    let key = |obs: &[f32]| obs.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    let mut first_from: HashMap<Vec<u32>, usize> = HashMap::new();
    let mut out = vec![None; data.len()];
    for (i, t) in data.iter().enumerate().rev() {
        if !t.terminated {
            out[i] = first_from.get(&key(t.next_obs)).copied();
        }
        first_from.insert(key(t.obs), i);
    }
    out
}

impl ValueModel {
    /// A V̂ that starts near 0 everywhere, initialised from `seed`.
    pub fn new(
        cfg: &ValueConfig,
        gamma: f64,
        round_len: usize,
        seed: u64,
        obs_dim: usize,
    ) -> Result<Self> {
        // Seeded (candle's own init is not).
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (vars, net, opt) = cfg.network(PREFIX, obs_dim, 1, &mut rng)?;
        Ok(ValueModel {
            gamma,
            lambda: cfg.lambda,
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
            mean_value: 0.0,
            rng,
        })
    }

    /// V̂(s) as the hot path has it.
    pub fn value(&self, obs: &[f32]) -> f64 {
        self.plain.forward(obs)[0] as f64
    }

    /// V̂ of a terminal s' is 0.
    pub fn next_value(&self, t: &TransitionRef<'_>) -> f64 {
        if t.terminated {
            0.0
        } else {
            self.value(t.next_obs)
        }
    }

    /// The clean states' value level: the mean V̂ over the last round's (or fit's) states.
    pub fn mean_value(&self) -> f64 {
        self.mean_value
    }

    /// Rounds fitted so far.
    pub fn rounds(&self) -> u64 {
        self.rounds
    }

    fn len(&self) -> usize {
        self.round.reward.len()
    }

    /// Records a clean transition; true when the round is complete.
    pub fn record(&mut self, t: &TransitionRef<'_>) -> bool {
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

    /// `epochs` TD(0) steps on the recorded round, then empties it.
    pub fn update(&mut self) -> Result<RoundReport> {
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
        let bootstrapping = round.bootstrap.iter().filter(|&&b| b > 0.0).count();
        if bootstrapping > 0 {
            let sum: f64 = (0..n)
                .map(|i| f64::from(round.bootstrap[i] * next_values[i]))
                .sum();
            self.mean_value = sum / bootstrapping as f64;
        }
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

    /// Fitted evaluation on a recording of clean transitions. Each sweep freezes V̂ and fits
    /// it, by one shuffled pass of minibatches of `round_len`, to the λ-returns
    /// G_t = r_t + γ((1 − λ)V̂(s_{t+1}) + λG_{t+1}), computed backwards along the recording's
    /// streams (a step's successor is the next step from its s', as the envs of a recording
    /// interleave) and bootstrapping where a stream is cut. A sweep shrinks V̂'s error by
    /// κ = γ(1 − λ)/(1 − γλ) (0.83 at γ 0.99, λ 0.95, against TD(0)'s 0.99), so ⌈ln 0.01 / ln κ⌉
    /// sweeps (25 there) leave 1 % of it; the fit runs those and then on until it has settled
    /// (a sweep moved V̂ by under 1 % of its size on average over the states: the minibatch
    /// noise stays above the step a contraction alone would show), at most `max_sweeps`. First the mean V̂ is
    /// moved to the constant fixpoint r̄ / (1 − γ·b̄) (b̄ the share of steps that bootstrap),
    /// its slowest mode.
    pub fn fit(&mut self, data: &[TransitionRef<'_>], max_sweeps: usize) -> Result<FitReport> {
        let n = data.len();
        if n == 0 {
            return Ok(FitReport::default());
        }
        let dev = Device::Cpu;
        let (gamma, lambda) = (self.gamma as f32, self.lambda as f32);
        let obs: Vec<f32> = data.iter().flat_map(|t| t.obs.iter().copied()).collect();
        let next_obs: Vec<f32> = data
            .iter()
            .flat_map(|t| t.next_obs.iter().copied())
            .collect();
        let bootstrap: Vec<f32> = data
            .iter()
            .map(|t| if t.terminated { 0.0 } else { 1.0 })
            .collect();
        let successor = successors(data);
        let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let mean_reward = data.iter().map(|t| t.reward).sum::<f64>() / n as f64;
        let fixpoint = mean_reward / (1.0 - self.gamma * mean(&bootstrap));
        self.shift_output(fixpoint - mean(&self.plain.forward(&obs)))?;
        let kappa = self.gamma * (1.0 - self.lambda) / (1.0 - self.gamma * self.lambda);
        let obs_tensor = Tensor::from_vec(obs.clone(), (n, self.obs_dim), &dev)?;
        let mut order: Vec<u32> = (0..n as u32).collect();
        let mut report = FitReport::default();
        let mut last = self.plain.forward(&obs);
        let mut returns = vec![0f32; n];
        // κ^sweeps ≤ 1 %: what is left of V̂'s initial error.
        let sweeps = (FIT_TOLERANCE.ln() / kappa.ln()).ceil() as usize;
        while report.sweeps < max_sweeps && (report.sweeps < sweeps || !report.settled) {
            let next_values = self.plain.forward(&next_obs);
            for i in (0..n).rev() {
                let v_next = bootstrap[i] * next_values[i];
                let ahead = successor[i].map_or(v_next, |j| returns[j]);
                returns[i] =
                    data[i].reward as f32 + gamma * ((1.0 - lambda) * v_next + lambda * ahead);
            }
            let targets = Tensor::from_slice(&returns, n, &dev)?;
            order.shuffle(&mut self.rng);
            let mut losses = Vec::new();
            for batch in order.chunks(self.round_len) {
                let ids = Tensor::from_slice(batch, batch.len(), &dev)?;
                let values = self
                    .net
                    .forward(&obs_tensor.index_select(&ids, 0)?)?
                    .squeeze(1)?;
                let loss = (values - targets.index_select(&ids, 0)?)?
                    .sqr()?
                    .mean_all()?;
                losses.push(loss.to_scalar::<f32>()? as f64);
                self.opt.step(&loss.backward()?)?;
            }
            self.plain = self.net.snapshot()?;
            report.sweeps += 1;
            report
                .td_loss
                .push(losses.iter().sum::<f64>() / losses.len() as f64);
            let now = self.plain.forward(&obs);
            let moved = now
                .iter()
                .zip(&last)
                .map(|(a, b)| (a - b).abs())
                .collect::<Vec<_>>();
            let size = now.iter().map(|v| v.abs()).collect::<Vec<_>>();
            report.settled = mean(&moved) <= FIT_TOLERANCE * mean(&size).max(1e-6);
            last = now;
        }
        self.mean_value = mean(&last);
        self.rounds += report.sweeps as u64;
        Ok(report)
    }

    /// Adds `by` to every output of V̂.
    fn shift_output(&mut self, by: f64) -> Result<()> {
        {
            let data = self.vars.data().lock().expect("VarMap lock poisoned");
            let bias = data
                .get(&format!("{PREFIX}.out.bias"))
                .expect("an Mlp's output layer has a bias");
            bias.set(&(bias.as_tensor() + by)?)?;
        }
        self.plain = self.net.snapshot()?;
        Ok(())
    }

    /// Clean transitions discarded because no update came in time.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// V̂'s parameters and value level as snapshot tensors.
    pub fn save(&self) -> Result<Vec<(String, Tensor)>> {
        let mut tensors = crate::snapshot::var_tensors(&self.vars)?;
        let level = Tensor::from_vec(vec![self.mean_value], 1, &Device::Cpu)?;
        tensors.push((MEAN_VALUE.into(), level));
        Ok(tensors)
    }

    /// Restores what [`ValueModel::save`] wrote, at round `round`; empties the round.
    pub fn load(&mut self, tensors: &HashMap<String, Tensor>, round: u64) -> Result<()> {
        crate::snapshot::set_vars(&self.vars, tensors)?;
        let level = tensors
            .get(MEAN_VALUE)
            .ok_or_else(|| crate::Error::Snapshot(format!("tensor {MEAN_VALUE} missing")))?;
        let [level] = level.to_vec1::<f64>()?[..] else {
            return Err(crate::Error::Snapshot(format!(
                "{MEAN_VALUE} has {} entries, not 1",
                level.elem_count()
            )));
        };
        self.mean_value = level;
        self.plain = self.net.snapshot()?;
        self.round = Round::default();
        self.rounds = round;
        Ok(())
    }
}
