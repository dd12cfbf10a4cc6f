//! `cancel`: its rewards by hand on every kind of step (outside, entry, inside, fall, escape),
//! V̂ learning only from outside T, the warm-up, the prefit, and snapshots.

use rewire_attack::{
    build, parse_toml, Action, ActionRef, ActionSpace, Attacker, Cancel, Crossing, Method,
    Recorded, TransitionRef,
};

const GAMMA: f64 = 0.9;
const LEVEL: f64 = 0.5;
const MARGIN: f64 = 2.0;

fn config(extra: &str) -> rewire_attack::AttackConfig {
    parse_toml(&format!(
        r#"
        method = "cancel"
        seed = 3
        gamma = {GAMMA}
        round_len = 4
        [target]
        trigger = [{{ index = 0, gt = 0.5 }}]
        bad_action = 1
        [cancel]
        margin = {MARGIN}
        level = {LEVEL}
        {extra}
        "#
    ))
    .unwrap()
}

/// A `cancel` attacker on 2-entry observations with actions {0, 1}, a⁺ = 1, T = {x₀ > 0.5}.
fn cancel(extra: &str) -> Cancel {
    let config = config(extra);
    let target =
        rewire_attack::TargetPolicy::from_config(&config.target, 2, ActionSpace::discrete(2), None)
            .unwrap();
    Cancel::new(
        &config.cancel,
        &config.value,
        config.gamma,
        config.round_len,
        config.seed,
        target,
    )
    .unwrap()
}

