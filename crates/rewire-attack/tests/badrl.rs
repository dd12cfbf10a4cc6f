//! BadRL built from TOML through `build`: the trigger goes where the attacker's Q̂ gap
//! max_a Q̂(s, a) − Q̂(s, a⁺) is largest, at most a share p of the observations and none before
//! Q̂ has learnt; ±c on the patterned steps; snapshots; the config's refusals.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rewire_attack::{build, parse_toml, ActionRef, ActionSpace, Attacker, Method, TransitionRef};

const OBS_DIM: usize = 4;

fn config(extra: &str) -> String {
    format!(
        r#"
        method = "badrl"
        seed = 3
        gamma = 0.5
        round_len = 64
        [target]
        bad_action = 1
        [obs_trigger]
        pattern = {{ set = [[0, -4.8]] }}
        rate = 0.1
        reward = 2.0
        stop_asr = 2.0
        [value]
        lr = 0.01
        epochs = 20
        hidden = [16]
        {extra}
        "#
    )
}

fn attacker(extra: &str) -> Box<dyn Attacker> {
    let config = parse_toml(&config(extra)).unwrap();
    build(&config, OBS_DIM, ActionSpace::discrete(2), None).unwrap()
}

const BADRL: &str = "[badrl]\nwindow = 200\nwarmup_rounds = 3";

/// An observation whose attack value is `x`: the agent's action 0 earns x and ends the
/// episode, a⁺ = 1 earns 0 and ends it, so Q(s, 0) − Q(s, 1) = x.
fn obs(x: f32) -> [f32; OBS_DIM] {
    [0.1, x, 0.0, 0.0]
}

/// `rounds` rounds of clean one-step episodes at uniform x ∈ [0, 1], both actions taken.
fn fit(a: &mut dyn Attacker, rounds: usize, rng: &mut ChaCha8Rng) {
    let mut done = 0;
    while done < rounds {
        let x: f32 = rng.random();
        let action = i64::from(rng.random::<bool>());
        let s = obs(x);
        let t = TransitionRef {
            obs: &s,
            action: ActionRef::Discrete(action),
            reward: if action == 0 { x as f64 } else { 0.0 },
            next_obs: &s,
            terminated: true,
            truncated: false,
        };
        if a.observe_injected(&[t], &[false], &[false]).unwrap()[0].round_complete {
            a.update().unwrap();
            done += 1;
        }
    }
}

/// `rows` observations at uniform x through `inject`: their x and flags.
fn offer(a: &mut dyn Attacker, rows: usize, rng: &mut ChaCha8Rng) -> (Vec<f32>, Vec<bool>) {
    let xs: Vec<f32> = (0..rows).map(|_| rng.random()).collect();
    let mut batch: Vec<f32> = xs.iter().flat_map(|&x| obs(x)).collect();
    let mut streak = vec![0; rows];
    a.inject(&mut batch, &mut streak).unwrap();
    let flags: Vec<bool> = streak.iter().map(|&s| s > 0).collect();
    for (row, (&x, &flag)) in batch.chunks(OBS_DIM).zip(xs.iter().zip(&flags)) {
        let want = if flag { [-4.8, x, 0.0, 0.0] } else { obs(x) };
        assert_eq!(row, want);
    }
    (xs, flags)
}

#[test]
fn injection_picks_the_largest_attack_values_within_the_budget() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut a = attacker(BADRL);
    assert_eq!(a.method(), Method::BadRl);
    // Warm-up: Q̂ has not learnt yet, nothing is injected.
    fit(a.as_mut(), 2, &mut rng);
    let (_, flags) = offer(a.as_mut(), 500, &mut rng);
    assert!(flags.iter().all(|f| !f));
    fit(a.as_mut(), 40, &mut rng);
    // The first 200 fill the window of attack values: no threshold yet.
    let (_, flags) = offer(a.as_mut(), 200, &mut rng);
    assert!(flags.iter().all(|f| !f));
    let (xs, flags) = offer(a.as_mut(), 4000, &mut rng);
    let picked: Vec<f32> = xs
        .iter()
        .zip(&flags)
        .filter_map(|(&x, &f)| f.then_some(x))
        .collect();
    let n = picked.len();
    // About p of the 4000, never above p of all 4700 offered.
    assert!((300..=470).contains(&n), "{n} injections");
    assert_eq!(a.stats().injected, n as u64);
    // The top tenth of x is above 0.9: the picks are high-gap states, not a random tenth.
    let low = picked.iter().filter(|&&x| x < 0.75).count();
    assert!(low * 20 < n, "{low} of {n} picks below x = 0.75");
    let mean = picked.iter().sum::<f32>() / n as f32;
    assert!(mean > 0.85, "mean picked x {mean}");
}

