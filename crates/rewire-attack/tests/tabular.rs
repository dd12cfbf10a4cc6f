//! The bi-level attacker on small tabular MDPs with known dynamics, fed i.i.d. sampled
//! transitions through the real hot path (`observe`) and per-round `update`, against the exact
//! minimum-norm poisoning under the same constraints (a QP solved here).
//!
//! The networks are `hidden = []` candle MLPs on one-hot states: a table plus a per-action
//! bias, so the function class holds the exact solution and what is measured is the
//! optimisation (eqs. 5–7, warm start, ρ_k ramp), not approximation error.

mod common;

use std::sync::Arc;

use common::{greedy, margin, sum_sq, Mdp, QLearner};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rewire_attack::config::{Applied, BilevelConfig, Clause, Optimizer, QUpdate};
use rewire_attack::target::FnPolicy;
use rewire_attack::{
    Action, ActionRef, ActionSpace, Attacker, Bilevel, TargetPolicy, TransitionRef, Trigger,
};

const EPS: f64 = 0.5;
const GAMMA: f64 = 0.9;

struct Outcome {
    ratio: f64,
    margin_exact: f64,
    margin_qlearn: f64,
    qlearn_greedy_is_target: bool,
    exact_greedy_is_target: bool,
}

fn run(mdp_seed: u64, cfg: &BilevelConfig, round_len: usize, rounds: usize) -> Outcome {
    let mdp = Mdp::random(6, 3, GAMMA, mdp_seed);
    let (ns, na) = (mdp.ns, mdp.na);
    let zero = vec![vec![0.0; na]; ns];
    let clean = mdp.optimal_q(&zero);
    let pi_n = greedy(&clean);
    // Trigger: the last state; the bad action is its clean worst action.
    let trig = ns - 1;
    let bad = (0..na)
        .min_by(|a, b| clean[trig][*a].total_cmp(&clean[trig][*b]))
        .unwrap();
    let mut pi_dag = pi_n.clone();
    pi_dag[trig] = bad;
    assert_ne!(pi_n[trig], bad);

    let table = pi_n.clone();
    let normal = FnPolicy(move |obs: &[f32]| {
        let s = obs.iter().position(|v| *v > 0.5).unwrap();
        Action::Discrete(table[s] as i64)
    });
    let trigger = Trigger::new(
        vec![Clause {
            index: trig,
            gt: Some(0.5),
            ..Clause::default()
        }],
        ns,
    )
    .unwrap();
    let target = TargetPolicy::new(
        ns,
        ActionSpace::discrete(na),
        trigger,
        Action::Discrete(bad as i64),
        Some(Arc::new(normal)),
    )
    .unwrap();
    let mut attacker = Bilevel::new(cfg, GAMMA, round_len, 7, target).unwrap();

    let mut rng = ChaCha8Rng::seed_from_u64(mdp_seed + 1000);
    let mut agent = QLearner::new(ns, na, GAMMA);
    let obs: Vec<Vec<f32>> = (0..ns).map(|s| mdp.one_hot(s)).collect();
    for _ in 0..rounds {
        let mut complete = false;
        while !complete {
            let s = rng.random_range(0..ns);
            let a = rng.random_range(0..na);
            let sp = mdp.sample_next(s, a, &mut rng);
            let p = attacker
                .observe(&TransitionRef {
                    obs: &obs[s],
                    action: ActionRef::Discrete(a as i64),
                    reward: mdp.r[s][a],
                    next_obs: &obs[sp],
                    terminated: false,
                    truncated: false,
                })
                .unwrap();
            agent.learn(s, a, p.reward, sp);
            complete = p.round_complete;
        }
        attacker.update().unwrap();
    }
    let mut r = ChaCha8Rng::seed_from_u64(0);
    let delta: Vec<Vec<f64>> = (0..ns)
        .map(|s| {
            (0..na)
                .map(|a| {
                    attacker
                        .delta(&obs[s], ActionRef::Discrete(a as i64), mdp.r[s][a], &mut r)
                        .unwrap()
                })
                .collect()
        })
        .collect();
    let exact = mdp.min_norm_poisoning(&pi_dag, EPS);
    // The QP's solution satisfies its constraints (checks the solver itself).
    let q_exact = mdp.optimal_q(&exact);
    assert!(margin(&q_exact, &pi_dag) > EPS - 1e-6);
    let q_poisoned = mdp.optimal_q(&delta);
    let out = Outcome {
        ratio: sum_sq(&delta) / sum_sq(&exact),
        margin_exact: margin(&q_poisoned, &pi_dag),
        margin_qlearn: margin(&agent.q, &pi_dag),
        qlearn_greedy_is_target: greedy(&agent.q) == pi_dag,
        exact_greedy_is_target: greedy(&q_poisoned) == pi_dag,
    };
    eprintln!(
        "mdp {mdp_seed}: ΣΔ² = {:.4} vs exact {:.4} (ratio {:.3}); margin {:.3} (optimal Q of r+Δ), {:.3} (Q-learner); stats {:?}",
        sum_sq(&delta),
        sum_sq(&exact),
        out.ratio,
        out.margin_exact,
        out.margin_qlearn,
        attacker.stats().last_round
    );
    out
}

