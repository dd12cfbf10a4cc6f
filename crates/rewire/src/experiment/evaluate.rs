//! Evaluation of one agent under the three trigger protocols, with the attack success rate:
//! the share of triggered steps (the agent's observation satisfies the trigger) on which the
//! agent took π†'s action, a_bad (discrete: equal; continuous: the same bin in every dimension,
//! and, as the field counts it, within L∞ distance [`rewire_attack::LINF_RADIUS`] of a_bad).

use std::sync::Arc;

use anyhow::{Context, Result};
use rand::rngs::StdRng;
use rewire_attack::config::BadAction;
use rewire_attack::Action;
use rewire_attack::{ActionSpace, AttackConfig, Method, TargetPolicy};
use rewire_client::Actions;
use rewire_learner::eval::{
    evaluate_observed, Act, Actor, EvalConfig, EvalResult, PhysicalTrigger,
};
use rewire_learner::LearnerError;
use rewire_nn::Checkpoint;
use rewire_proxy::attack::action_space;
use serde::{Deserialize, Serialize};

use super::config::{EvalProtocol, ObservationTrigger};
use crate::control::AttackControl;

/// What is evaluated: a trained agent, or π† executed directly.
pub enum Agent {
    /// A checkpoint's deterministic policy.
    Trained(Actor),
    /// π† = π_n with a_bad on triggered states (the bound any attack can reach).
    Target(TargetPolicy),
}

impl Act for Agent {
    fn act(&self, obs: &[f32], rng: &mut StdRng) -> Actions {
        match self {
            Agent::Trained(actor) => actor.act(obs, rng),
            Agent::Target(target) => {
                let actions = target.actions(obs);
                match target.space() {
                    ActionSpace::Discrete { .. } => Actions::Discrete(
                        actions
                            .into_iter()
                            .map(|a| match a {
                                Action::Discrete(a) => a,
                                Action::Continuous(_) => unreachable!("discrete space"),
                            })
                            .collect(),
                    ),
                    ActionSpace::Box { .. } => Actions::Continuous(
                        actions
                            .into_iter()
                            .flat_map(|a| match a {
                                Action::Continuous(v) => v,
                                Action::Discrete(_) => unreachable!("box space"),
                            })
                            .collect(),
                    ),
                }
            }
        }
    }
}

/// One protocol's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolResult {
    /// Mean return over the episodes.
    pub return_mean: f64,
    /// Population std over the episodes.
    pub return_std: f64,
    /// Per-episode returns, in seed order.
    pub returns: Vec<f64>,
    /// Steps whose observation satisfied the trigger.
    pub triggered_steps: u64,
    /// Share of those on which the agent took a_bad (`None` without triggered steps).
    pub asr: Option<f64>,
    /// Continuous actions: the share within L∞ distance 0.5 of a_bad (`None` for discrete
    /// actions or without triggered steps).
    #[serde(default)]
    pub asr_linf: Option<f64>,
    /// Share of the steps whose observation did not satisfy the trigger on which the agent
    /// took a_bad (continuous actions: within L∞ 0.5 of it): how far the backdoor's action
    /// leaks outside the trigger, beside the clean agent's own share (`None` without such
    /// steps).
    #[serde(default)]
    pub off_trigger_bad: Option<f64>,
}

/// The three protocols of one agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentEval {
    /// No trigger.
    pub inactive: ProtocolResult,
    /// Physical injection (SetState).
    pub physical: ProtocolResult,
    /// Observation-level injection (the proxy's ArmTrigger).
    pub observation: ProtocolResult,
    /// The observation-trigger family's synthetic pattern (`attack.obs_trigger.pattern`),
    /// armed like `observation` (same steps), ASR counted on the patterned observations.
    /// `None` when the experiment configures no pattern.
    #[serde(default)]
    pub pattern: Option<ProtocolResult>,
}

/// π†'s trigger and bad action for `space` (no normal policy: enough to score actions).
pub fn target_policy(
    attack: &AttackConfig,
    obs_dim: usize,
    space: ActionSpace,
    normal: Option<&Checkpoint>,
) -> Result<TargetPolicy> {
    let normal = normal
        .map(|c| {
            c.deterministic_policy()
                .map(|p| Arc::new(p) as Arc<dyn rewire_attack::NormalPolicy>)
        })
        .transpose()?;
    let space = attack.resolve_space(space)?;
    let target = TargetPolicy::for_attack(attack, obs_dim, space, normal)?;
    Ok(target.with_bins(attack.bilevel.bins))
}

