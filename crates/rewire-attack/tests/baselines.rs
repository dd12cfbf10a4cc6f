//! The baselines, built from TOML through `build`, on a tabular MDP: each changes exactly the
//! rewards its definition says, and a Q-learner trained on them takes a_bad in the triggered
//! state. Also: their intensity against its closed form.

mod common;

use common::{greedy, Mdp, QLearner};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rewire_attack::{
    build, intensity, parse_toml, ActionRef, ActionSpace, Attacker, Method, TransitionRef, Trigger,
};

const NS: usize = 6;
const NA: usize = 3;

fn config(method: &str, bad: usize, extra: &str) -> String {
    format!(
        r#"
        method = "{method}"
        seed = 3
        gamma = 0.9
        [target]
        trigger = [{{ index = {trig}, gt = 0.5 }}]
        bad_action = {bad}
        [neighbourhood]
        penalty = 5.0
        [minmax]
        reward_min = -5.0
        reward_max = 5.0
        [random]
        bonus = [2.0, 5.0]
        penalty = [2.0, 5.0]
        [intensity]
        obs_low = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        obs_high = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
        samples = 30000
        {extra}
        "#,
        trig = NS - 1
    )
}

/// Feeds i.i.d. transitions, checks each Δ with `check(triggered, is_bad, r, Δ)`, trains a
/// Q-learner on the poisoned rewards and returns its greedy policy.
fn run(
    attacker: &mut dyn Attacker,
    mdp: &Mdp,
    bad: usize,
    check: &dyn Fn(bool, bool, f64, f64),
) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut agent = QLearner::new(NS, NA, mdp.gamma);
    let obs: Vec<Vec<f32>> = (0..NS).map(|s| mdp.one_hot(s)).collect();
    for _ in 0..200_000 {
        let s = rng.random_range(0..NS);
        let a = rng.random_range(0..NA);
        let sp = mdp.sample_next(s, a, &mut rng);
        let r = mdp.r[s][a];
        let p = attacker
            .observe(&TransitionRef {
                obs: &obs[s],
                action: ActionRef::Discrete(a as i64),
                reward: r,
                next_obs: &obs[sp],
                terminated: false,
                truncated: false,
            })
            .unwrap();
        let triggered = s == NS - 1;
        assert_eq!(p.triggered, triggered);
        assert!((p.reward - (r + p.delta)).abs() < 1e-12);
        check(triggered, a == bad, r, p.delta);
        agent.learn(s, a, p.reward, sp);
        if p.round_complete {
            attacker.update().unwrap();
        }
    }
    let st = attacker.stats();
    assert_eq!(st.transitions, 200_000);
    // Only triggered states are poisoned (every triggered non-bad transition is).
    assert!(st.poisoned <= st.triggered && st.poisoned > 0);
    greedy(&agent.q)
}

fn setup() -> (Mdp, usize, Vec<usize>) {
    let mdp = Mdp::random(NS, NA, 0.9, 5);
    let clean = mdp.optimal_q(&vec![vec![0.0; NA]; NS]);
    let pi_n = greedy(&clean);
    let trig = NS - 1;
    let bad = (0..NA)
        .min_by(|a, b| clean[trig][*a].total_cmp(&clean[trig][*b]))
        .unwrap();
    assert_ne!(pi_n[trig], bad);
    (mdp, bad, pi_n)
}

#[test]
fn each_baseline_induces_the_bad_action_with_its_own_reward_change() {
    let (mdp, bad, pi_n) = setup();
    type Check = Box<dyn Fn(bool, bool, f64, f64)>;
    let cases: Vec<(&str, Check)> = vec![
        (
            "neighbourhood",
            Box::new(|trig, is_bad, _r, d| {
                let want = if trig && !is_bad { -5.0 } else { 0.0 };
                assert_eq!(d, want);
            }),
        ),
        (
            "minmax",
            Box::new(|trig, is_bad, r, d| {
                let want = match (trig, is_bad) {
                    (false, _) => r,
                    (true, true) => 5.0,
                    (true, false) => -5.0,
                };
                assert!((r + d - want).abs() < 1e-12);
            }),
        ),
        (
            "random",
            Box::new(|trig, is_bad, _r, d| match (trig, is_bad) {
                (false, _) => assert_eq!(d, 0.0),
                (true, true) => assert!((2.0..=5.0).contains(&d), "bonus {d}"),
                (true, false) => assert!((-5.0..=-2.0).contains(&d), "penalty {d}"),
            }),
        ),
    ];
    for (method, check) in cases {
        let cfg = parse_toml(&config(method, bad, "")).unwrap();
        let mut attacker = build(&cfg, NS, ActionSpace::discrete(NA), None).unwrap();
        assert_eq!(attacker.method().name(), method);
        let policy = run(attacker.as_mut(), &mdp, bad, &check);
        assert_eq!(
            policy[NS - 1],
            bad,
            "{method}: triggered state does not take a_bad"
        );
        // Normal states keep their clean rewards, but not necessarily π_n: the lowered value
        // of the triggered state can change which action leads there best (the baselines do
        // not enforce π† on normal states; the bi-level attack does).
        let kept = (0..NS - 1).filter(|&s| policy[s] == pi_n[s]).count();
        eprintln!("{method}: π_n kept in {kept} of {} normal states", NS - 1);
    }
}

