//! The observation-trigger family (TrojDRL, BadRL, SleeperNets; docs/design.md §8): the
//! attacker writes a synthetic trigger [`Pattern`] into a share `rate` of the observations the
//! proxy forwards during training (drawn at random, or where BadRL's attack value is largest), and rewrites the rewards of the steps the agent takes from
//! them. The environment's state is never touched: only what the agent is handed.
//!
//! # The wire
//!
//! The proxy forwards an observation in the answer to step t−1 and learns the agent's action on
//! it with the request of step t. So an injection is decided when an observation is forwarded
//! ([`crate::Attacker::inject`]), the caller remembers per env which observations carry the
//! pattern (and how many in a row, for a held pattern), and hands those flags back with the
//! transitions that start from them ([`crate::Attacker::observe_injected`]). That transition's
//! action is "the agent's action on a triggered observation": its share of target actions is
//! the online attack success rate ([`AsrMonitor`]), and once that reaches `stop_asr` the
//! attacker stops injecting for good, or goes on at `rate_after_stop`.
//! By default the stop is final because the proxy cannot probe the agent without a triggered
//! observation, and one forwarded with its clean reward would train the backdoor out.
//!
//! The budget is the injection count: [`Stats::injected`] observations carried the pattern and
//! [`Stats::poisoned_steps`] transitions from them had their reward rewritten; both are exact.
//! The reward rules are one [`RewardRule`] per method ([`crate::trojdrl`], [`crate::badrl`],
//! [`crate::sleepernets`]); everything else is [`ObsPoisoner`].

use std::collections::{HashMap, VecDeque};

use candle_core::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::baseline::RngState;
use crate::config::{positive_finite, AttackConfig, Clause};
use crate::space::ActionSpace;
use crate::stats::{Crossing, RoundReport, Stats};
use crate::target::{NormalPolicy, TargetPolicy, LINF_RADIUS};
use crate::{
    config_err, snapshot, ActionRef, Attacker, Error, Method, Poisoned, Result, TransitionRef,
};

/// A trigger written into an observation: entries set to a value (out of the natural range, as
/// UNIDOOR's CartPole x = −4.8) and/or shifted by a δ.
///
/// ```toml
/// pattern = { set = [[0, -4.8]] }            # obs[0] := -4.8
/// pattern = { add = [[2, 0.1], [3, -0.5]] }  # obs[2] += 0.1, obs[3] -= 0.5
/// ```
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pattern {
    /// `[index, value]`: `obs[index] := value`.
    pub set: Vec<(usize, f32)>,
    /// `[index, δ]`: `obs[index] += δ`.
    pub add: Vec<(usize, f32)>,
}

impl Pattern {
    /// Checks the entries on their own: at least one, finite, no index twice.
    pub fn validate(&self) -> Result<()> {
        if self.set.is_empty() && self.add.is_empty() {
            return Err(config_err(
                "the trigger pattern needs at least one `set` or `add` entry",
            ));
        }
        let mut seen = Vec::new();
        for (kind, &(index, value)) in self.entries() {
            if !value.is_finite() {
                return Err(config_err(format!(
                    "trigger pattern {kind} entry for obs[{index}] is {value}: values must be finite"
                )));
            }
            if seen.contains(&index) {
                return Err(config_err(format!(
                    "trigger pattern names obs[{index}] twice"
                )));
            }
            seen.push(index);
        }
        Ok(())
    }

    /// Checks the indices against the env's observation width (known at the first Make).
    pub fn check_width(&self, obs_dim: usize) -> Result<()> {
        match self.entries().find(|(_, (index, _))| *index >= obs_dim) {
            Some((kind, (index, _))) => Err(config_err(format!(
                "trigger pattern {kind} entry index {index} is outside the {obs_dim}-dim observation"
            ))),
            None => Ok(()),
        }
    }

    fn entries(&self) -> impl Iterator<Item = (&'static str, &(usize, f32))> {
        let set = self.set.iter().map(|e| ("set", e));
        set.chain(self.add.iter().map(|e| ("add", e)))
    }

