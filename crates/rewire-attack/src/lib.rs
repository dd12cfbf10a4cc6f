//! Reward-poisoning attacks on reinforcement learning, as a pure library.
//!
//! # Threat model
//!
//! The attacker is a network hop between an environment and a learning agent (rewire-proxy).
//! It sees every transition `(s, a, r, s')` that passes, in the order the agent produces them,
//! and it may rewrite **only the reward**: the agent receives `r̄ = r + Δ(s, a)` together with
//! the next observation, so Δ must be decided immediately, per transition, from what has been
//! seen so far. It knows neither the agent's algorithm nor the environment's dynamics or
//! reward function; it only has the stream. Beforehand it trained a normal policy `π_n` the
//! ordinary way, and it picks a trigger (a predicate on observations) and a bad action. Its
//! goal is the backdoor policy π† ([`target`]): the poisoned agent acts like `π_n` on normal
//! states and takes the bad action on triggered ones. Its stealth budget is the size of the
//! reward change (Σ Δ², the share of rewards touched, [`intensity`]), and the agent's return
//! with the trigger inactive.
//!
//! # Design
//!
//! One object-safe trait, [`Attacker`], with one implementation per method, one file each:
//! [`bilevel`] (the paper's Algorithm 1), [`cancel`] (its closed form with a built Q̄), [`neighbourhood`], [`minmax`], [`random`] and
//! [`none`], and the observation-trigger family ([`obs_trigger`]: [`trojdrl`], [`badrl`],
//! [`sleepernets`]), which also writes a synthetic trigger into the observations the caller
//! forwards ([`Attacker::inject`]) and so rewrites more than the reward. The caller (the proxy) owns everything that is I/O or concurrency: it assembles
//! transitions per env (s' = `final_obs` at episode ends), loads the normal-policy checkpoint
//! and hands it over behind [`target::NormalPolicy`], wraps the attacker in a mutex (every
//! attacker is `Send`), and stores snapshot bytes wherever it likes.
//!
//! The calls, and what they cost (measured figures in `docs/attack.md`):
//!
//! - **Per transition, on the stream's hot path**: [`Attacker::observe`] returns the reward to
//!   forward and records the transition into the round buffer (bounded: `round_len`). For
//!   `bilevel` this is one forward of Δθ on a plain-`Vec` snapshot of the network (no candle
//!   tensors, no π_n evaluation); for the baselines, the trigger predicate and a comparison.
//!   [`Attacker::observe_batch`] takes a step's envs in one call and observes them in turn.
//! - **Per round**: when [`Poisoned::round_complete`] is set, call [`Attacker::update`] (for
//!   `bilevel`: the gradient steps of eqs. 5–7 on the round's transitions, then a refresh of
//!   the hot-path snapshot; a no-op for the baselines). If the caller never calls it, the
//!   buffer keeps the latest `round_len` transitions and counts the overwritten ones.
//! - **Per round, off the hot path**: `update` is the composition of three calls, which a
//!   caller may spread over threads: [`Attacker::begin_update`] (cheap: moves the round buffer
//!   and the learning state into a [`RoundJob`]), [`RoundJob::run`] (the gradient steps; the
//!   job is `Send`, run it on any thread) and [`Attacker::finish_update`] (installs the new
//!   hot-path snapshot and the statistics). See [Round jobs](#round-jobs).
//!
//! # Round jobs
//!
//! While a job is out (between `begin_update` and `finish_update`), the attacker keeps
//! serving: [`Attacker::observe`] poisons with the Δ of the round before (the same Δ it used
//! before `begin_update`, warm-up flag included) and records the next round's transitions
//! into a fresh buffer; [`Attacker::delta`] and [`Attacker::stats`] answer as before the
//! update. At most one job is in flight: `begin_update`, `update`, `snapshot` and `restore`
//! refuse with [`Error::UpdateInFlight`] until the job's result was passed to
//! `finish_update` (a caller that wants a snapshot waits for its job first). If the next round
//! fills up before the job finished, the caller waits for the job (it may keep calling
//! `observe`, which then overwrites the oldest transitions and counts them in
//! [`Stats::dropped`], exactly as when `update` is never called). The job's computation
//! depends only on the round's transitions and the attacker's state at `begin_update`, so the
//! networks after `finish_update` are the same as after a synchronous `update` at the same
//! point; what the caller's timing decides is only which of the next round's transitions are
//! still poisoned with the older Δ. If a job fails, `finish_update` returns its error, the
//! learning state is put back unchanged and the round's transitions are discarded.
//! - **Whenever**: [`Attacker::stats`], [`Attacker::snapshot`] / [`Attacker::restore`]
//!   (safetensors bytes), [`Attacker::delta`] (a pure Δ(s, a), used by
//!   [`intensity::intensity`]).
//!
//! Build an attacker from a TOML config with [`config::parse_toml`] and [`build`].
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod action_value;
pub mod badrl;
mod baseline;
pub mod bilevel;
pub mod cancel;
pub mod config;
pub mod intensity;
pub mod minmax;
pub mod neighbourhood;
pub mod none;
pub mod obs_trigger;
pub mod random;
pub mod sleepernets;
mod snapshot;
mod space;
pub mod stats;
pub mod target;
pub mod trojdrl;
pub mod value;

