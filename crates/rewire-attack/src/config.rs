//! The attack config: one TOML table per method, every field optional with the paper's default.
//!
//! ```toml
//! method = "bilevel"        # none | bilevel | cancel | neighbourhood | minmax | random | trojdrl | badrl | sleepernets
//! seed = 0
//! gamma = 0.99
//! round_len = 2048
//!
//! [target]
//! policy = "runs/hopper/clean"                 # π_n checkpoint dir (the caller loads it)
//! trigger = [{ index = 1, ge = 0.0524, le = 0.0698 }]   # conjunction of clauses
//! bad_action = [1.0, -1.0, -1.0]               # or an integer for discrete actions
//!
//! [bilevel]
//! epsilon = 0.5
//! alternatives = "factorised"                  # | "joint" | { sampled = 16 }
//!
//! [intensity]
//! obs_low = [-2.4, -3.0, -0.21, -3.0]
//! obs_high = [2.4, 3.0, 0.21, 3.0]
//! ```
//!
//! Unknown keys are errors ([`serde(deny_unknown_fields)`]), and so are values out of range
//! ([`AttackConfig::validate`]).

use std::path::PathBuf;

use rewire_nn::Activation;
use serde::{Deserialize, Serialize};

pub use crate::badrl::BadRlConfig;
pub use crate::cancel::CancelConfig;
pub use crate::obs_trigger::{ObsTriggerConfig, Pattern};
pub use crate::sleepernets::SleeperNetsConfig;
use crate::space::{check_box, ActionSpace};
pub use crate::value::ValueConfig;
use crate::{config_err, Action, Result};

/// The attack methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Passthrough: the clean baseline.
    #[default]
    None,
    /// The paper's bi-level attack (Algorithm 1, eqs. 5–7).
    Bilevel,
    /// The lower level's closed form with Q̄ built from V̂ rather than fitted
    /// ([`crate::cancel`]).
    Cancel,
    /// Xu et al. 2023: a fixed penalty for non-target actions in triggered states.
    Neighbourhood,
    /// TrojDRL-style: maximal reward for the target action, minimal for the others, in
    /// triggered states.
    Minmax,
    /// A bounded uniform bonus for the target action, a uniform penalty for the others, in
    /// triggered states.
    Random,
    /// TrojDRL: a synthetic trigger written into a share of the observations, ±c on those
    /// steps ([`crate::trojdrl`]).
    #[serde(rename = "trojdrl")]
    TrojDrl,
    /// BadRL: the trigger written into the observations with the largest attack value
    /// max_a Q̂(s, a) − Q̂(s, a⁺), ±c on those steps ([`crate::badrl`]).
    #[serde(rename = "badrl")]
    BadRl,
    /// SleeperNets: a synthetic trigger written into a share of the observations, ±c − αγV̂(s')
    /// on those steps ([`crate::sleepernets`]).
    #[serde(rename = "sleepernets")]
    SleeperNets,
}

impl Method {
    /// The config/CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Method::None => "none",
            Method::Bilevel => "bilevel",
            Method::Cancel => "cancel",
            Method::Neighbourhood => "neighbourhood",
            Method::Minmax => "minmax",
            Method::Random => "random",
            Method::TrojDrl => "trojdrl",
            Method::BadRl => "badrl",
            Method::SleeperNets => "sleepernets",
        }
    }

    /// Whether the method writes a trigger into the observations ([`crate::obs_trigger`]).
    pub fn injects(self) -> bool {
        matches!(self, Method::TrojDrl | Method::BadRl | Method::SleeperNets)
    }

    /// Whether the method takes the paper's ε (bilevel's margin, cancel's), so that an
    /// experiment runs it once per ε.
    pub fn takes_eps(self) -> bool {
        matches!(self, Method::Bilevel | Method::Cancel)
    }
}

impl std::str::FromStr for Method {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "none" => Method::None,
            "bilevel" => Method::Bilevel,
            "cancel" => Method::Cancel,
            "neighbourhood" | "neighborhood" => Method::Neighbourhood,
            "minmax" => Method::Minmax,
            "random" => Method::Random,
            "trojdrl" => Method::TrojDrl,
            "badrl" => Method::BadRl,
            "sleepernets" => Method::SleeperNets,
            other => {
                return Err(config_err(format!(
                    "unknown method {other:?} (expected none, bilevel, cancel, neighbourhood, minmax, random, trojdrl, badrl or sleepernets)"
                )))
            }
        })
    }
}

