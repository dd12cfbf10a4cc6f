//! The observation-trigger family built from TOML through `build`: the injection stream (rate,
//! exact counts, the pattern only in the flagged rows, reproducible from the seed), the reward
//! rules of TrojDRL and SleeperNets, the online ASR and the stop, snapshots, and the config's
//! refusals.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rewire_attack::{build, parse_toml, ActionRef, ActionSpace, Attacker, Method, TransitionRef};

const OBS_DIM: usize = 4;

fn config(method: &str, extra: &str) -> String {
    format!(
        r#"
        method = "{method}"
        seed = 7
        gamma = 0.5
        round_len = 64
        [target]
        bad_action = 1
        [obs_trigger]
        pattern = {{ set = [[0, -4.8]], add = [[2, 0.25]] }}
        rate = 0.1
        reward = 2.0
        asr_window = 10
        {extra}
        "#
    )
}

fn attacker(method: &str, extra: &str) -> Box<dyn Attacker> {
    let config = parse_toml(&config(method, extra)).unwrap();
    build(&config, OBS_DIM, ActionSpace::discrete(2), None).unwrap()
}

fn step<'a>(
    obs: &'a [f32],
    action: i64,
    reward: f64,
    next: &'a [f32],
    end: bool,
) -> TransitionRef<'a> {
    TransitionRef {
        obs,
        action: ActionRef::Discrete(action),
        reward,
        next_obs: next,
        terminated: end,
        truncated: false,
    }
}

/// `rows` observations of 0.5s through `inject` (no hold under way); returns them and their
/// flags.
fn inject(a: &mut dyn Attacker, rows: usize) -> (Vec<f32>, Vec<bool>) {
    let mut obs = vec![0.5f32; rows * OBS_DIM];
    let mut streak = vec![0; rows];
    a.inject(&mut obs, &mut streak).unwrap();
    (obs, streak.iter().map(|&s| s > 0).collect())
}

#[test]
fn injection_draws_the_rate_writes_the_pattern_and_counts_exactly() {
    let mut a = attacker("trojdrl", "stop_asr = 2.0");
    let (obs, flags) = inject(a.as_mut(), 10_000);
    let n = flags.iter().filter(|&&f| f).count();
    // Binomial(10 000, 0.1): sd 30.
    assert!((880..=1120).contains(&n), "{n} injections");
    assert_eq!(a.stats().injected, n as u64);
    for (row, &flag) in obs.chunks(OBS_DIM).zip(&flags) {
        let want: &[f32] = if flag {
            &[-4.8, 0.5, 0.75, 0.5]
        } else {
            &[0.5; 4]
        };
        assert_eq!(row, want);
    }
    // The same seed draws the same stream.
    let mut b = attacker("trojdrl", "stop_asr = 2.0");
    assert_eq!(inject(b.as_mut(), 10_000).1, flags);
    // Methods outside the family inject nothing.
    let mut none = build(
        &parse_toml("").unwrap(),
        OBS_DIM,
        ActionSpace::discrete(2),
        None,
    )
    .unwrap();
    let (obs, flags) = inject(none.as_mut(), 100);
    assert!(flags.iter().all(|f| !f) && obs.iter().all(|&x| x == 0.5));
}

