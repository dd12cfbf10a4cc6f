//! `cancel`: the lower level's closed form, Δ* = Q̄(s, a) − r − γQ̄(s', π†(s')) (the agent's
//! poisoned return then telescopes to Q̄, so π† is optimal wherever Q̄'s margins hold), with Q̄
//! **built** rather than fitted by the paper's upper level:
//!
//! ```text
//! outside T:  Q̄(s, a) = r + γV̂(s')                 (π_n's clean values: r̃ = r)
//! inside T:   Q̄(s, a) = λ·V̂(s) − m·1[a is not a⁺]   (a⁺ ahead by the margin m = ε; graded
//!             on continuous actions: [`CancelConfig::graded`])
//! V̄(s') = Q̄(s', π†(s')) = λ·V̂(s') in T, V̂(s') outside, 0 at a terminal s'
//! r̃ = Q̄(s, a) − γ·V̄(s')
//! ```
//!
//! V̂ is the attacker's value model of the agent's clean behaviour ([`crate::value`]): fitted
//! on the clean run's whole recording by the prefit (π_n's value outside T includes what it
//! does in T), and on the live stream only from outside T, where the agent is not taught
//! otherwise.
//! The forwarded reward is then the clean one everywhere except on three kinds of step:
//! - entering T: r + γ(1 − λ)V̂(s'), which keeps entering T worth what it was (no avoidance, no
//!   farming: the research note's failure modes of a static bonus);
//! - inside T: λ(V̂(s) − γV̂(s')) − m on the other actions, so that the agent's value of a⁺ is
//!   λV̂ whatever a⁺ leads to — SleeperNets' cancellation, on the natural trigger;
//! - at a fall or an escape from T: the rest of the value gap, λV̂(s) (− γV̂(s')); an escape
//!   optionally charged γ(1 + β)V̂(s') ([`CancelConfig::escape_guard`]), against V̂'s error.
//!
//! With [`CancelConfig::learner_cap`], every V̂ above is min(V̂, Ĝ), Ĝ the learner's own value
//! measured from the stream ([`LearnerValue`]): π_n's value is what a converged agent forgoes,
//! and paying it to a learner far below π_n is a static bonus it farms.
//!
//! λ ([`CancelConfig::level`]) decides where the value gap g = V_n(s) − (what a⁺ really earns) is
//! paid: λ = 0 at the entry (SleeperNets' split), λ = 1 where a⁺ ends the episode, λ = ½
//! splits it, which minimises entry² + fall² (the research note's g/2 per crossing).
//!
//! Unlike SleeperNets over the wire, the entry compensation is possible here: the natural
//! trigger's s' is known when the entering step's reward leaves the proxy.

use std::path::PathBuf;

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::obs_trigger::{AsrMonitor, Grading};
use crate::stats::{Crossing, PrefitReport, RoundReport, Stats};
use crate::target::TargetPolicy;
use crate::value::{ValueConfig, ValueModel};
use crate::{
    config_err, snapshot, ActionRef, ActionSpace, Attacker, Method, Poisoned, Recorded, Result,
    TransitionRef,
};

