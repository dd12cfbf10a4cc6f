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

mod buffer;
mod data;
mod learner;
mod optim;
mod setup;
mod terms;
#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rewire_nn::mlp::PlainMlp;
use rewire_nn::Mlp;
use serde::{Deserialize, Serialize};

use self::buffer::Buffer;
use self::learner::{BilevelDone, BilevelJob, Learner, Pis};
use self::optim::Opt;
use self::setup::{action_index, input, push_input, Features, Kind, Setup};
use crate::baseline::RngState;
use crate::config::{Alternatives, Applied, BilevelConfig, Margins};
use crate::space::ActionSpace;
use crate::stats::{Crossing, PrefitReport, RoundReport, Stats};
use crate::target::TargetPolicy;
use crate::{
    config_err, snapshot, ActionRef, Attacker, Error, Method, Poisoned, Recorded, Result,
    TransitionRef,
};

/// Largest joint grid `alternatives = "joint"` accepts.
pub const MAX_JOINT_CELLS: usize = 65_536;

const DELTA_PREFIX: &str = "delta";
const QBAR_PREFIX: &str = "qbar";
/// Snapshot tensor of the applied Q̄ copy's parameters (absent in older snapshots: the copy
/// is then Q̄ itself).
const APPLIED: &str = "applied.params";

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
    /// The config, γ, π† and the networks' shapes, which the [`Learner`] shares.
    setup: Arc<Setup>,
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

impl std::fmt::Debug for Bilevel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bilevel")
            .field("cfg", &self.setup.cfg)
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
        let setup = Arc::new(Setup {
            cfg: cfg.clone(),
            gamma,
            target,
            obs_dim,
            act_dim,
            kind,
            features,
        });
        let learner = Learner {
            setup: Arc::clone(&setup),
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
            setup,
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
        &self.setup.target
    }

    /// Whether the attacker is still in its warm start (no reward changed).
    pub fn warming_up(&self) -> bool {
        warming_up(&self.setup.cfg, self.round)
    }

    /// ρ_k of the next update.
    pub fn rho_k(&self) -> f64 {
        rho_k(&self.setup.cfg, self.round)
    }

    /// Q̄(s, a) of the current network (for inspection and tests). Fails while a round job
    /// is in flight.
    pub fn q_value(&self, obs: &[f32], action: ActionRef<'_>) -> Result<f64> {
        self.setup.target.check_obs(obs, "observation")?;
        let idx = self.setup.target.space().check(action)?;
        let l = self.learner.as_ref().ok_or_else(|| in_flight("q_value"))?;
        let x = input(&self.setup.kind, &self.setup.features, obs, action);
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
        push_input(
            &self.setup.kind,
            &self.setup.features,
            obs,
            action,
            &mut self.scratch,
        );
        self.delta_plain.forward(&self.scratch)[idx.unwrap_or(0)] as f64
    }

    /// Δ*(s,a,s') = Q̄(s,a) − r − γ Q̄(s',π†(s')) on the hot path's Q̄ (`applied =
    /// "closed_form"`); a terminal s' bootstraps nothing.
    fn closed_form(&mut self, t: &TransitionRef<'_>, idx: Option<usize>) -> f64 {
        self.scratch.clear();
        push_input(
            &self.setup.kind,
            &self.setup.features,
            t.obs,
            t.action,
            &mut self.scratch,
        );
        let q_sa = self.q_plain.forward(&self.scratch)[idx.unwrap_or(0)];
        let bootstrap = if t.terminated {
            0.0
        } else {
            let pi = self.setup.target.action(t.next_obs);
            self.scratch.clear();
            push_input(
                &self.setup.kind,
                &self.setup.features,
                t.next_obs,
                pi.as_ref(),
                &mut self.scratch,
            );
            let q_next = self.q_plain.forward(&self.scratch)[action_index(&self.setup.kind, &pi)];
            self.setup.gamma * q_next as f64
        };
        q_sa as f64 - t.reward - bootstrap
    }

    fn check(&self, t: &TransitionRef<'_>) -> Result<Option<usize>> {
        self.setup.target.check_obs(t.obs, "observation")?;
        self.setup
            .target
            .check_obs(t.next_obs, "next observation")?;
        if !t.reward.is_finite() {
            return Err(Error::Transition("reward is not finite".into()));
        }
        self.setup.target.space().check(t.action)
    }

    fn state(&self, learner: &Learner, adam_steps: Option<[i32; 2]>) -> State {
        State {
            round: self.round,
            stats: self.stats.clone(),
            rng: RngState::of(&learner.rng),
            adam_steps,
            replay_head: learner.replay.head,
            warmup_rounds: Some(self.setup.cfg.warmup_rounds),
        }
    }
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

