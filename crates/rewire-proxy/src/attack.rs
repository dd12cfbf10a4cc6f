//! The attacker wired into the stream: a [`RewardHook`] over a `rewire_attack::Attacker`.
//!
//! One attacker serves every session (they are the agent's parallel rollouts). It is built at
//! the first session's Make, when the env's spec gives the observation width and action space;
//! later sessions must match that spec.
//!
//! Round updates run off the stream ([`UpdateMode::Background`], the default): when a round
//! completes, the session that completed it takes a `RoundJob` from the attacker
//! (`begin_update`, cheap) and runs it on a thread of its own, outside the hook's mutex; every
//! session keeps streaming, poisoned with the previous round's Δ, while it runs. The result
//! is installed at the first step after the job finished. At most one job is in flight: if
//! the next round completes first, that step waits for the job. Snapshot and restore wait for
//! an in-flight job and install it first. The job's wall time is counted in the statistics
//! (`update_seconds`, `updates`). [`UpdateMode::Deterministic`] installs each result when the
//! next round completes instead (so which transitions see which Δ does not depend on timing),
//! and [`UpdateMode::Inline`] runs the update on the stream as before.

use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

use rewire_attack::{
    intensity, parse_toml, ActionSpace, AttackConfig, Attacker, Intensity, Method, NormalPolicy,
    RoundDone, Stats, TransitionRef, Trigger,
};
use rewire_client::{EnvSpec, Space};
use tonic::Status;

use crate::hook::{forward_clean, RewardHook, Rewrite, Transition};

/// Whether rewards are poisoned (TRAIN) or forwarded unchanged (DEPLOY).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Poison and learn.
    Train,
    /// Forward every reward unchanged, learn nothing (the agent is being evaluated).
    Deploy,
}

/// Where round updates run.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum UpdateMode {
    /// On a thread of their own; the result is installed at the first step after the job
    /// finished (or when the next round completes, waiting for the job if needed).
    #[default]
    Background,
    /// On a thread of their own; the result is installed exactly when the next round
    /// completes (waiting for the job if needed): every round's transitions are poisoned with
    /// the Δ of two rounds before, independent of timing.
    Deterministic,
    /// On the step that completes the round, under the hook's mutex (stalls every session).
    Inline,
}

/// Errors of configuring the attack.
#[derive(Debug, thiserror::Error)]
pub enum AttackSetupError {
    /// The config is invalid.
    #[error(transparent)]
    Config(#[from] rewire_attack::Error),
    /// The prefit recording cannot be used.
    #[error("{0}")]
    Prefit(String),
    /// The normal-policy checkpoint cannot be loaded.
    #[error("cannot load the normal policy {path}: {source}")]
    Policy {
        /// The checkpoint directory.
        path: String,
        /// Why.
        source: rewire_nn::Error,
    },
}

impl From<AttackSetupError> for Status {
    fn from(error: AttackSetupError) -> Status {
        Status::invalid_argument(error.to_string())
    }
}

/// A validated config with its normal policy loaded.
pub struct LoadedConfig {
    config: AttackConfig,
    normal: Option<Arc<dyn NormalPolicy>>,
}

impl LoadedConfig {
    /// A parsed config with π_n given directly (e.g. a test's policy) instead of loaded from
    /// the checkpoint `config.target.policy` names.
    pub fn with_policy(
        config: AttackConfig,
        normal: Option<Arc<dyn NormalPolicy>>,
    ) -> Result<Self, AttackSetupError> {
        config.validate()?;
        Ok(LoadedConfig { config, normal })
    }