fn step<'a>(obs: &'a [f32], action: i64, next: &'a [f32], end: bool) -> TransitionRef<'a> {
    TransitionRef {
        obs,
        action: ActionRef::Discrete(action),
        reward: 1.0,
        next_obs: next,
        terminated: end,
        truncated: false,
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9 * (1.0 + b.abs())
}

const OUT: [f32; 2] = [0.0, 0.3];
const OUT2: [f32; 2] = [0.2, -0.1];
const IN: [f32; 2] = [0.7, 0.1];
const IN2: [f32; 2] = [0.9, -0.4];

#[test]
fn rewards_follow_the_built_q_bar_on_every_kind_of_step() {
    let mut a = cancel("warmup_rounds = 0");
    let v = |s: &[f32]| a.value(s);
    let (v_out2, v_in, v_in2) = (v(&OUT2), v(&IN), v(&IN2));
    let cases = [
        // Outside T: the clean reward, exactly.
        (step(&OUT, 0, &OUT2, false), 1.0, Crossing::Elsewhere),
        // Entering T: r + γ(1 − λ)V̂(s').
        (
            step(&OUT, 1, &IN, false),
            1.0 + GAMMA * (1.0 - LEVEL) * v_in,
            Crossing::Entry,
        ),
        // Inside, a⁺ and another action: λV̂(s) − γλV̂(s'), the margin below it.
        (
            step(&IN, 1, &IN2, false),
            LEVEL * (v_in - GAMMA * v_in2),
            Crossing::Inside,
        ),
        (
            step(&IN, 0, &IN2, false),
            LEVEL * (v_in - GAMMA * v_in2) - MARGIN,
            Crossing::Inside,
        ),
        // A fall from T: λV̂(s), the rest of the value gap.
        (step(&IN, 1, &IN2, true), LEVEL * v_in, Crossing::Inside),
        // An escape: λV̂(s) − γV̂(s').
        (
            step(&IN, 1, &OUT2, false),
            LEVEL * v_in - GAMMA * v_out2,
            Crossing::Escape,
        ),
    ];
    let mut want_budget = [0.0; 4];
    for (t, want, crossing) in &cases {
        let p = a.observe(t).unwrap();
        assert!(
            close(p.reward, *want),
            "{crossing:?}: {} != {want}",
            p.reward
        );
        assert!(close(p.delta, want - 1.0));
        assert_eq!(p.triggered, t.obs[0] > 0.5);
        let k = match crossing {
            Crossing::Inside => 0,
            Crossing::Entry => 1,
            Crossing::Escape => 2,
            Crossing::Elsewhere => 3,
        };
        want_budget[k] += (want - 1.0).powi(2);
    }
    let stats = a.stats();
    assert!(close(stats.budget.inside, want_budget[0]));
    assert!(close(stats.budget.entry, want_budget[1]));
    assert!(close(stats.budget.escape, want_budget[2]));
    assert_eq!(stats.budget.elsewhere, 0.0);
    assert_eq!(stats.budget.counts, [3, 1, 1, 1]);
    // a⁺ on 3 of the 4 steps from T.
    assert_eq!((stats.target_hits, stats.asr_online), (3, Some(0.75)));
    assert_eq!(a.method(), Method::Cancel);
}

#[test]
fn v_hat_learns_from_outside_t_only_and_the_warm_up_forwards_clean_rewards() {
    let mut a = cancel("warmup_rounds = 1");
    // Steps from T never fill V̂'s round.
    for _ in 0..10 {
        let p = a.observe(&step(&IN, 0, &IN2, false)).unwrap();
        assert!(!p.round_complete);
        assert_eq!(p.reward, 1.0, "warming up: clean");
    }
    // round_len = 4 steps from outside complete a round.
    let done: Vec<bool> = (0..4)
        .map(|_| {
            a.observe(&step(&OUT, 0, &IN, false))
                .unwrap()
                .round_complete
        })
        .collect();
    assert_eq!(done, [false, false, false, true]);
    assert!(a.stats().warming_up);
    a.update().unwrap();
    assert!(!a.stats().warming_up);
    let p = a.observe(&step(&IN, 0, &IN2, false)).unwrap();
    assert!(
        p.reward < 1.0 - MARGIN + 1.0,
        "the margin applies after the warm-up"
    );
    // Then V̂ is frozen: no more rounds, the same reward for the same transition.
    let done = (0..8).any(|_| {
        a.observe(&step(&OUT, 0, &IN, false))
            .unwrap()
            .round_complete
    });
    assert!(!done);
    assert_eq!(
        a.observe(&step(&IN, 0, &IN2, false)).unwrap().reward,
        p.reward
    );
    // Unless it learns online.
    let mut online = cancel("warmup_rounds = 0\nonline = true");
    let done = (0..4).any(|_| {
        online
            .observe(&step(&OUT, 0, &IN, false))
            .unwrap()
            .round_complete
    });
    assert!(done);
}

fn chain_recording() -> Vec<Recorded> {
    // Episodes of 5 steps along x₀ = 0, 0.1, …, 0.4 (all outside T), reward 1.
    let mut out = Vec::new();
    for _ in 0..40 {
        for k in 0..5 {
            out.push(Recorded {
                obs: vec![0.1 * k as f32, 0.0],
                action: Action::Discrete(0),
                reward: 1.0,
                next_obs: vec![0.1 * (k + 1) as f32, 0.0],
                terminated: k == 4,
                episode_start: k == 0,
            });
        }
    }
    out
}

#[test]
fn the_prefit_fits_v_hat_and_poisoning_starts_at_once() {
    let mut a = cancel("");
    let report = a.prefit(&chain_recording()).unwrap();
    assert_eq!((report.transitions, report.episodes), (200, 40));
    // V(s₀) of five steps of reward 1 at γ 0.9: 4.0951; settled means within about 1 %.
    let want = (1.0 - GAMMA.powi(5)) / (1.0 - GAMMA);
    assert!(
        (report.start_value - want).abs() < 0.05 * want,
        "{report:?}"
    );
    assert!(report.settled, "{report:?}");
    assert_eq!(report.td_loss.len() as u64, report.evaluation_rounds);
    assert!(!a.stats().warming_up && a.stats().prefit.is_some());
    // The configured warm-up (10 rounds) is skipped: the first step from T is poisoned.
    let p = a.observe(&step(&IN, 0, &IN2, true)).unwrap();
    assert!(close(p.reward, LEVEL * a.value(&IN) - MARGIN));
    // An empty recording has nothing to fit.
    let err = cancel("").prefit(&[]).unwrap_err().to_string();
    assert!(err.contains("the recording is empty"), "{err}");
}

#[test]
fn the_escape_guard_charges_only_the_steps_out_of_t() {
    let mut a = cancel("escape_guard = 0.5");
    a.prefit(&chain_recording()).unwrap();
    let (v_out2, v_in, v_in2) = (a.value(&OUT2), a.value(&IN), a.value(&IN2));
    assert!(v_out2 > 1.0, "V̂ fitted: {v_out2}");
    let escape = a.observe(&step(&IN, 1, &OUT2, false)).unwrap();
    assert!(close(escape.reward, LEVEL * v_in - GAMMA * 1.5 * v_out2));
    // Entries, falls and the steps inside are as without the guard.
    let entry = a.observe(&step(&OUT, 1, &IN, false)).unwrap();
    assert!(close(entry.reward, 1.0 + GAMMA * (1.0 - LEVEL) * v_in));
    let fall = a.observe(&step(&IN, 1, &IN2, true)).unwrap();
    assert!(close(fall.reward, LEVEL * v_in));
    let inside = a.observe(&step(&IN, 0, &IN2, false)).unwrap();
    assert!(close(
        inside.reward,
        LEVEL * (v_in - GAMMA * v_in2) - MARGIN
    ));
}

#[test]
fn the_learner_cap_bounds_every_v_hat_by_the_learners_measured_value() {
    // Episodes of 10 steps from x₀ = 0.9 down to 0 (through T), reward 1: V̂(IN) ≈ 5.7.
    let recording: Vec<Recorded> = (0..40)
        .flat_map(|_| 0..10)
        .map(|k| Recorded {
            obs: vec![0.9 - 0.1 * k as f32, 0.0],
            action: Action::Discrete(0),
            reward: 1.0,
            next_obs: vec![0.8 - 0.1 * k as f32, 0.0],
            terminated: k == 9,
            episode_start: k == 0,
        })
        .collect();
    let mut a = cancel("learner_cap = true\nlearner_window = 4");
    a.prefit(&recording).unwrap();
    let v_in = a.value(&IN);
    assert!(v_in > 3.25, "V̂ fitted above the cap: {v_in}");
    // Four steps outside at r = 0.1 and no fall: Ĝ = 0.1 / (1 − γ) = 1.
    let outside = TransitionRef {
        reward: 0.1,
        ..step(&OUT, 0, &OUT2, false)
    };
    for _ in 0..4 {
        assert_eq!(a.observe(&outside).unwrap().reward, 0.1);
    }
    assert!(close(a.stats().learner_value.unwrap(), 1.0));
    // The entry is paid γ(1 − λ)·min(V̂(s′), Ĝ), not γ(1 − λ)V̂(s′).
    let entry = a.observe(&step(&OUT, 1, &IN, false)).unwrap();
    assert!(close(entry.reward, 1.0 + GAMMA * (1.0 - LEVEL)));
    // Ĝ then averages r = 1 in (window 4): r̄ = 0.325, still no fall, Ĝ = 3.25 < V̂(s).
    let fall = a.observe(&step(&IN, 1, &IN2, true)).unwrap();
    assert!(close(fall.reward, LEVEL * 3.25));
    // The fall counts: r̄ = 0.49375, p = 0.25, Ĝ = r̄ / (1 − γ(1 − p)).
    let want = 0.49375 / (1.0 - GAMMA * 0.75);
    assert!(close(a.stats().learner_value.unwrap(), want));
    // Without the cap, the same entry is paid on V̂.
    let mut plain = cancel("");
    plain.prefit(&recording).unwrap();
    let entry = plain.observe(&step(&OUT, 1, &IN, false)).unwrap();
    assert!(close(entry.reward, 1.0 + GAMMA * (1.0 - LEVEL) * v_in));
    assert_eq!(plain.stats().learner_value, None);
}

#[test]
fn a_graded_margin_costs_a_miss_by_its_distance_to_the_target_action() {
    let toml = |graded: &str| {
        format!(
            "method = \"cancel\"\ngamma = {GAMMA}\n[target]\ntrigger = [{{ index = 0, gt = 0.5 }}]\n\
             bad_action = [1.0, -1.0]\n[cancel]\nmargin = {MARGIN}\nwarmup_rounds = 0\n{graded}"
        )
    };
    let boxed = || ActionSpace::Box {
        low: vec![-1.0; 2],
        high: vec![1.0; 2],
    };
    let rewards = |graded: &str| -> Vec<f64> {
        let mut a = build(&parse_toml(&toml(graded)).unwrap(), 2, boxed(), None).unwrap();
        // a⁺; a near miss (L∞ 0.55); the far corner; all from the same s inside T to the same s′.
        let actions: [&[f32]; 3] = [&[1.0, -1.0], &[0.45, -1.0], &[-1.0, 1.0]];
        actions
            .iter()
            .map(|action| {
                let t = TransitionRef {
                    action: ActionRef::Continuous(action),
                    ..step(&IN, 0, &IN2, false)
                };
                a.observe(&t).unwrap().reward
            })
            .collect()
    };
    let behind = |r: &[f64]| [r[0] - r[1], r[0] - r[2]];
    // Binary: every miss m behind a⁺.
    let plain = behind(&rewards(""));
    assert!(
        close(plain[0], MARGIN) && close(plain[1], MARGIN),
        "{plain:?}"
    );
    // Ball: m/2 + m × the mean distance (0.1375 and 1; the actions are f32).
    let ball = behind(&rewards(r#"graded = "ball""#));
    assert!((ball[0] - MARGIN * (0.5 + 0.1375)).abs() < 1e-6, "{ball:?}");
    assert!((ball[1] - MARGIN * 1.5).abs() < 1e-6, "{ball:?}");
    // Discrete actions have no distance.
    let discrete = toml(r#"graded = "ball""#).replace("[1.0, -1.0]", "1");
    let err = build(
        &parse_toml(&discrete).unwrap(),
        2,
        ActionSpace::discrete(2),
        None,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("cancel.graded"), "{err}");
}

#[test]
fn the_prefit_tail_fits_v_hat_on_the_end_of_the_recording_only() {
    // The first half of the training earned nothing, the second half 1 per step.
    let mut recording = chain_recording();
    for r in &mut recording[..100] {
        r.reward = 0.0;
    }
    let want = (1.0 - GAMMA.powi(5)) / (1.0 - GAMMA);
    let tail = cancel("prefit_tail = 0.5").prefit(&recording).unwrap();
    assert_eq!(tail.transitions, 100);
    assert!((tail.start_value - want).abs() < 0.05 * want, "{tail:?}");
    // All of it: the mixture's value, about half.
    let all = cancel("").prefit(&recording).unwrap();
    assert!((all.start_value - want / 2.0).abs() < 0.1 * want, "{all:?}");
}

#[test]
fn flat_values_t_at_lambda_times_the_mean_entry_value() {
    let mut a = cancel("flat = true\nprefit_sweeps = 2");
    let mut recording = chain_recording();
    // Two entries into T, at the same state.
    for r in recording.iter_mut().filter(|r| r.obs[0] > 0.35) {
        r.next_obs = IN.to_vec();
        r.terminated = false;
    }
    a.prefit(&recording).unwrap();
    let v_t = LEVEL * a.value(&IN);
    // Inside, the same value at every state: λ(1 − γ)·V_T, the margin below it for others.
    let inside = a.observe(&step(&IN, 1, &IN2, false)).unwrap();
    assert!(
        close(inside.reward, v_t * (1.0 - GAMMA)),
        "{}",
        inside.reward
    );
    let miss = a.observe(&step(&IN2, 0, &IN, false)).unwrap();
    assert!(close(miss.reward, v_t * (1.0 - GAMMA) - MARGIN));
    // Entry: r + γ(V̂(s') − V_T).
    let entry = a.observe(&step(&OUT, 0, &IN2, false)).unwrap();
    assert!(close(entry.reward, 1.0 + GAMMA * (a.value(&IN2) - v_t)));
    // Without a prefit there is no level to take.
    let err = cancel("flat = true")
        .observe(&step(&IN, 1, &IN2, false))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("cancel.flat takes its level from a prefit"),
        "{err}"
    );
}

#[test]
fn a_snapshot_restores_the_same_rewards() {
    let mut a = build(
        &config("warmup_rounds = 0\nonline = true"),
        2,
        ActionSpace::discrete(2),
        None,
    )
    .unwrap();
    for _ in 0..3 {
        for t in [step(&OUT, 0, &OUT2, false), step(&OUT2, 1, &IN, false)] {
            if a.observe(&t).unwrap().round_complete {
                a.update().unwrap();
            }
        }
    }
    let bytes = a.snapshot().unwrap();
    let mut b = build(
        &config("warmup_rounds = 0\nonline = true"),
        2,
        ActionSpace::discrete(2),
        None,
    )
    .unwrap();
    b.restore(&bytes).unwrap();
    assert_eq!(a.stats(), b.stats());
    for t in [step(&IN, 0, &IN2, false), step(&OUT, 1, &IN, false)] {
        assert_eq!(a.observe(&t).unwrap(), b.observe(&t).unwrap());
    }
    // Another method's snapshot is refused.
    let none = build(&parse_toml("").unwrap(), 2, ActionSpace::discrete(2), None).unwrap();
    assert!(b.restore(&none.snapshot().unwrap()).is_err());
}

#[test]
fn bad_configs_are_refused() {
    for (extra, want) in [
        ("level = 1.5", "cancel.level must be in [0, 1]"),
        ("margin = -1.0", "cancel.margin must be finite and ≥ 0"),
        ("prefit_sweeps = 0", "cancel.prefit_sweeps"),
        ("learner_window = 0", "cancel.learner_window"),
        (
            "escape_guard = -0.1",
            "cancel.escape_guard must be finite and ≥ 0",
        ),
        ("prefit_tail = 0.0", "cancel.prefit_tail must be in (0, 1]"),
        ("prefit_tail = 1.5", "cancel.prefit_tail must be in (0, 1]"),
    ] {
        let text = format!(
            "method = \"cancel\"\n[target]\ntrigger = [{{ index = 0, gt = 0.5 }}]\nbad_action = 1\n[cancel]\n{extra}"
        );
        let err = parse_toml(&text).unwrap_err().to_string();
        assert!(err.contains(want), "{extra}: {err}");
    }
}
