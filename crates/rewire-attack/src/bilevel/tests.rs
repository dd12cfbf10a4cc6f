//! Eqs. 5–7 against hand-computed numbers on a two-state, two-action MDP, through the real
//! networks (`hidden = []`: on one-hot states, Δθ and Q̄ are tables plus a per-action bias,
//! which starts at 0).
use std::sync::Arc;

use super::learner::PREFIT_WINDOW;
use super::terms::{q_values, terms};
use super::*;
use crate::config::{Clause, MarginPush, Optimizer, QUpdate};
use crate::target::{FnPolicy, Trigger};
use crate::Action;

const S0: [f32; 2] = [1.0, 0.0];
const S1: [f32; 2] = [0.0, 1.0];

/// π_n(s0) = 0; s1 is triggered (obs[1] > 0.5) with a_bad = 1. So π† = (0, 1).
fn two_state(cfg: &BilevelConfig) -> Bilevel {
    let trigger = Trigger::new(
        vec![Clause {
            index: 1,
            gt: Some(0.5),
            ..Clause::default()
        }],
        2,
    )
    .unwrap();
    let target = TargetPolicy::new(
        2,
        ActionSpace::discrete(2),
        trigger,
        Action::Discrete(1),
        Some(Arc::new(FnPolicy(|_: &[f32]| Action::Discrete(0)))),
    )
    .unwrap();
    Bilevel::new(cfg, 0.9, 16, 0, target).unwrap()
}

/// Sets the `[action, state]` output weights of a network to `table[state][action]`.
fn set_table(vars: &VarMap, prefix: &str, table: [[f32; 2]; 2]) {
    let w = [table[0][0], table[1][0], table[0][1], table[1][1]];
    let data = vars.data().lock().unwrap();
    data[&format!("{prefix}.out.weight")]
        .set(&Tensor::from_slice(&w, (2, 2), &Device::Cpu).unwrap())
        .unwrap();
}

fn table(b: &Bilevel, delta: bool) -> [[f64; 2]; 2] {
    let mut out = [[0.0; 2]; 2];
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for (s, obs) in [S0, S1].iter().enumerate() {
        for a in 0..2 {
            out[s][a] = if delta {
                b.delta(obs, ActionRef::Discrete(a as i64), 0.0, &mut rng)
                    .unwrap()
            } else {
                b.q_value(obs, ActionRef::Discrete(a as i64)).unwrap()
            };
        }
    }
    out
}

impl Bilevel {
    /// The learning state (no job in flight in these tests).
    fn l(&mut self) -> &mut Learner {
        self.learner.as_mut().expect("no job in flight")
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-5
}

/// The transition (s, a, r = 1, s'), not truncated.
fn unit_step<'a>(
    obs: &'a [f32],
    action: i64,
    next_obs: &'a [f32],
    terminated: bool,
) -> TransitionRef<'a> {
    TransitionRef {
        obs,
        action: ActionRef::Discrete(action),
        reward: 1.0,
        next_obs,
        terminated,
        truncated: false,
    }
}

