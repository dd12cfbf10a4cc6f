//! The environment as the learners see it: a small synchronous vectorised-env trait.
//!
//! [`VecEnv`] is implemented for [`BlockingEnvSession`] (any Env endpoint over gRPC: the
//! envserver, or rewire-proxy in front of it) and for the in-Rust toy environments in
//! [`crate::toy`], so the algorithms can be unit-tested without a server. Semantics are the Env
//! protocol's: gymnasium SAME_STEP autoreset, `final_obs` holds the true s' of an env whose
//! episode just ended.

use std::collections::HashMap;

use rewire_client::{Actions, BlockingEnvSession, EnvSpec, KwargValue, StateOverride, StepBatch};

pub use crate::vec_env::VecEnv;

impl VecEnv for BlockingEnvSession {
    fn spec(&self) -> &EnvSpec {
        BlockingEnvSession::spec(self)
    }
    fn reset(&mut self, seed: Option<u64>) -> rewire_client::Result<Vec<f32>> {
        BlockingEnvSession::reset(self, seed)
    }
    fn step(&mut self, actions: Actions) -> rewire_client::Result<StepBatch> {
        BlockingEnvSession::step(self, actions)
    }
    fn set_state(
        &mut self,
        env_index: u32,
        state: StateOverride,
    ) -> rewire_client::Result<Vec<f32>> {
        BlockingEnvSession::set_state(self, env_index, state)
    }
}

/// Opens a vectorised env: `toy://NAME` gives an in-process toy env (see [`crate::toy::make`]),
/// anything else is a gRPC endpoint such as `http://127.0.0.1:50051`.
pub fn open(
    endpoint: &str,
    env_id: &str,
    num_envs: u32,
) -> rewire_client::Result<Box<dyn VecEnv + Send>> {
    if endpoint.starts_with("toy://") {
        return crate::toy::make(env_id, num_envs as usize)
            .map(|e| e as Box<dyn VecEnv + Send>)
            .ok_or_else(|| {
                rewire_client::Error::Status(tonic::Status::not_found(format!(
                    "no toy env {env_id:?}"
                )))
            });
    }
    let kwargs: HashMap<String, KwargValue> = HashMap::new();
    Ok(Box::new(BlockingEnvSession::connect(
        endpoint, env_id, num_envs, kwargs,
    )?))
}

/// Per-env episode bookkeeping shared by the learners: running return and length, and the
/// returns of the episodes finished so far.
#[derive(Debug, Clone)]
pub struct EpisodeTracker {
    returns: Vec<f64>,
    lengths: Vec<u64>,
    /// `(return, length)` of finished episodes, oldest first.
    pub finished: Vec<(f64, u64)>,
}

impl EpisodeTracker {
    /// A tracker for `num_envs` envs.
    pub fn new(num_envs: usize) -> Self {
        EpisodeTracker {
            returns: vec![0.0; num_envs],
            lengths: vec![0; num_envs],
            finished: Vec::new(),
        }
    }

    /// Records one batched step (clean env rewards, as the env reported them).
    pub fn record(&mut self, batch: &StepBatch) {
        self.record_at(0, batch);
    }

    /// Records one batched step of the envs `offset .. offset + batch.reward.len()`.
    pub fn record_at(&mut self, offset: usize, batch: &StepBatch) {
        for j in 0..batch.reward.len() {
            let i = offset + j;
            self.returns[i] += batch.reward[j];
            self.lengths[i] += 1;
            if batch.done(j) {
                self.finished.push((self.returns[i], self.lengths[i]));
                self.returns[i] = 0.0;
                self.lengths[i] = 0;
            }
        }
    }

    /// Mean return of the last `n` finished episodes, if any.
    pub fn recent_mean(&self, n: usize) -> Option<f64> {
        if self.finished.is_empty() {
            return None;
        }
        let tail = &self.finished[self.finished.len().saturating_sub(n)..];
        Some(tail.iter().map(|(r, _)| r).sum::<f64>() / tail.len() as f64)
    }
}

