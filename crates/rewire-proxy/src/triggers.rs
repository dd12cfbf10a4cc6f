//! Observation-level triggers: entries of an env's observation overwritten (or shifted) before
//! the agent sees them, from a step of each episode on (the paper's "δ added to the
//! observation"). The entries are a [`Pattern`], the same type the observation-trigger
//! attacks inject during training, so that deployment arms exactly what they trained.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::RwLock;

use rewire_attack::Pattern;

/// One armed trigger.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsTrigger {
    /// The session it applies to; `None`: every session.
    pub session: Option<u64>,
    /// The env within the session.
    pub env: usize,
    /// The first step of each episode whose observation is overwritten (0: the reset one).
    pub from_step: u64,
    /// Steps it holds; 0: until the episode ends.
    pub hold_steps: u64,
    /// What is written into the observation.
    pub pattern: Pattern,
}

impl ObsTrigger {
    fn applies(&self, session: u64, env: usize, t: u64) -> bool {
        self.session.is_none_or(|s| s == session)
            && self.env == env
            && t >= self.from_step
            && (self.hold_steps == 0 || t < self.from_step + self.hold_steps)
    }
}

/// The armed triggers of a proxy, shared by its sessions and its control service.
#[derive(Debug, Default)]
pub struct ObsTriggers {
    armed: RwLock<Vec<(u64, ObsTrigger)>>,
    /// Lets the stream skip the lock while nothing is armed (the usual case).
    any: AtomicBool,
    next_id: AtomicU64,
}

impl ObsTriggers {
    /// Arms a trigger; returns its id.
    pub fn arm(&self, trigger: ObsTrigger) -> u64 {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let mut armed = self.armed.write().unwrap_or_else(|p| p.into_inner());
        armed.push((id, trigger));
        self.any.store(true, Ordering::Release);
        id
    }

    /// Disarms every trigger; returns how many there were.
    pub fn disarm_all(&self) -> usize {
        let mut armed = self.armed.write().unwrap_or_else(|p| p.into_inner());
        self.any.store(false, Ordering::Release);
        std::mem::take(&mut *armed).len()
    }

    /// Overwrites `obs` (env `env`'s observation at step `t` of its episode) as armed.
    pub fn apply(&self, session: u64, env: usize, t: u64, obs: &mut [f32]) {
        if !self.any.load(Ordering::Acquire) {
            return;
        }
        let armed = self.armed.read().unwrap_or_else(|p| p.into_inner());
        for (_, trigger) in armed.iter().filter(|(_, tr)| tr.applies(session, env, t)) {
            trigger.pattern.apply(obs);
        }
    }
}