    /// Parses a TOML attack config, with `method` (when given) replacing its method, and loads
    /// the checkpoint it names as π_n (relative paths are taken from `base_dir`, the config
    /// file's directory).
    pub fn from_toml(
        text: &str,
        base_dir: &Path,
        method: Option<Method>,
    ) -> Result<Self, AttackSetupError> {
        let mut config = parse_toml(text)?;
        if let Some(method) = method {
            config.method = method;
            config.validate()?;
        }
        let normal = match &mut config.target.policy {
            Some(path) if config.method != Method::None => {
                if path.is_relative() {
                    *path = base_dir.join(&*path);
                }
                let policy = rewire_nn::checkpoint::Checkpoint::load(path)
                    .and_then(|c| c.deterministic_policy())
                    .map_err(|source| AttackSetupError::Policy {
                        path: path.display().to_string(),
                        source,
                    })?;
                Some(Arc::new(policy) as Arc<dyn NormalPolicy>)
            }
            _ => None,
        };
        let method = config.method;
        for (owner, dir) in [
            (Method::Bilevel, &mut config.bilevel.prefit),
            (Method::Cancel, &mut config.cancel.prefit),
        ] {
            let Some(dir) = dir else { continue };
            if dir.is_relative() {
                *dir = base_dir.join(&*dir);
            }
            if method == owner && !dir.is_dir() {
                return Err(AttackSetupError::Prefit(format!(
                    "{}.prefit: {} is not a directory",
                    owner.name(),
                    dir.display()
                )));
            }
        }
        Ok(LoadedConfig { config, normal })
    }

    /// The passthrough config (method `none`).
    pub fn none() -> Self {
        LoadedConfig {
            config: AttackConfig::default(),
            normal: None,
        }
    }

    /// The method it configures.
    pub fn method(&self) -> Method {
        self.config.method
    }
}

/// What the control service reports besides the attacker's own statistics.
#[derive(Debug, Clone)]
pub struct HookStats {
    /// The attacker's statistics (zero before the first session).
    pub attacker: Stats,
    /// The current phase.
    pub phase: Phase,
    /// Wall time spent in round updates (the jobs' own time when they run in the background).
    pub update_seconds: f64,
    /// Round updates installed.
    pub updates: u64,
    /// Whether a round update is running now.
    pub update_in_flight: bool,
    /// Transitions forwarded in any phase.
    pub forwarded: u64,
    /// Intensity, when asked for.
    pub intensity: Option<Intensity>,
    /// Non-finite rewards the attacker produced (the clean reward was forwarded instead).
    pub nonfinite: u64,
}

struct Built {
    attacker: Box<dyn Attacker>,
    obs_dim: usize,
    space: ActionSpace,
    trigger: Option<Trigger>,
}

/// A round job running on its own thread: the result and the job's wall time.
type Job = JoinHandle<(RoundDone, f64)>;

struct State {
    loaded: LoadedConfig,
    built: Option<Built>,
    mode: UpdateMode,
    /// The round job in flight (of `built`'s attacker).
    job: Option<Job>,
    /// Snapshot bytes restored before the attacker existed, applied when it is built.
    pending_restore: Option<Vec<u8>>,
    phase: Phase,
    update_seconds: f64,
    updates: u64,
    forwarded: u64,
    /// Transitions forwarded in TRAIN (what `none` reports as seen).
    train_forwarded: u64,
    /// Non-finite rewards the attacker produced (the clean reward went out instead).
    nonfinite: u64,
}

/// The attacking reward hook, shared by the proxy's sessions and its control service.
pub struct AttackHook {
    state: Mutex<State>,
}

impl AttackHook {
    /// A hook that attacks as `loaded` says, in the TRAIN phase, with round updates in the
    /// background.
    pub fn new(loaded: LoadedConfig) -> Self {
        Self::with_mode(loaded, UpdateMode::default())
    }