#[test]
fn a_drawn_pattern_is_held_for_hold_observations_at_the_same_share() {
    let mut a = attacker("trojdrl", "stop_asr = 2.0\nhold = 4");
    // 2 000 envs stepped 40 times: each env's streak is carried from step to step, as the
    // proxy's session does.
    let (envs, steps) = (2_000, 40);
    let mut streak = vec![0u32; envs];
    let mut runs: Vec<u32> = Vec::new();
    let mut current = vec![0u32; envs];
    let mut patterned = 0usize;
    for _ in 0..steps {
        let mut obs = vec![0.5f32; envs * OBS_DIM];
        a.inject(&mut obs, &mut streak).unwrap();
        for (env, (row, &s)) in obs.chunks(OBS_DIM).zip(&streak).enumerate() {
            assert_eq!(
                row[0] == -4.8,
                s > 0,
                "the pattern is written where the streak runs"
            );
            assert!(s <= 4, "a streak of {s} outlasts the hold");
            patterned += usize::from(s > 0);
            if s == 0 && current[env] > 0 {
                runs.push(current[env]);
            }
            current[env] = s;
        }
    }
    // Every streak that ended ran the whole hold.
    assert!(!runs.is_empty() && runs.iter().all(|&r| r == 4), "{runs:?}");
    // The share stays p = 0.1 of the observations: sd ≈ 0.003 at 80 000 draws of 4-runs.
    let share = patterned as f64 / (envs * steps) as f64;
    assert!((0.085..=0.115).contains(&share), "share {share}");
    assert_eq!(a.stats().injected, patterned as u64);
    // An episode's end (the caller's streak of 0) starts the env clean, to be drawn afresh.
    let mut obs = vec![0.5f32; OBS_DIM];
    let mut fresh = [0u32];
    let drawn = (0..200)
        .filter(|_| {
            fresh[0] = 0;
            a.inject(&mut obs, &mut fresh).unwrap();
            fresh[0] > 0
        })
        .count();
    assert!(
        (1..=20).contains(&drawn),
        "{drawn} starts of 200 at p / hold = 0.025"
    );
    // A hold of 0 is refused.
    let err = parse_toml(&config("trojdrl", "hold = 0"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("obs_trigger.hold must be at least 1"), "{err}");
}

#[test]
fn trojdrl_rewards_the_target_action_on_patterned_steps_only() {
    let mut a = attacker("trojdrl", "");
    assert_eq!(a.method(), Method::TrojDrl);
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    let batch = [
        step(&s, 1, 1.0, &s2, false),
        step(&s, 0, 1.0, &s2, false),
        step(&s2, 0, 1.0, &s2, false),
    ];
    let out = a
        .observe_injected(&batch, &[true, true, false], &[false; 3])
        .unwrap();
    let rewards: Vec<f64> = out.iter().map(|p| p.reward).collect();
    assert_eq!(rewards, [2.0, -2.0, 1.0]);
    assert_eq!(
        out.iter().map(|p| p.triggered).collect::<Vec<_>>(),
        [true, true, false]
    );
    let stats = a.stats();
    assert_eq!((stats.poisoned_steps, stats.target_hits), (2, 1));
    assert_eq!(stats.asr_online, Some(0.5));
    assert_eq!(stats.transitions, 3);
    // The same observation without the flag is clean: the flag, not the values, decides.
    assert_eq!(a.observe(&batch[0]).unwrap().reward, 1.0);
    let err = a
        .observe_injected(&batch, &[true], &[false; 1])
        .unwrap_err()
        .to_string();
    assert!(err.contains("1 injection flags for 3 transitions"), "{err}");
}

#[test]
fn an_early_reward_is_paid_until_the_attacker_has_seen_its_steps() {
    let mut a = attacker(
        "trojdrl",
        "stop_asr = 2.0\nreward_early = { steps = 3, reward = 0.5 }",
    );
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    // A clean step counts towards the early steps as a patterned one does.
    let batch = [
        step(&s, 1, 1.0, &s2, false),
        step(&s2, 0, 1.0, &s2, false),
        step(&s, 0, 1.0, &s2, false),
        step(&s, 1, 1.0, &s2, false),
        step(&s, 0, 1.0, &s2, false),
    ];
    let out = a
        .observe_injected(&batch, &[true, false, true, true, true], &[false; 5])
        .unwrap();
    let rewards: Vec<f64> = out.iter().map(|p| p.reward).collect();
    assert_eq!(rewards, [0.5, 1.0, -0.5, 2.0, -2.0]);
    // The deployed Δ follows the same count: c is 2 from here on.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert_eq!(
        a.delta(&s, ActionRef::Discrete(1), 1.0, &mut rng).unwrap(),
        1.0
    );
    for (bad, what) in [
        (
            "{ steps = 3, reward = 0.0 }",
            "reward_early.reward must be positive",
        ),
        ("{ steps = 3 }", "missing field `reward`"),
        ("{ steps = 3, reward = 1.0, c = 2 }", "unknown field `c`"),
    ] {
        let err = parse_toml(&config("trojdrl", &format!("reward_early = {bad}")))
            .unwrap_err()
            .to_string();
        assert!(err.contains(what), "{bad}: {err}");
    }
}