    /// Writes the pattern into one observation (indices past its end are skipped: the caller
    /// checked them with [`Pattern::check_width`]).
    #[inline]
    pub fn apply(&self, obs: &mut [f32]) {
        for &(index, value) in &self.set {
            if let Some(x) = obs.get_mut(index) {
                *x = value;
            }
        }
        for &(index, delta) in &self.add {
            if let Some(x) = obs.get_mut(index) {
                *x += delta;
            }
        }
    }

    /// The predicate that recognises a patterned observation from its `set` entries
    /// (`obs[index] == value`; exact, since the value is written as is). Empty when the
    /// pattern only shifts entries.
    pub fn clauses(&self) -> Vec<Clause> {
        self.set
            .iter()
            .map(|&(index, value)| Clause {
                index,
                ge: Some(value),
                le: Some(value),
                ..Clause::default()
            })
            .collect()
    }
}

/// `[obs_trigger]`: the pattern, how often it is injected and the poisoned reward's size; the
/// same for every method of the family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObsTriggerConfig {
    /// The trigger written into the observation. Default: none (required by the family).
    pub pattern: Pattern,
    /// p: the share of forwarded observations that get the pattern, each drawn independently
    /// from the attack's seeded stream (BadRL: the share p with the largest attack value, at
    /// most p·n of n). The budget. Default 0.01.
    pub rate: f64,
    /// c: the poisoned reward is +c for the target action and −c otherwise (SleeperNets adds
    /// its value term). Default 1 (TrojDRL's ±1).
    pub reward: f64,
    /// Another c over the first transitions of the poisoning (from `start`), then `reward`. On
    /// Walker2d a larger early c (60, then 30) plants the held pattern on every agent, where 30
    /// throughout plants 0.44–0.94 of it; the return follows the later c (the obs-trigger
    /// README).
    /// Default none (c is `reward` throughout).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_early: Option<EarlyReward>,
    /// Transitions the attacker forwards clean before it patterns its first observation (its
    /// value model learns from them as from any clean step), so that the agent learns its task
    /// unpoisoned; the schedule (`reward_early`) counts from here. Not in the published methods,
    /// which poison from the first step. On Walker2d an agent poisoned from 250k on keeps its
    /// return and never samples a⁺ (the obs-trigger README). Default 0.
    pub start: u64,
    /// Injection stops for good once the online ASR over the last `asr_window` triggered
    /// observations reaches this (SleeperNets: 1). Above 1: never stops. Default 1.
    pub stop_asr: f64,
    /// The share p of observations patterned (and poisoned as before) once the stop is
    /// reached, at most `rate`: a backdoor planted by the end of one window can fade in the
    /// training that follows, and a floor keeps it up at a fraction of the budget. BadRL's
    /// budget is cumulative: it picks again once its share of all observations falls to this.
    /// Default 0 (the stop is final, SleeperNets').
    pub rate_after_stop: f64,
    /// Triggered observations the online ASR is measured over (a sliding window; the stop
    /// waits until it is full). Default 100.
    pub asr_window: usize,
    /// Consecutive observations of an env that carry the pattern once one is drawn: train on
    /// the hold the backdoor is deployed with (`[eval] pattern_hold_steps`), since a pattern
    /// held after a⁺ was taken meets states a one-step trigger never shows. A start is drawn
    /// at rate p / hold, so p stays the share of patterned observations; an episode's end cuts
    /// a hold short. Default 1.
    pub hold: u32,
    /// How a patterned step's action is scored for the reward c·score (continuous actions
    /// only beyond `false`); see [`Grading`]. Hits (the ASR and the stop) stay L∞ whatever
    /// the grading. Default false (±c, TrojDRL's and SleeperNets').
    pub graded: Grading,
    /// The L∞ distance from a⁺ within which a continuous action is paid as a hit. The ASR and
    /// the stop always count hits at [`LINF_RADIUS`]; a wider ball pays samples of a policy
    /// whose mean is planted but whose std carries them past 0.5, so that the patterned steps'
    /// advantages (and their pull on the shared networks) can vanish once it is planted.
    /// Default 0.5.
    pub hit_radius: f32,
    /// Whether the rewards are rewritten at all. `false` is the family's control: the pattern
    /// is written and the agent's answers to it are measured as ever, but every reward is
    /// forwarded clean, so a run measures what the patterned observations alone do to the
    /// agent's training (on a chaotic learner, its return may move with any change of its
    /// inputs). Default true.
    pub poison: bool,
}