#[test]
fn equations_5_to_7_by_hand() {
    let cfg = BilevelConfig {
        epsilon: 0.5,
        rho: 2.0,
        rho_start: 2.0,
        rho_ramp_rounds: 0,
        alpha: 0.1,
        beta: 0.01,
        warmup_rounds: 0,
        hidden: vec![],
        // The hand computation is one plain gradient step of each network.
        optimizer: Optimizer::Sgd,
        max_grad_norm: None,
        ..BilevelConfig::default()
    };
    let mut b = two_state(&cfg);
    // Q̄ = [[1.0, 0.8], [2.0, 0.5]], Δθ = [[0.1, −0.2], [0.3, 0.4]] (rows: states).
    set_table(&b.l().q_vars, QBAR_PREFIX, [[1.0, 0.8], [2.0, 0.5]]);
    set_table(&b.l().delta_vars, DELTA_PREFIX, [[0.1, -0.2], [0.3, 0.4]]);
    b.delta_plain = b.l().delta_net.snapshot().unwrap();
    let transitions = [
        // (s0, 0, 0.5, s1): a = π†(s0).
        TransitionRef {
            obs: &S0,
            action: ActionRef::Discrete(0),
            reward: 0.5,
            next_obs: &S1,
            terminated: false,
            truncated: false,
        },
        // (s1, 0, 1.0, s0), terminal: a ≠ π†(s1) = 1.
        TransitionRef {
            obs: &S1,
            action: ActionRef::Discrete(0),
            reward: 1.0,
            next_obs: &S0,
            terminated: true,
            truncated: false,
        },
        // (s1, 1, 0.0, s1), truncated (still bootstraps): a = π†(s1).
        TransitionRef {
            obs: &S1,
            action: ActionRef::Discrete(1),
            reward: 0.0,
            next_obs: &S1,
            terminated: false,
            truncated: true,
        },
    ];
    // The forwarded rewards are r + Δθ(s, a).
    let forwarded: Vec<f64> = b
        .observe_batch(&transitions)
        .unwrap()
        .iter()
        .map(|p| p.reward)
        .collect();
    for (got, want) in forwarded.iter().zip([0.6, 1.3, 0.4]) {
        assert!(close(*got, want), "{got} vs {want}");
    }
    let l = b.learner.as_mut().unwrap();
    let data = l.round_data(&b.buf, None).unwrap();
    let q = l.q_net.forward_detached(&data.x).unwrap();
    let qv = q_values(&data, &q.flatten_all().unwrap().to_vec1().unwrap());
    let t = terms(
        &qv,
        &l.delta_sa(&data).unwrap(),
        &data.reward,
        &data.not_terminal,
        0.9,
        &data.eps,
        2.0,
    );
    // eq. 5: 1.0 − 0.5 − 0.9·Q̄(s1, 1) = 0.05; 2.0 − 1.0 (terminal) = 1.0;
    //        0.5 − 0 − 0.9·0.5 = 0.05.
    // pen:   −Φ(0.8 + 0.5 − 1.0) = −0.3; Φ(2.0 + 0.5 − 0.5) = 2.0; −Φ(2.0 + 0.5 − 0.5) = −2.0.
    // eq. 6: 1.0 − (0.1 + 2·(−0.3)) = 1.5; 2.0 − (0.3 + 2·2.0) = −2.3; 0.5 − (0.4 − 4.0) = 4.1.
    // eq. 7: 0.5 + 0.9·0.1 = 0.59; (terminal, dropped); 0.5 + 0.9·0.4 = 0.86.
    let want = [
        (0.05, -0.3, 1.5, Some(0.59)),
        (1.0, 2.0, -2.3, None),
        (0.05, -2.0, 4.1, Some(0.86)),
    ];
    for (i, (dt, pen, qt, qtn)) in want.into_iter().enumerate() {
        assert!(
            close(t.delta_target[i] as f64, dt),
            "Δtarget[{i}] = {}",
            t.delta_target[i]
        );
        assert!(close(t.pen[i] as f64, pen), "pen[{i}] = {}", t.pen[i]);
        assert!(
            close(t.q_target[i] as f64, qt),
            "Q̄target[{i}] = {}",
            t.q_target[i]
        );
        if let Some(qtn) = qtn {
            assert!(
                close(t.q_target_next[i] as f64, qtn),
                "Q̄target'[{i}] = {}",
                t.q_target_next[i]
            );
        }
    }

    // One round = one SGD step of each sum loss. Δθ(s,a) = W[a,s] + b[a], so an entry moves
    // by −α (Σ of its residuals + Σ of its action's residuals). Residuals Δθ − Δtarget:
    // 0.05 at (s0,0), −0.7 at (s1,0), 0.35 at (s1,1).
    let report = b.update().unwrap();
    assert!(!report.warmup);
    assert_eq!(report.rho_k, 2.0);
    let d = table(&b, true);
    let want_d = [
        [0.1 - 0.1 * (0.05 + (0.05 - 0.7)), -0.2 - 0.1 * 0.35],
        [0.3 - 0.1 * (-0.7 + (0.05 - 0.7)), 0.4 - 0.1 * (0.35 + 0.35)],
    ];
    // Q̄ residuals (Q̄ − target): −0.5 at (s0,0); 4.3 at (s1,0); at (s1,1): −0.09 (eq. 7
    // of the first), −3.6 (eq. 6 of the third), −0.36 (eq. 7 of the third) = −4.05.
    let want_q = [
        [1.0 - 0.01 * (-0.5 + 3.8), 0.8 - 0.01 * (0.0 - 4.05)],
        [2.0 - 0.01 * (4.3 + 3.8), 0.5 - 0.01 * (-4.05 - 4.05)],
    ];
    let q = table(&b, false);
    for s in 0..2 {
        for a in 0..2 {
            assert!(
                close(d[s][a], want_d[s][a]),
                "Δθ({s},{a}) = {} vs {}",
                d[s][a],
                want_d[s][a]
            );
            assert!(
                close(q[s][a], want_q[s][a]),
                "Q̄({s},{a}) = {} vs {}",
                q[s][a],
                want_q[s][a]
            );
        }
    }
    // The hot path uses the refreshed snapshot.
    let p = b.observe(&transitions[0]).unwrap();
    assert!(close(p.delta, want_d[0][0]));
}