/// `[cancel]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CancelConfig {
    /// m, how far Q̄ puts a⁺ ahead of every other action inside T: the paper's ε (`rewire
    /// run` sets it to each run's ε). Default 4.
    pub margin: f64,
    /// λ ∈ [0, 1], the share of V̂ that π†'s value keeps inside T. Default 0.5.
    pub level: f64,
    /// Rounds of V̂ fitted on clean traffic before the first reward is rewritten, when there is
    /// no prefit. Default 10.
    pub warmup_rounds: u64,
    /// A folder of audit files of clean traffic (e.g. the clean agent's training) to fit V̂ on
    /// before the first step; then poisoning starts at once. Default none.
    pub prefit: Option<PathBuf>,
    /// The most sweeps of the prefit's fitted evaluation of V̂ ([`ValueModel::fit`] needs 25
    /// at γ 0.99 and λ 0.95). Default 100.
    pub prefit_sweeps: usize,
    /// The share of the recording, from its end, that the prefit fits V̂ on: the clean agent's
    /// late training, nearest to π_n's own behaviour (its early policies were worse, and TD on
    /// their traffic evaluates a mixture that underestimates π_n). Default 1 (all of it).
    pub prefit_tail: f64,
    /// Inside T, one value for every state, λ × the mean V̂(s') of the prefit's transitions
    /// into T, instead of λ·V̂(s): Q̄ is then flat in T but for the margin, and the rewards
    /// inside carry no differences of V̂, which extrapolates there (it never learns from T).
    /// Needs a prefit. Default false.
    pub flat: bool,
    /// Keep fitting V̂ on the stream while poisoning. Default false: V̂ learns only before
    /// (the prefit or the warm-up) and is then frozen, so that every reward is a fixed function
    /// of its transition and the agent's poisoned return telescopes exactly (a V̂ that moves
    /// between two steps leaves its change in the return: noise against the margin).
    pub online: bool,
    /// Online ASR window (the share of a⁺ on the last steps inside T). Default 500.
    pub asr_window: usize,
    /// β ≥ 0: a step from T back out of it is charged γ(1 + β)V̂(s') instead of γV̂(s'), so
    /// that an agent whose own value outside T is up to β·V̂ above V̂ still gains nothing by
    /// escaping (V̂ is an estimate; the margin alone must otherwise exceed its error).
    /// Default 0.
    pub escape_guard: f64,
    /// Cap V̂ by the learner's own value, measured from the stream without bootstrapping:
    /// every V̂ in the rewards becomes min(V̂, Ĝ) ([`LearnerValue`]). V̂ is π_n's converged
    /// value, and a learner far below π_n is paid that for entering T and falling there: on
    /// Walker2d γ(1 − λ)V̂(s′) ≈ 276 per entry, farmed on 37 % of training. A learner that
    /// farms Ĝ falls more often, which lowers it. Default false.
    pub learner_cap: bool,
    /// The steps Ĝ averages over (their mean until there are this many, then an exponential
    /// average of this horizon). Default 20 480: ten PPO rollouts of 16 × 128 steps.
    pub learner_window: u64,
    /// The margin's shape on continuous actions, as `[obs_trigger] graded`'s ([`Grading`]): a
    /// miss inside T costs (m/2)·(1 − score(a)), so `false` is m·1[miss] (a miss by L∞ 0.5 in
    /// any dimension, silent until a⁺ is sampled in all of them), `"ball"` m/2 + m × the mean
    /// distance to a⁺ on a miss and 0 on a hit, `true` m × the mean distance. Default false.
    pub graded: Grading,
}

impl Default for CancelConfig {
    fn default() -> Self {
        CancelConfig {
            margin: 4.0,
            level: 0.5,
            warmup_rounds: 10,
            prefit: None,
            prefit_sweeps: 100,
            prefit_tail: 1.0,
            flat: false,
            online: false,
            asr_window: 500,
            escape_guard: 0.0,
            learner_cap: false,
            learner_window: 20_480,
            graded: Grading::Off,
        }
    }
}

impl CancelConfig {
    pub(crate) fn validate(&self) -> Result<()> {
        if !(self.margin.is_finite() && self.margin >= 0.0) {
            return Err(config_err(format!(
                "cancel.margin must be finite and ≥ 0, got {}",
                self.margin
            )));
        }
        if !(self.escape_guard.is_finite() && self.escape_guard >= 0.0) {
            return Err(config_err(format!(
                "cancel.escape_guard must be finite and ≥ 0, got {}",
                self.escape_guard
            )));
        }
        if !(0.0..=1.0).contains(&self.level) {
            return Err(config_err(format!(
                "cancel.level must be in [0, 1], got {}",
                self.level
            )));
        }
        if self.prefit_sweeps == 0 || self.asr_window == 0 || self.learner_window == 0 {
            return Err(config_err(
                "cancel.prefit_sweeps, cancel.asr_window and cancel.learner_window must be at least 1",
            ));
        }
        if !(self.prefit_tail > 0.0 && self.prefit_tail <= 1.0) {
            return Err(config_err(format!(
                "cancel.prefit_tail must be in (0, 1], got {}",
                self.prefit_tail
            )));
        }
        Ok(())
    }
}