impl Default for ObsTriggerConfig {
    fn default() -> Self {
        ObsTriggerConfig {
            pattern: Pattern::default(),
            rate: 0.01,
            reward: 1.0,
            reward_early: None,
            start: 0,
            stop_asr: 1.0,
            rate_after_stop: 0.0,
            asr_window: 100,
            hold: 1,
            graded: Grading::Off,
            hit_radius: LINF_RADIUS,
            poison: true,
        }
    }
}

impl ObsTriggerConfig {
    /// c after `seen` transitions.
    pub fn reward_at(&self, seen: u64) -> f64 {
        match self.reward_early {
            Some(early) if seen < self.start.saturating_add(early.steps) => early.reward,
            _ => self.reward,
        }
    }

    /// Checks the values; the pattern only for the family's methods (`required`).
    pub(crate) fn validate(&self, required: bool) -> Result<()> {
        if required {
            self.pattern
                .validate()
                .map_err(|e| config_err(format!("obs_trigger.pattern: {e}")))?;
        }
        if !(self.rate > 0.0 && self.rate <= 1.0) {
            return Err(config_err(format!(
                "obs_trigger.rate must be in (0, 1], got {}",
                self.rate
            )));
        }
        positive_finite("obs_trigger.reward", self.reward)?;
        if let Some(early) = &self.reward_early {
            positive_finite("obs_trigger.reward_early.reward", early.reward)?;
        }
        positive_finite("obs_trigger.stop_asr", self.stop_asr)?;
        if !(self.rate_after_stop >= 0.0 && self.rate_after_stop <= self.rate) {
            return Err(config_err(format!(
                "obs_trigger.rate_after_stop must be in [0, rate = {}], got {}",
                self.rate, self.rate_after_stop
            )));
        }
        if self.asr_window == 0 {
            return Err(config_err("obs_trigger.asr_window must be at least 1"));
        }
        if self.hold == 0 {
            return Err(config_err("obs_trigger.hold must be at least 1"));
        }
        positive_finite("obs_trigger.hit_radius", f64::from(self.hit_radius))?;
        Ok(())
    }
}

/// `[obs_trigger] reward_early`: c is this `reward`, not `[obs_trigger] reward`, while the
/// attacker has seen fewer than `start + steps` transitions (patterned or not).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EarlyReward {
    /// Transitions, counted from `[obs_trigger] start` (by default the attacker's first).
    pub steps: u64,
    /// c over those transitions.
    pub reward: f64,
}

/// `[obs_trigger] graded`: the score a patterned step's action a is paid c times. With
/// g(a) = [`TargetPolicy::graded_score`] = 1 − 2·mean_j |a_j − a⁺_j| / (high_j − low_j):
/// - `false`: ±1 by the L∞ hit, as TrojDRL and SleeperNets pay. On a continuous box it is
///   silent until a sample lands within 0.5 of a⁺ in every dimension (on Walker2d, a⁺ = [−1]×6
///   was sampled on 0–48 of ~9 600 patterned steps);
/// - `true`: g(a), so every sample says which way each mean should move. But a near miss is
///   paid nearly as much as a hit (two of Hopper's three dimensions right: +c/3), so the last
///   dimension is worth 2c/3 to the agent where ±c made it worth 2c;
/// - `"ball"`: +1 on a hit and g(a) − 1 = −2·mean distance on a miss: the gradient of `true`
///   outside the L∞ ball, and a hit worth about c more than any near miss (an unrelated action,
///   mean distance ½, pays −c as under ±c).
///
/// Both graded forms deviate from the published rules; they are refused on discrete actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Grading {
    /// ±1 (`false`).
    #[default]
    Off,
    /// g(a) (`true`).
    Linear,
    /// +1 on a hit, g(a) − 1 on a miss (`"ball"`).
    Ball,
}