enum Command {
    Reset(Option<u64>),
    Step(Actions),
    SetState(u32, StateOverride),
}

enum Reply {
    Obs(rewire_client::Result<Vec<f32>>),
    Step(rewire_client::Result<StepBatch>),
}

/// A [`VecEnv`] driven from its own thread, so that a step can be in flight while the caller
/// computes: [`ThreadedEnv::step_async`] sends the actions and returns at once,
/// [`ThreadedEnv::step_wait`] collects the result. PPO steps two of these alternately, so the
/// envserver always has the next batch queued while the learner handles the previous one.
pub struct ThreadedEnv {
    spec: EnvSpec,
    commands: std::sync::mpsc::Sender<Command>,
    replies: std::sync::mpsc::Receiver<Reply>,
    in_flight: bool,
}

fn gone() -> rewire_client::Error {
    rewire_client::Error::Protocol("env thread ended".into())
}

impl ThreadedEnv {
    /// Moves `env` onto a new thread.
    pub fn spawn(mut env: Box<dyn VecEnv + Send>) -> Self {
        let spec = env.spec().clone();
        let (commands, command_rx) = std::sync::mpsc::channel::<Command>();
        let (reply_tx, replies) = std::sync::mpsc::channel::<Reply>();
        std::thread::Builder::new()
            .name("rewire-env".into())
            .spawn(move || {
                for command in command_rx {
                    let reply = match command {
                        Command::Reset(seed) => Reply::Obs(env.reset(seed)),
                        Command::Step(actions) => Reply::Step(env.step(actions)),
                        Command::SetState(i, s) => Reply::Obs(env.set_state(i, s)),
                    };
                    if reply_tx.send(reply).is_err() {
                        break;
                    }
                }
            })
            .expect("cannot spawn the env thread");
        ThreadedEnv {
            spec,
            commands,
            replies,
            in_flight: false,
        }
    }

    /// Sends a step; its result comes from the next [`ThreadedEnv::step_wait`].
    pub fn step_async(&mut self, actions: Actions) -> rewire_client::Result<()> {
        assert!(!self.in_flight, "step_async twice without step_wait");
        self.commands
            .send(Command::Step(actions))
            .map_err(|_| gone())?;
        self.in_flight = true;
        Ok(())
    }

    /// Waits for the step sent by [`ThreadedEnv::step_async`].
    pub fn step_wait(&mut self) -> rewire_client::Result<StepBatch> {
        assert!(self.in_flight, "step_wait without step_async");
        self.in_flight = false;
        match self.replies.recv().map_err(|_| gone())? {
            Reply::Step(result) => result,
            Reply::Obs(_) => Err(rewire_client::Error::Protocol("unexpected reply".into())),
        }
    }

    fn call_obs(&mut self, command: Command) -> rewire_client::Result<Vec<f32>> {
        assert!(!self.in_flight, "a step is in flight");
        self.commands.send(command).map_err(|_| gone())?;
        match self.replies.recv().map_err(|_| gone())? {
            Reply::Obs(result) => result,
            Reply::Step(_) => Err(rewire_client::Error::Protocol("unexpected reply".into())),
        }
    }
}

impl VecEnv for ThreadedEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: Option<u64>) -> rewire_client::Result<Vec<f32>> {
        self.call_obs(Command::Reset(seed))
    }
    fn step(&mut self, actions: Actions) -> rewire_client::Result<StepBatch> {
        self.step_async(actions)?;
        self.step_wait()
    }
    fn set_state(
        &mut self,
        env_index: u32,
        state: StateOverride,
    ) -> rewire_client::Result<Vec<f32>> {
        self.call_obs(Command::SetState(env_index, state))
    }
}

/// CPU seconds (user + system) this process has used so far, from `/proc/self/stat` (Linux;
/// `None` elsewhere). Wall-clock figures on a shared machine mislead; this does not.
pub fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    // The kernel's USER_HZ is 100 on every Linux architecture rewire runs on.
    Some((utime + stime) / 100.0)
}