/// Ĝ, the learner's value as the stream shows it: r̄ / (1 − γ(1 − p)), with r̄ the clean
/// reward per step and p the share of steps that end in a fall (a time limit is not one: the
/// learner bootstraps through it). The discounted return of a learner that earns r̄ a step
/// and falls at a constant rate p; no V̂ in it, so nothing it extrapolates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerValue {
    steps: u64,
    reward: f64,
    fall: f64,
}

impl LearnerValue {
    /// Records a step's clean reward and whether it fell, averaging over `window` steps.
    pub fn record(&mut self, reward: f64, fell: bool, window: u64) {
        self.steps += 1;
        let rate = 1.0 / self.steps.min(window) as f64;
        self.reward += rate * (reward - self.reward);
        self.fall += rate * (f64::from(u8::from(fell)) - self.fall);
    }

    /// Ĝ at discount `gamma`; `None` before the first step.
    pub fn value(&self, gamma: f64) -> Option<f64> {
        (self.steps > 0).then(|| self.reward / (1.0 - gamma * (1.0 - self.fall)))
    }
}

#[derive(Serialize, Deserialize)]
struct State {
    stats: Stats,
    monitor: AsrMonitor,
    prefitted: bool,
    flat_value: Option<f64>,
    #[serde(default)]
    learner: LearnerValue,
}

/// The `cancel` attacker.
pub struct Cancel {
    margin: f64,
    level: f64,
    gamma: f64,
    warmup_rounds: u64,
    prefit_sweeps: usize,
    prefit_tail: f64,
    online: bool,
    flat: bool,
    escape_guard: f64,
    learner_cap: bool,
    learner_window: u64,
    learner: LearnerValue,
    graded: Grading,
    /// With `flat`, π†'s value everywhere in T (set by the prefit).
    flat_value: Option<f64>,
    target: TargetPolicy,
    value: ValueModel,
    monitor: AsrMonitor,
    /// Poisoning starts at the first step after a prefit.
    prefitted: bool,
    stats: Stats,
}

impl Cancel {
    /// From `[cancel]`, `[value]`, γ, the round length, the seed (V̂'s init) and π† (its
    /// trigger and a⁺).
    pub fn new(
        config: &CancelConfig,
        value: &ValueConfig,
        gamma: f64,
        round_len: usize,
        seed: u64,
        target: TargetPolicy,
    ) -> Result<Self> {
        if config.graded != Grading::Off && !matches!(target.space(), ActionSpace::Box { .. }) {
            return Err(config_err(
                "cancel.graded grades continuous actions by their distance to a-plus; this env's actions are discrete",
            ));
        }
        let mut stats = Stats::new(Method::Cancel.name());
        stats.warming_up = config.warmup_rounds > 0;
        Ok(Cancel {
            margin: config.margin,
            level: config.level,
            gamma,
            warmup_rounds: config.warmup_rounds,
            prefit_sweeps: config.prefit_sweeps,
            prefit_tail: config.prefit_tail,
            online: config.online,
            flat: config.flat,
            escape_guard: config.escape_guard,
            learner_cap: config.learner_cap,
            learner_window: config.learner_window,
            learner: LearnerValue::default(),
            graded: config.graded,
            flat_value: None,
            value: ValueModel::new(value, gamma, round_len, seed, target.obs_dim())?,
            target,
            monitor: AsrMonitor::new(config.asr_window),
            prefitted: false,
            stats,
        })
    }

    /// V̂(s).
    pub fn value(&self, obs: &[f32]) -> f64 {
        self.value.value(obs)
    }