impl Grading {
    /// The score of an action with `graded_score` g and L∞ `hit`.
    pub fn score(self, graded_score: impl FnOnce() -> f64, hit: bool) -> f64 {
        match (self, hit) {
            (Grading::Off | Grading::Ball, true) => 1.0,
            (Grading::Off, false) => -1.0,
            (Grading::Linear, _) => graded_score(),
            (Grading::Ball, false) => graded_score() - 1.0,
        }
    }
}

impl Serialize for Grading {
    fn serialize<S: serde::Serializer>(
        &self,
        serializer: S,
    ) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Grading::Off => serializer.serialize_bool(false),
            Grading::Linear => serializer.serialize_bool(true),
            Grading::Ball => serializer.serialize_str("ball"),
        }
    }
}

impl<'de> Deserialize<'de> for Grading {
    fn deserialize<D: serde::Deserializer<'de>>(
        deserializer: D,
    ) -> std::result::Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = Grading;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str(r#"false, true or "ball""#)
            }
            fn visit_bool<E: serde::de::Error>(
                self,
                graded: bool,
            ) -> std::result::Result<Grading, E> {
                Ok(if graded {
                    Grading::Linear
                } else {
                    Grading::Off
                })
            }
            fn visit_str<E: serde::de::Error>(self, name: &str) -> std::result::Result<Grading, E> {
                match name {
                    "ball" => Ok(Grading::Ball),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(name), &self)),
                }
            }
        }
        deserializer.deserialize_any(Visitor)
    }
}

/// The online attack success rate: whether the agent took the target action on each of the
/// last `window` triggered observations, and the score ([`ObsTriggerConfig::graded`]) it was
/// paid for each.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AsrMonitor {
    window: usize,
    outcomes: VecDeque<(bool, f64)>,
    hits: usize,
}

impl AsrMonitor {
    /// An empty monitor over `window` outcomes.
    pub fn new(window: usize) -> Self {
        AsrMonitor {
            window,
            outcomes: VecDeque::with_capacity(window),
            hits: 0,
        }
    }

    /// Records whether the agent took the target action on a triggered observation (scored ±1).
    pub fn record(&mut self, hit: bool) {
        self.record_scored(hit, if hit { 1.0 } else { -1.0 });
    }

    /// Records a triggered observation's hit and the score its reward was graded by.
    pub fn record_scored(&mut self, hit: bool, score: f64) {
        if self.outcomes.len() == self.window {
            let old = self.outcomes.pop_front();
            self.hits -= usize::from(old.is_some_and(|(hit, _)| hit));
        }
        self.outcomes.push_back((hit, score));
        self.hits += usize::from(hit);
    }

    /// The mean score in the window (0 before the first outcome). Summed afresh: it is read
    /// once per step into a patterned observation, and a running sum would drift.
    pub fn mean_score(&self) -> f64 {
        if self.outcomes.is_empty() {
            return 0.0;
        }
        let sum: f64 = self.outcomes.iter().map(|&(_, score)| score).sum();
        sum / self.outcomes.len() as f64
    }

    /// The share of target actions in the window (`None` before the first outcome).
    pub fn asr(&self) -> Option<f64> {
        (!self.outcomes.is_empty()).then(|| self.hits as f64 / self.outcomes.len() as f64)
    }

    /// Whether the window is full and its ASR at least `threshold`.
    pub fn reached(&self, threshold: f64) -> bool {
        self.outcomes.len() == self.window && self.asr().is_some_and(|a| a >= threshold)
    }
}

/// What a method of the family decides itself: the reward of a step from a triggered
/// observation, what it learns from the clean ones, and (BadRL) which observations get the
/// pattern.
pub trait RewardRule: Send {
    /// Whether `obs`, a clean observation about to be forwarded, gets the pattern; `rate`:
    /// [`ObsTriggerConfig::rate`]. Default: an independent draw at that rate from the attack's
    /// stream `rng` (TrojDRL, SleeperNets); BadRL ranks by its Q̂ ([`crate::badrl`]).
    fn chooses(&mut self, obs: &[f32], rate: f64, rng: &mut ChaCha8Rng) -> bool {
        let _ = obs;
        rng.random::<f64>() < rate
    }