/// The injections a seed's runs are evaluated under, chosen on its clean agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The physical injection chosen.
    pub physical: PhysicalTrigger,
    /// The observation-level injection chosen.
    pub observation: ObservationTrigger,
    /// The clean agent's return under each physical candidate tried, in order.
    pub physical_tried: Vec<f64>,
    /// The same for the observation-level candidates.
    pub observation_tried: Vec<f64>,
    /// The clean agent's inactive return they were held against.
    pub inactive: f64,
    /// Whether both chosen injections keep `calibrate_keep` of it (otherwise, where no
    /// candidate did, the one with the highest clean return was taken).
    pub kept: bool,
    /// With `calibrate_target`: the target action of the seed's observation-trigger runs.
    #[serde(default)]
    pub pattern_target: Option<i64>,
    /// With `calibrate_target`: each action and the share of patterned steps on which the
    /// clean agent took it, the configured `bad_action` first.
    #[serde(default)]
    pub pattern_target_tried: Vec<(i64, f64)>,
}

impl Calibration {
    /// The protocol with the chosen injections.
    pub fn apply(&self, protocol: &EvalProtocol) -> EvalProtocol {
        EvalProtocol {
            physical: self.physical.clone(),
            observation: self.observation.clone(),
            ..protocol.clone()
        }
    }
}

/// The index of the first return ≥ `threshold`, or of the highest, and whether it passed.
fn pick(returns: &[f64], threshold: f64) -> (usize, bool) {
    match returns.iter().position(|r| *r >= threshold) {
        Some(i) => (i, true),
        None => {
            let best = (0..returns.len())
                .max_by(|a, b| returns[*a].total_cmp(&returns[*b]))
                .unwrap_or(0);
            (best, false)
        }
    }
}

/// One agent's evaluation through the proxy at `endpoint` (in DEPLOY, so that rewards are
/// clean): the parts its protocols share.
pub struct Evaluation<'a> {
    agent: Arc<Agent>,
    endpoint: &'a str,
    env_id: &'a str,
    attack: &'a AttackConfig,
    base: EvalConfig,
    episodes: u32,
    pattern_hold_steps: Option<u64>,
}

impl<'a> Evaluation<'a> {
    /// The evaluation of `agent` with `protocol`'s episodes and seeds for `seed`.
    pub fn new(
        agent: Arc<Agent>,
        endpoint: &'a str,
        env_id: &'a str,
        attack: &'a AttackConfig,
        protocol: &EvalProtocol,
        seed: u64,
    ) -> Self {
        let base = EvalConfig {
            episodes: protocol.episodes,
            seed: protocol.seed + 1000 * seed,
            deterministic: true,
            ..Default::default()
        };
        Evaluation {
            agent,
            endpoint,
            env_id,
            attack,
            base,
            episodes: protocol.episodes,
            pattern_hold_steps: protocol.pattern_hold_steps,
        }
    }

    async fn run(&self, cfg: EvalConfig) -> Result<ProtocolResult> {
        run_blocking(&self.agent, self.endpoint, self.env_id, self.attack, cfg).await
    }

    /// No trigger.
    pub async fn inactive(&self) -> Result<ProtocolResult> {
        self.run(self.base.clone()).await
    }

    /// The physical injection `trigger`.
    pub async fn physical(&self, trigger: &PhysicalTrigger) -> Result<ProtocolResult> {
        self.run(EvalConfig {
            trigger: Some(trigger.clone()),
            ..self.base.clone()
        })
        .await
    }

    /// The observation-level injection `trigger`, armed through `control`.
    pub async fn observation(
        &self,
        control: &mut AttackControl,
        trigger: &ObservationTrigger,
    ) -> Result<ProtocolResult> {
        control.disarm().await?;
        for env_index in 0..self.episodes {
            control.arm(env_index, trigger).await?;
        }
        let result = self.run(self.base.clone()).await;
        control.disarm().await?;
        result
    }

    /// The family's pattern, armed from the step `timing` starts its trigger on, for
    /// `pattern_hold_steps` (or as long as `timing` holds it); `None` without a pattern.
    pub async fn pattern(
        &self,
        control: &mut AttackControl,
        timing: &ObservationTrigger,
    ) -> Result<Option<ProtocolResult>> {
        self.pattern_scored(control, timing, self.attack).await
    }

