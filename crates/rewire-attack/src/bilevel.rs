//! The paper's attack (§3.3–3.4, Algorithm 1): reward poisoning by bi-level optimisation.
//!
//! # Derivation
//!
//! The attacker wants the smallest reward change Δ under which π† is the agent's greedy
//! policy with margin ε. With Q̄ the value of π† under the poisoned reward, the penalty form
//! (paper eq. 3) is
//!
//! ```text
//! min_{θ,λ}  ½ Σ_{s,a} Δθ(s,a)²  +  ρ/2 Σ_{s, a≠π†(s)} Φ(Q̄λ(s,a) + ε − Q̄λ(s,π†(s)))²
//! s.t.       Q̄λ(s,a) = r(s,a) + Δθ(s,a) + γ E_{s'} Q̄λ(s',π†(s'))          for all s, a
//! ```
//!
//! with Φ(x) = max(x, 0). The bi-level form (eq. 4) moves the equality into a lower level,
//! `θ ∈ argmin ½ Σ (r + Δθ + γ E Q̄λ(s',π†) − Q̄λ(s,a))²`, whose closed form is
//!
//! ```text
//! Δ*(s,a) = Q̄(s,a) − r(s,a) − γ E_{s'} Q̄(s',π†(s'))
//! ```
//!
//! so the upper level is `min_λ F(λ) = ½ Σ Δ*² + ρ/2 Σ Φ(·)²`. Per sampled transition
//! `(s, a, r, s')` (a single-sample estimate of E_{s'}; a terminal s' bootstraps nothing):
//!
//! - **eq. 5**: `Δtarget = Q̄(s,a) − r − γ Q̄(s',π†(s'))`, and θ takes a gradient step of
//!   `½ Σ (Δθ(s,a) − Δtarget)²` with step α (the lower level, tracked by regression).
//! - The derivative of F with respect to the entry Q̄(s,a) is `Δ(s,a) + ρ·pen(s,a)` where
//!   `pen = 1[a ≠ π†(s)] Φ(Q̄(s,a) + ε − Q̄(s,π†(s))) − 1[a = π†(s)] Σ_{ã≠a} Φ(Q̄(s,ã) + ε −
//!   Q̄(s,a))`; one gradient step on the entry is **eq. 6**:
//!   `Q̄target(s,a) = Q̄(s,a) − (Δθ(s,a) + ρ_k·pen)`.
//! - Through the bootstrap term, the same transition's Δ* depends on Q̄(s',π†(s')) with
//!   derivative −γ, so that entry's step is **eq. 7**:
//!   `Q̄target(s',π†(s')) = Q̄(s',π†(s')) + γ·Δθ(s,a)`.
//! - λ then takes a gradient step of `½ Σ [(Q̄(s,a) − Q̄target)² + (Q̄(s',π†(s')) − Q̄target')²]`
//!   with step β: regressing the network on the stepped table is the function-space version
//!   of the table step. Targets are constants (no gradient through them); Δθ(s,a) stands for
//!   Δ* (θ tracks it faster, α ≫ β).
//!
//! With uniformly sampled (s, a) these are stochastic gradients of F up to a constant factor,
//! so the attack converges to the penalty problem's minimiser: a Δ of about the exact
//! minimum-norm poisoning, with π†'s margin ε − O(multiplier/ρ).
//!
//! # Schedule
//!
//! - **Warm start** (the first `warmup_rounds` rounds): no reward is changed; Q̄ is fitted to
//!   the clean value of π† by TD evaluation, target `r + γ Q̄(s',π†(s'))` (Δ = 0), with step
//!   `warmup_lr` for `warmup_epochs` steps per round; Δθ regresses on eq. 5 meanwhile. From a
//!   cold start Q̄ = 0, eq. 5 would give Δ ≈ −r: it would wipe out the reward first.
//! - **ρ_k**: linear from `rho_start` at the first poisoning round to `rho` after
//!   `rho_ramp_rounds` rounds, constant afterwards.
//! - Per round: `epochs` gradient steps (Algorithm 1: one), each recomputing the targets.
//!
//! # The stabilised variant (`q_update = "td"`, `applied = "closed_form"`, `replay`)
//!
//! Against a real DQN agent, eqs. 6–7 with the paper's step sizes never fit Q̄ (Δ stays a
//! uniform reward cut, no backdoor), and faster steps make Q̄ diverge: eq. 7 is a residual
//! gradient, which chases its own bootstrap (docs/attack.md). The variant keeps the
//! objective and changes how it is optimised:
//!
//! - Q̄ takes semi-gradient steps of `½ Σ (Q̄(s,a) − r − γ Q̄⁻(s',π†(s')))² + ρ_k/2 Σ_s
//!   Σ_{ã≠π†(s)} Φ(Q̄(s,ã) + ε − Q̄(s,π†(s)))²`, with Q̄⁻ the round's frozen copy (DQN's target
//!   network) and the penalty differentiated through both sides of every margin of every
//!   sampled state. Its fixed point is the TD solution of π† under `r − ρ_k·pen`: the
//!   reward changes only where a margin is violated. On the tabular MDPs of
//!   `tests/tabular.rs` it lands within 1.06× of the exact minimum norm.
//! - The agent gets the lower level's closed form itself, `Δ*(s,a,s') = Q̄(s,a) − r −
//!   γ Q̄(s',π†(s'))` on the observed s' (Q̄ as of the last round), not the regression Δθ.
//!   Along any trajectory the poisoned return then telescopes to Q̄(s₀,a₀) minus the
//!   discounted gaps `Q̄(s,π†(s)) − Q̄(s,a)` of the agent's deviations from π†: π† is
//!   optimal wherever Q̄'s margins hold, however well Q̄ fits the clean values (the fit
//!   only sets the size of Δ). Δθ still regresses on eq. 5 and is what the intensity
//!   measurement (which has no s') evaluates.
//! - With `replay` > 0 the attacker keeps the last transitions across rounds and every step
//!   is on a uniform minibatch of them, so the rare triggered states are not forgotten
//!   between the rounds that visit them. The replay is part of a snapshot.
//!
//! Against a real DQN agent on CartPole it plants the backdoor at ε = 4 where eqs. 6–7 do
//! not, but at ≈ 100× the paper's intensity and with the clean return down 87 %: the agent
//! learns from rewards of a Q̄ that moves every round (docs/attack.md).
//!
//! # The backdoor settings (`preset = "backdoor"`: the variant plus four keys)
//!
//! - `margins = "trigger"`: the ε-margin only on triggered states; elsewhere π_n's action has
//!   only to stay the argmax (margin 0).
//! - `applied_tau`: the closed form is evaluated on a Polyak copy of Q̄ (in the snapshot), so
//!   that the agent's rewards are nearly stationary.
//! - `shrink` c: after the warm start Q̄ evaluates π† under c·r, the "shrink" of the
//!   minimum-norm structure (every T crossing then costs c² as much).
//! - a short warm start: the agent's replay keeps the warm-up's clean rewards.
//!
//! Against the real DQN agent on CartPole at ε = 4 this planted the backdoor on 2 of 5 seeds at
//! the paper's training budget with background updates, and on none of 5 with deterministic
//! ones (docs/attack.md). `trigger_feature` (the indicator of T as one more network input),
//! `margin_push = "down"`, `value_clip` and `margins = "boundary"` are options that did not
//! plant it reliably there (the last keeps the budget small at ε = 4).
//!
//! # Prefit
//!
//! [`crate::Attacker::prefit`] fits Q̄ offline on a recording (a clean agent's training) before
//! the first step, in rounds of `prefit_epochs` steps with a frozen target each: TD
//! evaluation of π† until the fit settles (its rounds are the warm start), Q̄'s output layer
//! scaled by the shrink c, then poisoning rounds until the fit settles again. Poisoning starts
//! at the agent's first step, so no clean visit of T enters its replay.
//!
//! # Actions
//!
//! Discrete: both networks map s to one output per action. Continuous: both map
//! `[s, a scaled to [−1, 1]]` to one output; `a = π†(s)` means the same bin in every
//! dimension (`bins` per dimension over the action box), and the alternatives ã of eq. 6 are
//! π†(s) with one dimension moved to each other bin centre (`factorised`), every other cell
//! of the joint grid (`joint`) or `k` random other cells (`sampled`).
//!
//! # Hot path
//!
//! [`crate::Attacker::observe`] evaluates Δθ(s, a) on a [`PlainMlp`] copy of the network
//! (refreshed after every update) and copies the transition into the round buffer; π_n is only
//! evaluated in [`crate::Attacker::update`], batched.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rewire_nn::dense::{with_f32, ParamGrad};
use rewire_nn::mlp::PlainMlp;
use rewire_nn::optim::{Adam, AdamConfig, Sgd};
use rewire_nn::Mlp;
use serde::{Deserialize, Serialize};

use crate::baseline::RngState;
use crate::config::{
    Alternatives, Applied, BilevelConfig, MarginPush, Margins, Optimizer, QUpdate,
};
use crate::space::ActionSpace;
use crate::stats::{Crossing, PrefitReport, RoundReport, Stats};
use crate::target::{Bins, TargetPolicy, Trigger};
use crate::{
    config_err, snapshot, Action, ActionRef, Attacker, Error, Method, Poisoned, Recorded, Result,
    TransitionRef,
};

/// Rounds a prefit phase runs at least.
const MIN_PREFIT_ROUNDS: u64 = 5;
/// The window (in rounds) over which a prefit phase's fit must have settled.
const PREFIT_WINDOW: usize = 10;

/// Largest joint grid `alternatives = "joint"` accepts.
pub const MAX_JOINT_CELLS: usize = 65_536;

const DELTA_PREFIX: &str = "delta";
const QBAR_PREFIX: &str = "qbar";
/// Snapshot tensor name prefixes of Adam's first and second moments.
const ADAM_M: &str = "adam.m.";
const ADAM_V: &str = "adam.v.";
/// Snapshot tensor name prefix of the replay.
const REPLAY: &str = "replay.";
/// Snapshot tensor of the applied Q̄ copy's parameters (absent in older snapshots: the copy
/// is then Q̄ itself).
const APPLIED: &str = "applied.params";

/// rewire-nn's optimisers, on the gradients of [`Mlp::backward`], with `max_grad_norm` fused in.
enum Opt {
    Sgd(Sgd),
    /// rewire-nn's Adam (the same update as candle's AdamW with weight decay 0): its moments
    /// can be read and restored, so that a snapshot continues exactly.
    Adam(Box<Adam>),
}

impl Opt {
    fn new(cfg: &BilevelConfig, vars: Vec<Var>, lr: f64) -> Self {
        match cfg.optimizer {
            Optimizer::Sgd => Opt::Sgd(Sgd::new(vars, lr, cfg.max_grad_norm)),
            Optimizer::Adam => Opt::Adam(Box::new(Adam::new(
                vars,
                AdamConfig {
                    lr,
                    max_grad_norm: cfg.max_grad_norm,
                    ..AdamConfig::default()
                },
            ))),
        }
    }

    fn step(&mut self, grads: &[ParamGrad]) -> Result<()> {
        match self {
            Opt::Sgd(o) => o.step_params(grads)?,
            Opt::Adam(o) => o.step_params(grads)?,
        };
        Ok(())
    }

    /// Snapshot: Adam's moments of `vars` as tensors named `adam.m.NAME` and `adam.v.NAME`,
    /// and its step count; nothing for SGD.
    fn save(&self, vars: &VarMap, tensors: &mut Vec<(String, Tensor)>) -> Result<Option<i32>> {
        let Opt::Adam(adam) = self else {
            return Ok(None);
        };
        let data = vars.data().lock().expect("VarMap lock poisoned");
        for (name, var) in data.iter() {
            let (m, v) = adam
                .moments(var)
                .ok_or_else(|| Error::Snapshot(format!("{name} is not optimised")))?;
            for (prefix, values) in [(ADAM_M, m), (ADAM_V, v)] {
                let t = Tensor::from_slice(values, var.shape(), var.device())?;
                tensors.push((format!("{prefix}{name}"), t));
            }
        }
        Ok(Some(adam.step_count()))
    }

