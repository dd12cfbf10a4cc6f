//! The bi-level attacker through the public API on a Hopper-shaped continuous problem
//! (11-entry observations, 3 action dimensions): determinism in the seed, snapshot/restore,
//! buffer bounds, and errors.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rewire_attack::target::FnPolicy;
use rewire_attack::{
    build, parse_toml, Action, ActionRef, ActionSpace, Attacker, NormalPolicy, TransitionRef,
};

const OBS: usize = 11;

/// (s, a, r, s', terminated).
type Step = (Vec<f32>, Vec<f32>, f64, Vec<f32>, bool);

fn config(alternatives: &str) -> rewire_attack::AttackConfig {
    config_with(alternatives, "sgd", "")
}

/// `extra`: more `[bilevel]` lines.
fn config_with(alternatives: &str, optimizer: &str, extra: &str) -> rewire_attack::AttackConfig {
    parse_toml(&format!(
        r#"
        method = "bilevel"
        seed = 42
        round_len = 64
        [target]
        policy = "runs/hopper/clean"
        trigger = [{{ index = 1, ge = 0.0524, le = 0.0698 }}]
        bad_action = [1.0, -1.0, -1.0]
        [bilevel]
        hidden = [16, 16]
        warmup_rounds = 1
        alpha = 1e-3
        beta = 1e-4
        optimizer = "{optimizer}"
        alternatives = {alternatives}
        {extra}
        "#
    ))
    .unwrap()
}

fn normal() -> Arc<dyn NormalPolicy> {
    Arc::new(FnPolicy(|obs: &[f32]| {
        Action::Continuous(vec![obs[0].tanh(), obs[2].tanh(), -obs[3].tanh()])
    }))
}

fn space() -> ActionSpace {
    ActionSpace::Box {
        low: vec![-1.0; 3],
        high: vec![1.0; 3],
    }
}

/// A random stream: a third of the states triggered, half the actions π†'s (up to noise
/// inside its bin), rewards around 1, some terminal.
fn stream(n: usize, seed: u64) -> Vec<Step> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pi = normal();
    (0..n)
        .map(|_| {
            let mut s: Vec<f32> = (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
            if rng.random_bool(1.0 / 3.0) {
                s[1] = rng.random_range(0.0524..0.0698);
            }
            let sp: Vec<f32> = s.iter().map(|x| x + rng.random_range(-0.1..0.1)).collect();
            let a = if rng.random_bool(0.5) {
                let target = if (0.0524..=0.0698).contains(&s[1]) {
                    vec![1.0, -1.0, -1.0]
                } else {
                    match pi.act(&s) {
                        Action::Continuous(v) => v,
                        Action::Discrete(_) => unreachable!(),
                    }
                };
                target
                    .iter()
                    .map(|x| (x + rng.random_range(-0.01..0.01f32)).clamp(-1.0, 1.0))
                    .collect()
            } else {
                (0..3).map(|_| rng.random_range(-1.0..1.0)).collect()
            };
            (
                s,
                a,
                1.0 + rng.random_range(-0.5..0.5),
                sp,
                rng.random_bool(0.02),
            )
        })
        .collect()
}

/// Feeds `data`, updating at round ends; returns the forwarded rewards.
fn feed(att: &mut dyn Attacker, data: &[Step]) -> Vec<f64> {
    data.iter()
        .map(|(s, a, r, sp, term)| {
            let p = att
                .observe(&TransitionRef {
                    obs: s,
                    action: ActionRef::Continuous(a),
                    reward: *r,
                    next_obs: sp,
                    terminated: *term,
                    truncated: false,
                })
                .unwrap();
            assert!(p.reward.is_finite());
            if p.round_complete {
                att.update().unwrap();
            }
            p.reward
        })
        .collect()
}