impl Attacker for Bilevel {
    fn method(&self) -> Method {
        Method::Bilevel
    }

    fn observe(&mut self, t: &TransitionRef<'_>) -> Result<Poisoned> {
        let idx = self.check(t)?;
        let triggered = self.setup.target.trigger().holds(t.obs);
        let delta = if self.warming_up() {
            0.0
        } else {
            match self.setup.cfg.applied {
                Applied::Network => self.delta_plain(t.obs, t.action, idx),
                Applied::ClosedForm => self.closed_form(t, idx),
            }
        };
        if self
            .buf
            .push(t, idx, self.setup.obs_dim, self.setup.act_dim)
        {
            self.stats.dropped += 1;
        }
        let next = self.setup.target.trigger().holds(t.next_obs);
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
                self.q_plain
                    .polyak(&q_plain, self.setup.cfg.applied_tau as f32);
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
        self.setup.target.check_obs(obs, "observation")?;
        let idx = self.setup.target.space().check(action)?;
        if self.warming_up() {
            return Ok(0.0);
        }
        let x = input(&self.setup.kind, &self.setup.features, obs, action);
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
        let mut buf = Buffer::new(recording.len(), self.setup.obs_dim, self.setup.act_dim);
        let mut starts = Vec::new();
        for r in recording {
            let t = r.as_ref();
            let idx = self.check(&t)?;
            buf.push(&t, idx, self.setup.obs_dim, self.setup.act_dim);
            if r.episode_start {
                starts.extend_from_slice(&r.obs);
            }
        }
        let l = self.learner.as_mut().ok_or_else(|| in_flight("prefit"))?;
        let (report, last, (delta_plain, q_plain)) = l.prefit(&buf, &starts)?;
        // The prefit set the warm start's length: its evaluation rounds.
        self.setup = Arc::clone(&l.setup);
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
        if l.setup.cfg.replay > 0 {
            l.replay
                .save(self.setup.obs_dim, self.setup.act_dim, &mut tensors)?;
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
        let warmup_lr = self.setup.cfg.warmup_lr;
        let l = self.learner.as_mut().ok_or_else(|| in_flight("restore"))?;
        let (tensors, state): (_, State) = snapshot::read(Method::Bilevel.name(), bytes)?;
        let warmup_rounds = state.warmup_rounds.unwrap_or(self.setup.cfg.warmup_rounds);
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
        let mut opt_delta = Opt::new(&l.setup.cfg, l.delta_vars.all_vars(), l.setup.cfg.alpha);
        let mut cfg = l.setup.cfg.clone();
        cfg.warmup_rounds = warmup_rounds;
        let lr = if warming_up(&cfg, state.round) {
            warmup_lr
        } else {
            l.setup.cfg.beta
        };
        let mut opt_q = Opt::new(&l.setup.cfg, l.q_vars.all_vars(), lr);
        if let Some([steps_delta, steps_q]) = state.adam_steps {
            opt_delta.load(&l.delta_vars, &tensors, steps_delta)?;
            opt_q.load(&l.q_vars, &tensors, steps_q)?;
        }
        let replay = if l.setup.cfg.replay > 0 {
            Buffer::load(
                &tensors,
                l.setup.cfg.replay,
                state.replay_head,
                self.setup.obs_dim,
                self.setup.act_dim,
            )?
        } else {
            Buffer::new(0, self.setup.obs_dim, self.setup.act_dim)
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
        l.set_warmup_rounds(warmup_rounds);
        self.setup = Arc::clone(&l.setup);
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