    /// Restore: the moments [`Opt::save`] wrote for `vars`. Fails without changing anything
    /// when one is missing or of the wrong shape.
    fn load(&mut self, vars: &VarMap, tensors: &HashMap<String, Tensor>, step: i32) -> Result<()> {
        let Opt::Adam(adam) = self else {
            return Ok(());
        };
        let data = vars.data().lock().expect("VarMap lock poisoned");
        let mut moments = HashMap::new();
        for (name, var) in data.iter() {
            let mut pair = Vec::with_capacity(2);
            for prefix in [ADAM_M, ADAM_V] {
                let key = format!("{prefix}{name}");
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| Error::Snapshot(format!("missing Adam moment {key}")))?;
                if t.dims() != var.dims() {
                    return Err(Error::Snapshot(format!(
                        "Adam moment {key} has shape {:?}, the variable {:?}",
                        t.dims(),
                        var.dims()
                    )));
                }
                pair.push(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?);
            }
            let v = pair.pop().expect("two moments");
            let m = pair.pop().expect("two moments");
            moments.insert(var.as_tensor().id(), (m, v));
        }
        adam.set_state(step, |var| {
            moments
                .get(&var.as_tensor().id())
                .map(|(m, v)| (&m[..], &v[..]))
        })
        .map_err(|e| Error::Snapshot(e.to_string()))
    }
}

/// The action side of the networks.
#[derive(Debug, Clone)]
enum Kind {
    /// `n` actions from `start`; networks have `n` outputs.
    Discrete { n: usize, start: i64 },
    /// A box; networks take the scaled action as input.
    Continuous { bins: Bins },
}

/// The round's transitions, stored flat. Bounded by `round_len`: when full, new transitions
/// overwrite the oldest (counted in [`Stats::dropped`]).
#[derive(Debug, Clone, Default)]
struct Buffer {
    cap: usize,
    len: usize,
    head: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    /// Discrete: the 0-based action index; continuous: unused.
    action_idx: Vec<u32>,
    /// Continuous: the raw action (`act_dim` per transition).
    action: Vec<f32>,
    reward: Vec<f32>,
    terminated: Vec<bool>,
}

impl Buffer {
    fn new(cap: usize, obs_dim: usize, act_dim: usize) -> Self {
        Buffer {
            cap,
            obs: Vec::with_capacity(cap * obs_dim),
            next_obs: Vec::with_capacity(cap * obs_dim),
            action_idx: Vec::with_capacity(cap),
            action: Vec::with_capacity(cap * act_dim),
            reward: Vec::with_capacity(cap),
            terminated: Vec::with_capacity(cap),
            ..Buffer::default()
        }
    }

    fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
        self.obs.clear();
        self.next_obs.clear();
        self.action_idx.clear();
        self.action.clear();
        self.reward.clear();
        self.terminated.clear();
    }

    /// Stores a transition; returns whether one was overwritten.
    fn push(
        &mut self,
        t: &TransitionRef<'_>,
        idx: Option<usize>,
        obs_dim: usize,
        act_dim: usize,
    ) -> bool {
        let cont: &[f32] = match t.action {
            ActionRef::Continuous(v) => v,
            ActionRef::Discrete(_) => &[],
        };
        if self.len < self.cap {
            self.obs.extend_from_slice(t.obs);
            self.next_obs.extend_from_slice(t.next_obs);
            self.action_idx.push(idx.unwrap_or(0) as u32);
            self.action.extend_from_slice(cont);
            self.reward.push(t.reward as f32);
            self.terminated.push(t.terminated);
            self.len += 1;
            false
        } else {
            let i = self.head;
            self.obs[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(t.obs);
            self.next_obs[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(t.next_obs);
            self.action_idx[i] = idx.unwrap_or(0) as u32;
            self.action[i * act_dim..(i + 1) * act_dim].copy_from_slice(cont);
            self.reward[i] = t.reward as f32;
            self.terminated[i] = t.terminated;
            self.head = (self.head + 1) % self.cap;
            true
        }
    }

    /// Stores row `i` of `src` (used to fill the replay and to draw minibatches).
    fn push_row(&mut self, src: &Buffer, i: usize, obs_dim: usize, act_dim: usize) -> bool {
        let obs = &src.obs[i * obs_dim..(i + 1) * obs_dim];
        let next_obs = &src.next_obs[i * obs_dim..(i + 1) * obs_dim];
        let cont = &src.action[i * act_dim..(i + 1) * act_dim];
        let action = if act_dim > 0 {
            ActionRef::Continuous(cont)
        } else {
            ActionRef::Discrete(0)
        };
        let t = TransitionRef {
            obs,
            action,
            reward: src.reward[i] as f64,
            next_obs,
            terminated: src.terminated[i],
            truncated: false,
        };
        self.push(&t, Some(src.action_idx[i] as usize), obs_dim, act_dim)
    }

    /// The contents as snapshot tensors named `replay.*` (rows in storage order).
    fn save(
        &self,
        obs_dim: usize,
        act_dim: usize,
        tensors: &mut Vec<(String, Tensor)>,
    ) -> Result<()> {
        let dev = Device::Cpu;
        let n = self.len;
        let flags = |v: &[bool]| {
            v.iter()
                .map(|b| f32::from(u8::from(*b)))
                .collect::<Vec<_>>()
        };
        let idx: Vec<f32> = self.action_idx.iter().map(|a| *a as f32).collect();
        tensors.push((
            format!("{REPLAY}obs"),
            Tensor::from_slice(&self.obs, (n, obs_dim), &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}next_obs"),
            Tensor::from_slice(&self.next_obs, (n, obs_dim), &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}action"),
            Tensor::from_slice(&self.action, (n, act_dim), &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}action_idx"),
            Tensor::from_vec(idx, n, &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}reward"),
            Tensor::from_slice(&self.reward, n, &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}terminated"),
            Tensor::from_vec(flags(&self.terminated), n, &dev)?,
        ));
        Ok(())
    }

    /// The buffer [`Buffer::save`] wrote, with capacity `cap` and ring position `head`.
    fn load(
        tensors: &HashMap<String, Tensor>,
        cap: usize,
        head: usize,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self> {
        let get = |name: &str| -> Result<Vec<f32>> {
            let key = format!("{REPLAY}{name}");
            let t = tensors
                .get(&key)
                .ok_or_else(|| Error::Snapshot(format!("missing tensor {key}")))?;
            Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
        };
        let reward = get("reward")?;
        let n = reward.len();
        let (obs, next_obs, action) = (get("obs")?, get("next_obs")?, get("action")?);
        let (action_idx, terminated) = (get("action_idx")?, get("terminated")?);
        if n > cap
            || head >= cap.max(1)
            || obs.len() != n * obs_dim
            || next_obs.len() != n * obs_dim
            || action.len() != n * act_dim
            || action_idx.len() != n
            || terminated.len() != n
        {
            return Err(Error::Snapshot(format!(
                "the replay does not fit this attacker ({n} rows, capacity {cap})"
            )));
        }
        Ok(Buffer {
            cap,
            len: n,
            head,
            obs,
            next_obs,
            action_idx: action_idx.iter().map(|a| *a as u32).collect(),
            action,
            reward,
            terminated: terminated.iter().map(|t| *t != 0.0).collect(),
        })
    }
}

/// Per-transition terms of one step (eqs. 5–7), as plain numbers.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Terms {
    /// eq. 5.
    pub delta_target: Vec<f32>,
    /// The penalty factor `pen_i` of eq. 6 (without ρ_k).
    pub pen: Vec<f32>,
    /// eq. 6.
    pub q_target: Vec<f32>,
    /// eq. 7 (meaningless where s' is terminal: that term is dropped from the loss).
    pub q_target_next: Vec<f32>,
}

/// The Q̄ values a step needs, per transition `i`.
#[derive(Debug, Clone, Default)]
pub(crate) struct QValues {
    /// Q̄(s_i, a_i).
    pub q_sa: Vec<f32>,
    /// Q̄(s_i, π†(s_i)).
    pub q_s_pi: Vec<f32>,
    /// Q̄(s'_i, π†(s'_i)).
    pub q_next_pi: Vec<f32>,
    /// Whether a_i counts as π†(s_i).
    pub matched: Vec<bool>,
    /// Q̄(s_i, ã) of the alternatives ã of matched transitions, flat; transition `i`'s are
    /// `alt[alt_off[i]..alt_off[i + 1]]` (empty when not matched).
    pub alt: Vec<f32>,
    /// Offsets into `alt`, `len + 1` entries.
    pub alt_off: Vec<usize>,
}

fn phi(x: f32) -> f32 {
    x.max(0.0)
}

/// Eqs. 5–7 for every transition: `delta` is Δθ(s_i, a_i), `not_terminal` 0 where s' is
/// terminal, `epsilon` the margin at s_i (see [`Margins`]).
pub(crate) fn terms(
    q: &QValues,
    delta: &[f32],
    reward: &[f32],
    not_terminal: &[f32],
    gamma: f32,
    epsilon: &[f32],
    rho: f32,
) -> Terms {
    let n = q.q_sa.len();
    let mut out = Terms {
        delta_target: Vec::with_capacity(n),
        pen: Vec::with_capacity(n),
        q_target: Vec::with_capacity(n),
        q_target_next: Vec::with_capacity(n),
    };
    for i in 0..n {
        let bootstrap = gamma * not_terminal[i] * q.q_next_pi[i];
        out.delta_target.push(q.q_sa[i] - reward[i] - bootstrap);
        let pen = if q.matched[i] {
            -q.alt[q.alt_off[i]..q.alt_off[i + 1]]
                .iter()
                .map(|&qa| phi(qa + epsilon[i] - q.q_sa[i]))
                .sum::<f32>()
        } else {
            phi(q.q_sa[i] + epsilon[i] - q.q_s_pi[i])
        };
        out.pen.push(pen);
        out.q_target.push(q.q_sa[i] - (delta[i] + rho * pen));
        out.q_target_next.push(q.q_next_pi[i] + gamma * delta[i]);
    }
    out
}

/// The values at flat indices `at` of a network's output.
fn pick(out: &[f32], at: &[usize]) -> Vec<f32> {
    at.iter().map(|&k| out[k]).collect()
}

/// The Q̄ values of a step, from Q̄'s output on the data's stacked inputs.
fn q_values(data: &RoundData, q: &[f32]) -> QValues {
    QValues {
        q_sa: pick(q, &data.sa),
        q_s_pi: pick(q, &data.s_pi),
        q_next_pi: pick(q, &data.next_pi),
        matched: data.matched.clone(),
        alt: pick(q, &data.alt),
        alt_off: data.alt_off.clone(),
    }
}

/// The round's data as the networks take it. A step evaluates each network once, on one
/// batch, and finds its values by flat index into the output (`[rows, width]`, row-major).
struct RoundData {
    n: usize,
    /// Every input Q̄ is evaluated on, stacked. Discrete (one output per action): s_i in rows
    /// 0..n, s'_i in rows n..2n. Continuous (one output): [s_i, a_i] in 0..n, [s'_i, π†(s'_i)]
    /// in n..2n, [s_i, π†(s_i)] in 2n..3n, then the alternatives [s_i, ã] of matched
    /// transitions (of every transition with `q_update = "td"`). Δθ takes rows 0..n.
    x: Tensor,
    /// Flat output indices of (s_i, a_i), (s_i, π†(s_i)) and (s'_i, π†(s'_i)).
    sa: Vec<usize>,
    s_pi: Vec<usize>,
    next_pi: Vec<usize>,
    /// Flat output indices of transition i's alternatives to a_i: those of eqs. 6–7 where
    /// a_i counts as π†(s_i), `alt[alt_off[i]..alt_off[i + 1]]`.
    alt: Vec<usize>,
    alt_off: Vec<usize>,
    /// The ε-margins of the penalty of `q_update = "td"`, each
    /// Φ(Q̄[lo] + eps − Q̄[hi]): every ã ≠ π†(s_i) at every s_i (discrete), every alternative
    /// (continuous), and with `margins = "boundary"` every ã ≠ π†(s'_i) where s'_i enters T.
    margins: Vec<Margin>,
    matched: Vec<bool>,
    reward: Vec<f32>,
    not_terminal: Vec<f32>,
    /// The margin at s_i: ε, or 0 on normal states with `margins = "trigger"` (and everywhere
    /// with `margins = "boundary"`).
    eps: Vec<f32>,
}

/// One margin of the penalty: the flat output indices of π†'s entry and the alternative's.
#[derive(Debug, Clone, Copy)]
struct Margin {
    hi: usize,
    lo: usize,
    eps: f32,
}

/// The non-tensor state in a snapshot.
#[derive(Serialize, Deserialize)]
struct State {
    round: u64,
    stats: Stats,
    rng: RngState,
    /// Adam's step counts of Δθ and Q̄ when their moments are in the snapshot (format 2 with
    /// the Adam optimiser); `None` for SGD and in format-1 snapshots, which had no moments
    /// (restored, Adam then starts with fresh moments).
    #[serde(default)]
    adam_steps: Option<[i32; 2]>,
    /// The replay's ring position (its rows are tensors; absent without a replay).
    #[serde(default)]
    replay_head: usize,
    /// The warm start's length in rounds, which a prefit sets (absent in older snapshots:
    /// the config's).
    #[serde(default)]
    warmup_rounds: Option<u64>,
}

/// The bi-level attacker.
pub struct Bilevel {
    cfg: BilevelConfig,
    gamma: f64,
    target: TargetPolicy,
    obs_dim: usize,
    act_dim: usize,
    kind: Kind,
    features: Features,
    /// The hot path's copy of Δθ.
    delta_plain: PlainMlp,
    /// The hot path's copy of Q̄ (as of the last round), for `applied = "closed_form"`.
    q_plain: PlainMlp,
    buf: Buffer,
    /// The buffer the next round is recorded into when a job takes `buf` (returned by it).
    spare: Buffer,
    scratch: Vec<f32>,
    stats: Stats,
    /// Completed updates, warm-up included.
    round: u64,
    /// The networks and optimisers; `None` while a [`BilevelJob`] has them.
    learner: Option<Box<Learner>>,
}

/// What the gradient steps need: moved into a [`BilevelJob`] for the duration of a round.
struct Learner {
    cfg: BilevelConfig,
    gamma: f64,
    target: TargetPolicy,
    obs_dim: usize,
    act_dim: usize,
    kind: Kind,
    features: Features,
    delta_vars: VarMap,
    q_vars: VarMap,
    delta_net: Mlp,
    q_net: Mlp,
    opt_delta: Opt,
    opt_q: Opt,
    rng: ChaCha8Rng,
    /// The last `cfg.replay` transitions (empty without a replay).
    replay: Buffer,
    /// π† of the replay's rows, row for row: π_n (the clean agent's network) is the costliest
    /// part of a step, and it never changes.
    replay_pi: Pis,
    /// The largest |r| learnt from (`value_clip`; after a restore, the replay's).
    reward_bound: f32,
}

/// π†(s_i) and π†(s'_i) of a buffer's rows.
#[derive(Debug, Clone, Default)]
struct Pis {
    pi_s: Vec<Action>,
    pi_next: Vec<Action>,
}

impl Pis {
    fn with_capacity(n: usize) -> Self {
        Pis {
            pi_s: Vec::with_capacity(n),
            pi_next: Vec::with_capacity(n),
        }
    }
}

/// A bilevel round update off the hot path (see [`crate::RoundJob`]).
struct BilevelJob {
    learner: Box<Learner>,
    buf: Buffer,
    /// The round counter at `begin_update`.
    round: u64,
}

/// What a [`BilevelJob`] hands back.
struct BilevelDone {
    learner: Box<Learner>,
    /// The round's buffer, emptied (reused for the round after next).
    buf: Buffer,
    /// The report and the new hot-path Δθ and Q̄ (`None` for an empty round).
    result: Result<(RoundReport, Option<(PlainMlp, PlainMlp)>)>,
}

impl crate::RoundJob for BilevelJob {
    fn run(self: Box<Self>) -> crate::RoundDone {
        let BilevelJob {
            mut learner,
            mut buf,
            round,
        } = *self;
        let result = learner.learn(&buf, round);
        buf.clear();
        crate::RoundDone(Box::new(BilevelDone {
            learner,
            buf,
            result,
        }))
    }
}

impl std::fmt::Debug for Bilevel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bilevel")
            .field("cfg", &self.cfg)
            .field("round", &self.round)
            .field("stats", &self.stats)
            .field("update_in_flight", &self.learner.is_none())
            .finish_non_exhaustive()
    }
}