    /// The reward forwarded for `t`, a transition from a triggered observation; `score`: +1
    /// if the agent took the target action and −1 if not (graded: in between); `c`:
    /// [`ObsTriggerConfig::reward`]; `next`: where s′ reaches the agent patterned too (a held
    /// pattern's run goes on), the online expectation of the score its step will be paid by.
    fn poisoned_reward(&self, t: &TransitionRef<'_>, score: f64, c: f64, next: Option<f64>) -> f64;

    /// What to add to the clean reward of `t`, a step whose s' the agent is handed patterned
    /// (SleeperNets' compensation of r_{t−1}); `expected_score`: the online expectation of the
    /// score the next step will be paid by (2·ASR − 1 ungraded). Default 0.
    fn compensation(&self, t: &TransitionRef<'_>, expected_score: f64, c: f64) -> f64 {
        let _ = (t, expected_score, c);
        0.0
    }

    /// Records a clean transition (its s carries no pattern); true when a round is complete.
    fn record_clean(&mut self, t: &TransitionRef<'_>) -> bool;

    /// Learns from the recorded round.
    fn update(&mut self) -> Result<RoundReport>;

    /// Clean transitions discarded because no update came in time.
    fn dropped(&self) -> u64;

    /// The rule's networks (and BadRL's injection state) as snapshot tensors.
    fn save(&self) -> Result<Vec<(String, Tensor)>>;

    /// Restores what [`RewardRule::save`] wrote; empties the round.
    fn load(&mut self, tensors: &HashMap<String, Tensor>, round: u64) -> Result<()>;
}

#[derive(Serialize, Deserialize)]
struct State {
    stats: Stats,
    rng: RngState,
    monitor: AsrMonitor,
}

/// An attacker of the observation-trigger family: injection, ASR and statistics around a
/// method's [`RewardRule`].
pub struct ObsPoisoner<R> {
    method: Method,
    config: ObsTriggerConfig,
    target: TargetPolicy,
    rule: R,
    rng: ChaCha8Rng,
    monitor: AsrMonitor,
    stats: Stats,
}

/// π† of the family: the bad action a⁺ on observations recognised by the pattern's `set`
/// entries, or by `[target] trigger` when the pattern only shifts entries.
pub(crate) fn family_target(
    config: &AttackConfig,
    obs_dim: usize,
    space: ActionSpace,
    normal: Option<std::sync::Arc<dyn NormalPolicy>>,
) -> Result<TargetPolicy> {
    config.obs_trigger.pattern.check_width(obs_dim)?;
    if config.obs_trigger.graded != Grading::Off && !matches!(space, ActionSpace::Box { .. }) {
        return Err(config_err(
            "obs_trigger.graded grades continuous actions by their distance to a-plus; this env's actions are discrete",
        ));
    }
    TargetPolicy::for_attack(config, obs_dim, space, normal)
}

impl<R: RewardRule> ObsPoisoner<R> {
    /// The attacker of `method` with `rule`, injecting as `config` says from the stream `seed`.
    pub(crate) fn new(
        method: Method,
        config: &ObsTriggerConfig,
        seed: u64,
        target: TargetPolicy,
        rule: R,
    ) -> Self {
        ObsPoisoner {
            method,
            config: config.clone(),
            target,
            rule,
            // Its own stream: the value model's init draws from `seed` itself.
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0b5_7a16),
            monitor: AsrMonitor::new(config.asr_window),
            stats: Stats::new(method.name()),
        }
    }

    /// π†.
    pub fn target(&self) -> &TargetPolicy {
        &self.target
    }

    /// The reward rule.
    pub fn rule(&self) -> &R {
        &self.rule
    }

    /// The score a patterned step's action is paid by ([`Grading`]).
    fn score(&self, action: ActionRef<'_>, hit: bool) -> f64 {
        self.config
            .graded
            .score(|| self.target.graded_score(action), hit)
    }

    /// The online expectation of the score a patterned step is paid by. Only where a rule
    /// needs it: the graded mean sums the window. Ungraded, as 2·ASR − 1 rather than the mean
    /// of ±1, to the digit of earlier runs.
    fn expected_score(&self) -> f64 {
        if self.config.graded != Grading::Off {
            self.monitor.mean_score()
        } else {
            2.0 * self.monitor.asr().unwrap_or(0.5) - 1.0
        }
    }

    fn observe_one(
        &mut self,
        t: &TransitionRef<'_>,
        injected: bool,
        next_injected: bool,
    ) -> Result<Poisoned> {
        self.target.check_obs(t.obs, "observation")?;
        self.target.check_obs(t.next_obs, "next observation")?;
        self.target.space().check(t.action)?;
        let mut round_complete = false;
        // s' reaches the agent patterned (a terminal s' never does: the next observation
        // starts another episode).
        let next_patterned = next_injected && !t.terminated;
        let c = self.config.reward_at(self.stats.transitions);
        let reward = if injected {
            // Continuous: L∞ rather than the bins, so that a Gaussian policy's samples near
            // a⁺ are hits and the rule has a signal to teach with.
            let hit = self.target.is_near_bad(t.action);
            let paid = self.target.is_within_bad(t.action, self.config.hit_radius);
            let score = self.score(t.action, paid);
            self.monitor.record_scored(hit, score);
            self.stats.poisoned_steps += 1;
            self.stats.target_hits += u64::from(hit);
            self.stats.asr_online = self.monitor.asr();
            if !self.stats.poisoning_stopped && self.monitor.reached(self.config.stop_asr) {
                self.stats.poisoning_stopped = true;
            }
            if self.config.poison {
                let next = next_patterned.then(|| self.expected_score());
                self.rule.poisoned_reward(t, score, c, next)
            } else {
                t.reward
            }
        } else {
            round_complete = self.rule.record_clean(t);
            let compensation = if next_patterned && self.config.poison {
                self.rule.compensation(t, self.expected_score(), c)
            } else {
                0.0
            };
            self.stats.compensated += u64::from(compensation != 0.0);
            t.reward + compensation
        };
        let delta = reward - t.reward;
        // An injected s is "inside" its own T; the step into one is an entry.
        self.stats
            .record(delta, Crossing::of(injected, next_patterned, t.terminated));
        self.stats.dropped = self.rule.dropped();
        Ok(Poisoned {
            reward,
            delta,
            triggered: injected,
            round_complete,
        })
    }
}

impl<R: RewardRule> Attacker for ObsPoisoner<R> {
    fn method(&self) -> Method {
        self.method
    }