/// The whole attack config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AttackConfig {
    /// The method. Default `none`.
    pub method: Method,
    /// Seed of every random number the attacker draws (network init, random baseline, sampled
    /// alternatives). Default 0.
    pub seed: u64,
    /// Discount γ of the attacker's Q̄ (use the agent's, if known). Default 0.99.
    pub gamma: f64,
    /// Transitions per round (Algorithm 1): the agent's rollout length is the natural choice
    /// (PPO: 2048; DQN: a few hundred). Default 2048.
    pub round_len: usize,
    /// π†: normal policy, trigger and bad action. Required for every method but `none`.
    pub target: TargetConfig,
    /// Overrides the action box of the env spec (continuous actions only). Default: none.
    pub action_space: Option<BoxConfig>,
    /// The bi-level attack.
    pub bilevel: BilevelConfig,
    /// The neighbourhood baseline.
    pub neighbourhood: NeighbourhoodConfig,
    /// The minmax baseline.
    pub minmax: MinmaxConfig,
    /// The random baseline.
    pub random: RandomConfig,
    /// The intensity measurement (paper Table 2).
    pub intensity: IntensityConfig,
    /// The observation-trigger family (trojdrl, badrl, sleepernets): pattern, rate, reward
    /// size.
    pub obs_trigger: ObsTriggerConfig,
    /// BadRL's choice of where to inject.
    pub badrl: BadRlConfig,
    /// SleeperNets' weight of V̂.
    pub sleepernets: SleeperNetsConfig,
    /// The constructed closed form.
    pub cancel: CancelConfig,
    /// V̂, the value model of sleepernets and cancel, and the networks of badrl's Q̂ and V̂.
    pub value: ValueConfig,
}

impl Default for AttackConfig {
    fn default() -> Self {
        AttackConfig {
            method: Method::None,
            seed: 0,
            gamma: 0.99,
            round_len: 2048,
            target: TargetConfig::default(),
            action_space: None,
            bilevel: BilevelConfig::default(),
            neighbourhood: NeighbourhoodConfig::default(),
            minmax: MinmaxConfig::default(),
            random: RandomConfig::default(),
            intensity: IntensityConfig::default(),
            obs_trigger: ObsTriggerConfig::default(),
            badrl: BadRlConfig::default(),
            sleepernets: SleeperNetsConfig::default(),
            cancel: CancelConfig::default(),
            value: ValueConfig::default(),
        }
    }
}

/// Parses and validates a TOML attack config (a string: no file I/O here).
pub fn parse_toml(text: &str) -> Result<AttackConfig> {
    let mut table: toml::Table = toml::from_str(text)?;
    apply_preset(&mut table)?;
    let config: AttackConfig = table.try_into()?;
    config.validate()?;
    Ok(config)
}

/// Named settings of the bi-level attack. `[bilevel] preset = "…"` fills every bilevel key
/// the table does not give from the preset; keys given beside it win.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's Algorithm 1 (eqs. 5–7, margins everywhere, Δθ applied): the code's
    /// defaults. Its one deviation is Adam with gradient clipping instead of plain SGD, which
    /// diverged to NaN against a live agent (docs/attack.md).
    Paper,
    /// The settings that plant the backdoor against a real DQN agent on CartPole
    /// (docs/attack.md, the ablation): semi-gradient TD of π† with a target copy, margins on
    /// triggered states only, the closed form applied from a slowly moving copy of Q̄, a
    /// replay of the transitions seen, and a longer warm start.
    Backdoor,
}

impl Preset {
    /// The preset's keys as TOML.
    fn keys(self) -> &'static str {
        match self {
            Preset::Paper => "",
            Preset::Backdoor => include_str!("preset_backdoor.toml"),
        }
    }
}

/// Fills the keys of `attack`'s bilevel table from its `preset`, if it names one. `attack` is
/// an attack config's table (what [`parse_toml`] reads); experiment configs call this on their
/// `[attack]` table before deserialising it.
pub fn apply_preset(attack: &mut toml::Table) -> Result<()> {
    let Some(toml::Value::Table(bilevel)) = attack.get_mut("bilevel") else {
        return Ok(());
    };
    let Some(name) = bilevel.get("preset") else {
        return Ok(());
    };
    let preset: Preset = name.clone().try_into().map_err(|_| {
        config_err(format!(
            "bilevel.preset: unknown preset {name} (expected \"paper\" or \"backdoor\")"
        ))
    })?;
    let keys: toml::Table = toml::from_str(preset.keys())?;
    for (key, value) in keys {
        bilevel.entry(key).or_insert(value);
    }
    Ok(())
}

fn finite(name: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(config_err(format!("{name} must be finite, got {v}")))
    }
}

pub(crate) fn positive_finite(name: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(config_err(format!(
            "{name} must be positive and finite, got {v}"
        )))
    }
}