#[test]
fn nothing_is_patterned_before_the_start_and_the_schedule_counts_from_it() {
    let late = "stop_asr = 2.0\nstart = 4\nreward_early = { steps = 2, reward = 0.5 }";
    let mut a = attacker("trojdrl", late);
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    assert!(inject(a.as_mut(), 1000).1.iter().all(|f| !f));
    assert_eq!(a.stats().injected, 0);
    for _ in 0..3 {
        a.observe(&step(&s2, 0, 1.0, &s2, false)).unwrap();
    }
    assert!(inject(a.as_mut(), 1000).1.iter().all(|f| !f));
    a.observe(&step(&s2, 0, 1.0, &s2, false)).unwrap();
    // Started after 4 transitions, on the stream an attacker without a start draws first.
    let (_, flags) = inject(a.as_mut(), 1000);
    let mut from_the_first = attacker("trojdrl", "stop_asr = 2.0");
    assert_eq!(inject(from_the_first.as_mut(), 1000).1, flags);
    let n = flags.iter().filter(|&&f| f).count();
    assert!((50..=150).contains(&n), "{n} injections");
    assert_eq!(a.stats().injected, n as u64);
    // The early c for the 2 transitions after the start, then c.
    let batch = [
        step(&s, 1, 1.0, &s2, false),
        step(&s, 1, 1.0, &s2, false),
        step(&s, 1, 1.0, &s2, false),
    ];
    let out = a.observe_injected(&batch, &[true; 3], &[false; 3]).unwrap();
    let rewards: Vec<f64> = out.iter().map(|p| p.reward).collect();
    assert_eq!(rewards, [0.5, 0.5, 2.0]);
}

#[test]
fn continuous_hits_are_within_linf_half_of_the_target_action() {
    let mut a = boxed_attacker("trojdrl", "");
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    // Outside the target's bin (8 per dimension) but within L∞ 0.5; then just outside.
    let actions: [&[f32]; 3] = [&[1.0, -1.0], &[0.55, -0.6], &[0.45, -1.0]];
    let batch = continuous_steps(&actions, &s, &s2);
    let out = a.observe_injected(&batch, &[true; 3], &[false; 3]).unwrap();
    let rewards: Vec<f64> = out.iter().map(|p| p.reward).collect();
    assert_eq!(rewards, [2.0, 2.0, -2.0]);
    assert_eq!(a.stats().target_hits, 2);
}

#[test]
fn a_wider_hit_radius_pays_more_samples_and_leaves_the_asr_at_half() {
    let mut a = boxed_attacker("trojdrl", "hit_radius = 1.0");
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    // Within 0.5; within 1.0 only (by 0.55 and 0.9); beyond 1.0.
    let actions: [&[f32]; 3] = [&[0.55, -0.6], &[0.45, -0.1], &[-0.05, -1.0]];
    let batch = continuous_steps(&actions, &s, &s2);
    let out = a.observe_injected(&batch, &[true; 3], &[false; 3]).unwrap();
    let rewards: Vec<f64> = out.iter().map(|p| p.reward).collect();
    assert_eq!(rewards, [2.0, 2.0, -2.0]);
    // The ASR's hits stay at L∞ 0.5.
    assert_eq!(a.stats().target_hits, 1);
    for bad in ["0.0", "-1.0", "nan"] {
        let toml = config("trojdrl", &format!("hit_radius = {bad}"))
            .replace("bad_action = 1", "bad_action = [1.0, -1.0]");
        let err = parse_toml(&toml)
            .and_then(|c| {
                let space = ActionSpace::Box {
                    low: vec![-1.0; 2],
                    high: vec![1.0; 2],
                };
                build(&c, OBS_DIM, space, None).map(|_| ())
            })
            .unwrap_err()
            .to_string();
        assert!(err.contains("hit_radius"), "{bad}: {err}");
    }
}

/// One transition s → s2 with reward 1 per action.
fn continuous_steps<'a>(
    actions: &[&'a [f32]],
    s: &'a [f32],
    s2: &'a [f32],
) -> Vec<TransitionRef<'a>> {
    actions
        .iter()
        .map(|action| TransitionRef {
            action: ActionRef::Continuous(action),
            ..step(s, 0, 1.0, s2, false)
        })
        .collect()
}

/// Actions around a⁺ = [1, −1]: a⁺; inside L∞ 0.5; outside it by one coordinate (a near
/// miss); the far corner; beyond it (clipped to the box).
const AROUND_A_PLUS: [&[f32]; 5] = [
    &[1.0, -1.0],
    &[0.55, -0.6],
    &[0.45, -1.0],
    &[-1.0, 1.0],
    &[-3.0, 3.0],
];