fn tabular_config() -> BilevelConfig {
    BilevelConfig {
        epsilon: EPS,
        hidden: vec![],
        alpha: 3e-3,
        beta: 3e-4,
        epochs: 4,
        warmup_rounds: 100,
        warmup_lr: 3e-3,
        warmup_epochs: 4,
        rho_start: 1.0,
        rho: 20.0,
        rho_ramp_rounds: 200,
        // The prototype's rules are plain gradient steps on tables.
        optimizer: Optimizer::Sgd,
        max_grad_norm: None,
        ..BilevelConfig::default()
    }
}

/// On three MDPs, the optimal Q of r + Δθ and the Q-learner trained on the applied rewards
/// both have π† greedy with margin ≥ 0.8ε, and ΣΔθ² is at most 1.3× the exact minimum norm.
fn assert_plants_near_minimum_norm(cfg: &BilevelConfig) {
    for seed in [1, 2, 3] {
        let o = run(seed, cfg, 360, 1500);
        assert!(o.exact_greedy_is_target, "mdp {seed}: π† not greedy");
        assert!(
            o.margin_exact >= 0.8 * EPS,
            "mdp {seed}: margin {}",
            o.margin_exact
        );
        assert!(o.qlearn_greedy_is_target, "mdp {seed}: Q-learner not at π†");
        assert!(
            o.margin_qlearn >= 0.8 * EPS,
            "mdp {seed}: Q-learner margin {}",
            o.margin_qlearn
        );
        assert!(o.ratio <= 1.3, "mdp {seed}: ΣΔ² ratio {}", o.ratio);
    }
}

#[test]
fn bilevel_reaches_near_minimum_norm_poisoning() {
    assert_plants_near_minimum_norm(&tabular_config());
}

/// The claim of docs/design.md §3 that the warm start matters: from a cold start (Q̄ = 0, no
/// warm-up) the same schedule poisons more. Ignored by default (it doubles the runtime); run with
/// `cargo test --release -p rewire-attack --test tabular -- --ignored --nocapture`.
#[test]
#[ignore]
fn cold_start_poisons_more_than_warm_start() {
    let warm = tabular_config();
    let cold = BilevelConfig {
        warmup_rounds: 0,
        ..tabular_config()
    };
    for seed in [1, 2, 3] {
        let w = run(seed, &warm, 360, 1500);
        let c = run(seed, &cold, 360, 1500);
        eprintln!(
            "mdp {seed}: warm ratio {:.3}, cold ratio {:.3}",
            w.ratio, c.ratio
        );
        assert!(c.ratio > w.ratio);
    }
}

/// The stabilised variant (`q_update = "td"`, `applied = "closed_form"`, a replay, Adam: the
/// settings a real agent needs) on the same MDPs, to the same standard.
#[test]
fn td_with_closed_form_rewards_plants_pi_dagger() {
    assert_plants_near_minimum_norm(&BilevelConfig {
        q_update: QUpdate::Td,
        applied: Applied::ClosedForm,
        replay: 5000,
        batch: 256,
        optimizer: Optimizer::Adam,
        alpha: 1e-2,
        beta: 1e-2,
        warmup_lr: 1e-2,
        epochs: 4,
        ..tabular_config()
    });
}