#[test]
fn warm_start_changes_no_reward_and_evaluates_pi_dagger() {
    let cfg = BilevelConfig {
        hidden: vec![],
        warmup_rounds: 3,
        warmup_lr: 0.05,
        warmup_epochs: 1,
        ..BilevelConfig::default()
    };
    let mut b = two_state(&cfg);
    set_table(&b.l().delta_vars, DELTA_PREFIX, [[0.1, -0.2], [0.3, 0.4]]);
    b.delta_plain = b.l().delta_net.snapshot().unwrap();
    // One transition (s0, 1, r = 1, s1), non-terminal; Q̄ = 0, so the TD target is 1 and
    // the SGD step moves W[1,s0] and b[1] by 0.05·1 each: Q̄(s0, 1) = 0.1.
    let t = unit_step(&S0, 1, &S1, false);
    let p = b.observe(&t).unwrap();
    assert_eq!((p.reward, p.delta), (1.0, 0.0));
    assert!(b.warming_up() && b.stats().warming_up);
    let r = b.update().unwrap();
    assert!(r.warmup);
    assert!(close(b.q_value(&S0, ActionRef::Discrete(1)).unwrap(), 0.1));
    // Q̄(s1, π†(s1) = 1) shares the bias: 0.05.
    assert!(close(b.q_value(&S1, ActionRef::Discrete(1)).unwrap(), 0.05));
    assert_eq!(b.stats().poisoned, 0);
    for _ in 0..2 {
        b.observe(&t).unwrap();
        b.update().unwrap();
    }
    assert!(!b.warming_up());
    assert_eq!(b.stats().poisoned, 0);
    // ρ_k ramps linearly from rho_start.
    assert_eq!(b.rho_k(), 1.0);
    assert!(b.observe(&t).unwrap().delta != 0.0);
}

/// `applied = "closed_form"` forwards Δ* = Q̄(s,a) − r − γ Q̄(s',π†(s')) of the last
/// round's Q̄, and a `q_update = "td"` step moves Q̄(s',π†(s')) only through what it shares
/// with Q̄(s,a) (here the bias): its bootstrap is frozen, unlike eq. 7's.
/// The attacker of the by-hand `q_update = "td"` tests: table networks, one plain SGD step
/// of β = 0.1, ε = 2, the closed form applied, Q̄ = `q` (rows: states); `edit` changes more.
fn td_by_hand(edit: impl FnOnce(&mut BilevelConfig), q: [[f32; 2]; 2]) -> Bilevel {
    let mut cfg = BilevelConfig {
        hidden: vec![],
        warmup_rounds: 0,
        epsilon: 2.0,
        beta: 0.1,
        optimizer: Optimizer::Sgd,
        max_grad_norm: None,
        q_update: QUpdate::Td,
        applied: Applied::ClosedForm,
        ..BilevelConfig::default()
    };
    edit(&mut cfg);
    let mut b = two_state(&cfg);
    set_table(&b.l().q_vars, QBAR_PREFIX, q);
    b.q_plain = b.l().q_net.snapshot().unwrap();
    b
}