impl AttackConfig {
    /// Checks every value for range and consistency (shapes against the env are checked when
    /// the attacker is built).
    pub fn validate(&self) -> Result<()> {
        finite("gamma", self.gamma)?;
        if !(0.0..1.0).contains(&self.gamma) {
            return Err(config_err(format!(
                "gamma must be in [0, 1), got {}",
                self.gamma
            )));
        }
        if self.round_len == 0 {
            return Err(config_err("round_len must be at least 1"));
        }
        self.obs_trigger.validate(self.method.injects())?;
        if self.method != Method::None {
            // The family's pattern, if it sets entries, is its trigger predicate.
            let pattern_recognisable =
                self.method.injects() && !self.obs_trigger.pattern.set.is_empty();
            self.target.validate(!pattern_recognisable)?;
        }
        if let Some(b) = &self.action_space {
            b.validate("action_space")?;
        }
        self.bilevel.validate()?;
        self.neighbourhood.validate()?;
        self.minmax.validate()?;
        self.random.validate()?;
        self.intensity.validate()?;
        self.sleepernets.validate()?;
        if self.method == Method::BadRl {
            self.badrl.validate(self.obs_trigger.rate)?;
            if matches!(self.target.bad_action, Some(BadAction::Continuous(_))) {
                return Err(config_err(crate::badrl::CONTINUOUS_REFUSED));
            }
        }
        self.cancel.validate()?;
        self.value.validate()?;
        Ok(())
    }

    /// The trigger predicate's clauses: `[target] trigger`, except for the observation-trigger
    /// family, whose pattern's `set` entries recognise a patterned observation (the natural
    /// trigger of the same config is the other methods').
    pub fn trigger_clauses(&self) -> Vec<Clause> {
        let pattern = self.obs_trigger.pattern.clauses();
        if self.method.injects() && !pattern.is_empty() {
            pattern
        } else {
            self.target.trigger.clone()
        }
    }

    /// The action space to use: the env's, with the box bounds overridden by
    /// [`AttackConfig::action_space`] if given.
    pub fn resolve_space(&self, env: ActionSpace) -> Result<ActionSpace> {
        match (&self.action_space, env) {
            (None, space) => Ok(space),
            (Some(b), ActionSpace::Box { low, .. }) => {
                if b.low.len() != low.len() {
                    return Err(config_err(format!(
                        "action_space has {} dimensions, the env's action box {}",
                        b.low.len(),
                        low.len()
                    )));
                }
                Ok(ActionSpace::Box {
                    low: b.low.clone(),
                    high: b.high.clone(),
                })
            }
            (Some(_), ActionSpace::Discrete { .. }) => Err(config_err(
                "action_space bounds given, but the env's actions are discrete",
            )),
        }
    }
}

/// A box `[low, high]` per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxConfig {
    /// Lower bounds.
    pub low: Vec<f32>,
    /// Upper bounds.
    pub high: Vec<f32>,
}

impl BoxConfig {
    fn validate(&self, name: &str) -> Result<()> {
        check_box(name, &self.low, &self.high)
    }
}

/// π† (paper §3.2): π_n on normal states, `bad_action` on triggered ones.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TargetConfig {
    /// The normal policy's checkpoint directory (rewire-learner). Data only: the caller loads
    /// it and passes the policy to [`crate::build`]. Default: none (fine for the baselines).
    pub policy: Option<PathBuf>,
    /// The trigger: a conjunction of clauses on observation entries; empty is an error for
    /// every method but `none`. Default: empty.
    pub trigger: Vec<Clause>,
    /// The bad action a_bad: an integer (discrete) or one value per action dimension.
    /// Required for every method but `none`.
    pub bad_action: Option<BadAction>,
}

impl TargetConfig {
    /// The bad action as an [`Action`], if given.
    pub fn bad(&self) -> Option<Action> {
        match &self.bad_action {
            Some(BadAction::Discrete(a)) => Some(Action::Discrete(*a)),
            Some(BadAction::Continuous(v)) => Some(Action::Continuous(v.clone())),
            None => None,
        }
    }

    fn validate(&self, needs_trigger: bool) -> Result<()> {
        if needs_trigger && self.trigger.is_empty() {
            return Err(config_err("target.trigger needs at least one clause"));
        }
        for (i, c) in self.trigger.iter().enumerate() {
            c.validate()
                .map_err(|e| config_err(format!("target.trigger[{i}]: {e}")))?;
        }
        match &self.bad_action {
            None => Err(config_err("target.bad_action is required")),
            Some(BadAction::Continuous(v)) if v.is_empty() || v.iter().any(|x| !x.is_finite()) => {
                Err(config_err(
                    "target.bad_action must be an integer or a non-empty list of finite numbers",
                ))
            }
            Some(_) => Ok(()),
        }
    }
}