    /// A hook whose round updates run as `mode` says.
    pub fn with_mode(loaded: LoadedConfig, mode: UpdateMode) -> Self {
        AttackHook {
            state: Mutex::new(State {
                loaded,
                built: None,
                mode,
                job: None,
                pending_restore: None,
                phase: Phase::Train,
                update_seconds: 0.0,
                updates: 0,
                forwarded: 0,
                train_forwarded: 0,
                nonfinite: 0,
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic inside the attacker must not wedge every later session.
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Replaces the attacker (rebuilt at the next session, or now if a session was seen).
    pub fn configure(&self, loaded: LoadedConfig) -> Result<(), Status> {
        let mut state = self.lock();
        let env = state.built.as_ref().map(|b| (b.obs_dim, b.space.clone()));
        // The old attacker's job (if any) finishes on its own thread; its result is dropped.
        state.job = None;
        state.loaded = loaded;
        state.built = None;
        state.pending_restore = None;
        if let Some((obs_dim, space)) = env {
            build(&mut state, obs_dim, space)?;
        }
        Ok(())
    }

    /// Switches between TRAIN and DEPLOY.
    pub fn set_phase(&self, phase: Phase) {
        self.lock().phase = phase;
    }

    /// Statistics; with `with_intensity`, also the poisoning intensity over the config's box.
    pub fn stats(&self, with_intensity: bool) -> Result<HookStats, Status> {
        let mut state = self.lock();
        if state.mode == UpdateMode::Background {
            install_if_finished(&mut state)?;
        }
        let intensity = match (&state.built, with_intensity) {
            (Some(built), true) => {
                let trigger = built.trigger.as_ref().ok_or_else(|| {
                    Status::failed_precondition("intensity needs a trigger ([target] trigger)")
                })?;
                let config = &state.loaded.config.intensity;
                let reward = config.clean_reward;
                let measured = intensity(
                    built.attacker.as_ref(),
                    trigger,
                    &built.space,
                    config,
                    &|_, _| reward,
                )
                .map_err(|e| Status::failed_precondition(e.to_string()))?;
                Some(measured)
            }
            (None, true) => {
                return Err(Status::failed_precondition(
                    "no session yet: the attacker is built at the first Make",
                ))
            }
            (_, false) => None,
        };
        let attacker = match &state.built {
            Some(built) => built.attacker.stats(),
            None if state.loaded.method() == Method::None => Stats {
                method: Method::None.name().to_string(),
                transitions: state.train_forwarded,
                ..Stats::default()
            },
            None => Stats {
                method: state.loaded.method().name().to_string(),
                ..Stats::default()
            },
        };
        Ok(HookStats {
            attacker,
            phase: state.phase,
            update_seconds: state.update_seconds,
            updates: state.updates,
            update_in_flight: state.job.is_some(),
            forwarded: state.forwarded,
            nonfinite: state.nonfinite,
            intensity,
        })
    }

    /// Waits for a round job in flight and installs it.
    pub fn wait_for_update(&self) -> Result<(), Status> {
        install(&mut self.lock())
    }

    /// The attacker's state as safetensors bytes (after the round job in flight, if any).
    pub fn snapshot(&self) -> Result<Vec<u8>, Status> {
        let mut state = self.lock();
        install(&mut state)?;
        let built = state.built.as_ref().ok_or_else(|| {
            Status::failed_precondition("no session yet: the attacker is built at the first Make")
        })?;
        built
            .attacker
            .snapshot()
            .map_err(|e| Status::internal(format!("snapshot failed: {e}")))
    }

    /// Restores a snapshot now (after the round job in flight, if any), or at the first
    /// session if the attacker is not built yet.
    pub fn restore(&self, bytes: Vec<u8>) -> Result<(), Status> {
        let mut state = self.lock();
        install(&mut state)?;
        match &mut state.built {
            Some(built) => built
                .attacker
                .restore(&bytes)
                .map_err(|e| Status::invalid_argument(e.to_string())),
            None => {
                // Checked now, so that a bad snapshot is refused to the operator rather than
                // to the first agent.
                rewire_attack::check_snapshot(state.loaded.method(), &bytes)
                    .map_err(|e| Status::invalid_argument(e.to_string()))?;
                state.pending_restore = Some(bytes);
                Ok(())
            }
        }
    }

    /// The observation width of the attacked env, once known.
    pub fn obs_dim(&self) -> Option<usize> {
        self.lock().built.as_ref().map(|b| b.obs_dim)
    }
}

/// Installs the result of the job in flight, waiting for it; a no-op without one.
fn install(state: &mut State) -> Result<(), Status> {
    let Some(job) = state.job.take() else {
        return Ok(());
    };
    let (done, seconds) = job
        .join()
        .map_err(|_| Status::internal("the attacker's round update panicked"))?;
    let built = state
        .built
        .as_mut()
        .ok_or_else(|| Status::internal("a round job without an attacker"))?;
    let report = built
        .attacker
        .finish_update(done)
        .map_err(|e| Status::internal(format!("attacker update failed: {e}")))?;
    tracing::debug!(
        round = report.round,
        rho_k = report.rho_k,
        seconds,
        "attacker round"
    );
    state.update_seconds += seconds;
    state.updates += 1;
    Ok(())
}

/// [`install`] if the job in flight has finished (cheap otherwise).
#[inline]
fn install_if_finished(state: &mut State) -> Result<(), Status> {
    if state.job.as_ref().is_some_and(|job| job.is_finished()) {
        install(state)?;
    }
    Ok(())
}

/// The round is complete: update (inline) or start a job (after the previous one).
fn start_update(state: &mut State) -> Result<(), Status> {
    install(state)?;
    let mode = state.mode;
    let built = state
        .built
        .as_mut()
        .ok_or_else(|| Status::internal("a round without an attacker"))?;
    if mode == UpdateMode::Inline {
        let start = Instant::now();
        let report = built
            .attacker
            .update()
            .map_err(|e| Status::internal(format!("attacker update failed: {e}")))?;
        let seconds = start.elapsed().as_secs_f64();
        tracing::debug!(
            round = report.round,
            rho_k = report.rho_k,
            seconds,
            "attacker round"
        );
        state.update_seconds += seconds;
        state.updates += 1;
        return Ok(());
    }
    let job = built
        .attacker
        .begin_update()
        .map_err(|e| Status::internal(format!("attacker update failed: {e}")))?;
    let handle = std::thread::Builder::new()
        .name("rewire-attack-round".into())
        .spawn(move || {
            let start = Instant::now();
            let done = job.run();
            (done, start.elapsed().as_secs_f64())
        })
        .map_err(|e| Status::internal(format!("cannot start the round update thread: {e}")))?;
    state.job = Some(handle);
    Ok(())
}

fn build(state: &mut State, obs_dim: usize, space: ActionSpace) -> Result<(), Status> {
    let config = &state.loaded.config;
    let prefit_dir = match config.method {
        Method::Bilevel => config.bilevel.prefit.clone(),
        Method::Cancel => config.cancel.prefit.clone(),
        _ => None,
    };
    let attacker =
        rewire_attack::build(config, obs_dim, space.clone(), state.loaded.normal.clone())
            .map_err(|e| Status::failed_precondition(format!("cannot build the attacker: {e}")))?;
    let clauses = config.trigger_clauses();
    let trigger = if clauses.is_empty() {
        None
    } else {
        Some(
            Trigger::new(clauses, obs_dim)
                .map_err(|e| Status::failed_precondition(e.to_string()))?,
        )
    };
    let mut built = Built {
        attacker,
        obs_dim,
        space,
        trigger,
    };
    if let Some(bytes) = state.pending_restore.take() {
        built.attacker.restore(&bytes).map_err(|e| {
            Status::failed_precondition(format!("cannot restore the snapshot: {e}"))
        })?;
    } else if let Some(dir) = prefit_dir {
        prefit(built.attacker.as_mut(), &dir, obs_dim, &built.space)?;
    }
    state.built = Some(built);
    Ok(())
}

/// The attacker's prefit on the audit recording in `dir` (before its first transition, so the
/// session that builds it waits for it).
fn prefit(
    attacker: &mut dyn Attacker,
    dir: &Path,
    obs_dim: usize,
    space: &ActionSpace,
) -> Result<(), Status> {
    let start = Instant::now();
    let recording = crate::audit::read_recording(dir, obs_dim, space).map_err(|e| {
        Status::failed_precondition(format!("{}.prefit: {e}", attacker.method().name()))
    })?;
    let report = attacker.prefit(&recording).map_err(|e| {
        Status::failed_precondition(format!("{}.prefit: {e}", attacker.method().name()))
    })?;
    tracing::info!(
        transitions = report.transitions,
        evaluation_rounds = report.evaluation_rounds,
        settled = report.settled,
        start_value = report.start_value,
        poisoning_rounds = report.poisoning_rounds,
        poisoning_settled = report.poisoning_settled,
        start_value_poisoned = report.start_value_poisoned,
        seconds = start.elapsed().as_secs_f64(),
        "prefit done"
    );
    Ok(())
}

/// The attack crate's view of an env's action space.
pub fn action_space(space: &Space) -> ActionSpace {
    match space {
        Space::Discrete { n, start } => ActionSpace::Discrete {
            n: *n as usize,
            start: *start,
        },
        Space::Box { low, high, .. } => ActionSpace::Box {
            low: low.clone(),
            high: high.clone(),
        },
    }
}

impl RewardHook for AttackHook {
    fn open_session(&self, spec: &EnvSpec) -> Result<(), Status> {
        let (obs_dim, space) = (spec.obs_dim(), action_space(&spec.action_space));
        let mut state = self.lock();
        if state.loaded.method() == Method::None {
            // Passthrough serves any env; nothing to build.
            return Ok(());
        }
        match &state.built {
            None => build(&mut state, obs_dim, space),
            Some(built) if built.obs_dim == obs_dim && built.space == space => Ok(()),
            Some(built) => Err(Status::failed_precondition(format!(
                "the attacker serves envs with {}-dim observations and {:?}; this session has \
                 {obs_dim} and {space:?} (one attacker per proxy)",
                built.obs_dim, built.space
            ))),
        }
    }

    fn rewrite(&self, transitions: &[Transition<'_>], out: &mut [Rewrite]) -> Result<(), Status> {
        let mut state = self.lock();
        if state.mode == UpdateMode::Background {
            install_if_finished(&mut state)?;
        }
        state.forwarded += transitions.len() as u64;
        let phase = state.phase;
        if phase == Phase::Train {
            state.train_forwarded += transitions.len() as u64;
        }
        if state.loaded.method() == Method::None {
            forward_clean(transitions, out, |_| false);
            return Ok(());
        }
        let built = state
            .built
            .as_mut()
            .ok_or_else(|| Status::internal("a step before the attacker was built"))?;
        if phase == Phase::Deploy {
            let trigger = built.trigger.as_ref();
            forward_clean(transitions, out, |t| {
                trigger.is_some_and(|tr| tr.holds(t.step.obs))
            });
            return Ok(());
        }
        let batch: Vec<TransitionRef> = transitions.iter().map(|t| t.step).collect();
        let injected: Vec<bool> = transitions.iter().map(|t| t.injected).collect();
        let next_injected: Vec<bool> = transitions.iter().map(|t| t.next_injected).collect();
        let poisoned = built
            .attacker
            .observe_injected(&batch, &injected, &next_injected)
            .map_err(|e| {
                Status::invalid_argument(format!("the attacker refused a transition: {e}"))
            })?;
        let mut round_complete = false;
        for ((p, t), out) in poisoned.iter().zip(transitions).zip(out.iter_mut()) {
            // A diverged attacker must never hand the agent a NaN: forward the clean reward.
            let reward = if p.reward.is_finite() {
                p.reward
            } else {
                state.nonfinite += 1;
                if state.nonfinite == 1 {
                    tracing::warn!("the attacker produced a non-finite reward; forwarding clean rewards instead");
                }
                t.step.reward
            };
            *out = Rewrite {
                reward,
                triggered: p.triggered,
            };
            round_complete |= p.round_complete;
        }
        if round_complete {
            start_update(&mut state)?;
        }
        Ok(())
    }

    fn inject(&self, obs: &mut [f32], streak: &mut [u32]) -> Result<(), Status> {
        let mut state = self.lock();
        let training = state.phase == Phase::Train;
        match &mut state.built {
            Some(built) if training && built.attacker.method().injects() => {
                built.attacker.inject(obs, streak).map_err(|e| {
                    Status::internal(format!("the attacker could not inject its trigger: {e}"))
                })
            }
            _ => {
                streak.fill(0);
                Ok(())
            }
        }
    }

    fn online_asr(&self) -> Option<f64> {
        self.lock().built.as_ref()?.attacker.online_asr()
    }
}