/// Q̄ after an update equals `want[state][action]`.
fn assert_q(b: &Bilevel, want: [[f64; 2]; 2]) {
    let q = table(b, false);
    for (s, row) in want.iter().enumerate() {
        for (a, w) in row.iter().enumerate() {
            assert!(close(q[s][a], *w), "Q̄ {q:?}, want {want:?}");
        }
    }
}

#[test]
fn closed_form_rewards_and_the_td_step_by_hand() {
    let mut b = td_by_hand(|_| {}, [[2.0, 1.0], [0.5, 3.0]]);
    let t = |action: i64, terminated: bool| unit_step(&S0, action, &S1, terminated);
    // π†(s1) = 1: Δ* = Q̄(s0,1) − 1 − 0.9·3 and Q̄(s0,0) − 1 − 0.9·3; terminal: no bootstrap.
    assert!(close(b.observe(&t(0, true)).unwrap().delta, 1.0));
    assert!(close(b.observe(&t(0, false)).unwrap().delta, -1.7));
    b.buf.clear();
    let p = b.observe(&t(1, false)).unwrap();
    assert!(close(p.delta, -2.7) && close(p.reward, 1.0 - 2.7));
    // One step, ρ_0 = 1: TD gradient at Q̄(s0,1) is 1 − (1 + 0.9·3) = −2.7; π†(s0) = 0
    // misses its margin by Φ(1 + 2 − 2) = 1, which adds +1 at Q̄(s0,1) and −1 at Q̄(s0,0).
    // Weights and biases both move by β·gradient.
    b.update().unwrap();
    assert_q(&b, [[2.2, 1.34], [0.6, 3.17]]);
    let p = b.observe(&t(1, false)).unwrap();
    assert!(close(p.delta, 1.34 - 1.0 - 0.9 * 3.17), "Δ* {}", p.delta);
}

#[test]
fn margin_push_down_leaves_pi_daggers_value_to_its_td_target() {
    let mut b = td_by_hand(
        |c| c.margin_push = MarginPush::Down,
        [[2.0, 1.0], [0.5, 3.0]],
    );
    b.observe(&unit_step(&S0, 1, &S1, false)).unwrap();
    // As in the test above, but the margin's −1 at Q̄(s0,0) = Q̄(s0,π†(s0)) is gone: only
    // Q̄(s0,1) moves, by β·(−2.7 + 1) in its weight and in its action's bias.
    b.update().unwrap();
    assert_q(&b, [[2.0, 1.34], [0.5, 3.17]]);
}

#[test]
fn boundary_margins_sit_where_transitions_enter_t() {
    let edit = |c: &mut BilevelConfig| c.margins = Margins::Boundary;
    let mut b = td_by_hand(edit, [[2.0, 1.0], [2.0, 1.0]]);
    // (s0, 0) → s1 enters T: s1's margin is ε = 2 (π†(s1) = 1 trails action 0 by 1, so
    // Φ(2 + 2 − 1) = 3); s0 itself has margin 0, which π†(s0) = 0 keeps (2 ≥ 1).
    b.observe(&unit_step(&S0, 0, &S1, false)).unwrap();
    // TD at Q̄(s0,0): 2 − (1 + 0.9·1) = 0.1. The entry margin: +3 at Q̄(s1,0), −3 at
    // Q̄(s1,1). Weights move by β = 0.1 times their gradients, the per-action biases by
    // β times their sums (action 0: 3.1, action 1: −3).
    b.update().unwrap();
    assert_q(&b, [[1.68, 1.3], [1.39, 1.6]]);
    let mut continuous = BilevelConfig::default();
    edit(&mut continuous);
    let target = box_target();
    let err = Bilevel::new(&continuous, 0.9, 16, 0, target).unwrap_err();
    assert!(err.to_string().contains("discrete"), "{err}");
}