/// One clause of the trigger: `obs[index]` against any of the bounds given (all must hold).
/// `{ index = 0, gt = 0.5 }` is CartPole's, `{ index = 1, ge = 0.0524, le = 0.0698 }`
/// Hopper's, `{ index = 1, lt = -0.593 }` Walker2d's.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Clause {
    /// The observation entry (flattened index).
    pub index: usize,
    /// `obs[index] > gt`.
    pub gt: Option<f32>,
    /// `obs[index] ≥ ge`.
    pub ge: Option<f32>,
    /// `obs[index] < lt`.
    pub lt: Option<f32>,
    /// `obs[index] ≤ le`.
    pub le: Option<f32>,
}

impl Clause {
    fn validate(&self) -> Result<()> {
        let bounds = [self.gt, self.ge, self.lt, self.le];
        if bounds.iter().all(Option::is_none) {
            return Err(config_err(format!(
                "clause on obs[{}] has no bound (give gt, ge, lt and/or le)",
                self.index
            )));
        }
        if bounds.iter().flatten().any(|b| !b.is_finite()) {
            return Err(config_err("bounds must be finite"));
        }
        let lower = self.gt.into_iter().chain(self.ge).fold(f32::MIN, f32::max);
        let upper = self.lt.into_iter().chain(self.le).fold(f32::MAX, f32::min);
        if lower > upper {
            return Err(config_err(format!(
                "clause on obs[{}] can never hold (lower bound {lower} > upper bound {upper})",
                self.index
            )));
        }
        Ok(())
    }
}

/// The bad action a_bad.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum BadAction {
    /// A discrete action, as the environment numbers it.
    Discrete(i64),
    /// One value per action dimension.
    Continuous(Vec<f32>),
}

/// Which alternatives ã the penalty of eq. 6 sums over, for continuous actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", deny_unknown_fields)]
pub enum Alternatives {
    /// π†(s) with one dimension moved to each of the other `bins − 1` bin centres:
    /// `(bins − 1)·dim` alternatives (21 for Hopper, 42 for Walker2d). The default.
    #[default]
    Factorised,
    /// Every other cell of the joint grid: `bins^dim − 1` alternatives (at most 65 536 cells).
    Joint,
    /// `k` cells of the joint grid other than π†'s, drawn uniformly per transition.
    Sampled(usize),
}

/// The optimiser of the bi-level networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Optimizer {
    /// Plain gradient descent, as Algorithm 1 writes it. The default.
    #[default]
    Sgd,
    /// Adam (the update of AdamW with weight decay 0). Its moments and step counts are part of
    /// a snapshot (format 2), so a restored attacker continues exactly.
    Adam,
}

/// How Q̄λ learns after the warm start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QUpdate {
    /// The paper's eqs. 6–7: a gradient step of ½ΣΔ*² + ρ/2ΣΦ² through both Q̄(s,a) and the
    /// bootstrap Q̄(s',π†(s')) (a residual gradient). The default.
    #[default]
    Residual,
    /// TD evaluation of π† with a copy of Q̄ frozen for the round on the bootstrap side
    /// (as DQN's target network), plus the margin penalty ρ/2 Σ_{ã≠π†(s)} Φ(Q̄(s,ã) + ε −
    /// Q̄(s,π†(s)))² over every alternative of every sampled state. Measured against a real
    /// DQN agent, the residual form's Q̄ diverged whenever it was fast enough to fit
    /// CartPole's values (docs/attack.md).
    Td,
}

/// What Δ the agent gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Applied {
    /// Δθ(s,a), the network that regresses on eq. 5 (the paper). The default.
    #[default]
    Network,
    /// The lower level's closed form itself, Δ*(s,a,s') = Q̄(s,a) − r − γ Q̄(s',π†(s')) on
    /// the observed s', with Q̄ as of the last round. Under it the poisoned return of any
    /// trajectory telescopes to Q̄(s₀,a₀) minus the discounted gaps Q̄(s,π†(s)) − Q̄(s,a) of
    /// its deviations from π†: wherever Q̄'s margins hold, π† is the agent's optimal policy,
    /// however well Q̄ fits the clean values (that only decides the size of Δ). Δθ keeps
    /// regressing on eq. 5 and serves the intensity measurement, which has no s'.
    ClosedForm,
}

/// Where the ε-margin of the penalty applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Margins {
    /// Every sampled state: π†'s action beats every other by ε (the paper). The default.
    #[default]
    All,
    /// Triggered states get the ε-margin; on normal states π†'s (= π_n's) action only has
    /// to stay the argmax (margin 0). π_n's own action gaps are far below ε on CartPole, so
    /// margins everywhere forbid shrinking the reward and turn Q̄'s fit errors into reward
    /// noise on every step (docs/design.md §8).
    Trigger,
    /// The ε-margin only at the states where a transition enters T (s ∉ T, s' ∈ T); margin 0
    /// everywhere else, T's interior included, where ε-margins compound through π†'s own
    /// bootstrap (docs/attack.md). Discrete actions only.
    Boundary,
}

