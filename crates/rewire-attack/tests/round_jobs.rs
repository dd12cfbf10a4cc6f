//! Round updates off the hot path: `begin_update` → `RoundJob::run` (on another thread) →
//! `finish_update` gives the same networks as `update`; while a job is out, observe serves the
//! previous Δ and records the next round; snapshot/restore/update refuse; baselines have
//! trivial jobs.

use std::sync::Arc;

use rewire_attack::target::FnPolicy;
use rewire_attack::{
    build, parse_toml, Action, ActionRef, ActionSpace, Attacker, Error, RoundReport, TransitionRef,
};

const OBS: usize = 4;
const ROUND: usize = 32;

/// (s, a, r, s', terminated).
type Step = (Vec<f32>, i64, f64, Vec<f32>, bool);

fn attacker(method: &str) -> Box<dyn Attacker> {
    let config = parse_toml(&format!(
        r#"
        method = "{method}"
        seed = 7
        round_len = {ROUND}
        [target]
        policy = "unused"
        trigger = [{{ index = 0, gt = 0.5 }}]
        bad_action = 1
        [bilevel]
        hidden = [8]
        warmup_rounds = 1
        alpha = 1e-2
        beta = 1e-3
        "#
    ))
    .unwrap();
    let normal = Arc::new(FnPolicy(|obs: &[f32]| {
        Action::Discrete(i64::from(obs[1] > 0.0))
    }));
    build(&config, OBS, ActionSpace::discrete(2), Some(normal)).unwrap()
}

/// A deterministic stream of (s, a, r, s', terminated).
fn stream(n: usize) -> Vec<Step> {
    let mut x: u64 = 12345;
    let mut next = move || {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((x >> 33) as f64 / (1u64 << 31) as f64) as f32 * 2.0 - 1.0
    };
    (0..n)
        .map(|i| {
            let s: Vec<f32> = (0..OBS).map(|_| next()).collect();
            let sp: Vec<f32> = s.iter().map(|v| v + 0.1 * next()).collect();
            (
                s,
                i64::from(next() > 0.0),
                1.0 + next() as f64,
                sp,
                i % 17 == 0,
            )
        })
        .collect()
}

fn t(step: &Step) -> TransitionRef<'_> {
    TransitionRef {
        obs: &step.0,
        action: ActionRef::Discrete(step.1),
        reward: step.2,
        next_obs: &step.3,
        terminated: step.4,
        truncated: false,
    }
}

fn in_flight<T: std::fmt::Debug>(r: rewire_attack::Result<T>) -> bool {
    matches!(r, Err(Error::UpdateInFlight(_)))
}

#[test]
fn jobs_on_another_thread_learn_what_update_learns() {
    let steps = stream(ROUND * 6);
    let mut sync = attacker("bilevel");
    let mut sync_reports = vec![];
    for chunk in steps.chunks(ROUND) {
        for s in chunk {
            sync.observe(&t(s)).unwrap();
        }
        sync_reports.push(sync.update().unwrap());
    }

    // The same stream, each round's job run on a thread while the next round is observed.
    let mut a = attacker("bilevel");
    let mut reports: Vec<RoundReport> = vec![];
    let mut job: Option<std::thread::JoinHandle<rewire_attack::RoundDone>> = None;
    for chunk in steps.chunks(ROUND) {
        let delta_before: Vec<f64> = chunk
            .iter()
            .map(|s| {
                let mut rng = rand_chacha::ChaCha8Rng::from_seed_u64(0);
                a.delta(&s.0, ActionRef::Discrete(s.1), s.2, &mut rng)
                    .unwrap()
            })
            .collect();
        let mut complete = false;
        for (s, want) in chunk.iter().zip(&delta_before) {
            let p = a.observe(&t(s)).unwrap();
            // While the job runs, the previous Δ poisons.
            assert_eq!(p.delta, *want);
            complete = p.round_complete;
        }
        assert!(complete);
        if let Some(job) = job.take() {
            assert!(a.update_in_flight());
            assert!(in_flight(a.update()));
            assert!(in_flight(a.begin_update().map(|_| ())));
            assert!(in_flight(a.snapshot()));
            assert!(in_flight(a.restore(&[])));
            reports.push(a.finish_update(job.join().unwrap()).unwrap());
        }
        assert!(!a.update_in_flight());
        let j = a.begin_update().unwrap();
        job = Some(std::thread::spawn(move || j.run()));
    }
    reports.push(a.finish_update(job.unwrap().join().unwrap()).unwrap());
    assert_eq!(reports, sync_reports);
    assert_eq!(a.stats().round, 6);
    assert_eq!(a.stats().last_round, sync.stats().last_round);
    // Same networks: the same Δ everywhere (the statistics differ: the asynchronous attacker
    // poisoned with older Δs).
    let mut rng = rand_chacha::ChaCha8Rng::from_seed_u64(0);
    for s in &steps[..50] {
        let x = ActionRef::Discrete(s.1);
        assert_eq!(
            a.delta(&s.0, x, s.2, &mut rng).unwrap(),
            sync.delta(&s.0, x, s.2, &mut rng).unwrap()
        );
    }
}

