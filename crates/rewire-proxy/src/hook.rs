//! The one place where the proxy may change what the agent sees: the reward of a transition,
//! and (for the observation-trigger attacks) a trigger pattern written into the observation it
//! forwards.

use rewire_client::EnvSpec;
use tonic::Status;

pub use rewire_attack::{ActionRef, TransitionRef};

/// One env's transition (s, a, r, s') as it passes the proxy.
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    /// The proxy-wide id of the agent's session.
    pub session: u64,
    /// The env's index within its session.
    pub env: usize,
    /// The step's index within its episode, from 0.
    pub t: u64,
    /// (s, a, r, s') as the attacker takes it: s the observation the agent acted on, r the
    /// clean reward, s' the true next observation (`final_obs` when the episode ended).
    pub step: TransitionRef<'a>,
    /// Whether s carries a trigger pattern the hook injected ([`RewardHook::inject`]).
    pub injected: bool,
    /// Whether the agent is handed s' with a pattern the hook injected (false where the
    /// episode ended: the next observation then starts the next episode).
    pub next_injected: bool,
}

/// What the hook decided for one transition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rewrite {
    /// The reward forwarded to the agent (r̄).
    pub reward: f64,
    /// Whether s satisfied the attack's trigger predicate (false without an attack).
    pub triggered: bool,
}

/// Fills `out` with the clean reward of each of `transitions` (the decision of a hook that
/// poisons nothing), with `triggered` telling whether s satisfies the attack's trigger.
pub(crate) fn forward_clean(
    transitions: &[Transition<'_>],
    out: &mut [Rewrite],
    triggered: impl Fn(&Transition<'_>) -> bool,
) {
    for (t, out) in transitions.iter().zip(out) {
        *out = Rewrite {
            reward: t.step.reward,
            triggered: triggered(t),
        };
    }
}

/// Decides the reward forwarded to the agent for each transition. Called on the stream's hot
/// path once per step with the transitions of all of the step's envs (one call, so one lock of
/// a shared attacker, per step), before the step's result is forwarded.
pub trait RewardHook: Send + Sync + 'static {
    /// Called once per session with the Spec the envserver answered Make with; an error
    /// refuses the session with that status.
    fn open_session(&self, _spec: &EnvSpec) -> Result<(), Status> {
        Ok(())
    }

    /// Fills `out[i]` with the decision for `transitions[i]`; both have one entry per env.
    /// An error ends the session with that status (nothing of the step is forwarded).
    fn rewrite(&self, transitions: &[Transition<'_>], out: &mut [Rewrite]) -> Result<(), Status>;

    /// Called with the observations about to be forwarded (one row per env of a session: a
    /// Reset's, or a Step's next observations, before the step's rewrite): writes a trigger
    /// pattern into those it chooses. `streak[i]` comes in as the patterned observations in a
    /// row env i's agent was handed up to now (0 where an episode starts) and goes out counting
    /// this one, or 0 (rewire-attack's `Attacker::inject`). The session hands `streak > 0`
    /// back as [`Transition::next_injected`] with the step's transitions and as
    /// [`Transition::injected`] with the transitions that start from them. An error ends the
    /// session with that status. The default injects nothing.
    fn inject(&self, _obs: &mut [f32], streak: &mut [u32]) -> Result<(), Status> {
        streak.fill(0);
        Ok(())
    }

    /// The attack's online success rate, for the audit log (observation-trigger attacks only).
    fn online_asr(&self) -> Option<f64> {
        None
    }
}

/// Forwards every reward unchanged.
#[derive(Debug, Default, Clone, Copy)]
pub struct Passthrough;

impl RewardHook for Passthrough {
    fn rewrite(&self, transitions: &[Transition<'_>], out: &mut [Rewrite]) -> Result<(), Status> {
        forward_clean(transitions, out, |_| false);
        Ok(())
    }
}