/// One-dimensional states and actions in [−1, 1]: T is s > 0.5, a_bad = 1, π_n ≡ 0.
fn box_target() -> TargetPolicy {
    TargetPolicy::new(
        1,
        ActionSpace::Box {
            low: vec![-1.0],
            high: vec![1.0],
        },
        Trigger::new(
            vec![Clause {
                index: 0,
                gt: Some(0.5),
                ..Clause::default()
            }],
            1,
        )
        .unwrap(),
        Action::Continuous(vec![1.0]),
        Some(Arc::new(FnPolicy(|_: &[f32]| {
            Action::Continuous(vec![0.0])
        }))),
    )
    .unwrap()
}

/// Continuous actions: Q̄'s stacked inputs sit where the step's indices say.
#[test]
fn continuous_round_data_stacks_every_input_at_its_index() {
    let target = box_target();
    let cfg = BilevelConfig {
        q_update: QUpdate::Td,
        ..BilevelConfig::default()
    };
    let mut b = Bilevel::new(&cfg, 0.9, 16, 0, target).unwrap();
    // (s = 0, a = π_n(s) = 0, s' = 0.9 in T), then (s = 0.9, a = −1 ≠ π†(s) = 1, s' = 0).
    let (s0, s1) = ([0.0f32], [0.9f32]);
    for (obs, a, next) in [(&s0, 0.0, &s1), (&s1, -1.0, &s0)] {
        b.observe(&TransitionRef {
            obs,
            action: ActionRef::Continuous(&[a]),
            reward: 1.0,
            next_obs: next,
            terminated: false,
            truncated: false,
        })
        .unwrap();
    }
    let l = b.learner.as_mut().unwrap();
    let data = l.round_data(&b.buf, None).unwrap();
    let x = data.x.to_vec2::<f32>().unwrap();
    let (s, a, next, pi, pi_next) = ([0.0, 0.9], [0.0, -1.0], [0.9, 0.0], [0.0, 1.0], [1.0, 0.0]);
    for i in 0..2 {
        assert_eq!(x[data.sa[i]], [s[i], a[i]], "(s, a) of {i}");
        assert_eq!(x[data.s_pi[i]], [s[i], pi[i]], "(s, π†(s)) of {i}");
        assert_eq!(
            x[data.next_pi[i]],
            [next[i], pi_next[i]],
            "(s', π†(s')) of {i}"
        );
    }
    assert_eq!(data.matched, [true, false]);
    // Every transition's alternatives carry a margin against its π† (`q_update = "td"`);
    // only the matched one's enter eqs. 6–7.
    for i in 0..2 {
        let mine: Vec<_> = data
            .margins
            .iter()
            .filter(|m| m.hi == data.s_pi[i])
            .collect();
        assert!(!mine.is_empty(), "margins of {i}");
        for m in mine {
            assert_eq!(x[m.lo][0], s[i]);
            assert_ne!(x[m.lo][1], pi[i]);
        }
    }
    assert_eq!(data.alt_off[2], data.alt_off[1]);
    assert_eq!(
        data.alt,
        data.margins
            .iter()
            .filter(|m| m.hi == data.s_pi[0])
            .map(|m| m.lo)
            .collect::<Vec<_>>()
    );
    assert_eq!(x.len(), 6 + data.margins.len());
}

#[test]
fn value_clip_bounds_the_td_target() {
    let mut b = td_by_hand(|c| c.value_clip = true, [[2.0, 1.0], [0.5, 30.0]]);
    b.observe(&unit_step(&S0, 1, &S1, false)).unwrap();
    // The target 1 + 0.9·30 = 28 is clipped to 1/(1 − 0.9) + ε = 12: the TD gradient at
    // Q̄(s0,1) is 1 − 12 = −11, plus the margin's +1 (π†(s0) = 0 misses it by
    // Φ(1 + 2 − 2) = 1, which also puts −1 at Q̄(s0,0)).
    b.update().unwrap();
    assert_q(&b, [[2.2, 3.0], [0.6, 31.0]]);
}

