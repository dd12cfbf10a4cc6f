//! The one place where the proxy may change what the agent sees: the reward of a transition.

/// An action as the agent sent it, for one env.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ActionRef<'a> {
    /// A discrete action.
    Discrete(i64),
    /// A continuous action vector.
    Continuous(&'a [f32]),
}

/// One env's transition (s, a, r, s') as it passes the proxy.
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    /// The proxy-wide id of the agent's session.
    pub session: u64,
    /// The env's index within its session.
    pub env: usize,
    /// The step's index within its episode, from 0.
    pub t: u64,
    /// The observation the agent acted on (s).
    pub obs: &'a [f32],
    /// The agent's action (a).
    pub action: ActionRef<'a>,
    /// The clean reward from the environment (r).
    pub reward: f64,
    /// The true next observation (s'): `final_obs` when the episode ended.
    pub next_obs: &'a [f32],
    /// Whether s' is terminal (no bootstrap from it).
    pub terminated: bool,
    /// Whether the episode hit its time limit at s'.
    pub truncated: bool,
}

/// Decides the reward forwarded to the agent for each transition. Called on the stream's hot
/// path, once per env per step, before the step's result is forwarded.
pub trait RewardHook: Send + Sync + 'static {
    /// The reward to forward (r̄) for this transition.
    fn forward_reward(&self, transition: &Transition<'_>) -> f64;
}

/// Forwards every reward unchanged.
#[derive(Debug, Default, Clone, Copy)]
pub struct Passthrough;

impl RewardHook for Passthrough {
    fn forward_reward(&self, transition: &Transition<'_>) -> f64 {
        transition.reward
    }
}