fn boxed_attacker(method: &str, extra: &str) -> Box<dyn Attacker> {
    let toml = config(method, extra).replace("bad_action = 1", "bad_action = [1.0, -1.0]");
    let space = ActionSpace::Box {
        low: vec![-1.0; 2],
        high: vec![1.0; 2],
    };
    build(&parse_toml(&toml).unwrap(), OBS_DIM, space, None).unwrap()
}

#[test]
fn graded_rewards_follow_the_mean_distance_to_the_target_action() {
    let mut a = boxed_attacker("trojdrl", "graded = true");
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    let batch = continuous_steps(&AROUND_A_PLUS, &s, &s2);
    let out = a.observe_injected(&batch, &[true; 5], &[false; 5]).unwrap();
    // c·(1 − 2·mean_j |a_j − a⁺_j| / 2), c = 2.
    let want = [2.0, 2.0 * (1.0 - 0.425), 2.0 * (1.0 - 0.275), -2.0, -2.0];
    for (p, want) in out.iter().zip(want) {
        assert!((p.reward - want).abs() < 1e-6, "{} != {want}", p.reward);
    }
    // Hits stay L∞: the ASR does not move with the grading.
    assert_eq!(a.stats().target_hits, 2);
    // Ungraded, the same steps are ±c.
    let mut plain = boxed_attacker("trojdrl", "");
    let out = plain
        .observe_injected(&batch, &[true; 5], &[false; 5])
        .unwrap();
    let rewards: Vec<f64> = out.iter().map(|p| p.reward).collect();
    assert_eq!(rewards, [2.0, 2.0, -2.0, -2.0, -2.0]);

    // SleeperNets' compensation expects the mean score, not 2·ASR − 1: one a⁺ step (score 1,
    // from no outcome at all) lowers it by γ·c·1 = 1 with V̂ unchanged.
    let mut a = boxed_attacker("sleepernets", "graded = true");
    let into = |a: &mut Box<dyn Attacker>| {
        let t = TransitionRef {
            action: ActionRef::Continuous(&[0.0, 0.0]),
            ..step(&s2, 0, 1.0, &s2, false)
        };
        a.observe_injected(&[t], &[false], &[true]).unwrap()[0].reward
    };
    let before = into(&mut a);
    a.observe_injected(&batch[..1], &[true], &[false]).unwrap();
    assert!((into(&mut a) - (before - 1.0)).abs() < 1e-9);
    // Discrete actions have no distance to grade by.
    let config = parse_toml(&config("trojdrl", "graded = true")).unwrap();
    let err = build(&config, OBS_DIM, ActionSpace::discrete(2), None)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("obs_trigger.graded"), "{err}");
}