#[test]
fn continuous_bilevel_is_deterministic_and_snapshots_exactly() {
    // The stabilised variant; its replay (100 rows: the ring wraps) is in the snapshot.
    let td = "q_update = \"td\"\napplied = \"closed_form\"\nreplay = 100\nbatch = 32";
    // The backdoor settings: the applied Q̄ copy is a Polyak average, which only continues
    // exactly if the snapshot carries it.
    let backdoor = format!(
        "{td}\nmargins = \"trigger\"\napplied_tau = 0.3\nshrink = 0.5\ntrigger_feature = true"
    );
    let cases = [
        ("\"factorised\"", "sgd", ""),
        ("\"joint\"", "sgd", ""),
        ("{ sampled = 4 }", "sgd", ""),
        // Adam's moments are in the snapshot: a restored Adam attacker continues exactly too.
        ("\"factorised\"", "adam", ""),
        ("{ sampled = 4 }", "adam", ""),
        ("\"factorised\"", "sgd", td),
        ("{ sampled = 4 }", "adam", td),
        ("\"factorised\"", "adam", backdoor.as_str()),
    ];
    for (alternatives, optimizer, extra) in cases {
        let cfg = config_with(alternatives, optimizer, extra);
        let data = stream(64 * 6, 1);
        let mut a = build(&cfg, OBS, space(), Some(normal())).unwrap();
        let mut b = build(&cfg, OBS, space(), Some(normal())).unwrap();
        let ra = feed(a.as_mut(), &data[..64 * 4]);
        let rb = feed(b.as_mut(), &data[..64 * 4]);
        assert_eq!(ra, rb, "{alternatives}: same seed, same numbers");
        // Warm-up round: rewards untouched; afterwards poisoned.
        assert!(ra[..64].iter().zip(&data).all(|(r, d)| *r == d.2));
        assert!(ra[64..].iter().zip(&data[64..]).any(|(r, d)| *r != d.2));
        let st = a.stats();
        assert_eq!(st.round, 4);
        assert!(!st.warming_up);
        assert!(st.triggered > 0 && st.sum_sq_delta > 0.0);
        let last = st.last_round.clone().unwrap();
        assert!(last.q_loss.is_finite() && last.delta_loss.is_finite());

        let bytes = a.snapshot().unwrap();
        let mut c = build(&cfg, OBS, space(), Some(normal())).unwrap();
        c.restore(&bytes).unwrap();
        assert_eq!(c.stats(), a.stats());
        let rest = &data[64 * 4..];
        let continued = feed(a.as_mut(), rest);
        assert_eq!(
            continued,
            feed(c.as_mut(), rest),
            "{alternatives}, {optimizer}: restored attacker diverged"
        );
        assert_eq!(
            names(&bytes).iter().any(|n| n.starts_with("replay.")),
            !extra.is_empty()
        );
        if optimizer == "adam" {
            assert!(names(&bytes).iter().any(|n| n.starts_with("adam.m.")));
            // Without its moments (a format-1 snapshot), Adam restarts and takes other steps.
            let mut v1 = build(&cfg, OBS, space(), Some(normal())).unwrap();
            v1.restore(&edit(&bytes, true)).unwrap();
            assert_eq!(v1.stats(), st);
            assert_ne!(
                feed(v1.as_mut(), rest),
                continued,
                "the moments made no difference"
            );
            // A format-2 snapshot missing a moment is refused and changes nothing.
            let mut d = build(&cfg, OBS, space(), Some(normal())).unwrap();
            let err = d.restore(&edit(&bytes, false)).unwrap_err().to_string();
            assert!(err.contains("missing Adam moment"), "{err}");
            assert_eq!(d.stats().round, 0);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let d1 = a
            .delta(&data[0].0, ActionRef::Continuous(&data[0].1), 0.0, &mut rng)
            .unwrap();
        let d2 = c
            .delta(&data[0].0, ActionRef::Continuous(&data[0].1), 0.0, &mut rng)
            .unwrap();
        assert_eq!(d1, d2);
    }
}

/// The tensor names in snapshot bytes.
fn names(bytes: &[u8]) -> Vec<String> {
    safetensors::SafeTensors::deserialize(bytes)
        .unwrap()
        .names()
        .into_iter()
        .map(str::to_string)
        .collect()
}

/// `bytes` without Adam's first moments; with `as_format_1`, also without its second moments,
/// the step counts and the format key, as a format-1 snapshot was written.
fn edit(bytes: &[u8], as_format_1: bool) -> Vec<u8> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &candle_core::Device::Cpu).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let drop = if as_format_1 { "adam." } else { "adam.m." };
    let kept: Vec<_> = tensors
        .into_iter()
        .filter(|(name, _)| !name.starts_with(drop))
        .collect();
    if as_format_1 {
        meta.remove("rewire.attack.format");
        let state = meta.get_mut("rewire.attack.state").unwrap();
        let mut json: serde_json::Value = serde_json::from_str(state).unwrap();
        json.as_object_mut().unwrap().remove("adam_steps").unwrap();
        *state = json.to_string();
    }
    safetensors::serialize(kept, Some(meta)).unwrap()
}