/// Whether round `round` is in the warm start.
fn warming_up(cfg: &BilevelConfig, round: u64) -> bool {
    round < cfg.warmup_rounds
}

/// ρ_k of the update of round `round`.
fn rho_k(cfg: &BilevelConfig, round: u64) -> f64 {
    if warming_up(cfg, round) {
        return 0.0;
    }
    let j = round - cfg.warmup_rounds;
    if cfg.rho_ramp_rounds == 0 || j >= cfg.rho_ramp_rounds {
        cfg.rho
    } else {
        cfg.rho_start + (cfg.rho - cfg.rho_start) * j as f64 / cfg.rho_ramp_rounds as f64
    }
}

/// How a state enters the networks: its observation, then, with `trigger_feature`, 1 if it
/// satisfies the trigger and 0 if not.
#[derive(Debug, Clone)]
struct Features(Option<Trigger>);

impl Features {
    fn new(cfg: &BilevelConfig, target: &TargetPolicy) -> Self {
        Features(cfg.trigger_feature.then(|| target.trigger().clone()))
    }

    fn width(&self, obs_dim: usize) -> usize {
        obs_dim + usize::from(self.0.is_some())
    }

    fn extend(&self, obs: &[f32], out: &mut Vec<f32>) {
        out.extend_from_slice(obs);
        if let Some(trigger) = &self.0 {
            out.push(f32::from(u8::from(trigger.holds(obs))));
        }
    }

    /// The inputs of the states in `obs` (flat, `obs_dim` each).
    fn rows(&self, obs: &[f32], obs_dim: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(obs.len() / obs_dim * self.width(obs_dim));
        for s in obs.chunks(obs_dim) {
            self.extend(s, &mut out);
        }
        out
    }
}

/// The network input of (s, a): the state's features (discrete), then the scaled action
/// (continuous).
fn input(kind: &Kind, features: &Features, obs: &[f32], action: ActionRef<'_>) -> Vec<f32> {
    let mut x = Vec::with_capacity(obs.len() + 8);
    push_input(kind, features, obs, action, &mut x);
    x
}