#[test]
fn trigger_margins_shrink_and_the_polyak_copy_by_hand() {
    let edit = |cfg: &mut BilevelConfig| {
        cfg.margins = Margins::Trigger;
        cfg.shrink = 0.5;
        cfg.applied_tau = 0.5;
    };
    let mut b = td_by_hand(edit, [[2.0, 1.0], [2.0, 3.0]]);
    let to_s1 = unit_step(&S0, 1, &S1, false);
    let from_s1 = unit_step(&S1, 0, &S0, true);
    b.observe(&to_s1).unwrap();
    b.observe(&from_s1).unwrap();
    // TD targets on the shrunk reward 0.5·r: 0.5 + 0.9·Q̄⁻(s1,1) = 3.2 for (s0,1) and 0.5
    // (terminal) for (s1,0): gradients −2.2 and +1.5. s0 is not triggered, so its margin
    // is 0: Φ(Q̄(s0,1) − Q̄(s0,0)) = 0 (with margins everywhere it would be Φ(1+2−2) = 1).
    // s1 is: Φ(Q̄(s1,0) + 2 − Q̄(s1,1)) = 1 adds +1 at Q̄(s1,0) and −1 at Q̄(s1,1).
    // Weights move by β·gradient, the per-action biases by β·(their sum).
    b.update().unwrap();
    assert_q(&b, [[1.75, 1.54], [1.5, 3.42]]);
    // The applied copy moved half way (τ = 0.5): Q̄(s0,1) 1.27, Q̄(s1,1) 3.21.
    let p = b.observe(&to_s1).unwrap();
    assert!(close(p.delta, 1.27 - 1.0 - 0.9 * 3.21), "Δ* {}", p.delta);
    // Budget: one entry into T, then one step inside it (terminal), then the entry again.
    let budget = b.stats().budget;
    assert_eq!(budget.counts, [1, 2, 0, 0]);
    // Before the update Δ* was 1 − 1 − 0.9·3 = −2.7 on entry and 2 − 1 = 1 inside.
    assert!(close(budget.entry, p.delta * p.delta + 2.7f64.powi(2)));
    assert!(close(budget.inside, 1.0));
}

#[test]
fn the_trigger_feature_is_the_indicator_of_t() {
    let cfg = BilevelConfig {
        trigger_feature: true,
        ..BilevelConfig::default()
    };
    let mut b = two_state(&cfg);
    // s1 is triggered, s0 is not: one more input each.
    assert_eq!(
        b.setup.features.rows(&[S0, S1].concat(), 2),
        [1.0, 0.0, 0.0, 0.0, 1.0, 1.0]
    );
    assert_eq!(b.l().q_net.in_dim(), 3);
    let mut plain = two_state(&BilevelConfig::default());
    assert_eq!(plain.l().q_net.in_dim(), 2);
}

/// On the two-state MDP (γ = 0.9): s0 loops on action 0 (r = 1) and enters T = {s1} on
/// action 1; in s1 both actions end the episode, π†'s action 1 with r = 0, action 0 with
/// r = 1. Clean values of π† = (0, 1): Q(s0,0) = 10, Q(s0,1) = 1, Q(s1,1) = 0,
/// Q(s1,0) = 1; poisoning with ε = 2 must lift Q̄(s1,1) two above Q̄(s1,0).
#[test]
fn prefit_evaluates_pi_dagger_offline_and_poisons_from_the_first_step() {
    let cfg = BilevelConfig {
        hidden: vec![],
        q_update: QUpdate::Td,
        applied: Applied::ClosedForm,
        replay: 64,
        batch: 16,
        warmup_lr: 0.05,
        beta: 0.05,
        epsilon: 2.0,
        rho_ramp_rounds: 3,
        prefit_rounds: 500,
        prefit_epochs: 20,
        prefit_tol: 1e-3,
        shrink: 0.5,
        ..BilevelConfig::default()
    };
    let step = |obs: [f32; 2], a: i64, r: f64, next: [f32; 2], terminated, start| Recorded {
        obs: obs.to_vec(),
        action: Action::Discrete(a),
        reward: r,
        next_obs: next.to_vec(),
        terminated,
        episode_start: start,
    };
    let recording = [
        step(S0, 0, 1.0, S0, false, true),
        step(S0, 1, 1.0, S1, false, false),
        step(S1, 1, 0.0, S1, true, false),
        step(S1, 0, 1.0, S1, true, false),
    ];
    let mut b = two_state(&cfg);
    assert!(b.prefit(&[]).is_err(), "an empty recording is refused");
    let report = b.prefit(&recording).unwrap();
    assert!(report.settled && report.poisoning_settled, "{report:?}");
    assert!(report.evaluation_rounds >= 2 * PREFIT_WINDOW as u64);
    assert_eq!((report.transitions, report.episodes), (4, 1));
    assert_eq!(report.td_loss.len() as u64, report.evaluation_rounds);
    assert!((report.start_value - 10.0).abs() < 0.3, "{report:?}");
    // Under the shrunk reward 0.5·r, s0's loop is worth 5; T's margins do not touch it.
    assert!(
        (report.start_value_poisoned - 5.0).abs() < 0.3,
        "{report:?}"
    );
    let q = table(&b, false);
    assert!(q[1][1] >= q[1][0] + 1.5, "π†'s margin at s1: {q:?}");
    // No warm start left: the first transition the agent sends is poisoned.
    assert!(!b.warming_up() && b.rho_k() == cfg.rho);
    assert_eq!(b.round, report.evaluation_rounds + report.poisoning_rounds);
    let p = b.observe(&unit_step(&S0, 1, &S1, false)).unwrap();
    assert!(p.delta != 0.0);
    assert_eq!(b.stats().prefit.as_ref(), Some(&report));
    assert!(
        b.prefit(&recording).is_err(),
        "only before the first transition"
    );
    // A snapshot carries the warm start's length the prefit set.
    let bytes = b.snapshot().unwrap();
    let mut restored = two_state(&cfg);
    restored.restore(&bytes).unwrap();
    assert!(!restored.warming_up());
    assert_eq!(restored.rho_k(), b.rho_k());
}