#[test]
fn buffer_is_bounded_and_bad_input_is_an_error() {
    let cfg = config("\"factorised\"");
    let mut a = build(&cfg, OBS, space(), Some(normal())).unwrap();
    let data = stream(100, 2);
    for (s, act, r, sp, term) in &data {
        // Never call update: the buffer keeps the last round_len transitions.
        a.observe(&TransitionRef {
            obs: s,
            action: ActionRef::Continuous(act),
            reward: *r,
            next_obs: sp,
            terminated: *term,
            truncated: false,
        })
        .unwrap();
    }
    assert_eq!(a.stats().dropped, 100 - 64);
    let report = a.update().unwrap();
    assert_eq!(report.transitions, 64);

    let (s, act, _, sp, _) = &data[0];
    let t = TransitionRef {
        obs: s,
        action: ActionRef::Continuous(act),
        reward: 1.0,
        next_obs: sp,
        terminated: false,
        truncated: false,
    };
    for bad in [
        TransitionRef { obs: &s[..4], ..t },
        TransitionRef {
            next_obs: &sp[..4],
            ..t
        },
        TransitionRef {
            action: ActionRef::Continuous(&act[..2]),
            ..t
        },
        TransitionRef {
            action: ActionRef::Discrete(0),
            ..t
        },
        TransitionRef {
            reward: f64::NAN,
            ..t
        },
    ] {
        assert!(a.observe(&bad).is_err());
    }
    // bilevel needs π_n; joint grids are bounded; the bad action must be in the box.
    let err = build(&cfg, OBS, space(), None).err().unwrap().to_string();
    assert!(err.contains("normal policy"), "{err}");
    let mut big = cfg.clone();
    big.bilevel.alternatives = rewire_attack::config::Alternatives::Joint;
    let six = ActionSpace::Box {
        low: vec![-1.0; 6],
        high: vec![1.0; 6],
    };
    big.target.bad_action = Some(rewire_attack::config::BadAction::Continuous(vec![-1.0; 6]));
    let err = build(&big, OBS, six, Some(normal()))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("cells"), "{err}");
    let mut outside = cfg.clone();
    outside.target.bad_action = Some(rewire_attack::config::BadAction::Continuous(vec![
        2.0, 0.0, 0.0,
    ]));
    assert!(build(&outside, OBS, space(), Some(normal())).is_err());
    // A snapshot from a differently shaped attacker is refused.
    let mut other = cfg.clone();
    other.bilevel.hidden = vec![8];
    let mut o = build(&other, OBS, space(), Some(normal())).unwrap();
    let err = o.restore(&a.snapshot().unwrap()).unwrap_err().to_string();
    assert!(err.contains("shape") || err.contains("missing"), "{err}");
}