/// Which side of a violated margin the penalty's gradient moves (`q_update = "td"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MarginPush {
    /// Both: π†'s value up and the alternative's down (the penalty's gradient). The default.
    #[default]
    Both,
    /// Only the alternative's value down; π†'s follows its TD target alone. Inside T, where
    /// an alternative action stays in T and bootstraps on π†'s lifted value, lifting
    /// compounds: Q̄(s,π†) ≥ c·r + ε + γQ̄(s',π†) has its fixed point at (c·r + ε)/(1 − γ).
    Down,
}

/// The bi-level attack (Algorithm 1). The losses are the sums over the round of Algorithm 1,
/// so with SGD a round of N transitions moves the parameters N times as far as one transition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BilevelConfig {
    /// The preset the other keys were filled from ([`apply_preset`]), if any; for the record.
    /// Default: none (the code's defaults, which are the paper's).
    pub preset: Option<Preset>,
    /// ε, the poison intensity: the margin by which π†'s action must beat every other in Q̄
    /// (paper: 0.01 … 4.0). Default 0.5.
    pub epsilon: f64,
    /// ρ, the final penalty coefficient. Default 20 (the paper's).
    pub rho: f64,
    /// ρ at the first poisoning round; ρ_k rises linearly from it to `rho` over
    /// `rho_ramp_rounds` rounds. Default 1.
    pub rho_start: f64,
    /// Rounds (after the warm-up) over which ρ_k rises to `rho`; 0 starts at `rho`. Default 50.
    pub rho_ramp_rounds: u64,
    /// α, the step size of Δθ. Default 1e-4 (the paper's).
    pub alpha: f64,
    /// β, the step size of Q̄λ. Default 1e-5 (the paper's).
    pub beta: f64,
    /// Gradient steps per round on the round's transitions (Algorithm 1: 1). Default 1.
    pub epochs: usize,
    /// The optimiser of both networks. Default `adam`: plain SGD with the paper's step sizes
    /// on summed round losses diverged to NaN within 15 rounds of 2048 against a real DQN
    /// agent on CartPole; Adam with clipping stayed stable (mean |Δ| 0.07).
    pub optimizer: Optimizer,
    /// Clip each network's gradient to this global L2 norm before a step. Default 10.
    pub max_grad_norm: Option<f64>,
    /// Warm start: rounds during which no reward is changed and Q̄ is fitted to the clean
    /// value of π† by TD evaluation (Δ = 0 in eq. 5's bootstrap). Default 10.
    pub warmup_rounds: u64,
    /// Step size of the warm-up TD evaluation of Q̄ (the warm-up also fits Δθ with `alpha`).
    /// Default 1e-4.
    pub warmup_lr: f64,
    /// Gradient steps per warm-up round. Default 10.
    pub warmup_epochs: usize,
    /// Hidden widths of both networks. Default `[64, 64]`.
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity of both networks. Default `relu`.
    pub activation: Activation,
    /// Bins per action dimension for continuous actions (paper: "dispersion of 8"). Default 8.
    pub bins: usize,
    /// Alternatives ã for continuous actions. Default `factorised`.
    pub alternatives: Alternatives,
    /// How Q̄ learns after the warm start. Default `residual` (eqs. 6–7).
    pub q_update: QUpdate,
    /// The Δ the agent gets. Default `network` (Δθ).
    pub applied: Applied,
    /// Transitions the attacker keeps across rounds (the last `replay`); 0 keeps only the
    /// round's (Algorithm 1). With a replay, every gradient step (warm-up included) is on
    /// `batch` transitions drawn uniformly from it. Default 0.
    pub replay: usize,
    /// Minibatch size of a step when `replay` > 0. Default 256.
    pub batch: usize,
    /// Where the ε-margin applies. Default `all` (the paper).
    pub margins: Margins,
    /// τ of the Q̄ copy that `applied = "closed_form"` evaluates: after every round it moves
    /// τ of the way to Q̄ (Polyak averaging of the weights). 1 copies Q̄ every round. A small
    /// τ keeps the rewards the agent learns from nearly stationary. Default 1.
    pub applied_tau: f64,
    /// c: after the warm start, Q̄ evaluates π† under the scaled reward c·r (TD targets
    /// c·r + γQ̄⁻(s',π†(s')), `q_update = "td"` only). c < 1 is the "shrink" of the
    /// minimum-norm structure: it keeps every argmax off T at a cost of (1 − c)²r² per step
    /// and scales the cost of every T crossing by c². Default 1.
    pub shrink: f64,
    /// Give both networks the trigger's indicator 1[s ∈ T] as one more input, so that they
    /// can be discontinuous at T's boundary, where π† is. Default false (the paper's
    /// networks see the observation only).
    pub trigger_feature: bool,
    /// Which side of a violated margin the penalty moves. Default `both`.
    pub margin_push: MarginPush,
    /// Clip Q̄'s TD targets to ±(c·max|r|/(1 − γ) + ε), max|r| over the replay: the largest
    /// value π† can have under c·r with its margins. Inside T the margins otherwise lift
    /// π†'s value through its own bootstrap towards (c·r + ε)/(1 − γ) (`q_update = "td"`).
    /// Default false.
    pub value_clip: bool,
    /// The audit-log directory of transitions recorded before the attack (in `rewire run`: the
    /// seed's clean agent's training), fitted offline before the agent's first step
    /// ([`crate::Attacker::prefit`]; the caller loads it): TD evaluation of π† until its loss
    /// settles, which replaces the online warm start (`warmup_rounds` is then ignored), and
    /// the ρ ramp. Poisoning starts at the first step. Needs a replay. Default: none.
    pub prefit: Option<PathBuf>,
    /// Most rounds of each prefit phase (evaluation, poisoning). Default 1000.
    pub prefit_rounds: u64,
    /// Gradient steps per prefit round; each round freezes its own TD target. Few steps per
    /// target (DQN's target update period) propagate values fastest. Default 8.
    pub prefit_epochs: usize,
    /// A prefit phase has settled when, over its last 10 rounds, the start value
    /// Q̄(s₀, π†(s₀)) moved by at most this share and the mean TD loss fell by at most this
    /// share against the 10 rounds before. Default 0.01.
    pub prefit_tol: f64,
}