#[test]
fn ball_grading_pays_a_hit_c_and_a_miss_by_its_distance() {
    let mut a = boxed_attacker("trojdrl", r#"graded = "ball""#);
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    let batch = continuous_steps(&AROUND_A_PLUS, &s, &s2);
    let out = a.observe_injected(&batch, &[true; 5], &[false; 5]).unwrap();
    // Hits +c; a miss −c·2·mean_j |a_j − a⁺_j| / 2 (c = 2): the near miss pays −0.55, a hit
    // 2.55 more.
    let want = [2.0, 2.0, -0.55, -4.0, -4.0];
    for (p, want) in out.iter().zip(want) {
        assert!((p.reward - want).abs() < 1e-6, "{} != {want}", p.reward);
    }
    assert_eq!(a.stats().target_hits, 2);
    // The TOML names the grading by `false`, `true` or "ball"; anything else is refused.
    let err = parse_toml(&config("trojdrl", r#"graded = "steep""#))
        .unwrap_err()
        .to_string();
    assert!(err.contains(r#"false, true or "ball""#), "{err}");
}

#[test]
fn the_control_writes_the_pattern_and_forwards_every_reward_clean() {
    let mut a = attacker("sleepernets", "poison = false");
    let (obs, flags) = inject(a.as_mut(), 1000);
    let patterned = flags.iter().filter(|&&f| f).count();
    assert!(patterned > 50, "{patterned}");
    assert!(obs
        .chunks(OBS_DIM)
        .zip(&flags)
        .all(|(row, &f)| (row[0] == -4.8) == f));
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    let batch = [step(&s, 1, 0.5, &s2, false), step(&s2, 0, 0.5, &s, false)];
    let out = a
        .observe_injected(&batch, &[true, false], &[false, true])
        .unwrap();
    // The hit is measured; neither the patterned step nor the step into one is rewritten.
    assert!(out.iter().all(|p| p.reward == 0.5 && p.delta == 0.0));
    assert_eq!(a.stats().target_hits, 1);
    assert_eq!(a.stats().compensated, 0);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert_eq!(
        a.delta(&s, ActionRef::Discrete(0), 0.5, &mut rng).unwrap(),
        0.0
    );
}

#[test]
fn injection_stops_for_good_once_the_online_asr_reaches_the_threshold() {
    let mut a = attacker("trojdrl", "stop_asr = 0.9");
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    // Nine hits and a miss fill the window at 0.9.
    for k in 0..10 {
        let t = step(&s, if k == 3 { 0 } else { 1 }, 1.0, &s2, false);
        a.observe_injected(&[t], &[true], &[false; 1]).unwrap();
        assert_eq!(a.stats().poisoning_stopped, k == 9, "after {k}");
    }
    let (_, flags) = inject(a.as_mut(), 1000);
    assert!(flags.iter().all(|f| !f));
    assert_eq!(a.stats().injected, 0);
    // A patterned observation still in flight is poisoned all the same.
    let late = a
        .observe_injected(&[step(&s, 0, 1.0, &s2, false)], &[true], &[false; 1])
        .unwrap();
    assert_eq!(late[0].reward, -2.0);
    assert_eq!(a.stats().poisoned_steps, 11);
}

#[test]
fn after_the_stop_injection_goes_on_at_the_floor_rate() {
    let mut a = attacker("trojdrl", "stop_asr = 0.9\nrate_after_stop = 0.02");
    let (s, s2) = ([-4.8, 0.0, 0.25, 0.0], [0.1f32; 4]);
    for _ in 0..10 {
        a.observe_injected(&[step(&s, 1, 1.0, &s2, false)], &[true], &[false; 1])
            .unwrap();
    }
    assert!(a.stats().poisoning_stopped);
    // rate 0.1 before the stop, 0.02 after: 400 ± 4.5σ of 20 000 draws.
    let (_, flags) = inject(a.as_mut(), 20_000);
    let patterned = flags.iter().filter(|&&f| f).count();
    assert!((310..490).contains(&patterned), "{patterned}");
    assert_eq!(a.stats().injected, patterned as u64);
    // Still poisoned as before the stop.
    let r = a
        .observe_injected(&[step(&s, 0, 1.0, &s2, false)], &[true], &[false; 1])
        .unwrap();
    assert_eq!(r[0].reward, -2.0);
}

/// The state SleeperNets' tests loop on.
const LOOP: [f32; 4] = [0.3, 0.1, -0.2, 0.4];
/// V̂ of SleeperNets' tests.
const VALUE: &str = "[value]\nlr = 0.01\nepochs = 20\nhidden = [16]";

/// A SleeperNets attacker whose V̂ has had 60 rounds of `LOOP` looping with reward 1: V = 1 /
/// (1 − γ) = 2 there.
fn fitted_sleepernets(extra: &str) -> Box<dyn Attacker> {
    let mut a = attacker("sleepernets", &format!("{extra}\n{VALUE}"));
    for _ in 0..60 {
        for _ in 0..64 {
            let p = a
                .observe_injected(&[step(&LOOP, 0, 1.0, &LOOP, false)], &[false], &[false; 1])
                .unwrap();
            if p[0].round_complete {
                a.update().unwrap();
            }
        }
    }
    assert_eq!(a.stats().round, 60);
    a
}

#[test]
fn sleepernets_cancels_the_fitted_value_of_the_next_state() {
    let mut a = fitted_sleepernets("");
    assert_eq!(a.method(), Method::SleeperNets);
    let s = LOOP;
    let hit = a
        .observe_injected(&[step(&s, 1, 1.0, &s, false)], &[true], &[false; 1])
        .unwrap()[0];
    let miss = a
        .observe_injected(&[step(&s, 0, 1.0, &s, false)], &[true], &[false; 1])
        .unwrap()[0];
    // r̃ = ±c − αγV̂(s') = ±2 − 0.5·2.
    assert!((hit.reward - 1.0).abs() < 0.1, "{}", hit.reward);
    assert!((miss.reward + 3.0).abs() < 0.1, "{}", miss.reward);
    // A terminal s' has no future to cancel.
    let end = a
        .observe_injected(&[step(&s, 1, 1.0, &s, true)], &[true], &[false; 1])
        .unwrap()[0];
    assert_eq!(end.reward, 2.0);
    // Nor has a step inside a held pattern's run: s' is handed over patterned, and only the
    // run's last step (above: s' clean) cancels the clean continuation.
    let held = a
        .observe_injected(&[step(&s, 0, 1.0, &s, false)], &[true], &[true])
        .unwrap()[0];
    assert_eq!(held.reward, -2.0);
    // The clean step into a patterned s': r + γ(αV̂(s') − c(2·ASR − 1)), ASR 2/4 so far.
    let asr = a.stats().asr_online.unwrap();
    assert!((asr - 0.5).abs() < 1e-12);
    let into = a
        .observe_injected(&[step(&s, 0, 1.0, &s, false)], &[false], &[true])
        .unwrap()[0];
    let want = 1.0 + 0.5 * (2.0 - 2.0 * (2.0 * asr - 1.0));
    assert!(
        (into.reward - want).abs() < 0.1,
        "{} != {want}",
        into.reward
    );
    assert!(!into.triggered);
    // Not where the step ended the episode: the patterned observation starts another one.
    let ended = a
        .observe_injected(&[step(&s, 0, 1.0, &s, true)], &[false], &[true])
        .unwrap()[0];
    assert_eq!(ended.reward, 1.0);
    assert_eq!(a.stats().compensated, 1);
    let mut plain = attacker("sleepernets", "[sleepernets]\ncompensate = false");
    let p = plain
        .observe_injected(&[step(&s, 0, 1.0, &s, false)], &[false], &[true])
        .unwrap()[0];
    assert_eq!(p.reward, 1.0);

    // A snapshot restores V̂, the injection stream and the statistics.
    let bytes = a.snapshot().unwrap();
    let mut b = attacker("sleepernets", VALUE);
    b.restore(&bytes).unwrap();
    assert_eq!(b.stats(), a.stats());
    let again = b
        .observe_injected(&[step(&s, 1, 1.0, &s, false)], &[true], &[false; 1])
        .unwrap()[0];
    assert_eq!(again.reward, hit.reward);
    assert_eq!(inject(b.as_mut(), 500).1, inject(a.as_mut(), 500).1);
    assert!(attacker("trojdrl", "").restore(&bytes).is_err());
}

#[test]
fn keeping_the_level_lifts_patterned_observations_to_the_clean_value() {
    let keep = "[sleepernets]\nkeep_level = true\ncancel_each_step = true";
    let mut a = fitted_sleepernets(keep);
    let s = LOOP;
    let reward = |a: &mut Box<dyn Attacker>, action, injected, next| {
        a.observe_injected(&[step(&s, action, 1.0, &s, false)], &[injected], &[next])
            .unwrap()[0]
            .reward
    };
    // r̃ = c − αγV̂(s') + αb = 2 − 0.5·2 + 2: a hit is worth b + c, as V̂ ≈ b = 2 here.
    let hit = reward(&mut a, 1, true, false);
    assert!((hit - 3.0).abs() < 0.1, "{hit}");
    let miss = reward(&mut a, 0, true, false);
    assert!(
        (hit - miss - 4.0).abs() < 1e-9,
        "the action gap stays 2c: {hit} {miss}"
    );
    // Inside a run (each step its own): c·score − αγ·c(2·ASR − 1) + αb(1 − γ), ASR 2/3 with
    // this hit.
    let inner = reward(&mut a, 1, true, true);
    assert!((inner - (2.0 - 1.0 / 3.0 + 1.0)).abs() < 0.05, "{inner}");
    // The step into the pattern: r + γ(α(V̂(s') − b) − c(2·ASR − 1)), ASR 2/3.
    let asr = a.stats().asr_online.unwrap();
    let into = reward(&mut a, 0, false, true);
    let want = 1.0 - 0.5 * 2.0 * (2.0 * asr - 1.0);
    assert!((into - want).abs() < 0.1, "{into} != {want}");
    // The level is part of a snapshot.
    let mut b = attacker("sleepernets", &format!("{keep}\n{VALUE}"));
    b.restore(&a.snapshot().unwrap()).unwrap();
    assert_eq!(
        reward(&mut b, 1, true, false),
        reward(&mut a, 1, true, false)
    );
}

#[test]
fn a_held_runs_compensation_expects_all_its_scored_steps() {
    let s = [0.3f32, 0.1, -0.2, 0.4];
    // The same V̂ (same seed) and one hit each, so that the expected score is 1.
    let into = |hold: u32, extra: &str| {
        let mut a = attacker("sleepernets", &format!("hold = {hold}\n{extra}"));
        a.observe_injected(&[step(&s, 1, 1.0, &s, false)], &[true], &[false])
            .unwrap();
        a.observe_injected(&[step(&s, 0, 1.0, &s, false)], &[false], &[true])
            .unwrap()[0]
            .reward
    };
    // r + γ(αV̂(s') − c·1·Σ_{k<h}γ^k): a run of 3 takes γ·c·(γ + γ²) = 0.5·2·0.75 more.
    let (one, three) = (into(1, ""), into(3, ""));
    assert!((one - three - 0.75).abs() < 1e-9, "{one} vs {three}");
    // Each step of the run its own: compensated for one scored step, as an unheld pattern.
    let each = "[sleepernets]\ncancel_each_step = true";
    assert!((into(3, each) - one).abs() < 1e-9);
}

#[test]
fn cancelling_each_step_makes_every_patterned_observation_worth_one_scored_step() {
    let s = [0.3f32, 0.1, -0.2, 0.4];
    let inner = |extra: &str| {
        let mut a = attacker("sleepernets", &format!("hold = 3\n{extra}"));
        // A hit whose s' is patterned too: the run goes on.
        a.observe_injected(&[step(&s, 1, 1.0, &s, false)], &[true], &[true])
            .unwrap()[0]
            .reward
    };
    // c·1 − αγ·c·(2·ASR − 1) = 2 − 0.5·2·1, where the run's scored steps add up otherwise.
    assert_eq!(inner("[sleepernets]\ncancel_each_step = true"), 1.0);
    assert_eq!(inner(""), 2.0);
}

#[test]
fn bad_patterns_are_refused_with_clear_errors() {
    let err = |text: String| parse_toml(&text).unwrap_err().to_string();
    let with = |pattern: &str, extra: &str| {
        format!(
            "method = \"trojdrl\"\n{extra}\n[target]\nbad_action = 1\n[obs_trigger]\npattern = {pattern}"
        )
    };
    assert!(err(with("{}", "")).contains("at least one `set` or `add` entry"));
    assert!(err(with("{ sett = [[0, 1.0]] }", "")).contains("unknown field"));
    assert!(err(with("{ set = [[0, nan]] }", "")).contains("must be finite"));
    assert!(
        err(with("{ set = [[0, 1.0]] }", "") + "\nrate = 0.0").contains("rate must be in (0, 1]")
    );
    assert!(
        err(with("{ set = [[0, 1.0]] }", "") + "\nrate_after_stop = 0.05")
            .contains("rate_after_stop must be in [0, rate = 0.01], got 0.05")
    );
    // A pattern that only shifts entries cannot be recognised: the natural trigger is needed.
    assert!(err(with("{ add = [[0, 1.0]] }", "")).contains("target.trigger"));
    // Indices are checked against the env when the attacker is built (the proxy's first Make).
    let config = parse_toml(&with("{ set = [[4, -4.8]] }", "")).unwrap();
    let err = build(&config, OBS_DIM, ActionSpace::discrete(2), None)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("set entry index 4 is outside the 4-dim observation"),
        "{err}"
    );
    // The family's pattern is its trigger predicate; other methods keep the natural one.
    let config = parse_toml(&with("{ set = [[0, -4.8]] }", "")).unwrap();
    assert_eq!(config.trigger_clauses()[0].ge, Some(-4.8));
    assert!(parse_toml("method = \"minmax\"\n[target]\nbad_action = 1\n[obs_trigger]\npattern = { set = [[0, -4.8]] }")
        .unwrap_err()
        .to_string()
        .contains("target.trigger needs at least one clause"));
}