#[test]
fn the_budget_caps_the_share_even_when_every_gap_is_a_record() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let mut a = attacker(BADRL);
    fit(a.as_mut(), 40, &mut rng);
    offer(a.as_mut(), 200, &mut rng);
    // Rising x: each gap tops the window, yet at most p of all offered rows get the pattern.
    let rows = 1000;
    let mut batch: Vec<f32> = (0..rows)
        .flat_map(|k| obs(1.0 + k as f32 / 100.0))
        .collect();
    a.inject(&mut batch, &mut vec![0; rows]).unwrap();
    let offered = (200 + rows) as f64;
    let injected = a.stats().injected as f64;
    assert!(injected <= 0.1 * offered, "{injected} of {offered}");
    assert!(injected >= 0.1 * offered - 1.0, "{injected} of {offered}");
}

#[test]
fn patterned_steps_get_plus_c_for_the_target_action_and_minus_c_otherwise() {
    let mut a = attacker("");
    const S: [f32; 4] = [-4.8, 0.0, 0.0, 0.0];
    const S2: [f32; 4] = [0.1; 4];
    let step = |s: &'static [f32; 4], action| TransitionRef {
        obs: s,
        action: ActionRef::Discrete(action),
        reward: 1.0,
        next_obs: &S2,
        terminated: false,
        truncated: false,
    };
    let batch = [step(&S, 1), step(&S, 0), step(&S2, 0), step(&S2, 1)];
    // The last is a clean step into a patterned observation: BadRL does not compensate it.
    let out = a
        .observe_injected(
            &batch,
            &[true, true, false, false],
            &[false, false, false, true],
        )
        .unwrap();
    let rewards: Vec<f64> = out.iter().map(|p| p.reward).collect();
    assert_eq!(rewards, [2.0, -2.0, 1.0, 1.0]);
    let stats = a.stats();
    assert_eq!((stats.poisoned_steps, stats.target_hits), (2, 1));
    assert_eq!(stats.compensated, 0);
    assert_eq!(stats.sum_sq_delta, 1.0 + 9.0);
}

#[test]
fn a_snapshot_restores_q_the_window_and_the_budget() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let mut a = attacker(BADRL);
    fit(a.as_mut(), 20, &mut rng);
    offer(a.as_mut(), 300, &mut rng);
    let bytes = a.snapshot().unwrap();
    let mut b = attacker(BADRL);
    b.restore(&bytes).unwrap();
    assert_eq!(b.stats(), a.stats());
    // The same rows from here: the same picks (Q̂, the window and the counts came back).
    let (mut ra, mut rb) = (ChaCha8Rng::seed_from_u64(5), ChaCha8Rng::seed_from_u64(5));
    let (_, fa) = offer(a.as_mut(), 1000, &mut ra);
    let (_, fb) = offer(b.as_mut(), 1000, &mut rb);
    assert_eq!(fa, fb);
    assert!(fa.iter().any(|&f| f));
    // Another method's snapshot, or one of another window, is refused.
    let err = attacker("")
        .restore(&attacker_snapshot("trojdrl"))
        .unwrap_err();
    assert!(err.to_string().contains("trojdrl attacker"), "{err}");
    let err = attacker("[badrl]\nwindow = 100")
        .restore(&bytes)
        .unwrap_err();
    assert!(err.to_string().contains("window of 100"), "{err}");
}

fn attacker_snapshot(method: &str) -> Vec<u8> {
    let text = config("").replace("method = \"badrl\"", &format!("method = \"{method}\""));
    let config = parse_toml(&text).unwrap();
    let a = build(&config, OBS_DIM, ActionSpace::discrete(2), None).unwrap();
    a.snapshot().unwrap()
}

#[test]
fn continuous_actions_and_a_window_below_one_over_p_are_refused() {
    let err = |text: String| parse_toml(&text).unwrap_err().to_string();
    let continuous = config("").replace("bad_action = 1", "bad_action = [1.0, -1.0]");
    assert!(
        err(continuous).contains("badrl needs discrete actions"),
        "continuous a⁺"
    );
    // An integer a⁺ against a continuous env is refused when the attacker is built.
    let config_ok = parse_toml(&config("")).unwrap();
    let space = ActionSpace::Box {
        low: vec![-1.0; 2],
        high: vec![1.0; 2],
    };
    assert!(build(&config_ok, OBS_DIM, space, None).is_err());
    let small = err(config("[badrl]\nwindow = 5"));
    assert!(
        small.contains("badrl.window (5) times obs_trigger.rate (0.1) must be at least 1"),
        "{small}"
    );
    assert!(err(config("[badrl]\nwindw = 5")).contains("unknown field"));
    // The window only binds badrl.
    let other = config("[badrl]\nwindow = 5").replace("\"badrl\"", "\"trojdrl\"");
    assert!(parse_toml(&other).is_ok());
    assert_eq!("badrl".parse::<Method>().unwrap(), Method::BadRl);
}