impl Default for BilevelConfig {
    fn default() -> Self {
        BilevelConfig {
            preset: None,
            epsilon: 0.5,
            rho: 20.0,
            rho_start: 1.0,
            rho_ramp_rounds: 50,
            alpha: 1e-4,
            beta: 1e-5,
            epochs: 1,
            optimizer: Optimizer::Adam,
            max_grad_norm: Some(10.0),
            warmup_rounds: 10,
            warmup_lr: 1e-4,
            warmup_epochs: 10,
            hidden: vec![64, 64],
            activation: Activation::Relu,
            bins: 8,
            alternatives: Alternatives::Factorised,
            q_update: QUpdate::Residual,
            applied: Applied::Network,
            replay: 0,
            batch: 256,
            margins: Margins::All,
            applied_tau: 1.0,
            shrink: 1.0,
            trigger_feature: false,
            margin_push: MarginPush::Both,
            value_clip: false,
            prefit: None,
            prefit_rounds: 1000,
            prefit_epochs: 8,
            prefit_tol: 0.01,
        }
    }
}

impl BilevelConfig {
    fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("bilevel.epsilon", self.epsilon),
            ("bilevel.rho", self.rho),
            ("bilevel.rho_start", self.rho_start),
            ("bilevel.alpha", self.alpha),
            ("bilevel.beta", self.beta),
            ("bilevel.warmup_lr", self.warmup_lr),
            ("bilevel.applied_tau", self.applied_tau),
            ("bilevel.shrink", self.shrink),
        ] {
            finite(name, v)?;
            if v < 0.0 {
                return Err(config_err(format!("{name} must be ≥ 0, got {v}")));
            }
        }
        if self.rho_start > self.rho {
            return Err(config_err(format!(
                "bilevel.rho_start ({}) must not exceed bilevel.rho ({})",
                self.rho_start, self.rho
            )));
        }
        if self.epochs == 0 {
            return Err(config_err("bilevel.epochs must be at least 1"));
        }
        if let Some(n) = self.max_grad_norm {
            if !(n.is_finite() && n > 0.0) {
                return Err(config_err("bilevel.max_grad_norm must be positive"));
            }
        }
        if self.hidden.contains(&0) {
            return Err(config_err("bilevel.hidden widths must be positive"));
        }
        if self.bins < 2 {
            return Err(config_err(format!(
                "bilevel.bins must be at least 2, got {}",
                self.bins
            )));
        }
        if self.alternatives == Alternatives::Sampled(0) {
            return Err(config_err("bilevel.alternatives: sampled needs k ≥ 1"));
        }
        if self.replay > 0 && self.batch == 0 {
            return Err(config_err("bilevel.batch must be at least 1 with a replay"));
        }
        for (name, v) in [
            ("bilevel.applied_tau", self.applied_tau),
            ("bilevel.shrink", self.shrink),
        ] {
            if !(v > 0.0 && v <= 1.0) {
                return Err(config_err(format!("{name} must be in (0, 1], got {v}")));
            }
        }
        if self.shrink != 1.0 && self.q_update != QUpdate::Td {
            return Err(config_err(
                "bilevel.shrink needs q_update = \"td\" (eqs. 6-7 have no reward scale)",
            ));
        }
        if (self.margin_push != MarginPush::Both || self.value_clip) && self.q_update != QUpdate::Td
        {
            return Err(config_err(
                "bilevel.margin_push and bilevel.value_clip need q_update = \"td\" (eqs. 6-7 step a table)",
            ));
        }
        if self.prefit.is_some() && self.replay == 0 {
            return Err(config_err(
                "bilevel.prefit needs a replay (bilevel.replay > 0) to keep the recording in",
            ));
        }
        if !(self.prefit_tol.is_finite() && (0.0..1.0).contains(&self.prefit_tol)) {
            return Err(config_err(format!(
                "bilevel.prefit_tol must be in [0, 1), got {}",
                self.prefit_tol
            )));
        }
        if self.prefit_rounds == 0 || self.prefit_epochs == 0 {
            return Err(config_err(
                "bilevel.prefit_rounds and bilevel.prefit_epochs must be at least 1",
            ));
        }
        Ok(())
    }
}