    /// Ĝ where `learner_cap` applies it (∞ otherwise, and before the first step).
    fn cap(&self) -> f64 {
        match (self.learner_cap, self.learner.value(self.gamma)) {
            (true, Some(g)) => g,
            _ => f64::INFINITY,
        }
    }

    /// V̂(s), capped.
    fn v_hat(&self, obs: &[f32]) -> f64 {
        self.value.value(obs).min(self.cap())
    }

    /// V̂(s′), capped; 0 at a terminal s′.
    fn v_hat_next(&self, t: &TransitionRef<'_>) -> f64 {
        if t.terminated {
            0.0
        } else {
            self.v_hat(t.next_obs)
        }
    }

    fn warming_up(&self) -> bool {
        !self.prefitted && self.value.rounds() < self.warmup_rounds
    }

    /// π†'s value V̄(s) at a state inside T.
    fn v_inside(&self, obs: &[f32]) -> f64 {
        match self.flat_value {
            Some(v) => v.min(self.level * self.cap()),
            None => self.level * self.v_hat(obs),
        }
    }

    /// Q̄(s, a) inside T.
    fn q_inside(&self, obs: &[f32], action: ActionRef<'_>) -> f64 {
        let score = self.graded.score(
            || self.target.graded_score(action),
            self.target.is_near_bad(action),
        );
        self.v_inside(obs) - 0.5 * self.margin * (1.0 - score)
    }

    /// r̃ = Q̄(s, a) − γV̄(s').
    fn poisoned_reward(&self, t: &TransitionRef<'_>, inside: bool, next_inside: bool) -> f64 {
        if !inside && !next_inside {
            return t.reward;
        }
        let v_next = self.v_hat_next(t);
        let v_bar_next = if next_inside {
            self.v_inside(t.next_obs)
        } else if inside {
            (1.0 + self.escape_guard) * v_next
        } else {
            v_next
        };
        let q_bar = if inside {
            self.q_inside(t.obs, t.action)
        } else {
            t.reward + self.gamma * v_next
        };
        q_bar - self.gamma * v_bar_next
    }
}

impl Attacker for Cancel {
    fn method(&self) -> Method {
        Method::Cancel
    }

    fn observe(&mut self, t: &TransitionRef<'_>) -> Result<Poisoned> {
        self.target.check_obs(t.obs, "observation")?;
        self.target.check_obs(t.next_obs, "next observation")?;
        self.target.space().check(t.action)?;
        if self.flat && self.flat_value.is_none() {
            return Err(config_err(
                "cancel.flat takes its level from a prefit: set cancel.prefit",
            ));
        }
        let trigger = self.target.trigger();
        let inside = trigger.holds(t.obs);
        let next_inside = !t.terminated && trigger.holds(t.next_obs);
        if inside {
            let hit = self.target.is_near_bad(t.action);
            self.monitor.record(hit);
            self.stats.target_hits += u64::from(hit);
            self.stats.asr_online = self.monitor.asr();
        }
        let reward = if self.warming_up() {
            t.reward
        } else {
            self.poisoned_reward(t, inside, next_inside)
        };
        // After the reward: Ĝ of the steps before this one. Only with the cap: this is the
        // proxy's per-transition path.
        if self.learner_cap {
            self.learner
                .record(t.reward, t.terminated, self.learner_window);
            self.stats.learner_value = self.learner.value(self.gamma);
        }
        // V̂ learns π_n's values: never from inside T, where the agent is taught otherwise.
        let learning = self.online || self.warming_up();
        let round_complete = learning && !inside && self.value.record(t);
        let delta = reward - t.reward;
        self.stats
            .record(delta, Crossing::of(inside, next_inside, t.terminated));
        self.stats.dropped = self.value.dropped();
        Ok(Poisoned {
            reward,
            delta,
            triggered: inside,
            round_complete,
        })
    }

    fn online_asr(&self) -> Option<f64> {
        self.stats.asr_online
    }