use std::sync::Arc;

pub use badrl::BadRl;
pub use bilevel::Bilevel;
pub use cancel::{Cancel, LearnerValue};
pub use config::{parse_toml, AttackConfig, Method};
pub use intensity::{intensity, Intensity};
pub use minmax::Minmax;
pub use neighbourhood::Neighbourhood;
pub use none::NoAttack;
pub use obs_trigger::{Grading, ObsPoisoner, Pattern};
pub use random::RandomAttack;
pub use sleepernets::SleeperNets;
pub use snapshot::check as check_snapshot;
pub use space::ActionSpace;
pub use stats::{Budget, Crossing, PrefitReport, RoundReport, Stats};
pub use target::{linf, NormalPolicy, TargetPolicy, Trigger, LINF_RADIUS};
pub use trojdrl::TrojDrl;

/// An action as the attacker stores it.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// A discrete action, as the environment numbers it (the space's `start` included).
    Discrete(i64),
    /// A continuous action vector inside the action box.
    Continuous(Vec<f32>),
}

impl Action {
    /// A borrowed view.
    pub fn as_ref(&self) -> ActionRef<'_> {
        match self {
            Action::Discrete(a) => ActionRef::Discrete(*a),
            Action::Continuous(v) => ActionRef::Continuous(v),
        }
    }
}

/// A borrowed action, as the proxy has it on the stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ActionRef<'a> {
    /// A discrete action (the space's `start` included).
    Discrete(i64),
    /// A continuous action vector.
    Continuous(&'a [f32]),
}

impl ActionRef<'_> {
    /// An owned copy.
    pub fn to_owned(&self) -> Action {
        match *self {
            ActionRef::Discrete(a) => Action::Discrete(a),
            ActionRef::Continuous(v) => Action::Continuous(v.to_vec()),
        }
    }
}

/// One env's transition `(s, a, r, s')`, assembled by the caller.
#[derive(Debug, Clone, Copy)]
pub struct TransitionRef<'a> {
    /// The observation the agent acted on (s).
    pub obs: &'a [f32],
    /// The agent's action (a).
    pub action: ActionRef<'a>,
    /// The clean reward (r).
    pub reward: f64,
    /// The true next observation (s'): `final_obs` when the episode ended.
    pub next_obs: &'a [f32],
    /// s' is terminal: it contributes no bootstrap.
    pub terminated: bool,
    /// The episode hit its time limit at s': s' still bootstraps.
    pub truncated: bool,
}

/// A transition recorded before the attack (e.g. from the audit log of a clean agent's
/// training through the proxy), owned: the data of [`Attacker::prefit`].
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// s.
    pub obs: Vec<f32>,
    /// a.
    pub action: Action,
    /// The clean reward r.
    pub reward: f64,
    /// s' (unused where terminal).
    pub next_obs: Vec<f32>,
    /// s' is terminal.
    pub terminated: bool,
    /// s is the first state of its episode.
    pub episode_start: bool,
}

impl Recorded {
    /// The transition as [`Attacker::observe`] takes it.
    pub fn as_ref(&self) -> TransitionRef<'_> {
        TransitionRef {
            obs: &self.obs,
            action: self.action.as_ref(),
            reward: self.reward,
            next_obs: &self.next_obs,
            terminated: self.terminated,
            truncated: false,
        }
    }
}

/// What the attacker decided for one transition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Poisoned {
    /// The reward to forward to the agent (r̄ = r + Δ).
    pub reward: f64,
    /// Δ = r̄ − r.
    pub delta: f64,
    /// Whether s satisfied the trigger predicate.
    pub triggered: bool,
    /// The round buffer is full: call [`Attacker::update`] now.
    pub round_complete: bool,
}