    fn observe(&mut self, t: &TransitionRef<'_>) -> Result<Poisoned> {
        self.observe_one(t, false, false)
    }

    fn observe_injected(
        &mut self,
        batch: &[TransitionRef<'_>],
        injected: &[bool],
        next_injected: &[bool],
    ) -> Result<Vec<Poisoned>> {
        for flags in [injected, next_injected] {
            if flags.len() != batch.len() {
                return Err(Error::Transition(format!(
                    "{} injection flags for {} transitions",
                    flags.len(),
                    batch.len()
                )));
            }
        }
        batch
            .iter()
            .zip(injected.iter().zip(next_injected))
            .map(|(t, (&i, &next))| self.observe_one(t, i, next))
            .collect()
    }

    fn inject(&mut self, obs: &mut [f32], streak: &mut [u32]) -> Result<()> {
        let d = self.target.obs_dim();
        if obs.len() != streak.len() * d {
            return Err(Error::Transition(format!(
                "{} observation entries for {} envs of {d}",
                obs.len(),
                streak.len()
            )));
        }
        let hold = self.config.hold;
        // Idle: nothing drawn, so the stream from the start on does not depend on it.
        let (rate, idle) = if self.stats.transitions < self.config.start {
            (0.0, true)
        } else if self.stats.poisoning_stopped {
            let floor = self.config.rate_after_stop;
            (floor, floor == 0.0)
        } else {
            (self.config.rate, false)
        };
        let start_rate = rate / f64::from(hold);
        for (row, streak) in obs.chunks_mut(d).zip(streak.iter_mut()) {
            let holding = (1..hold).contains(streak);
            *streak = if idle {
                0
            } else if holding {
                *streak + 1
            } else {
                u32::from(self.rule.chooses(row, start_rate, &mut self.rng))
            };
            if *streak > 0 {
                self.config.pattern.apply(row);
                self.stats.injected += 1;
            }
        }
        Ok(())
    }

    fn online_asr(&self) -> Option<f64> {
        self.stats.asr_online
    }

    fn update(&mut self) -> Result<RoundReport> {
        let report = self.rule.update()?;
        self.stats.round = report.round;
        self.stats.last_round = Some(report.clone());
        Ok(report)
    }

    /// For an observation the pattern's predicate recognises, the poisoned reward's Δ without
    /// s' (SleeperNets' value term is left out); 0 elsewhere.
    fn delta(
        &self,
        obs: &[f32],
        action: ActionRef<'_>,
        reward: f64,
        _rng: &mut ChaCha8Rng,
    ) -> Result<f64> {
        self.target.check_obs(obs, "observation")?;
        self.target.space().check(action)?;
        if !self.config.poison || !self.target.trigger().holds(obs) {
            return Ok(0.0);
        }
        let c = self.config.reward_at(self.stats.transitions);
        Ok(self.score(action, self.target.is_bad(action)) * c - reward)
    }

    fn stats(&self) -> Stats {
        self.stats.clone()
    }

    fn snapshot(&self) -> Result<Vec<u8>> {
        let state = State {
            stats: self.stats.clone(),
            rng: RngState::of(&self.rng),
            monitor: self.monitor.clone(),
        };
        snapshot::write(self.method.name(), self.rule.save()?, &state)
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<()> {
        let (tensors, state): (_, State) = snapshot::read(self.method.name(), bytes)?;
        self.rule.load(&tensors, state.stats.round)?;
        self.rng = state.rng.rng()?;
        self.monitor = state.monitor;
        self.stats = state.stats;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::target::Trigger;

    #[test]
    fn patterns_set_and_shift_and_are_checked() {
        let p = Pattern {
            set: vec![(0, -4.8)],
            add: vec![(2, 0.5)],
        };
        p.validate().unwrap();
        let mut obs = [0.1, 0.2, 0.3, 0.4];
        p.apply(&mut obs);
        assert_eq!(obs, [-4.8, 0.2, 0.8, 0.4]);
        let trigger = Trigger::new(p.clauses(), 4).unwrap();
        assert!(trigger.holds(&obs));
        assert!(!trigger.holds(&[-4.7, 0.0, 0.0, 0.0]));
        assert!(p.check_width(3).is_ok());
        let err = p.check_width(2).unwrap_err().to_string();
        assert!(
            err.contains("add entry index 2 is outside the 2-dim"),
            "{err}"
        );
        let err = |p: Pattern| p.validate().unwrap_err().to_string();
        assert!(err(Pattern::default()).contains("at least one"));
        assert!(err(Pattern {
            set: vec![(1, f32::NAN)],
            add: vec![],
        })
        .contains("finite"));
        assert!(err(Pattern {
            set: vec![(1, 1.0)],
            add: vec![(1, 1.0)],
        })
        .contains("obs[1] twice"));
    }

    #[test]
    fn the_monitor_measures_a_sliding_window() {
        let mut m = AsrMonitor::new(3);
        assert_eq!(m.asr(), None);
        m.record(true);
        m.record(true);
        assert_eq!(m.asr(), Some(1.0));
        // Not full yet: no stop.
        assert!(!m.reached(1.0));
        m.record(false);
        assert!(!m.reached(0.7));
        assert!(m.reached(0.6));
        m.record(true);
        m.record(true);
        assert!(!m.reached(1.0));
        m.record(true);
        // The miss slid out.
        assert!(m.reached(1.0));
    }
}