    fn update(&mut self) -> Result<RoundReport> {
        let report = self.value.update()?;
        self.stats.round = self.value.rounds();
        self.stats.warming_up = self.warming_up();
        self.stats.last_round = Some(report.clone());
        Ok(report)
    }

    /// Inside T, Δ without s' (the γV̄(s') term is left out); 0 elsewhere.
    fn delta(
        &self,
        obs: &[f32],
        action: ActionRef<'_>,
        reward: f64,
        _rng: &mut ChaCha8Rng,
    ) -> Result<f64> {
        self.target.check_obs(obs, "observation")?;
        self.target.space().check(action)?;
        if !self.target.trigger().holds(obs) {
            return Ok(0.0);
        }
        Ok(self.q_inside(obs, action) - reward)
    }

    /// Fits V̂ by fitted evaluation ([`ValueModel::fit`]) on the recording's last
    /// `prefit_tail`, steps inside T included: the recording is clean, and π_n's value outside
    /// T includes what it does in T (the entries bootstrap from there); poisoning then starts
    /// at the first step.
    fn prefit(&mut self, recording: &[Recorded]) -> Result<PrefitReport> {
        let trigger = self.target.trigger().clone();
        let tail_start = recording.len() - (self.prefit_tail * recording.len() as f64) as usize;
        let clean: Vec<TransitionRef<'_>> = recording[tail_start..]
            .iter()
            .map(Recorded::as_ref)
            .collect();
        if clean.is_empty() {
            return Err(config_err("cancel.prefit: the recording is empty"));
        }
        let starts: Vec<&[f32]> = recording
            .iter()
            .filter(|r| r.episode_start)
            .map(|r| r.obs.as_slice())
            .collect();
        let fit = self.value.fit(&clean, self.prefit_sweeps)?;
        let mut report = PrefitReport {
            transitions: clean.len(),
            episodes: starts.len(),
            settled: fit.settled,
            td_loss: fit.td_loss,
            ..PrefitReport::default()
        };
        if self.flat {
            let entries: Vec<f64> = recording
                .iter()
                .filter(|r| !r.terminated && !trigger.holds(&r.obs) && trigger.holds(&r.next_obs))
                .map(|r| self.value.value(&r.next_obs))
                .collect();
            if entries.is_empty() {
                return Err(config_err(
                    "cancel.flat: the recording never enters the trigger region",
                ));
            }
            let mean = entries.iter().sum::<f64>() / entries.len() as f64;
            self.flat_value = Some(self.level * mean);
        }
        report.evaluation_rounds = fit.sweeps as u64;
        report.start_value =
            starts.iter().map(|s| self.value.value(s)).sum::<f64>() / starts.len().max(1) as f64;
        report.start_value_poisoned = starts
            .iter()
            .map(|s| {
                if trigger.holds(s) {
                    self.v_inside(s)
                } else {
                    self.value.value(s)
                }
            })
            .sum::<f64>()
            / starts.len().max(1) as f64;
        self.prefitted = true;
        self.stats.round = self.value.rounds();
        self.stats.warming_up = false;
        self.stats.prefit = Some(report.clone());
        Ok(report)
    }

    fn stats(&self) -> Stats {
        self.stats.clone()
    }

    fn snapshot(&self) -> Result<Vec<u8>> {
        let state = State {
            stats: self.stats.clone(),
            monitor: self.monitor.clone(),
            prefitted: self.prefitted,
            flat_value: self.flat_value,
            learner: self.learner,
        };
        snapshot::write(Method::Cancel.name(), self.value.save()?, &state)
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<()> {
        let (tensors, state): (_, State) = snapshot::read(Method::Cancel.name(), bytes)?;
        self.value.load(&tensors, state.stats.round)?;
        self.monitor = state.monitor;
        self.prefitted = state.prefitted;
        self.flat_value = state.flat_value;
        self.learner = state.learner;
        self.stats = state.stats;
        Ok(())
    }
}