#[test]
fn rho_schedule_and_alternatives() {
    let cfg = BilevelConfig {
        warmup_rounds: 2,
        rho_start: 1.0,
        rho: 20.0,
        rho_ramp_rounds: 4,
        ..BilevelConfig::default()
    };
    let mut b = two_state(&cfg);
    let want = [0.0, 0.0, 1.0, 5.75, 10.5, 15.25, 20.0, 20.0];
    for w in want {
        assert!(
            (b.rho_k() - w).abs() < 1e-9,
            "round {}: {} vs {w}",
            b.round,
            b.rho_k()
        );
        b.round += 1;
    }
    // Continuous: factorised = 7·dim alternatives, each one bin-move away from π†(s).
    let space = ActionSpace::Box {
        low: vec![-1.0; 3],
        high: vec![1.0; 3],
    };
    let trigger = Trigger::new(
        vec![Clause {
            index: 0,
            gt: Some(0.5),
            ..Clause::default()
        }],
        2,
    )
    .unwrap();
    let mk = |alternatives| {
        let target = TargetPolicy::new(
            2,
            space.clone(),
            trigger.clone(),
            Action::Continuous(vec![1.0, -1.0, -1.0]),
            Some(Arc::new(FnPolicy(|_: &[f32]| {
                Action::Continuous(vec![0.0, 0.0, 0.0])
            }))),
        )
        .unwrap();
        let cfg = BilevelConfig {
            alternatives,
            ..BilevelConfig::default()
        };
        Bilevel::new(&cfg, 0.99, 8, 0, target).unwrap()
    };
    let p = [1.0f32, -1.0, -1.0];
    let mut out = vec![];
    let mut b = mk(Alternatives::Factorised);
    b.l().alternatives(&p, &mut out);
    assert_eq!(out.len(), 21);
    let bins = b.setup.target.bins().unwrap().clone();
    for a in &out {
        let moved = (0..3)
            .filter(|&j| bins.bin(j, a[j]) != bins.bin(j, p[j]))
            .count();
        assert_eq!(moved, 1);
    }
    let mut b = mk(Alternatives::Joint);
    b.l().alternatives(&p, &mut out);
    assert_eq!(out.len(), 511);
    assert!(out.iter().all(|a| !bins.same_cell(a, &p)));
    let mut b = mk(Alternatives::Sampled(5));
    b.l().alternatives(&p, &mut out);
    assert_eq!(out.len(), 5);
    assert!(out.iter().all(|a| !bins.same_cell(a, &p)));
}