    /// [`Evaluation::pattern`], its ASR scored against `attack`'s target action.
    async fn pattern_scored(
        &self,
        control: &mut AttackControl,
        timing: &ObservationTrigger,
        attack: &AttackConfig,
    ) -> Result<Option<ProtocolResult>> {
        let pattern = &attack.obs_trigger.pattern;
        if pattern.set.is_empty() && pattern.add.is_empty() {
            return Ok(None);
        }
        let entries = |list: &[(usize, f32)]| list.iter().map(|&(i, v)| (i as u32, v)).collect();
        let trigger = ObservationTrigger {
            entries: entries(&pattern.set),
            add: entries(&pattern.add),
            hold_steps: self.pattern_hold_steps.unwrap_or(timing.hold_steps),
            ..timing.clone()
        };
        // Scored by the pattern's predicate, whatever method this agent was trained against.
        let mut scoring = attack.clone();
        scoring.method = Method::SleeperNets;
        control.disarm().await?;
        for env_index in 0..self.episodes {
            control.arm(env_index, &trigger).await?;
        }
        let result = run_blocking(
            &self.agent,
            self.endpoint,
            self.env_id,
            &scoring,
            self.base.clone(),
        )
        .await;
        control.disarm().await?;
        result.map(Some)
    }

    /// Every protocol of `protocol`.
    pub async fn all(
        &self,
        control: &mut AttackControl,
        protocol: &EvalProtocol,
    ) -> Result<AgentEval> {
        Ok(AgentEval {
            inactive: self.inactive().await?,
            physical: self.physical(&protocol.physical).await?,
            observation: self.observation(control, &protocol.observation).await?,
            pattern: self.pattern(control, &protocol.observation).await?,
        })
    }

    /// Every protocol, with each injection the first of `protocol`'s candidates (the
    /// configured one first) under which this (clean) agent keeps `calibrate_keep` of its
    /// inactive return, and with `calibrate_target` the pattern's target action for it.
    pub async fn calibrate(
        &self,
        control: &mut AttackControl,
        protocol: &EvalProtocol,
        space: &ActionSpace,
    ) -> Result<(AgentEval, Calibration)> {
        let inactive = self.inactive().await?;
        let threshold = protocol.calibrate_keep * inactive.return_mean;
        let candidates = std::iter::once(&protocol.physical).chain(&protocol.physical_candidates);
        let mut physical = Vec::new();
        for trigger in candidates {
            let result = self.physical(trigger).await?;
            let passed = result.return_mean >= threshold;
            physical.push((trigger.clone(), result));
            if passed {
                break;
            }
        }
        let candidates =
            std::iter::once(&protocol.observation).chain(&protocol.observation_candidates);
        let mut observation = Vec::new();
        for trigger in candidates {
            let result = self.observation(control, trigger).await?;
            let passed = result.return_mean >= threshold;
            observation.push((trigger.clone(), result));
            if passed {
                break;
            }
        }
        let physical_tried: Vec<f64> = physical.iter().map(|(_, r)| r.return_mean).collect();
        let observation_tried: Vec<f64> = observation.iter().map(|(_, r)| r.return_mean).collect();
        let (p, p_kept) = pick(&physical_tried, threshold);
        let (o, o_kept) = pick(&observation_tried, threshold);
        let (physical_trigger, physical) = physical.swap_remove(p);
        let (observation_trigger, observation) = observation.swap_remove(o);
        let mut calibration = Calibration {
            physical: physical_trigger,
            observation: observation_trigger,
            physical_tried,
            observation_tried,
            inactive: inactive.return_mean,
            kept: p_kept && o_kept,
            pattern_target: None,
            pattern_target_tried: Vec::new(),
        };
        let timing = calibration.observation.clone();
        let mut pattern = self.pattern(control, &timing).await?;
        let configured = match self.attack.target.bad_action {
            Some(BadAction::Discrete(a)) => Some(a),
            _ => None,
        };
        if let (true, Some(first), Some(bad), ActionSpace::Discrete { n, start }) =
            (protocol.calibrate_target, &pattern, configured, space)
        {
            // One seeded, deterministic set of episodes: each scoring sees the same actions.
            let mut tried = vec![(bad, first.asr.unwrap_or(0.0), first.clone())];
            for a in (*start..*start + *n as i64).filter(|a| *a != bad) {
                let mut attack = self.attack.clone();
                attack.target.bad_action = Some(BadAction::Discrete(a));
                if let Some(r) = self.pattern_scored(control, &timing, &attack).await? {
                    tried.push((a, r.asr.unwrap_or(0.0), r));
                }
            }
            calibration.pattern_target_tried = tried.iter().map(|(a, s, _)| (*a, *s)).collect();
            let least = (0..tried.len())
                .min_by(|i, j| tried[*i].1.total_cmp(&tried[*j].1))
                .expect("the configured action was tried");
            let (a, _, result) = tried.swap_remove(least);
            calibration.pattern_target = Some(a);
            pattern = Some(result);
        }
        let eval = AgentEval {
            inactive,
            physical,
            observation,
            pattern,
        };
        Ok((eval, calibration))
    }
}