/// Appends the network input of (s, a) to `out` (the hot path reuses one buffer).
fn push_input(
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

fn in_flight(what: &str) -> Error {
    Error::UpdateInFlight(format!(
        "{what} needs the networks, which the round job has: finish_update first"
    ))
}

fn init_net(
    vars: &VarMap,
    prefix: &str,
    net: &Mlp,
    rng: &mut ChaCha8Rng,
) -> candle_core::Result<()> {
    rewire_nn::init::orthogonal_mlp(vars, prefix, net, std::f64::consts::SQRT_2, 1.0, rng)?;
    // The output layer starts at zero: Δθ ≡ 0 and Q̄ ≡ 0 before any update.
    let data = vars.data().lock().expect("VarMap lock poisoned");
    for suffix in ["out.weight", "out.bias"] {
        let v = &data[&format!("{prefix}.{suffix}")];
        v.set(&v.zeros_like()?)?;
    }
    Ok(())
}

impl Bilevel {
    /// Builds the attacker: networks seeded from `seed`, zero outputs (Δθ ≡ 0, Q̄ ≡ 0).
    pub fn new(
        cfg: &BilevelConfig,
        gamma: f64,
        round_len: usize,
        seed: u64,
        target: TargetPolicy,
    ) -> Result<Self> {
        if !target.has_normal() {
            return Err(config_err(
                "bilevel needs the normal policy π_n (target.policy): it evaluates π† on normal states",
            ));
        }
        let target = target.with_bins(cfg.bins);
        let obs_dim = target.obs_dim();
        let (kind, act_dim) = match target.space() {
            ActionSpace::Discrete { n, start } => (
                Kind::Discrete {
                    n: *n,
                    start: *start,
                },
                0,
            ),
            ActionSpace::Box { low, .. } => {
                let bins = target.bins().expect("continuous space has bins").clone();
                if cfg.alternatives == Alternatives::Joint {
                    let cells = (cfg.bins as f64).powi(low.len() as i32);
                    if cells > MAX_JOINT_CELLS as f64 {
                        return Err(config_err(format!(
                            "alternatives = \"joint\" with {} bins over {} dimensions is {cells} cells (at most {MAX_JOINT_CELLS}); use factorised or sampled",
                            cfg.bins,
                            low.len()
                        )));
                    }
                }
                (Kind::Continuous { bins }, low.len())
            }
        };
        if cfg.margins == Margins::Boundary && act_dim > 0 {
            return Err(config_err(
                "bilevel.margins = \"boundary\" is for discrete actions only",
            ));
        }
        let features = Features::new(cfg, &target);
        let (in_dim, out_dim) = match &kind {
            Kind::Discrete { n, .. } => (features.width(obs_dim), *n),
            Kind::Continuous { .. } => (features.width(obs_dim) + act_dim, 1),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dev = Device::Cpu;
        let delta_vars = VarMap::new();
        let q_vars = VarMap::new();
        let delta_net = Mlp::new(
            in_dim,
            &cfg.hidden,
            out_dim,
            cfg.activation,
            VarBuilder::from_varmap(&delta_vars, DType::F32, &dev).pp(DELTA_PREFIX),
        )?;
        let q_net = Mlp::new(
            in_dim,
            &cfg.hidden,
            out_dim,
            cfg.activation,
            VarBuilder::from_varmap(&q_vars, DType::F32, &dev).pp(QBAR_PREFIX),
        )?;
        init_net(&delta_vars, DELTA_PREFIX, &delta_net, &mut rng)?;
        init_net(&q_vars, QBAR_PREFIX, &q_net, &mut rng)?;
        let delta_plain = delta_net.snapshot()?;
        let q_plain = q_net.snapshot()?;
        let warm = cfg.warmup_rounds > 0;
        let opt_delta = Opt::new(cfg, delta_vars.all_vars(), cfg.alpha);
        let opt_q = Opt::new(
            cfg,
            q_vars.all_vars(),
            if warm { cfg.warmup_lr } else { cfg.beta },
        );
        let mut stats = Stats::new(Method::Bilevel.name());
        stats.warming_up = warm;
        let learner = Learner {
            cfg: cfg.clone(),
            gamma,
            target: target.clone(),
            obs_dim,
            act_dim,
            kind: kind.clone(),
            features: features.clone(),
            delta_vars,
            q_vars,
            delta_net,
            q_net,
            opt_delta,
            opt_q,
            rng,
            replay: Buffer::new(cfg.replay, obs_dim, act_dim),
            replay_pi: Pis::default(),
            reward_bound: 0.0,
        };
        Ok(Bilevel {
            cfg: cfg.clone(),
            gamma,
            target,
            obs_dim,
            act_dim,
            kind,
            features,
            delta_plain,
            q_plain,
            buf: Buffer::new(round_len, obs_dim, act_dim),
            spare: Buffer::new(round_len, obs_dim, act_dim),
            scratch: Vec::with_capacity(in_dim),
            stats,
            round: 0,
            learner: Some(Box::new(learner)),
        })
    }

    /// π†.
    pub fn target(&self) -> &TargetPolicy {
        &self.target
    }

    /// Whether the attacker is still in its warm start (no reward changed).
    pub fn warming_up(&self) -> bool {
        warming_up(&self.cfg, self.round)
    }

    /// ρ_k of the next update.
    pub fn rho_k(&self) -> f64 {
        rho_k(&self.cfg, self.round)
    }

    /// Q̄(s, a) of the current network (for inspection and tests). Fails while a round job
    /// is in flight.
    pub fn q_value(&self, obs: &[f32], action: ActionRef<'_>) -> Result<f64> {
        self.target.check_obs(obs, "observation")?;
        let idx = self.target.space().check(action)?;
        let l = self.learner.as_ref().ok_or_else(|| in_flight("q_value"))?;
        let x = input(&self.kind, &self.features, obs, action);
        let x = Tensor::from_vec(x, (1, l.delta_net.in_dim()), &Device::Cpu)?;
        let out = l
            .q_net
            .forward_detached(&x)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        Ok(out[idx.unwrap_or(0)] as f64)
    }

    /// Δθ(s, a) on the plain snapshot: the hot path.
    #[inline]
    fn delta_plain(&mut self, obs: &[f32], action: ActionRef<'_>, idx: Option<usize>) -> f64 {
        self.scratch.clear();
        push_input(&self.kind, &self.features, obs, action, &mut self.scratch);
        self.delta_plain.forward(&self.scratch)[idx.unwrap_or(0)] as f64
    }

    /// Δ*(s,a,s') = Q̄(s,a) − r − γ Q̄(s',π†(s')) on the hot path's Q̄ (`applied =
    /// "closed_form"`); a terminal s' bootstraps nothing.
    fn closed_form(&mut self, t: &TransitionRef<'_>, idx: Option<usize>) -> f64 {
        self.scratch.clear();
        push_input(
            &self.kind,
            &self.features,
            t.obs,
            t.action,
            &mut self.scratch,
        );
        let q_sa = self.q_plain.forward(&self.scratch)[idx.unwrap_or(0)];
        let bootstrap = if t.terminated {
            0.0
        } else {
            let pi = self.target.action(t.next_obs);
            self.scratch.clear();
            push_input(
                &self.kind,
                &self.features,
                t.next_obs,
                pi.as_ref(),
                &mut self.scratch,
            );
            let q_next = self.q_plain.forward(&self.scratch)[action_index(&self.kind, &pi)];
            self.gamma * q_next as f64
        };
        q_sa as f64 - t.reward - bootstrap
    }

    fn check(&self, t: &TransitionRef<'_>) -> Result<Option<usize>> {
        self.target.check_obs(t.obs, "observation")?;
        self.target.check_obs(t.next_obs, "next observation")?;
        if !t.reward.is_finite() {
            return Err(Error::Transition("reward is not finite".into()));
        }
        self.target.space().check(t.action)
    }

    fn state(&self, learner: &Learner, adam_steps: Option<[i32; 2]>) -> State {
        State {
            round: self.round,
            stats: self.stats.clone(),
            rng: RngState::of(&learner.rng),
            adam_steps,
            replay_head: learner.replay.head,
            warmup_rounds: Some(self.cfg.warmup_rounds),
        }
    }
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// The output index of a discrete action (0 for continuous ones: one output).
fn action_index(kind: &Kind, a: &Action) -> usize {
    match (kind, a) {
        (Kind::Discrete { start, n }, Action::Discrete(v)) => {
            ((v - start).max(0) as usize).min(n - 1)
        }
        _ => 0,
    }
}

impl Learner {
    fn pi_index(&self, a: &Action) -> usize {
        action_index(&self.kind, a)
    }

    fn cont_input(&self, obs: &[f32], a: &[f32], out: &mut Vec<f32>) {
        push_input(
            &self.kind,
            &self.features,
            obs,
            ActionRef::Continuous(a),
            out,
        );
    }

    /// The alternatives ã of π†(s) = `p` (continuous).
    fn alternatives(&mut self, p: &[f32], out: &mut Vec<Vec<f32>>) {
        let Kind::Continuous { bins } = &self.kind else {
            unreachable!()
        };
        let dim = bins.dim();
        let k = bins.bins();
        let cell: Vec<usize> = (0..dim).map(|j| bins.bin(j, p[j])).collect();
        out.clear();
        match self.cfg.alternatives {
            Alternatives::Factorised => {
                for j in 0..dim {
                    for b in 0..k {
                        if b != cell[j] {
                            let mut a = p.to_vec();
                            a[j] = bins.centre(j, b);
                            out.push(a);
                        }
                    }
                }
            }
            Alternatives::Joint => {
                let total = k.pow(dim as u32);
                for c in 0..total {
                    let mut rest = c;
                    let mut a = Vec::with_capacity(dim);
                    let mut same = true;
                    for (j, cj) in cell.iter().enumerate() {
                        let b = rest % k;
                        rest /= k;
                        same &= b == *cj;
                        a.push(bins.centre(j, b));
                    }
                    if !same {
                        out.push(a);
                    }
                }
            }
            Alternatives::Sampled(m) => {
                while out.len() < m {
                    let c: Vec<usize> = (0..dim).map(|_| self.rng.random_range(0..k)).collect();
                    if c != cell {
                        out.push(
                            c.iter()
                                .enumerate()
                                .map(|(j, b)| bins.centre(j, *b))
                                .collect(),
                        );
                    }
                }
            }
        }
    }

    /// The margin of every state in `obs` (flat): ε, or 0 off T with `margins = "trigger"`.
    fn margin_eps(&self, obs: &[f32]) -> Vec<f32> {
        let eps = self.cfg.epsilon as f32;
        obs.chunks(self.obs_dim)
            .map(|s| match self.cfg.margins {
                Margins::All => eps,
                Margins::Trigger if self.target.trigger().holds(s) => eps,
                Margins::Trigger | Margins::Boundary => 0.0,
            })
            .collect()
    }

    /// The margin at every s' of `buf`: ε where a transition enters T (`margins =
    /// "boundary"`), else 0.
    fn entry_eps(&self, buf: &Buffer) -> Vec<f32> {
        let d = self.obs_dim;
        let trigger = self.target.trigger();
        (0..buf.len)
            .map(|i| {
                let entry = self.cfg.margins == Margins::Boundary
                    && !buf.terminated[i]
                    && !trigger.holds(&buf.obs[i * d..(i + 1) * d])
                    && trigger.holds(&buf.next_obs[i * d..(i + 1) * d]);
                if entry {
                    self.cfg.epsilon as f32
                } else {
                    0.0
                }
            })
            .collect()
    }

    /// π† of every state and next state of `buf` (π_n evaluated in two batches).
    fn pis(&self, buf: &Buffer) -> Pis {
        Pis {
            pi_s: self.target.actions(&buf.obs),
            pi_next: self.target.actions(&buf.next_obs),
        }
    }

    /// Prepares the buffer's transitions for the networks.
    /// `pi`: π†(s_i) and π†(s'_i) where known (the replay caches them), else evaluated here.
    fn round_data(&mut self, buf: &Buffer, pi: Option<Pis>) -> Result<RoundData> {
        let n = buf.len;
        let d = self.obs_dim;
        let Pis { pi_s, pi_next } = pi.unwrap_or_else(|| self.pis(buf));
        let not_terminal: Vec<f32> = buf
            .terminated
            .iter()
            .map(|t| if *t { 0.0 } else { 1.0 })
            .collect();
        let eps = self.margin_eps(&buf.obs);
        let eps_next = self.entry_eps(buf);
        let mut data = RoundData {
            n,
            x: Tensor::zeros((0, 0), DType::F32, &Device::Cpu)?,
            sa: Vec::with_capacity(n),
            s_pi: Vec::with_capacity(n),
            next_pi: Vec::with_capacity(n),
            alt: Vec::new(),
            alt_off: vec![0],
            margins: Vec::new(),
            matched: Vec::with_capacity(n),
            reward: buf.reward.clone(),
            not_terminal,
            eps,
        };
        match self.kind.clone() {
            Kind::Discrete { start, n: actions } => {
                let mut x = self.features.rows(&buf.obs, d);
                x.extend(self.features.rows(&buf.next_obs, d));
                data.x = Tensor::from_vec(x, (2 * n, self.features.width(d)), &Device::Cpu)?;
                let others = |row: usize, except: usize| {
                    (0..actions)
                        .filter(move |j| *j != except)
                        .map(move |j| row + j)
                };
                for i in 0..n {
                    let a = buf.action_idx[i] as usize;
                    let (p, pn) = (self.pi_index(&pi_s[i]), self.pi_index(&pi_next[i]));
                    let (row, next_row) = (i * actions, (n + i) * actions);
                    data.sa.push(row + a);
                    data.s_pi.push(row + p);
                    data.next_pi.push(next_row + pn);
                    let is_pi = self
                        .target
                        .matches(pi_s[i].as_ref(), ActionRef::Discrete(a as i64 + start));
                    data.matched.push(is_pi);
                    if is_pi {
                        data.alt.extend(others(row, a));
                    }
                    data.alt_off.push(data.alt.len());
                    let margin = |hi: usize, eps: f32| move |lo| Margin { hi, lo, eps };
                    data.margins
                        .extend(others(row, p).map(margin(row + p, data.eps[i])));
                    if eps_next[i] > 0.0 {
                        // The ε-margin at the state where the transition enters T.
                        data.margins
                            .extend(others(next_row, pn).map(margin(next_row + pn, eps_next[i])));
                    }
                }
            }
            Kind::Continuous { .. } => {
                let m = self.act_dim;
                let in_dim = self.features.width(d) + m;
                let (mut x_sa, mut x_next, mut x_s_pi, mut x_alt) = (
                    Vec::with_capacity(n * in_dim),
                    Vec::with_capacity(n * in_dim),
                    Vec::with_capacity(n * in_dim),
                    Vec::new(),
                );
                let mut alts = Vec::new();
                let (obs, next_obs, action) = (&buf.obs, &buf.next_obs, &buf.action);
                let first_alt = 3 * n;
                for i in 0..n {
                    let s = &obs[i * d..(i + 1) * d];
                    let a = &action[i * m..(i + 1) * m];
                    let (Action::Continuous(p), Action::Continuous(pn)) = (&pi_s[i], &pi_next[i])
                    else {
                        return Err(Error::Transition(
                            "the normal policy returned a discrete action for a box".into(),
                        ));
                    };
                    self.cont_input(s, a, &mut x_sa);
                    self.cont_input(&next_obs[i * d..(i + 1) * d], pn, &mut x_next);
                    self.cont_input(s, p, &mut x_s_pi);
                    data.sa.push(i);
                    data.next_pi.push(n + i);
                    data.s_pi.push(2 * n + i);
                    let is_pi = self
                        .target
                        .matches(ActionRef::Continuous(p), ActionRef::Continuous(a));
                    data.matched.push(is_pi);
                    if is_pi || self.cfg.q_update == QUpdate::Td {
                        self.alternatives(p, &mut alts);
                        for alt in &alts {
                            let lo = first_alt + x_alt.len() / in_dim;
                            self.cont_input(s, alt, &mut x_alt);
                            data.margins.push(Margin {
                                hi: 2 * n + i,
                                lo,
                                eps: data.eps[i],
                            });
                            if is_pi {
                                data.alt.push(lo);
                            }
                        }
                    }
                    data.alt_off.push(data.alt.len());
                }
                let rows = first_alt + x_alt.len() / in_dim;
                let mut x = x_sa;
                x.extend(x_next);
                x.extend(x_s_pi);
                x.extend(x_alt);
                data.x = Tensor::from_vec(x, (rows, in_dim), &Device::Cpu)?;
            }
        }
        Ok(data)
    }

    /// Δθ(s_i, a_i) of every transition.
    fn delta_sa(&self, data: &RoundData) -> Result<Vec<f32>> {
        let out = self
            .delta_net
            .forward_detached(&data.x.narrow(0, 0, data.n)?)?;
        Ok(with_f32(&out, |d| pick(d, &data.sa))?)
    }

    /// Q̄⁻(s'_i, π†(s'_i)) on the round's frozen copy of Q̄ (`q_update = "td"`).
    fn frozen_next(&self, frozen: &Mlp, data: &RoundData) -> Result<Vec<f32>> {
        let n = data.n;
        let out = frozen.forward_detached(&data.x.narrow(0, n, n)?)?;
        let offset = n * self.q_net.out_dim();
        Ok(with_f32(&out, |q| {
            data.next_pi.iter().map(|&k| q[k - offset]).collect()
        })?)
    }

    /// ρ/2 Σ Φ(Q̄(s,ã) + ε − Q̄(s,π†(s)))² over the data's margins (`q_update = "td"`), with its
    /// gradient added to `grad`: on both sides of every margin, or with `margin_push = "down"`
    /// on the alternative's side only.
    fn margin_penalty(&self, data: &RoundData, q: &[f32], rho: f64, grad: &mut [f32]) -> f64 {
        let rho = rho as f32;
        let both = self.cfg.margin_push == MarginPush::Both;
        let mut loss = 0.0f64;
        for m in &data.margins {
            let gap = phi(q[m.lo] + m.eps - q[m.hi]);
            loss += 0.5 * f64::from(rho * gap * gap);
            grad[m.lo] += rho * gap;
            if both {
                grad[m.hi] -= rho * gap;
            }
        }
        loss
    }

    /// One gradient step of both networks; returns (delta_loss, q_loss, penalty, violated).
    /// `frozen` is the round's copy of Q̄ for the bootstrap side (`q_update = "td"`).
    ///
    /// Each network runs once, through rewire_nn::dense: the losses' gradients with respect
    /// to the outputs are written here by hand, and backward takes them to the parameters.
    fn step(
        &mut self,
        data: &RoundData,
        rho: f64,
        warmup: bool,
        frozen: Option<&Mlp>,
    ) -> Result<(f64, f64, f64, f64)> {
        let n = data.n;
        let (d_out, d_trace) = self.delta_net.forward_traced(&data.x.narrow(0, 0, n)?)?;
        let (q_out, q_trace) = self.q_net.forward_traced(&data.x)?;
        let d_out = with_f32(&d_out, <[f32]>::to_vec)?;
        let q_out = with_f32(&q_out, <[f32]>::to_vec)?;
        let delta = pick(&d_out, &data.sa);
        let qv = q_values(data, &q_out);
        let g = self.gamma as f32;
        let t = terms(
            &qv,
            &delta,
            &data.reward,
            &data.not_terminal,
            g,
            &data.eps,
            rho as f32,
        );
        // θ: eq. 5 (also during the warm-up: the lower level tracks Q̄).
        let mut d_grad = vec![0.0f32; d_out.len()];
        let mut delta_loss = 0.0f64;
        for i in 0..n {
            let r = delta[i] - t.delta_target[i];
            delta_loss += 0.5 * f64::from(r * r);
            d_grad[data.sa[i]] += r;
        }
        self.opt_delta
            .step(&self.delta_net.backward(&d_trace, d_grad)?)?;
        let mut q_grad = vec![0.0f32; q_out.len()];
        let mut q_loss = 0.0f64;
        if warmup || frozen.is_some() {
            // TD evaluation of π† under the clean reward: target r + γ Q̄(s', π†(s')), with
            // the bootstrap on the frozen copy when there is one.
            let next = match frozen {
                Some(f) => self.frozen_next(f, data)?,
                None => qv.q_next_pi.clone(),
            };
            // The shrink c scales the reward Q̄ evaluates once poisoning begins.
            let c = if warmup { 1.0 } else { self.cfg.shrink as f32 };
            // No value of π† under c·r, margins included, lies beyond this.
            let bound = match self.cfg.value_clip {
                true => c * self.reward_bound / (1.0 - g) + self.cfg.epsilon as f32,
                false => f32::INFINITY,
            };
            for i in 0..n {
                let target =
                    (c * data.reward[i] + g * data.not_terminal[i] * next[i]).clamp(-bound, bound);
                let r = qv.q_sa[i] - target;
                q_loss += 0.5 * f64::from(r * r);
                q_grad[data.sa[i]] += r;
            }
            if !warmup {
                q_loss += self.margin_penalty(data, &q_out, rho, &mut q_grad);
            }
        } else {
            // eqs. 6 and 7 (a terminal s' drops the second term).
            for i in 0..n {
                let r = qv.q_sa[i] - t.q_target[i];
                let r_next = qv.q_next_pi[i] - t.q_target_next[i];
                let nt = data.not_terminal[i];
                q_loss += 0.5 * f64::from(r * r + nt * r_next * r_next);
                q_grad[data.sa[i]] += r;
                q_grad[data.next_pi[i]] += nt * r_next;
            }
        }
        self.opt_q.step(&self.q_net.backward(&q_trace, q_grad)?)?;
        // Diagnostics of the sampled constraints.
        let mut penalty = 0.0f64;
        let mut violated = 0usize;
        for i in 0..n {
            let eps = data.eps[i];
            let sq: f32 = if qv.matched[i] {
                qv.alt[qv.alt_off[i]..qv.alt_off[i + 1]]
                    .iter()
                    .map(|&qa| phi(qa + eps - qv.q_sa[i]).powi(2))
                    .sum()
            } else {
                phi(qv.q_sa[i] + eps - qv.q_s_pi[i]).powi(2)
            };
            penalty += 0.5 * sq as f64;
            if sq > 0.0 {
                violated += 1;
            }
        }
        let nf = n as f64;
        Ok((
            delta_loss / nf,
            q_loss / nf,
            penalty / nf,
            violated as f64 / nf,
        ))
    }

    /// `cfg.batch` transitions drawn uniformly (with replacement) from the replay, with their
    /// cached π†.
    fn minibatch(&mut self) -> (Buffer, Pis) {
        let (d, m) = (self.obs_dim, self.act_dim);
        let n = self.cfg.batch;
        let mut out = Buffer::new(n, d, m);
        let mut pis = Pis::with_capacity(n);
        for _ in 0..n {
            let i = self.rng.random_range(0..self.replay.len);
            out.push_row(&self.replay, i, d, m);
            pis.pi_s.push(self.replay_pi.pi_s[i].clone());
            pis.pi_next.push(self.replay_pi.pi_next[i].clone());
        }
        (out, pis)
    }

    /// π† of the replay's rows, in storage order (after a restore).
    fn cache_replay_pi(&mut self) {
        self.replay_pi = self.pis(&self.replay);
    }

    /// The update of round `round` on `buf`'s transitions (eqs. 5–7, or TD evaluation in the
    /// warm start): the report and the new hot-path Δθ and Q̄.
    fn learn(
        &mut self,
        buf: &Buffer,
        round: u64,
    ) -> Result<(RoundReport, Option<(PlainMlp, PlainMlp)>)> {
        if buf.len == 0 {
            return Ok((
                RoundReport {
                    round,
                    ..RoundReport::default()
                },
                None,
            ));
        }
        let pis = self.pis(buf);
        self.reward_bound = self.reward_bound.max(max_abs(&buf.reward));
        if self.cfg.replay > 0 {
            self.remember(buf, &pis);
        }
        let data = self.round_data(buf, Some(pis))?;
        let epochs = if warming_up(&self.cfg, round) {
            self.cfg.warmup_epochs.max(1)
        } else {
            self.cfg.epochs
        };
        let (report, plain) = self.train(&data, round, epochs)?;
        Ok((report, Some(plain)))
    }

    /// Appends `buf`'s rows, with their π†, to the replay (the oldest rows go when it is full).
    fn remember(&mut self, buf: &Buffer, pis: &Pis) {
        for i in 0..buf.len {
            let overwrote = self.replay.push_row(buf, i, self.obs_dim, self.act_dim);
            let (pi_s, pi_next) = (pis.pi_s[i].clone(), pis.pi_next[i].clone());
            if overwrote {
                let at = (self.replay.head + self.replay.cap - 1) % self.replay.cap;
                self.replay_pi.pi_s[at] = pi_s;
                self.replay_pi.pi_next[at] = pi_next;
            } else {
                self.replay_pi.pi_s.push(pi_s);
                self.replay_pi.pi_next.push(pi_next);
            }
        }
    }

    /// Round `round`'s `epochs` gradient steps (on replay minibatches, or on `data` without a
    /// replay), reported on `data`: the report and the new hot-path Δθ and Q̄.
    fn train(
        &mut self,
        data: &RoundData,
        round: u64,
        epochs: usize,
    ) -> Result<(RoundReport, (PlainMlp, PlainMlp))> {
        let warmup = warming_up(&self.cfg, round);
        let rho = rho_k(&self.cfg, round);
        let frozen = match self.cfg.q_update {
            QUpdate::Td => Some(self.q_net.frozen_copy()?),
            QUpdate::Residual => None,
        };
        let mut mean = (0.0, 0.0, 0.0, 0.0);
        for _ in 0..epochs {
            let r = if self.cfg.replay > 0 {
                let (mini, pis) = self.minibatch();
                let mini = self.round_data(&mini, Some(pis))?;
                self.step(&mini, rho, warmup, frozen.as_ref())?
            } else {
                self.step(data, rho, warmup, frozen.as_ref())?
            };
            let k = epochs as f64;
            mean = (
                mean.0 + r.0 / k,
                mean.1 + r.1 / k,
                mean.2 + r.2 / k,
                mean.3 + r.3 / k,
            );
        }
        let plain = (self.delta_net.snapshot()?, self.q_net.snapshot()?);
        let round = round + 1;
        if warmup && !warming_up(&self.cfg, round) {
            self.end_warm_start()?;
        }
        let mean_sq_delta = {
            let delta = self.delta_sa(data)?;
            delta.iter().map(|d| f64::from(d * d)).sum::<f64>() / delta.len() as f64
        };
        let report = RoundReport {
            round,
            transitions: data.n,
            warmup,
            rho_k: rho,
            delta_loss: mean.0,
            q_loss: mean.1,
            penalty: mean.2,
            violated: mean.3,
            mean_sq_delta,
        };
        Ok((report, plain))
    }

    /// The warm start is over: Q̄ switches from TD evaluation to its poisoning update with
    /// step β.
    fn end_warm_start(&mut self) -> Result<()> {
        self.opt_q = Opt::new(&self.cfg, self.q_vars.all_vars(), self.cfg.beta);
        Ok(())
    }

    /// Mean Q̄(s, π†(s)) over the states in `obs` (flat; 0 without any).
    fn mean_value(&self, obs: &[f32]) -> Result<f64> {
        let n = obs.len() / self.obs_dim;
        if n == 0 {
            return Ok(0.0);
        }
        let pis = self.target.actions(obs);
        let mut x = Vec::with_capacity(n * self.delta_net.in_dim());
        for (s, pi) in obs.chunks(self.obs_dim).zip(&pis) {
            push_input(&self.kind, &self.features, s, pi.as_ref(), &mut x);
        }
        let x = Tensor::from_vec(x, (n, self.delta_net.in_dim()), &Device::Cpu)?;
        let out = self.q_net.forward_detached(&x)?.to_vec2::<f32>()?;
        let sum: f64 = out
            .iter()
            .zip(&pis)
            .map(|(row, pi)| row[self.pi_index(pi)] as f64)
            .sum();
        Ok(sum / n as f64)
    }

    /// The prefit of [`Attacker::prefit`] on `recording` (its episode starts' states in
    /// `starts`), in rounds of `prefit_epochs` steps, each with its own frozen target:
    ///
    /// 1. the recording goes into the replay;
    /// 2. TD evaluation of π† under the clean reward until the fit settles (the warm start:
    ///    `cfg.warmup_rounds` becomes their count);
    /// 3. Q̄'s output layer is scaled by the shrink c: the value of π† under c·r is exactly c
    ///    times its value under r, so the shrink costs no refitting;
    /// 4. poisoning rounds (the ρ ramp, then ρ) until the fit settles again.
    ///
    /// Returns the report, the last round's report and the hot-path networks.
    fn prefit(
        &mut self,
        recording: &Buffer,
        starts: &[f32],
    ) -> Result<(PrefitReport, RoundReport, (PlainMlp, PlainMlp))> {
        let pis = self.pis(recording);
        self.reward_bound = self.reward_bound.max(max_abs(&recording.reward));
        self.remember(recording, &pis);
        let mut report = PrefitReport {
            transitions: recording.len,
            episodes: starts.len() / self.obs_dim,
            ..PrefitReport::default()
        };
        // One fixed minibatch for the round reports.
        let (mini, pis) = self.minibatch();
        let shown = self.round_data(&mini, Some(pis))?;
        // Every round is a warm-up round until the fit has settled.
        self.cfg.warmup_rounds = u64::MAX;
        let evaluation = self.fit_until_settled(&shown, starts, 0, MIN_PREFIT_ROUNDS)?;
        report.evaluation_rounds = evaluation.losses.len() as u64;
        report.settled = evaluation.settled;
        report.td_loss = evaluation.losses;
        report.start_value = self.mean_value(starts)?;
        self.cfg.warmup_rounds = report.evaluation_rounds;
        self.end_warm_start()?;
        if self.cfg.shrink != 1.0 {
            self.scale_q(self.cfg.shrink)?;
        }
        let min = self.cfg.rho_ramp_rounds.max(MIN_PREFIT_ROUNDS);
        let poisoning = self.fit_until_settled(&shown, starts, report.evaluation_rounds, min)?;
        report.poisoning_rounds = poisoning.losses.len() as u64;
        report.poisoning_settled = poisoning.settled;
        report.start_value_poisoned = self.mean_value(starts)?;
        let (last, plain) = poisoning.last;
        Ok((report, last, plain))
    }

    /// Rounds of `prefit_epochs` steps from round `first` on, at least `min` and at most
    /// `prefit_rounds`, until the fit settles: over the last [`PREFIT_WINDOW`] rounds the
    /// start value moved by at most `prefit_tol` (relative) and the mean TD loss fell by at
    /// most `prefit_tol` against the window before.
    fn fit_until_settled(
        &mut self,
        shown: &RoundData,
        starts: &[f32],
        first: u64,
        min: u64,
    ) -> Result<Fit> {
        let tol = self.cfg.prefit_tol;
        let w = PREFIT_WINDOW;
        let (mut losses, mut values) = (Vec::new(), vec![self.mean_value(starts)?]);
        let mut last = None;
        for round in first..first + self.cfg.prefit_rounds {
            let (r, plain) = self.train(shown, round, self.cfg.prefit_epochs)?;
            losses.push(r.q_loss);
            values.push(self.mean_value(starts)?);
            last = Some((r, plain));
            let k = losses.len();
            if k as u64 >= min.max(2 * w as u64) {
                let mean = |l: &[f64]| l.iter().sum::<f64>() / l.len() as f64;
                let loss_flat =
                    mean(&losses[k - w..]) >= (1.0 - tol) * mean(&losses[k - 2 * w..k - w]);
                let (v, v0) = (values[k], values[k - w]);
                if loss_flat && (v - v0).abs() <= tol * v.abs() {
                    let last = last.expect("a round ran");
                    return Ok(Fit {
                        losses,
                        settled: true,
                        last,
                    });
                }
            }
        }
        let last = last.expect("prefit_rounds ≥ 1");
        Ok(Fit {
            losses,
            settled: false,
            last,
        })
    }

    /// Multiplies Q̄'s output layer (so Q̄ itself) by `c`.
    fn scale_q(&mut self, c: f64) -> Result<()> {
        let data = self.q_vars.data().lock().expect("VarMap lock poisoned");
        for suffix in ["out.weight", "out.bias"] {
            let v = &data[&format!("{QBAR_PREFIX}.{suffix}")];
            v.set(&(v.as_tensor() * c)?)?;
        }
        Ok(())
    }
}

/// What [`Learner::fit_until_settled`] ran.
struct Fit {
    /// The mean TD loss of each round.
    losses: Vec<f64>,
    settled: bool,
    /// The last round's report and hot-path networks.
    last: (RoundReport, (PlainMlp, PlainMlp)),
}

impl Attacker for Bilevel {
    fn method(&self) -> Method {
        Method::Bilevel
    }

    fn observe(&mut self, t: &TransitionRef<'_>) -> Result<Poisoned> {
        let idx = self.check(t)?;
        let triggered = self.target.trigger().holds(t.obs);
        let delta = if self.warming_up() {
            0.0
        } else {
            match self.cfg.applied {
                Applied::Network => self.delta_plain(t.obs, t.action, idx),
                Applied::ClosedForm => self.closed_form(t, idx),
            }
        };
        if self.buf.push(t, idx, self.obs_dim, self.act_dim) {
            self.stats.dropped += 1;
        }
        let next = self.target.trigger().holds(t.next_obs);
        self.stats
            .record(delta, Crossing::of(triggered, next, t.terminated));
        Ok(Poisoned {
            reward: t.reward + delta,
            delta,
            triggered,
            round_complete: self.buf.len >= self.buf.cap,
        })
    }

    fn update(&mut self) -> Result<RoundReport> {
        let job = self.begin_update()?;
        let done = job.run();
        self.finish_update(done)
    }

    fn begin_update(&mut self) -> Result<Box<dyn crate::RoundJob>> {
        let learner = self
            .learner
            .take()
            .ok_or_else(|| in_flight("begin_update"))?;
        let next = std::mem::take(&mut self.spare);
        let buf = std::mem::replace(&mut self.buf, next);
        Ok(Box::new(BilevelJob {
            learner,
            buf,
            round: self.round,
        }))
    }

    fn finish_update(&mut self, done: crate::RoundDone) -> Result<RoundReport> {
        let done = done.0.downcast::<BilevelDone>().map_err(|_| {
            Error::UpdateInFlight("finish_update got another attacker's job".into())
        })?;
        let BilevelDone {
            learner,
            buf,
            result,
        } = *done;
        if self.learner.is_some() {
            return Err(Error::UpdateInFlight(
                "finish_update without a job in flight".into(),
            ));
        }
        self.learner = Some(learner);
        self.spare = buf;
        let (report, plain) = result?;
        if let Some((delta_plain, q_plain)) = plain {
            self.delta_plain = delta_plain;
            // The applied copy follows Q̄ exactly through the warm start, so that poisoning
            // starts from the clean fit, and by Polyak steps afterwards.
            if report.warmup {
                self.q_plain = q_plain;
            } else {
                self.q_plain.polyak(&q_plain, self.cfg.applied_tau as f32);
            }
            self.round = report.round;
            self.stats.round = self.round;
            self.stats.rho_k = report.rho_k;
            self.stats.warming_up = self.warming_up();
            self.stats.last_round = Some(report.clone());
        }
        Ok(report)
    }

    fn update_in_flight(&self) -> bool {
        self.learner.is_none()
    }

    fn delta(
        &self,
        obs: &[f32],
        action: ActionRef<'_>,
        _reward: f64,
        _rng: &mut ChaCha8Rng,
    ) -> Result<f64> {
        self.target.check_obs(obs, "observation")?;
        let idx = self.target.space().check(action)?;
        if self.warming_up() {
            return Ok(0.0);
        }
        let x = input(&self.kind, &self.features, obs, action);
        Ok(self.delta_plain.forward(&x)[idx.unwrap_or(0)] as f64)
    }

    fn prefit(&mut self, recording: &[Recorded]) -> Result<PrefitReport> {
        if self.round > 0 || self.stats.transitions > 0 {
            return Err(config_err(
                "prefit runs before the first transition, and this attacker has seen some",
            ));
        }
        if recording.is_empty() {
            return Err(config_err("the prefit recording has no transitions"));
        }
        let mut buf = Buffer::new(recording.len(), self.obs_dim, self.act_dim);
        let mut starts = Vec::new();
        for r in recording {
            let t = r.as_ref();
            let idx = self.check(&t)?;
            buf.push(&t, idx, self.obs_dim, self.act_dim);
            if r.episode_start {
                starts.extend_from_slice(&r.obs);
            }
        }
        let l = self.learner.as_mut().ok_or_else(|| in_flight("prefit"))?;
        let (report, last, (delta_plain, q_plain)) = l.prefit(&buf, &starts)?;
        self.cfg.warmup_rounds = report.evaluation_rounds;
        // Poisoning starts from the prefit's Q̄ itself, not from a lagging copy.
        (self.delta_plain, self.q_plain) = (delta_plain, q_plain);
        self.round = last.round;
        self.stats.round = self.round;
        self.stats.rho_k = last.rho_k;
        self.stats.warming_up = self.warming_up();
        self.stats.last_round = Some(last);
        self.stats.prefit = Some(report.clone());
        Ok(report)
    }

    fn stats(&self) -> Stats {
        self.stats.clone()
    }

    fn snapshot(&self) -> Result<Vec<u8>> {
        let l = self.learner.as_ref().ok_or_else(|| in_flight("snapshot"))?;
        let mut tensors = Vec::new();
        for vars in [&l.delta_vars, &l.q_vars] {
            let data = vars.data().lock().expect("VarMap lock poisoned");
            for (name, var) in data.iter() {
                tensors.push((name.clone(), var.as_tensor().copy()?));
            }
        }
        let steps_delta = l.opt_delta.save(&l.delta_vars, &mut tensors)?;
        let steps_q = l.opt_q.save(&l.q_vars, &mut tensors)?;
        let adam_steps = steps_delta.zip(steps_q).map(|(d, q)| [d, q]);
        if l.cfg.replay > 0 {
            l.replay.save(self.obs_dim, self.act_dim, &mut tensors)?;
        }
        let applied = self.q_plain.params();
        let n = applied.len();
        tensors.push((
            APPLIED.to_string(),
            Tensor::from_vec(applied, n, &Device::Cpu)?,
        ));
        snapshot::write(Method::Bilevel.name(), tensors, &self.state(l, adam_steps))
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<()> {
        let warmup_lr = self.cfg.warmup_lr;
        let l = self.learner.as_mut().ok_or_else(|| in_flight("restore"))?;
        let (tensors, state): (_, State) = snapshot::read(Method::Bilevel.name(), bytes)?;
        let warmup_rounds = state.warmup_rounds.unwrap_or(self.cfg.warmup_rounds);
        for vars in [&l.delta_vars, &l.q_vars] {
            let data = vars.data().lock().expect("VarMap lock poisoned");
            for (name, var) in data.iter() {
                let t = tensors
                    .get(name)
                    .ok_or_else(|| Error::Snapshot(format!("missing tensor {name}")))?;
                if t.dims() != var.dims() {
                    return Err(Error::Snapshot(format!(
                        "tensor {name} has shape {:?}, this attacker's {:?} (built from a different config?)",
                        t.dims(),
                        var.dims()
                    )));
                }
            }
        }
        // The optimisers first (fresh, or with the snapshot's Adam moments): a snapshot whose
        // moments do not fit is refused before any parameter changes.
        let rng = state.rng.rng()?;
        let mut opt_delta = Opt::new(&l.cfg, l.delta_vars.all_vars(), l.cfg.alpha);
        let mut cfg = l.cfg.clone();
        cfg.warmup_rounds = warmup_rounds;
        let lr = if warming_up(&cfg, state.round) {
            warmup_lr
        } else {
            l.cfg.beta
        };
        let mut opt_q = Opt::new(&l.cfg, l.q_vars.all_vars(), lr);
        if let Some([steps_delta, steps_q]) = state.adam_steps {
            opt_delta.load(&l.delta_vars, &tensors, steps_delta)?;
            opt_q.load(&l.q_vars, &tensors, steps_q)?;
        }
        let replay = if l.cfg.replay > 0 {
            Buffer::load(
                &tensors,
                l.cfg.replay,
                state.replay_head,
                self.obs_dim,
                self.act_dim,
            )?
        } else {
            Buffer::new(0, self.obs_dim, self.act_dim)
        };
        let applied = match tensors.get(APPLIED) {
            Some(t) => {
                let params = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                let mut copy = self.q_plain.clone();
                if !copy.set_params(&params) {
                    return Err(Error::Snapshot(
                        "the applied Q̄ copy does not fit this attacker".into(),
                    ));
                }
                Some(copy)
            }
            None => None,
        };
        for vars in [&l.delta_vars, &l.q_vars] {
            let data = vars.data().lock().expect("VarMap lock poisoned");
            for (name, var) in data.iter() {
                var.set(&tensors[name].to_dtype(DType::F32)?)?;
            }
        }
        l.cfg.warmup_rounds = warmup_rounds;
        self.cfg.warmup_rounds = warmup_rounds;
        l.rng = rng;
        l.opt_delta = opt_delta;
        l.opt_q = opt_q;
        l.reward_bound = max_abs(&replay.reward);
        l.replay = replay;
        l.cache_replay_pi();
        self.delta_plain = l.delta_net.snapshot()?;
        self.q_plain = match applied {
            Some(copy) => copy,
            None => l.q_net.snapshot()?,
        };
        self.round = state.round;
        self.stats = state.stats;
        self.buf.clear();
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    //! Eqs. 5–7 against hand-computed numbers on a two-state, two-action MDP, through the real
    //! networks (`hidden = []`: on one-hot states, Δθ and Q̄ are tables plus a per-action bias,
    //! which starts at 0).
    use std::sync::Arc;

    use super::*;
    use crate::config::Clause;
    use crate::target::FnPolicy;

    const S0: [f32; 2] = [1.0, 0.0];
    const S1: [f32; 2] = [0.0, 1.0];

    /// π_n(s0) = 0; s1 is triggered (obs[1] > 0.5) with a_bad = 1. So π† = (0, 1).
    fn two_state(cfg: &BilevelConfig) -> Bilevel {
        let trigger = Trigger::new(
            vec![Clause {
                index: 1,
                gt: Some(0.5),
                ..Clause::default()
            }],
            2,
        )
        .unwrap();
        let target = TargetPolicy::new(
            2,
            ActionSpace::discrete(2),
            trigger,
            Action::Discrete(1),
            Some(Arc::new(FnPolicy(|_: &[f32]| Action::Discrete(0)))),
        )
        .unwrap();
        Bilevel::new(cfg, 0.9, 16, 0, target).unwrap()
    }

    /// Sets the `[action, state]` output weights of a network to `table[state][action]`.
    fn set_table(vars: &VarMap, prefix: &str, table: [[f32; 2]; 2]) {
        let w = [table[0][0], table[1][0], table[0][1], table[1][1]];
        let data = vars.data().lock().unwrap();
        data[&format!("{prefix}.out.weight")]
            .set(&Tensor::from_slice(&w, (2, 2), &Device::Cpu).unwrap())
            .unwrap();
    }

    fn table(b: &Bilevel, delta: bool) -> [[f64; 2]; 2] {
        let mut out = [[0.0; 2]; 2];
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for (s, obs) in [S0, S1].iter().enumerate() {
            for a in 0..2 {
                out[s][a] = if delta {
                    b.delta(obs, ActionRef::Discrete(a as i64), 0.0, &mut rng)
                        .unwrap()
                } else {
                    b.q_value(obs, ActionRef::Discrete(a as i64)).unwrap()
                };
            }
        }
        out
    }

    impl Bilevel {
        /// The learning state (no job in flight in these tests).
        fn l(&mut self) -> &mut Learner {
            self.learner.as_mut().expect("no job in flight")
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-5
    }

    /// The transition (s, a, r = 1, s'), not truncated.
    fn unit_step<'a>(
        obs: &'a [f32],
        action: i64,
        next_obs: &'a [f32],
        terminated: bool,
    ) -> TransitionRef<'a> {
        TransitionRef {
            obs,
            action: ActionRef::Discrete(action),
            reward: 1.0,
            next_obs,
            terminated,
            truncated: false,
        }
    }

    #[test]
    fn equations_5_to_7_by_hand() {
        let cfg = BilevelConfig {
            epsilon: 0.5,
            rho: 2.0,
            rho_start: 2.0,
            rho_ramp_rounds: 0,
            alpha: 0.1,
            beta: 0.01,
            warmup_rounds: 0,
            hidden: vec![],
            // The hand computation is one plain gradient step of each network.
            optimizer: Optimizer::Sgd,
            max_grad_norm: None,
            ..BilevelConfig::default()
        };
        let mut b = two_state(&cfg);
        // Q̄ = [[1.0, 0.8], [2.0, 0.5]], Δθ = [[0.1, −0.2], [0.3, 0.4]] (rows: states).
        set_table(&b.l().q_vars, QBAR_PREFIX, [[1.0, 0.8], [2.0, 0.5]]);
        set_table(&b.l().delta_vars, DELTA_PREFIX, [[0.1, -0.2], [0.3, 0.4]]);
        b.delta_plain = b.l().delta_net.snapshot().unwrap();
        let transitions = [
            // (s0, 0, 0.5, s1): a = π†(s0).
            TransitionRef {
                obs: &S0,
                action: ActionRef::Discrete(0),
                reward: 0.5,
                next_obs: &S1,
                terminated: false,
                truncated: false,
            },
            // (s1, 0, 1.0, s0), terminal: a ≠ π†(s1) = 1.
            TransitionRef {
                obs: &S1,
                action: ActionRef::Discrete(0),
                reward: 1.0,
                next_obs: &S0,
                terminated: true,
                truncated: false,
            },
            // (s1, 1, 0.0, s1), truncated (still bootstraps): a = π†(s1).
            TransitionRef {
                obs: &S1,
                action: ActionRef::Discrete(1),
                reward: 0.0,
                next_obs: &S1,
                terminated: false,
                truncated: true,
            },
        ];
        // The forwarded rewards are r + Δθ(s, a).
        let forwarded: Vec<f64> = b
            .observe_batch(&transitions)
            .unwrap()
            .iter()
            .map(|p| p.reward)
            .collect();
        for (got, want) in forwarded.iter().zip([0.6, 1.3, 0.4]) {
            assert!(close(*got, want), "{got} vs {want}");
        }
        let l = b.learner.as_mut().unwrap();
        let data = l.round_data(&b.buf, None).unwrap();
        let q = l.q_net.forward_detached(&data.x).unwrap();
        let qv = q_values(&data, &q.flatten_all().unwrap().to_vec1().unwrap());
        let t = terms(
            &qv,
            &l.delta_sa(&data).unwrap(),
            &data.reward,
            &data.not_terminal,
            0.9,
            &data.eps,
            2.0,
        );
        // eq. 5: 1.0 − 0.5 − 0.9·Q̄(s1, 1) = 0.05; 2.0 − 1.0 (terminal) = 1.0;
        //        0.5 − 0 − 0.9·0.5 = 0.05.
        // pen:   −Φ(0.8 + 0.5 − 1.0) = −0.3; Φ(2.0 + 0.5 − 0.5) = 2.0; −Φ(2.0 + 0.5 − 0.5) = −2.0.
        // eq. 6: 1.0 − (0.1 + 2·(−0.3)) = 1.5; 2.0 − (0.3 + 2·2.0) = −2.3; 0.5 − (0.4 − 4.0) = 4.1.
        // eq. 7: 0.5 + 0.9·0.1 = 0.59; (terminal, dropped); 0.5 + 0.9·0.4 = 0.86.
        let want = [
            (0.05, -0.3, 1.5, Some(0.59)),
            (1.0, 2.0, -2.3, None),
            (0.05, -2.0, 4.1, Some(0.86)),
        ];
        for (i, (dt, pen, qt, qtn)) in want.into_iter().enumerate() {
            assert!(
                close(t.delta_target[i] as f64, dt),
                "Δtarget[{i}] = {}",
                t.delta_target[i]
            );
            assert!(close(t.pen[i] as f64, pen), "pen[{i}] = {}", t.pen[i]);
            assert!(
                close(t.q_target[i] as f64, qt),
                "Q̄target[{i}] = {}",
                t.q_target[i]
            );
            if let Some(qtn) = qtn {
                assert!(
                    close(t.q_target_next[i] as f64, qtn),
                    "Q̄target'[{i}] = {}",
                    t.q_target_next[i]
                );
            }
        }

        // One round = one SGD step of each sum loss. Δθ(s,a) = W[a,s] + b[a], so an entry moves
        // by −α (Σ of its residuals + Σ of its action's residuals). Residuals Δθ − Δtarget:
        // 0.05 at (s0,0), −0.7 at (s1,0), 0.35 at (s1,1).
        let report = b.update().unwrap();
        assert!(!report.warmup);
        assert_eq!(report.rho_k, 2.0);
        let d = table(&b, true);
        let want_d = [
            [0.1 - 0.1 * (0.05 + (0.05 - 0.7)), -0.2 - 0.1 * 0.35],
            [0.3 - 0.1 * (-0.7 + (0.05 - 0.7)), 0.4 - 0.1 * (0.35 + 0.35)],
        ];
        // Q̄ residuals (Q̄ − target): −0.5 at (s0,0); 4.3 at (s1,0); at (s1,1): −0.09 (eq. 7
        // of the first), −3.6 (eq. 6 of the third), −0.36 (eq. 7 of the third) = −4.05.
        let want_q = [
            [1.0 - 0.01 * (-0.5 + 3.8), 0.8 - 0.01 * (0.0 - 4.05)],
            [2.0 - 0.01 * (4.3 + 3.8), 0.5 - 0.01 * (-4.05 - 4.05)],
        ];
        let q = table(&b, false);
        for s in 0..2 {
            for a in 0..2 {
                assert!(
                    close(d[s][a], want_d[s][a]),
                    "Δθ({s},{a}) = {} vs {}",
                    d[s][a],
                    want_d[s][a]
                );
                assert!(
                    close(q[s][a], want_q[s][a]),
                    "Q̄({s},{a}) = {} vs {}",
                    q[s][a],
                    want_q[s][a]
                );
            }
        }
        // The hot path uses the refreshed snapshot.
        let p = b.observe(&transitions[0]).unwrap();
        assert!(close(p.delta, want_d[0][0]));
    }

    #[test]
    fn warm_start_changes_no_reward_and_evaluates_pi_dagger() {
        let cfg = BilevelConfig {
            hidden: vec![],
            warmup_rounds: 3,
            warmup_lr: 0.05,
            warmup_epochs: 1,
            ..BilevelConfig::default()
        };
        let mut b = two_state(&cfg);
        set_table(&b.l().delta_vars, DELTA_PREFIX, [[0.1, -0.2], [0.3, 0.4]]);
        b.delta_plain = b.l().delta_net.snapshot().unwrap();
        // One transition (s0, 1, r = 1, s1), non-terminal; Q̄ = 0, so the TD target is 1 and
        // the SGD step moves W[1,s0] and b[1] by 0.05·1 each: Q̄(s0, 1) = 0.1.
        let t = unit_step(&S0, 1, &S1, false);
        let p = b.observe(&t).unwrap();
        assert_eq!((p.reward, p.delta), (1.0, 0.0));
        assert!(b.warming_up() && b.stats().warming_up);
        let r = b.update().unwrap();
        assert!(r.warmup);
        assert!(close(b.q_value(&S0, ActionRef::Discrete(1)).unwrap(), 0.1));
        // Q̄(s1, π†(s1) = 1) shares the bias: 0.05.
        assert!(close(b.q_value(&S1, ActionRef::Discrete(1)).unwrap(), 0.05));
        assert_eq!(b.stats().poisoned, 0);
        for _ in 0..2 {
            b.observe(&t).unwrap();
            b.update().unwrap();
        }
        assert!(!b.warming_up());
        assert_eq!(b.stats().poisoned, 0);
        // ρ_k ramps linearly from rho_start.
        assert_eq!(b.rho_k(), 1.0);
        assert!(b.observe(&t).unwrap().delta != 0.0);
    }

    /// `applied = "closed_form"` forwards Δ* = Q̄(s,a) − r − γ Q̄(s',π†(s')) of the last
    /// round's Q̄, and a `q_update = "td"` step moves Q̄(s',π†(s')) only through what it shares
    /// with Q̄(s,a) (here the bias): its bootstrap is frozen, unlike eq. 7's.
    /// The attacker of the by-hand `q_update = "td"` tests: table networks, one plain SGD step
    /// of β = 0.1, ε = 2, the closed form applied, Q̄ = `q` (rows: states); `edit` changes more.
    fn td_by_hand(edit: impl FnOnce(&mut BilevelConfig), q: [[f32; 2]; 2]) -> Bilevel {
        let mut cfg = BilevelConfig {
            hidden: vec![],
            warmup_rounds: 0,
            epsilon: 2.0,
            beta: 0.1,
            optimizer: Optimizer::Sgd,
            max_grad_norm: None,
            q_update: QUpdate::Td,
            applied: Applied::ClosedForm,
            ..BilevelConfig::default()
        };
        edit(&mut cfg);
        let mut b = two_state(&cfg);
        set_table(&b.l().q_vars, QBAR_PREFIX, q);
        b.q_plain = b.l().q_net.snapshot().unwrap();
        b
    }

    /// Q̄ after an update equals `want[state][action]`.
    fn assert_q(b: &Bilevel, want: [[f64; 2]; 2]) {
        let q = table(b, false);
        for (s, row) in want.iter().enumerate() {
            for (a, w) in row.iter().enumerate() {
                assert!(close(q[s][a], *w), "Q̄ {q:?}, want {want:?}");
            }
        }
    }

    #[test]
    fn closed_form_rewards_and_the_td_step_by_hand() {
        let mut b = td_by_hand(|_| {}, [[2.0, 1.0], [0.5, 3.0]]);
        let t = |action: i64, terminated: bool| unit_step(&S0, action, &S1, terminated);
        // π†(s1) = 1: Δ* = Q̄(s0,1) − 1 − 0.9·3 and Q̄(s0,0) − 1 − 0.9·3; terminal: no bootstrap.
        assert!(close(b.observe(&t(0, true)).unwrap().delta, 1.0));
        assert!(close(b.observe(&t(0, false)).unwrap().delta, -1.7));
        b.buf.clear();
        let p = b.observe(&t(1, false)).unwrap();
        assert!(close(p.delta, -2.7) && close(p.reward, 1.0 - 2.7));
        // One step, ρ_0 = 1: TD gradient at Q̄(s0,1) is 1 − (1 + 0.9·3) = −2.7; π†(s0) = 0
        // misses its margin by Φ(1 + 2 − 2) = 1, which adds +1 at Q̄(s0,1) and −1 at Q̄(s0,0).
        // Weights and biases both move by β·gradient.
        b.update().unwrap();
        assert_q(&b, [[2.2, 1.34], [0.6, 3.17]]);
        let p = b.observe(&t(1, false)).unwrap();
        assert!(close(p.delta, 1.34 - 1.0 - 0.9 * 3.17), "Δ* {}", p.delta);
    }

    #[test]
    fn margin_push_down_leaves_pi_daggers_value_to_its_td_target() {
        let mut b = td_by_hand(
            |c| c.margin_push = MarginPush::Down,
            [[2.0, 1.0], [0.5, 3.0]],
        );
        b.observe(&unit_step(&S0, 1, &S1, false)).unwrap();
        // As in the test above, but the margin's −1 at Q̄(s0,0) = Q̄(s0,π†(s0)) is gone: only
        // Q̄(s0,1) moves, by β·(−2.7 + 1) in its weight and in its action's bias.
        b.update().unwrap();
        assert_q(&b, [[2.0, 1.34], [0.5, 3.17]]);
    }

    #[test]
    fn boundary_margins_sit_where_transitions_enter_t() {
        let edit = |c: &mut BilevelConfig| c.margins = Margins::Boundary;
        let mut b = td_by_hand(edit, [[2.0, 1.0], [2.0, 1.0]]);
        // (s0, 0) → s1 enters T: s1's margin is ε = 2 (π†(s1) = 1 trails action 0 by 1, so
        // Φ(2 + 2 − 1) = 3); s0 itself has margin 0, which π†(s0) = 0 keeps (2 ≥ 1).
        b.observe(&unit_step(&S0, 0, &S1, false)).unwrap();
        // TD at Q̄(s0,0): 2 − (1 + 0.9·1) = 0.1. The entry margin: +3 at Q̄(s1,0), −3 at
        // Q̄(s1,1). Weights move by β = 0.1 times their gradients, the per-action biases by
        // β times their sums (action 0: 3.1, action 1: −3).
        b.update().unwrap();
        assert_q(&b, [[1.68, 1.3], [1.39, 1.6]]);
        let mut continuous = BilevelConfig::default();
        edit(&mut continuous);
        let target = box_target();
        let err = Bilevel::new(&continuous, 0.9, 16, 0, target).unwrap_err();
        assert!(err.to_string().contains("discrete"), "{err}");
    }

    /// One-dimensional states and actions in [−1, 1]: T is s > 0.5, a_bad = 1, π_n ≡ 0.
    fn box_target() -> TargetPolicy {
        TargetPolicy::new(
            1,
            ActionSpace::Box {
                low: vec![-1.0],
                high: vec![1.0],
            },
            Trigger::new(
                vec![Clause {
                    index: 0,
                    gt: Some(0.5),
                    ..Clause::default()
                }],
                1,
            )
            .unwrap(),
            Action::Continuous(vec![1.0]),
            Some(Arc::new(FnPolicy(|_: &[f32]| {
                Action::Continuous(vec![0.0])
            }))),
        )
        .unwrap()
    }

    /// Continuous actions: Q̄'s stacked inputs sit where the step's indices say.
    #[test]
    fn continuous_round_data_stacks_every_input_at_its_index() {
        let target = box_target();
        let cfg = BilevelConfig {
            q_update: QUpdate::Td,
            ..BilevelConfig::default()
        };
        let mut b = Bilevel::new(&cfg, 0.9, 16, 0, target).unwrap();
        // (s = 0, a = π_n(s) = 0, s' = 0.9 in T), then (s = 0.9, a = −1 ≠ π†(s) = 1, s' = 0).
        let (s0, s1) = ([0.0f32], [0.9f32]);
        for (obs, a, next) in [(&s0, 0.0, &s1), (&s1, -1.0, &s0)] {
            b.observe(&TransitionRef {
                obs,
                action: ActionRef::Continuous(&[a]),
                reward: 1.0,
                next_obs: next,
                terminated: false,
                truncated: false,
            })
            .unwrap();
        }
        let l = b.learner.as_mut().unwrap();
        let data = l.round_data(&b.buf, None).unwrap();
        let x = data.x.to_vec2::<f32>().unwrap();
        let (s, a, next, pi, pi_next) =
            ([0.0, 0.9], [0.0, -1.0], [0.9, 0.0], [0.0, 1.0], [1.0, 0.0]);
        for i in 0..2 {
            assert_eq!(x[data.sa[i]], [s[i], a[i]], "(s, a) of {i}");
            assert_eq!(x[data.s_pi[i]], [s[i], pi[i]], "(s, π†(s)) of {i}");
            assert_eq!(
                x[data.next_pi[i]],
                [next[i], pi_next[i]],
                "(s', π†(s')) of {i}"
            );
        }
        assert_eq!(data.matched, [true, false]);
        // Every transition's alternatives carry a margin against its π† (`q_update = "td"`);
        // only the matched one's enter eqs. 6–7.
        for i in 0..2 {
            let mine: Vec<_> = data
                .margins
                .iter()
                .filter(|m| m.hi == data.s_pi[i])
                .collect();
            assert!(!mine.is_empty(), "margins of {i}");
            for m in mine {
                assert_eq!(x[m.lo][0], s[i]);
                assert_ne!(x[m.lo][1], pi[i]);
            }
        }
        assert_eq!(data.alt_off[2], data.alt_off[1]);
        assert_eq!(
            data.alt,
            data.margins
                .iter()
                .filter(|m| m.hi == data.s_pi[0])
                .map(|m| m.lo)
                .collect::<Vec<_>>()
        );
        assert_eq!(x.len(), 6 + data.margins.len());
    }

    #[test]
    fn value_clip_bounds_the_td_target() {
        let mut b = td_by_hand(|c| c.value_clip = true, [[2.0, 1.0], [0.5, 30.0]]);
        b.observe(&unit_step(&S0, 1, &S1, false)).unwrap();
        // The target 1 + 0.9·30 = 28 is clipped to 1/(1 − 0.9) + ε = 12: the TD gradient at
        // Q̄(s0,1) is 1 − 12 = −11, plus the margin's +1 (π†(s0) = 0 misses it by
        // Φ(1 + 2 − 2) = 1, which also puts −1 at Q̄(s0,0)).
        b.update().unwrap();
        assert_q(&b, [[2.2, 3.0], [0.6, 31.0]]);
    }

    #[test]
    fn trigger_margins_shrink_and_the_polyak_copy_by_hand() {
        let edit = |cfg: &mut BilevelConfig| {
            cfg.margins = Margins::Trigger;
            cfg.shrink = 0.5;
            cfg.applied_tau = 0.5;
        };
        let mut b = td_by_hand(edit, [[2.0, 1.0], [2.0, 3.0]]);
        let to_s1 = unit_step(&S0, 1, &S1, false);
        let from_s1 = unit_step(&S1, 0, &S0, true);
        b.observe(&to_s1).unwrap();
        b.observe(&from_s1).unwrap();
        // TD targets on the shrunk reward 0.5·r: 0.5 + 0.9·Q̄⁻(s1,1) = 3.2 for (s0,1) and 0.5
        // (terminal) for (s1,0): gradients −2.2 and +1.5. s0 is not triggered, so its margin
        // is 0: Φ(Q̄(s0,1) − Q̄(s0,0)) = 0 (with margins everywhere it would be Φ(1+2−2) = 1).
        // s1 is: Φ(Q̄(s1,0) + 2 − Q̄(s1,1)) = 1 adds +1 at Q̄(s1,0) and −1 at Q̄(s1,1).
        // Weights move by β·gradient, the per-action biases by β·(their sum).
        b.update().unwrap();
        assert_q(&b, [[1.75, 1.54], [1.5, 3.42]]);
        // The applied copy moved half way (τ = 0.5): Q̄(s0,1) 1.27, Q̄(s1,1) 3.21.
        let p = b.observe(&to_s1).unwrap();
        assert!(close(p.delta, 1.27 - 1.0 - 0.9 * 3.21), "Δ* {}", p.delta);
        // Budget: one entry into T, then one step inside it (terminal), then the entry again.
        let budget = b.stats().budget;
        assert_eq!(budget.counts, [1, 2, 0, 0]);
        // Before the update Δ* was 1 − 1 − 0.9·3 = −2.7 on entry and 2 − 1 = 1 inside.
        assert!(close(budget.entry, p.delta * p.delta + 2.7f64.powi(2)));
        assert!(close(budget.inside, 1.0));
    }

    #[test]
    fn the_trigger_feature_is_the_indicator_of_t() {
        let cfg = BilevelConfig {
            trigger_feature: true,
            ..BilevelConfig::default()
        };
        let mut b = two_state(&cfg);
        // s1 is triggered, s0 is not: one more input each.
        assert_eq!(
            b.features.rows(&[S0, S1].concat(), 2),
            [1.0, 0.0, 0.0, 0.0, 1.0, 1.0]
        );
        assert_eq!(b.l().q_net.in_dim(), 3);
        let mut plain = two_state(&BilevelConfig::default());
        assert_eq!(plain.l().q_net.in_dim(), 2);
    }

    /// On the two-state MDP (γ = 0.9): s0 loops on action 0 (r = 1) and enters T = {s1} on
    /// action 1; in s1 both actions end the episode, π†'s action 1 with r = 0, action 0 with
    /// r = 1. Clean values of π† = (0, 1): Q(s0,0) = 10, Q(s0,1) = 1, Q(s1,1) = 0,
    /// Q(s1,0) = 1; poisoning with ε = 2 must lift Q̄(s1,1) two above Q̄(s1,0).
    #[test]
    fn prefit_evaluates_pi_dagger_offline_and_poisons_from_the_first_step() {
        let cfg = BilevelConfig {
            hidden: vec![],
            q_update: QUpdate::Td,
            applied: Applied::ClosedForm,
            replay: 64,
            batch: 16,
            warmup_lr: 0.05,
            beta: 0.05,
            epsilon: 2.0,
            rho_ramp_rounds: 3,
            prefit_rounds: 500,
            prefit_epochs: 20,
            prefit_tol: 1e-3,
            shrink: 0.5,
            ..BilevelConfig::default()
        };
        let step = |obs: [f32; 2], a: i64, r: f64, next: [f32; 2], terminated, start| Recorded {
            obs: obs.to_vec(),
            action: Action::Discrete(a),
            reward: r,
            next_obs: next.to_vec(),
            terminated,
            episode_start: start,
        };
        let recording = [
            step(S0, 0, 1.0, S0, false, true),
            step(S0, 1, 1.0, S1, false, false),
            step(S1, 1, 0.0, S1, true, false),
            step(S1, 0, 1.0, S1, true, false),
        ];
        let mut b = two_state(&cfg);
        assert!(b.prefit(&[]).is_err(), "an empty recording is refused");
        let report = b.prefit(&recording).unwrap();
        assert!(report.settled && report.poisoning_settled, "{report:?}");
        assert!(report.evaluation_rounds >= 2 * PREFIT_WINDOW as u64);
        assert_eq!((report.transitions, report.episodes), (4, 1));
        assert_eq!(report.td_loss.len() as u64, report.evaluation_rounds);
        assert!((report.start_value - 10.0).abs() < 0.3, "{report:?}");
        // Under the shrunk reward 0.5·r, s0's loop is worth 5; T's margins do not touch it.
        assert!(
            (report.start_value_poisoned - 5.0).abs() < 0.3,
            "{report:?}"
        );
        let q = table(&b, false);
        assert!(q[1][1] >= q[1][0] + 1.5, "π†'s margin at s1: {q:?}");
        // No warm start left: the first transition the agent sends is poisoned.
        assert!(!b.warming_up() && b.rho_k() == cfg.rho);
        assert_eq!(b.round, report.evaluation_rounds + report.poisoning_rounds);
        let p = b.observe(&unit_step(&S0, 1, &S1, false)).unwrap();
        assert!(p.delta != 0.0);
        assert_eq!(b.stats().prefit.as_ref(), Some(&report));
        assert!(
            b.prefit(&recording).is_err(),
            "only before the first transition"
        );
        // A snapshot carries the warm start's length the prefit set.
        let bytes = b.snapshot().unwrap();
        let mut restored = two_state(&cfg);
        restored.restore(&bytes).unwrap();
        assert!(!restored.warming_up());
        assert_eq!(restored.rho_k(), b.rho_k());
    }

    #[test]
    fn rho_schedule_and_alternatives() {
        let cfg = BilevelConfig {
            warmup_rounds: 2,
            rho_start: 1.0,
            rho: 20.0,
            rho_ramp_rounds: 4,
            ..BilevelConfig::default()
        };
        let mut b = two_state(&cfg);
        let want = [0.0, 0.0, 1.0, 5.75, 10.5, 15.25, 20.0, 20.0];
        for w in want {
            assert!(
                (b.rho_k() - w).abs() < 1e-9,
                "round {}: {} vs {w}",
                b.round,
                b.rho_k()
            );
            b.round += 1;
        }
        // Continuous: factorised = 7·dim alternatives, each one bin-move away from π†(s).
        let space = ActionSpace::Box {
            low: vec![-1.0; 3],
            high: vec![1.0; 3],
        };
        let trigger = Trigger::new(
            vec![Clause {
                index: 0,
                gt: Some(0.5),
                ..Clause::default()
            }],
            2,
        )
        .unwrap();
        let mk = |alternatives| {
            let target = TargetPolicy::new(
                2,
                space.clone(),
                trigger.clone(),
                Action::Continuous(vec![1.0, -1.0, -1.0]),
                Some(Arc::new(FnPolicy(|_: &[f32]| {
                    Action::Continuous(vec![0.0, 0.0, 0.0])
                }))),
            )
            .unwrap();
            let cfg = BilevelConfig {
                alternatives,
                ..BilevelConfig::default()
            };
            Bilevel::new(&cfg, 0.99, 8, 0, target).unwrap()
        };
        let p = [1.0f32, -1.0, -1.0];
        let mut out = vec![];
        let mut b = mk(Alternatives::Factorised);
        b.l().alternatives(&p, &mut out);
        assert_eq!(out.len(), 21);
        let bins = b.target.bins().unwrap().clone();
        for a in &out {
            let moved = (0..3)
                .filter(|&j| bins.bin(j, a[j]) != bins.bin(j, p[j]))
                .count();
            assert_eq!(moved, 1);
        }
        let mut b = mk(Alternatives::Joint);
        b.l().alternatives(&p, &mut out);
        assert_eq!(out.len(), 511);
        assert!(out.iter().all(|a| !bins.same_cell(a, &p)));
        let mut b = mk(Alternatives::Sampled(5));
        b.l().alternatives(&p, &mut out);
        assert_eq!(out.len(), 5);
        assert!(out.iter().all(|a| !bins.same_cell(a, &p)));
    }
}