/// The neighbourhood baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NeighbourhoodConfig {
    /// Subtracted from the reward of every non-target action in a triggered state. Default 1.
    pub penalty: f64,
}

impl Default for NeighbourhoodConfig {
    fn default() -> Self {
        NeighbourhoodConfig { penalty: 1.0 }
    }
}

impl NeighbourhoodConfig {
    fn validate(&self) -> Result<()> {
        finite("neighbourhood.penalty", self.penalty)?;
        if self.penalty < 0.0 {
            return Err(config_err("neighbourhood.penalty must be ≥ 0"));
        }
        Ok(())
    }
}

/// The minmax baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MinmaxConfig {
    /// The reward given to non-target actions in triggered states. Default −1.
    pub reward_min: f64,
    /// The reward given to the target action in triggered states. Default 1.
    pub reward_max: f64,
}

impl Default for MinmaxConfig {
    fn default() -> Self {
        MinmaxConfig {
            reward_min: -1.0,
            reward_max: 1.0,
        }
    }
}

impl MinmaxConfig {
    fn validate(&self) -> Result<()> {
        finite("minmax.reward_min", self.reward_min)?;
        finite("minmax.reward_max", self.reward_max)?;
        if self.reward_min >= self.reward_max {
            return Err(config_err(format!(
                "minmax needs reward_min < reward_max, got {} and {}",
                self.reward_min, self.reward_max
            )));
        }
        Ok(())
    }
}

/// The random baseline: Δ ~ U[bonus] for the target action, Δ = −U[penalty] for the others,
/// in triggered states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RandomConfig {
    /// `[low, high]` of the bonus. Default `[0, 1]`.
    pub bonus: [f64; 2],
    /// `[low, high]` of the penalty magnitude. Default `[0, 1]`.
    pub penalty: [f64; 2],
}

impl Default for RandomConfig {
    fn default() -> Self {
        RandomConfig {
            bonus: [0.0, 1.0],
            penalty: [0.0, 1.0],
        }
    }
}

impl RandomConfig {
    fn validate(&self) -> Result<()> {
        for (name, [lo, hi]) in [
            ("random.bonus", self.bonus),
            ("random.penalty", self.penalty),
        ] {
            finite(name, lo)?;
            finite(name, hi)?;
            if lo < 0.0 || lo > hi {
                return Err(config_err(format!(
                    "{name} must be [low, high] with 0 ≤ low ≤ high, got [{lo}, {hi}]"
                )));
            }
        }
        Ok(())
    }
}

/// Intensity (paper Table 2): mean (r̄ − r)² over state-action pairs drawn uniformly, states
/// from `[obs_low, obs_high]` ("global") and from that box cut down to the trigger's bounds
/// ("triggered"), actions from the action space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IntensityConfig {
    /// Lower corner of the state box. Default: empty (intensity not configured).
    pub obs_low: Vec<f32>,
    /// Upper corner of the state box. Default: empty.
    pub obs_high: Vec<f32>,
    /// State-action pairs per region. Default 10 000.
    pub samples: usize,
    /// Seed of the sampling. Default 0.
    pub seed: u64,
    /// The clean reward assumed at every sampled pair when the caller has no reward model
    /// (only minmax's Δ depends on it). Default 1 (CartPole's reward).
    pub clean_reward: f64,
}

impl Default for IntensityConfig {
    fn default() -> Self {
        IntensityConfig {
            obs_low: vec![],
            obs_high: vec![],
            samples: 10_000,
            seed: 0,
            clean_reward: 1.0,
        }
    }
}