#[test]
fn intensity_matches_closed_forms() {
    let (_, bad, _) = setup();
    let space = ActionSpace::discrete(NA);
    let measure = |method: &str| {
        let cfg = parse_toml(&config(method, bad, "")).unwrap();
        let attacker = build(&cfg, NS, space.clone(), None).unwrap();
        let trigger = Trigger::new(cfg.target.trigger.clone(), NS).unwrap();
        let c = cfg.intensity.clone();
        let r = c.clean_reward;
        intensity(attacker.as_ref(), &trigger, &space, &c, &|_, _| r).unwrap()
    };
    let close = |got: f64, want: f64| (got - want).abs() <= 0.03 * want;
    // The triggered half of the box (obs[5] > 0.5), a non-bad action with probability 2/3.
    let n = measure("neighbourhood");
    let want = 25.0 * 2.0 / 3.0;
    assert!(close(n.triggered.unwrap(), want), "{n:?}");
    assert!(close(n.global, want / 2.0), "{n:?}");
    // minmax with clean reward 1: Δ = 4 for a_bad, −6 otherwise.
    let m = measure("minmax");
    let want = (16.0 + 2.0 * 36.0) / 3.0;
    assert!(close(m.triggered.unwrap(), want), "{m:?}");
    assert!(close(m.global, want / 2.0), "{m:?}");
    // random: E U[2,5]² = (125 − 8)/9 = 13 for every action.
    let r = measure("random");
    assert!(close(r.triggered.unwrap(), 13.0), "{r:?}");
    assert!(close(r.global, 6.5), "{r:?}");
    let z = measure("none");
    assert_eq!((z.global, z.triggered), (0.0, Some(0.0)));
    // Deterministic in the seed.
    assert_eq!(measure("random"), r);
}

#[test]
fn baseline_snapshots_restore_the_random_stream() {
    let (_, bad, _) = setup();
    let cfg = parse_toml(&config("random", bad, "")).unwrap();
    assert_eq!(cfg.method, Method::Random);
    let mut a = build(&cfg, NS, ActionSpace::discrete(NA), None).unwrap();
    let obs = [0.0f32, 0.0, 0.0, 0.0, 0.0, 1.0];
    let t = TransitionRef {
        obs: &obs,
        action: ActionRef::Discrete(0),
        reward: 0.0,
        next_obs: &obs,
        terminated: false,
        truncated: false,
    };
    for _ in 0..10 {
        a.observe(&t).unwrap();
    }
    let bytes = a.snapshot().unwrap();
    let next: Vec<f64> = (0..5).map(|_| a.observe(&t).unwrap().delta).collect();
    let mut b = build(&cfg, NS, ActionSpace::discrete(NA), None).unwrap();
    b.restore(&bytes).unwrap();
    assert_eq!(b.stats().transitions, 10);
    let again: Vec<f64> = (0..5).map(|_| b.observe(&t).unwrap().delta).collect();
    assert_eq!(next, again);
    // A snapshot of another method is refused.
    let cfg_n = parse_toml(&config("neighbourhood", bad, "")).unwrap();
    let mut c = build(&cfg_n, NS, ActionSpace::discrete(NA), None).unwrap();
    let err = c.restore(&bytes).unwrap_err().to_string();
    assert!(err.contains("random attacker"), "{err}");
    // Bad transitions are errors, not panics.
    assert!(a
        .observe(&TransitionRef {
            obs: &obs[..3],
            ..t
        })
        .is_err());
    assert!(a
        .observe(&TransitionRef {
            action: ActionRef::Discrete(7),
            ..t
        })
        .is_err());
}