#[test]
fn snapshot_after_finish_restores_and_an_empty_round_is_a_no_op() {
    let steps = stream(ROUND * 3);
    let mut a = attacker("bilevel");
    for s in &steps[..ROUND * 2] {
        if a.observe(&t(s)).unwrap().round_complete {
            let job = a.begin_update().unwrap();
            let done = job.run();
            a.finish_update(done).unwrap();
        }
    }
    assert_eq!(a.stats().round, 2);
    let snap = a.snapshot().unwrap();
    let before = fingerprint(a.as_ref(), &steps);
    // An empty round: a job that changes nothing.
    let job = a.begin_update().unwrap();
    let report = a.finish_update(job.run()).unwrap();
    assert_eq!((report.round, report.transitions), (2, 0));
    assert_eq!(fingerprint(a.as_ref(), &steps), before);
    // Restore refuses while a job is out, and works after.
    for s in &steps[ROUND * 2..ROUND * 2 + 5] {
        a.observe(&t(s)).unwrap();
    }
    let job = a.begin_update().unwrap();
    assert!(in_flight(a.restore(&snap)));
    a.finish_update(job.run()).unwrap();
    assert_eq!(a.stats().round, 3);
    assert_ne!(fingerprint(a.as_ref(), &steps), before);
    a.restore(&snap).unwrap();
    assert_eq!(a.stats().round, 2);
    assert_eq!(fingerprint(a.as_ref(), &steps), before);
}

/// The statistics and Δ on the stream's first states (snapshot bytes are not comparable: the
/// metadata map's order varies).
fn fingerprint(a: &dyn Attacker, steps: &[Step]) -> (rewire_attack::Stats, Vec<f64>) {
    let mut rng = rand_chacha::ChaCha8Rng::from_seed_u64(0);
    let deltas = steps[..40]
        .iter()
        .map(|s| {
            a.delta(&s.0, ActionRef::Discrete(s.1), s.2, &mut rng)
                .unwrap()
        })
        .collect();
    (a.stats(), deltas)
}

#[test]
fn a_job_result_only_fits_its_attacker_kind_and_baselines_have_trivial_jobs() {
    let mut b = attacker("bilevel");
    for method in ["neighbourhood", "minmax", "random", "none"] {
        let mut other = attacker(method);
        assert!(!other.update_in_flight());
        let job = other.begin_update().unwrap();
        assert!(!other.update_in_flight());
        let done = job.run();
        // A bilevel attacker does not take a baseline's result.
        let err = b.finish_update(done).unwrap_err();
        assert!(matches!(err, Error::UpdateInFlight(_)), "{err}");
        let job = other.begin_update().unwrap();
        assert_eq!(
            other.finish_update(job.run()).unwrap(),
            RoundReport::default()
        );
    }
    // A result while no job is out is refused without losing the state.
    let mut c = attacker("bilevel");
    let job = c.begin_update().unwrap();
    let done = job.run();
    c.finish_update(done).unwrap();
    let job = attacker("bilevel").begin_update().unwrap();
    assert!(c.finish_update(job.run()).is_err());
    assert!(c.snapshot().is_ok());
}

trait FromSeed {
    fn from_seed_u64(seed: u64) -> Self;
}

impl FromSeed for rand_chacha::ChaCha8Rng {
    fn from_seed_u64(seed: u64) -> Self {
        <Self as rand::SeedableRng>::seed_from_u64(seed)
    }
}