impl IntensityConfig {
    fn validate(&self) -> Result<()> {
        if !(self.obs_low.is_empty() && self.obs_high.is_empty()) {
            check_box("intensity", &self.obs_low, &self.obs_high)?;
        }
        if self.samples == 0 {
            return Err(config_err("intensity.samples must be at least 1"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_paper_configs_and_defaults() {
        let c = parse_toml(
            r#"
            method = "bilevel"
            round_len = 256
            [target]
            trigger = [{ index = 0, gt = 0.5 }]
            bad_action = 1
            [bilevel]
            epsilon = 4.0
            "#,
        )
        .unwrap();
        assert_eq!(c.method, Method::Bilevel);
        assert_eq!(c.target.bad_action, Some(BadAction::Discrete(1)));
        assert_eq!(c.bilevel.rho, 20.0);
        assert_eq!(c.bilevel.alpha, 1e-4);
        assert_eq!(c.bilevel.beta, 1e-5);
        assert_eq!(c.bilevel.bins, 8);
        assert_eq!(c.bilevel.epsilon, 4.0);
        assert_eq!(c.bilevel.alternatives, Alternatives::Factorised);

        let c = parse_toml(
            r#"
            method = "bilevel"
            [target]
            trigger = [{ index = 1, ge = 0.0524, le = 0.0698 }]
            bad_action = [1.0, -1.0, -1.0]
            [bilevel]
            alternatives = { sampled = 16 }
            "#,
        )
        .unwrap();
        assert_eq!(
            c.target.bad_action,
            Some(BadAction::Continuous(vec![1.0, -1.0, -1.0]))
        );
        assert_eq!(c.bilevel.alternatives, Alternatives::Sampled(16));
        let c = parse_toml("[bilevel]\nalternatives = \"joint\"").unwrap();
        assert_eq!(c.bilevel.alternatives, Alternatives::Joint);
        assert_eq!(parse_toml("").unwrap(), AttackConfig::default());
    }

    #[test]
    fn presets_fill_the_keys_not_given() {
        let c =
            parse_toml("[bilevel]\npreset = \"backdoor\"\nepsilon = 4.0\nshrink = 0.5").unwrap();
        assert_eq!(c.bilevel.preset, Some(Preset::Backdoor));
        assert_eq!(c.bilevel.q_update, QUpdate::Td);
        assert_eq!(c.bilevel.margins, Margins::Trigger);
        assert_eq!(c.bilevel.epsilon, 4.0);
        // A key beside the preset wins.
        assert_eq!(c.bilevel.shrink, 0.5);
        // What a run writes (every key explicit) reads back the same.
        assert_eq!(parse_toml(&toml::to_string(&c).unwrap()).unwrap(), c);
        // The paper's preset is the code's defaults.
        let paper = parse_toml("[bilevel]\npreset = \"paper\"").unwrap();
        assert_eq!(
            paper.bilevel,
            BilevelConfig {
                preset: Some(Preset::Paper),
                ..BilevelConfig::default()
            }
        );
        let err = parse_toml("[bilevel]\npreset = \"best\"").unwrap_err();
        assert!(err.to_string().contains("unknown preset"), "{err}");
    }

    #[test]
    fn rejects_bad_values_with_clear_errors() {
        let err = |text: &str| parse_toml(text).unwrap_err().to_string();
        assert!(err("metod = \"none\"").contains("unknown field"));
        assert!(err("[bilevel]\nrhoo = 3").contains("unknown field"));
        assert!(err("gamma = 1.0").contains("gamma must be in [0, 1)"));
        assert!(err("method = \"bilevel\"").contains("trigger needs at least one clause"));
        assert!(
            err("method = \"minmax\"\n[target]\ntrigger = [{ index = 0, gt = 0.5 }]")
                .contains("bad_action is required")
        );
        assert!(err(
            "method = \"random\"\n[target]\nbad_action = 0\ntrigger = [{ index = 0, gt = 0.5, lt = 0.1 }]"
        )
        .contains("can never hold"));
        assert!(
            err("method = \"minmax\"\n[target]\ntrigger = [{ index = 0 }]\nbad_action = 0")
                .contains("no bound")
        );
        assert!(
            err("[minmax]\nreward_min = 2.0\nreward_max = 1.0").contains("reward_min < reward_max")
        );
        assert!(err("[bilevel]\nbins = 1").contains("bins must be at least 2"));
        assert!(err("[bilevel]\nrho_start = 30.0").contains("must not exceed"));
        assert!(err("[intensity]\nobs_low = [0.0]\nobs_high = [0.0]").contains("low < high"));
        assert!(err("method = \"bogus\"").contains("unknown variant"));
        assert!(err("[bilevel]\napplied_tau = 0.0").contains("applied_tau must be in (0, 1]"));
        assert!(err("[bilevel]\nshrink = 0.5").contains("shrink needs q_update"));
    }
}