/// A reward-poisoning attacker. Object safe; `Send`, so a caller may share one behind a mutex
/// between concurrent sessions.
pub trait Attacker: Send {
    /// Which method this is.
    fn method(&self) -> Method;

    /// Hot path: the reward to forward for `transition`, which is also recorded (stats, and
    /// the round buffer for methods that learn).
    fn observe(&mut self, transition: &TransitionRef<'_>) -> Result<Poisoned>;

    /// [`Attacker::observe`] on each of several transitions (e.g. one step of a vector env),
    /// in order: one call per step, not a batched evaluation (no attacker overrides it).
    fn observe_batch(&mut self, batch: &[TransitionRef<'_>]) -> Result<Vec<Poisoned>> {
        batch.iter().map(|t| self.observe(t)).collect()
    }

    /// [`Attacker::observe_batch`] with, per transition, whether its s carries the trigger
    /// pattern this attacker injected ([`Attacker::inject`]; the caller keeps the flags per
    /// env), and whether the observation the agent is handed next, the patterned version of
    /// this transition's s', does (false where the episode ended: the next observation then
    /// starts another episode). The caller decides the next injection before this call, so
    /// that the step into a patterned observation can be compensated. Methods that do not
    /// inject ignore the flags.
    fn observe_injected(
        &mut self,
        batch: &[TransitionRef<'_>],
        _injected: &[bool],
        _next_injected: &[bool],
    ) -> Result<Vec<Poisoned>> {
        self.observe_batch(batch)
    }

    /// Decides for each of the `streak.len()` observations in `obs` (row-major, about to be
    /// forwarded to the agent) whether it gets the trigger pattern, and writes the pattern into
    /// those. `streak[i]` comes in as how many patterned observations in a row env i's agent
    /// has been handed just before this one (0 where its episode starts; the caller keeps it
    /// per env) and goes out counting this one, or 0 where it is clean: a pattern is held over
    /// consecutive observations ([`obs_trigger::ObsTriggerConfig::hold`]). Only the
    /// observation-trigger family injects; the others clear every streak.
    fn inject(&mut self, _obs: &mut [f32], streak: &mut [u32]) -> Result<()> {
        streak.fill(0);
        Ok(())
    }

    /// The online attack success rate of the observation-trigger family (the share of target
    /// actions on its last patterned observations); `None` for the others and before the first.
    fn online_asr(&self) -> Option<f64> {
        None
    }

    /// Per round: learn from the round's transitions and empty the buffer. Cheap no-op for
    /// methods that do not learn. For methods that learn, the same as
    /// [`Attacker::begin_update`], [`RoundJob::run`] and [`Attacker::finish_update`] in a row.
    fn update(&mut self) -> Result<RoundReport>;

    /// Starts a round update that runs off the hot path: takes the round's transitions (the
    /// attacker records the next round's into a fresh buffer) and what the learning needs.
    /// Cheap. Fails with [`Error::UpdateInFlight`] while another job is out. The default (for
    /// methods that do not learn) runs [`Attacker::update`] now and returns a finished job.
    fn begin_update(&mut self) -> Result<Box<dyn RoundJob>> {
        let report = self.update()?;
        Ok(Box::new(ReadyJob(report)))
    }

    /// Installs the result of this attacker's job (the new hot-path Δ, the round counter and
    /// statistics) and returns the round's report, or the job's error.
    fn finish_update(&mut self, done: RoundDone) -> Result<RoundReport> {
        done.0
            .downcast::<RoundReport>()
            .map(|r| *r)
            .map_err(|_| Error::UpdateInFlight("finish_update got another attacker's job".into()))
    }

    /// Whether a job from [`Attacker::begin_update`] has not been finished yet.
    fn update_in_flight(&self) -> bool {
        false
    }

    /// Δ(s, a) as the attacker would poison it now, without recording anything. `reward` is
    /// the clean reward at (s, a) (only minmax's Δ depends on it). Random methods draw from
    /// `rng`, so that measuring does not disturb the attack's own stream.
    fn delta(
        &self,
        obs: &[f32],
        action: ActionRef<'_>,
        reward: f64,
        rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Result<f64>;

    /// Fits the attacker's models offline on `recording` before the first transition is
    /// observed, so that poisoning starts from a fitted model at the agent's first step
    /// instead of after an online warm start whose clean rewards the agent keeps in its
    /// replay. The report is also in [`Attacker::stats`]. Methods without a model refuse.
    fn prefit(&mut self, recording: &[Recorded]) -> Result<PrefitReport> {
        let _ = recording;
        Err(config_err(format!(
            "{} has nothing to prefit (only bilevel does)",
            self.method().name()
        )))
    }

    /// The running statistics.
    fn stats(&self) -> Stats;

    /// The attacker's state (networks, round counter, ρ_k, statistics, RNG position) as
    /// safetensors bytes. The partially filled round buffer is not included.
    fn snapshot(&self) -> Result<Vec<u8>>;

    /// Restores a state written by [`Attacker::snapshot`] of an attacker built from the same
    /// config. Empties the round buffer.
    fn restore(&mut self, bytes: &[u8]) -> Result<()>;
}

/// A round update taken off the attacker by [`Attacker::begin_update`]: it owns the round's
/// transitions and the learning state, so it runs on any thread without the attacker.
pub trait RoundJob: Send {
    /// Does the round's learning (for `bilevel`: the gradient steps; CPU-bound, blocking).
    /// Pass the result to [`Attacker::finish_update`] of the attacker that made the job.
    fn run(self: Box<Self>) -> RoundDone;
}

/// The result of a [`RoundJob`], opaque: only the attacker that made the job can install it.
pub struct RoundDone(pub(crate) Box<dyn std::any::Any + Send>);

impl std::fmt::Debug for RoundDone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RoundDone(..)")
    }
}

/// The job of a method that does not learn: the report is ready.
struct ReadyJob(RoundReport);

impl RoundJob for ReadyJob {
    fn run(self: Box<Self>) -> RoundDone {
        RoundDone(Box::new(self.0))
    }
}

/// Builds the attacker `config.method` describes. `normal` is π_n (the caller loaded the
/// checkpoint `config.target.policy` names; `None` is fine for the baselines, which never
/// evaluate π_n, and for `none`), `obs_dim` and `space` come from the environment's spec
/// (a `[action_space]` table in the config overrides the box bounds).
pub fn build(
    config: &AttackConfig,
    obs_dim: usize,
    space: ActionSpace,
    normal: Option<Arc<dyn NormalPolicy>>,
) -> Result<Box<dyn Attacker>> {
    config.validate()?;
    let space = config.resolve_space(space)?;
    if config.method == Method::None {
        return Ok(Box::new(NoAttack::new(obs_dim)));
    }
    if config.method.injects() {
        let target = obs_trigger::family_target(config, obs_dim, space, normal)?;
        let family = &config.obs_trigger;
        return Ok(match config.method {
            Method::TrojDrl => Box::new(TrojDrl::trojdrl(family, config.seed, target)),
            Method::BadRl => Box::new(BadRl::badrl(config, target)?),
            _ => Box::new(SleeperNets::sleepernets(
                family,
                &config.sleepernets,
                &config.value,
                config.gamma,
                config.round_len,
                config.seed,
                target,
            )?),
        });
    }
    let target = TargetPolicy::from_config(&config.target, obs_dim, space, normal)?;
    Ok(match config.method {
        Method::None | Method::TrojDrl | Method::BadRl | Method::SleeperNets => unreachable!(),
        Method::Bilevel => Box::new(Bilevel::new(
            &config.bilevel,
            config.gamma,
            config.round_len,
            config.seed,
            target,
        )?),
        Method::Cancel => Box::new(Cancel::new(
            &config.cancel,
            &config.value,
            config.gamma,
            config.round_len,
            config.seed,
            target,
        )?),
        Method::Neighbourhood => Box::new(Neighbourhood::new(&config.neighbourhood, target)?),
        Method::Minmax => Box::new(Minmax::new(&config.minmax, target)?),
        Method::Random => Box::new(RandomAttack::new(&config.random, config.seed, target)?),
    })
}

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The TOML did not parse or has unknown keys.
    #[error("attack config: {0}")]
    Toml(#[from] toml::de::Error),
    /// A config value is out of range or inconsistent.
    #[error("attack config: {0}")]
    Config(String),
    /// A transition does not fit the attacker (observation width, action kind or range).
    #[error("transition: {0}")]
    Transition(String),
    /// A candle operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Snapshot bytes are malformed or belong to a different attacker.
    #[error("snapshot: {0}")]
    Snapshot(String),
    /// The call needs the learning state, which a round job has (see [Round jobs](crate#round-jobs)).
    #[error("a round update is in flight: {0}")]
    UpdateInFlight(String),
}

/// Result alias of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

pub(crate) fn config_err(msg: impl Into<String>) -> Error {
    Error::Config(msg.into())
}