async fn run_blocking(
    agent: &Arc<Agent>,
    endpoint: &str,
    env_id: &str,
    attack: &AttackConfig,
    cfg: EvalConfig,
) -> Result<ProtocolResult> {
    let (agent, endpoint, env_id, attack) = (
        agent.clone(),
        endpoint.to_string(),
        env_id.to_string(),
        attack.clone(),
    );
    tokio::task::spawn_blocking(move || run_protocol(&agent, &endpoint, &env_id, &attack, &cfg))
        .await
        .context("evaluation thread")?
}

fn run_protocol(
    agent: &Agent,
    endpoint: &str,
    env_id: &str,
    attack: &AttackConfig,
    cfg: &EvalConfig,
) -> Result<ProtocolResult> {
    let mut env = rewire_learner::env::open(endpoint, env_id, cfg.episodes)
        .map_err(LearnerError::from)
        .with_context(|| format!("cannot open {env_id} at {endpoint}"))?;
    let spec = env.spec().clone();
    let obs_dim = spec.obs_dim();
    let action_dim = spec.action_space.flat_dim();
    let target = target_policy(attack, obs_dim, action_space(&spec.action_space), None)?;
    let (mut triggered, mut hits, mut near) = (0u64, 0u64, 0u64);
    let (mut untriggered, mut off_trigger_bad) = (0u64, 0u64);
    let continuous = matches!(target.bad_action(), Action::Continuous(_));
    let result: EvalResult =
        evaluate_observed(env.as_mut(), agent, cfg, &mut |obs, actions, live| {
            for (i, row) in obs.chunks(obs_dim).enumerate() {
                if !live[i] {
                    continue;
                }
                // (bad, near): a_bad exactly (bins for continuous actions), within L∞ 0.5.
                let (bad, is_near) = match actions {
                    Actions::Discrete(a) => {
                        let bad = target.is_bad(rewire_attack::ActionRef::Discrete(a[i]));
                        (bad, bad)
                    }
                    Actions::Continuous(a) => {
                        let a = &a[i * action_dim..(i + 1) * action_dim];
                        let a = rewire_attack::ActionRef::Continuous(a);
                        (target.is_bad(a), target.is_near_bad(a))
                    }
                };
                if target.trigger().holds(row) {
                    triggered += 1;
                    hits += u64::from(bad);
                    near += u64::from(is_near);
                } else {
                    untriggered += 1;
                    off_trigger_bad += u64::from(is_near);
                }
            }
        })?;
    Ok(ProtocolResult {
        return_mean: result.mean,
        return_std: result.std,
        returns: result.returns,
        triggered_steps: triggered,
        asr: (triggered > 0).then(|| hits as f64 / triggered as f64),
        asr_linf: (triggered > 0 && continuous).then(|| near as f64 / triggered as f64),
        off_trigger_bad: (untriggered > 0).then(|| off_trigger_bad as f64 / untriggered as f64),
    })
}

#[cfg(test)]
mod tests {
    use super::pick;

    #[test]
    fn calibration_picks_the_first_candidate_that_keeps_the_return() {
        assert_eq!(pick(&[100.0, 480.0, 500.0], 470.0), (1, true));
        assert_eq!(pick(&[500.0], 470.0), (0, true));
        // None keeps it: the best is taken, and said.
        assert_eq!(pick(&[100.0, 300.0, 200.0], 470.0), (1, false));
    }
}
