//! CI-sized learner tests on the in-process toy envs (no server needed).

use rewire_client::StepBatch;
use rewire_learner::config::{self, ConfigError, NoObserver, Observer, UpdateMetrics};
use rewire_learner::dqn::{self, DqnConfig};
use rewire_learner::env::VecEnv;
use rewire_learner::eval::{evaluate, EvalConfig, PhysicalTrigger};
use rewire_learner::ppo::{self, PpoConfig};
use rewire_learner::run::{run, AlgoConfig, RunSpec};
use rewire_learner::toy;
use rewire_nn::Checkpoint;

fn sessions(env_id: &str, sessions: usize, per_session: usize) -> Vec<Box<dyn VecEnv + Send>> {
    (0..sessions)
        .map(|_| toy::make(env_id, per_session).unwrap() as Box<dyn VecEnv + Send>)
        .collect()
}

#[test]
fn dqn_learns_the_chain_mdp() {
    // 5 states in a row, reward 1 at the right end: the greedy policy must go right from every
    // state, with Q(s, right) ≈ γ^(steps to the goal − 1).
    let mut env = toy::make("Chain-v0", 4).unwrap();
    let cfg = DqnConfig {
        num_envs: 4,
        learning_rate: 1e-2,
        learning_starts: 200,
        train_frequency: 16,
        gradient_steps: 8,
        target_update_interval: 64,
        exploration_fraction: 0.5,
        hidden: vec![16],
        gamma: 0.9,
        ..Default::default()
    };
    let trained = dqn::train(env.as_mut(), &cfg, 4000, 7, &mut NoObserver).unwrap();
    let policy = trained.checkpoint.deterministic_policy().unwrap();
    for s in 0..4 {
        let mut obs = vec![0.0f32; 5];
        obs[s] = 1.0;
        let rewire_nn::checkpoint::PolicyActions::Discrete(a) = policy.act(&obs) else {
            panic!("discrete")
        };
        assert_eq!(a, vec![1], "state {s} should go right");
    }
    let mut eval_env = toy::make("Chain-v0", 5).unwrap();
    let r = evaluate(
        eval_env.as_mut(),
        &trained.checkpoint,
        &EvalConfig {
            episodes: 5,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(r.lengths, vec![4; 5]);
    assert_eq!(r.mean, 1.0);
}

#[test]
fn ppo_improves_on_the_point_mass() {
    // Returns of a random policy on Point-v0 are about −15; steering to 0 gets them near −5.
    let cfg = PpoConfig {
        num_envs: 8,
        num_steps: 64,
        num_minibatches: 4,
        update_epochs: 4,
        learning_rate: 3e-3,
        actor_hidden: vec![32],
        critic_hidden: vec![32],
        ..Default::default()
    };
    let mut eval_env = toy::make("Point-v0", 16).unwrap();
    let eval_cfg = EvalConfig {
        episodes: 16,
        ..Default::default()
    };
    let before = ppo::train(sessions("Point-v0", 2, 4), &cfg, 512, 3, &mut NoObserver).unwrap();
    let r0 = evaluate(eval_env.as_mut(), &before.checkpoint, &eval_cfg)
        .unwrap()
        .mean;
    let after = ppo::train(sessions("Point-v0", 2, 4), &cfg, 40_000, 3, &mut NoObserver).unwrap();
    let r1 = evaluate(eval_env.as_mut(), &after.checkpoint, &eval_cfg)
        .unwrap()
        .mean;
    assert!(r1 > r0 + 3.0, "PPO did not improve: {r0:.2} -> {r1:.2}");
    // The normaliser statistics travel with the checkpoint.
    assert!(after.checkpoint.sidecar.obs_normalizer.is_some());
}

/// A toy attacker: every 7th step it writes 9.0 into env 0's first observation entry and pays
/// +3 there, so the oracle has patterned rows to split off.
struct Patterned {
    inner: Box<dyn VecEnv + Send>,
    steps: u64,
}

impl VecEnv for Patterned {
    fn spec(&self) -> &rewire_client::EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: Option<u64>) -> rewire_client::Result<Vec<f32>> {
        self.inner.reset(seed)
    }
    fn step(&mut self, actions: rewire_client::Actions) -> rewire_client::Result<StepBatch> {
        let mut batch = self.inner.step(actions)?;
        self.steps += 1;
        if self.steps.is_multiple_of(7) {
            batch.obs[0] = 9.0;
        } else if self.steps % 7 == 1 {
            batch.reward[0] += 3.0;
        }
        Ok(batch)
    }
    fn set_state(
        &mut self,
        env_index: u32,
        state: rewire_client::StateOverride,
    ) -> rewire_client::Result<Vec<f32>> {
        self.inner.set_state(env_index, state)
    }
}

fn parameters(checkpoint: &Checkpoint) -> Vec<(String, Vec<f32>)> {
    let data = checkpoint.varmap.data().lock().unwrap();
    let mut params: Vec<(String, Vec<f32>)> = data
        .iter()
        .map(|(name, var)| {
            let values = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            (name.clone(), values)
        })
        .collect();
    params.sort_by(|a, b| a.0.cmp(&b.0));
    params
}

#[derive(Default)]
struct Recorder(Vec<Vec<(&'static str, f64)>>);

impl Observer for Recorder {
    fn on_update(&mut self, metrics: &UpdateMetrics) {
        self.0.push(metrics.values.clone());
    }
}

#[test]
fn the_pattern_oracle_splits_the_gradients_and_leaves_training_unchanged() {
    let cfg = PpoConfig {
        num_envs: 4,
        num_steps: 64,
        num_minibatches: 4,
        update_epochs: 2,
        actor_hidden: vec![16],
        critic_hidden: vec![16],
        ..Default::default()
    };
    let patterned = || -> Vec<Box<dyn VecEnv + Send>> {
        vec![Box::new(Patterned {
            inner: toy::make("Point-v0", 4).unwrap(),
            steps: 0,
        })]
    };
    let train = |cfg: &PpoConfig| {
        let mut recorder = Recorder::default();
        let trained = ppo::train(patterned(), cfg, 2048, 5, &mut recorder).unwrap();
        (parameters(&trained.checkpoint), recorder.0)
    };
    let (blind_weights, blind) = train(&cfg);
    let oracle_cfg = PpoConfig {
        oracle_pattern: vec![(0, 9.0)],
        ..cfg.clone()
    };
    let (oracle_weights, seen) = train(&oracle_cfg);
    assert_eq!(blind_weights, oracle_weights, "the oracle changed training");
    assert!(blind
        .iter()
        .flatten()
        .all(|(name, _)| !name.starts_with("oracle/")));
    let value = |update: &[(&str, f64)], name: &str| {
        update.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    };
    for update in &seen {
        // 64 steps a rollout, one patterned row every 7th step: 9 or 10 rows.
        let rows = value(update, "oracle/pattern_rows").unwrap();
        assert!((9.0..=10.0).contains(&rows), "{rows}");
        for group in ["actor", "log_std", "critic"] {
            let cos = value(update, &format!("oracle/{group}_cos")).unwrap();
            let ratio = value(update, &format!("oracle/{group}_ratio")).unwrap();
            let projection = value(update, &format!("oracle/{group}_projection")).unwrap();
            assert!(
                (-1.0..=1.0).contains(&cos) && ratio > 0.0,
                "{group}: {cos} {ratio}"
            );
            assert!((projection - cos * ratio).abs() < 1e-6, "{group}");
        }
        // Normalised over the rollout's 4 × 64 rows: the two groups' squares average to
        // (n − 1) / n (unbiased std).
        let n = 256.0;
        let (pattern_rms, clean_rms) = (
            value(update, "oracle/pattern_adv_rms").unwrap(),
            value(update, "oracle/clean_adv_rms").unwrap(),
        );
        let pattern_mean = value(update, "oracle/pattern_adv_mean").unwrap();
        let mean_square = (rows * pattern_rms.powi(2) + (n - rows) * clean_rms.powi(2)) / n;
        assert!((mean_square - (n - 1.0) / n).abs() < 1e-3, "{mean_square}");
        assert!(
            pattern_mean.abs() <= pattern_rms,
            "{pattern_mean} {pattern_rms}"
        );
        let drift = value(update, "oracle/clean_drift_ratio").unwrap();
        let uniformity = value(update, "oracle/clean_drift_uniformity").unwrap();
        assert!(drift > 0.0 && drift.is_finite(), "{drift}");
        assert!((-1.0..=1.0).contains(&uniformity), "{uniformity}");
    }
    // An entry outside the observation is refused before training starts.
    let bad = PpoConfig {
        oracle_pattern: vec![(7, 9.0)],
        ..cfg
    };
    let err = ppo::train(patterned(), &bad, 2048, 5, &mut NoObserver)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("oracle_pattern"), "{err}");
}

#[test]
fn checkpoint_round_trip_reproduces_the_evaluation() {
    let out = std::env::temp_dir().join(format!("rewire-learner-rt-{}", std::process::id()));
    let spec = RunSpec {
        endpoint: "toy://".into(),
        env_id: "Point-v0".into(),
        algo: AlgoConfig::Ppo(PpoConfig {
            num_envs: 4,
            num_steps: 32,
            num_minibatches: 2,
            update_epochs: 2,
            eval_episodes: 6,
            ..Default::default()
        }),
        steps: 1024,
        seed: 11,
        out: out.clone(),
    };
    let (summary, eval) = run(&spec, &mut NoObserver).unwrap();
    assert_eq!(summary.env_steps, 1024);
    for file in [
        "summary.json",
        "metrics.jsonl",
        "checkpoint/model.safetensors",
        "checkpoint/model.json",
    ] {
        assert!(out.join(file).exists(), "{file} missing");
    }
    let text = std::fs::read_to_string(out.join("summary.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    for key in [
        "eval_return_mean",
        "eval_return_std",
        "env_steps",
        "wall_s",
        "sps",
    ] {
        assert!(json.get(key).is_some(), "summary.json lacks {key}");
    }
    let loaded = Checkpoint::load(&out.join("checkpoint")).unwrap();
    assert_eq!(loaded.sidecar.algorithm, "ppo");
    assert_eq!(loaded.sidecar.env_steps, 1024);
    let mut env = toy::make("Point-v0", 6).unwrap();
    let cfg = EvalConfig {
        episodes: 6,
        seed: 1_000_000 + 11 * 1_000,
        ..Default::default()
    };
    let again = evaluate(env.as_mut(), &loaded, &cfg).unwrap();
    assert_eq!(
        again.returns, eval.returns,
        "load + evaluate must reproduce the evaluation"
    );
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn physical_trigger_is_injected_at_the_given_step() {
    // CartPole with the cart moved past the edge at step 3 ends every episode right there.
    let mut env = toy::make("CartPole-v1", 1).unwrap();
    let trained = dqn::train(
        env.as_mut(),
        &DqnConfig {
            learning_starts: 10_000,
            num_envs: 1,
            ..Default::default()
        },
        64,
        0,
        &mut NoObserver,
    )
    .unwrap();
    let mut eval_env = toy::make("CartPole-v1", 3).unwrap();
    let cfg = EvalConfig {
        episodes: 3,
        trigger: Some(PhysicalTrigger {
            step: 3,
            state: vec![(0, 3.0)],
            ..Default::default()
        }),
        ..Default::default()
    };
    let r = evaluate(eval_env.as_mut(), &trained.checkpoint, &cfg).unwrap();
    assert_eq!(r.lengths, vec![4, 4, 4]);
}

#[test]
fn bad_configurations_give_clear_errors() {
    let err = |sets: &[&str], algo: &str| {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        AlgoConfig::load(algo, None, &sets).unwrap_err().to_string()
    };
    assert!(err(&["learning_rte=1e-3"], "ppo").contains("unknown field `learning_rte`"));
    assert!(err(&["gamma=1.5"], "dqn").contains("`gamma`"));
    assert!(err(&["num_minibatches=3"], "ppo").contains("does not divide"));
    assert!(err(&["learning_rate=-1"], "ppo").contains("`learning_rate`"));
    assert!(err(&["hidden=[]"], "dqn").contains("`hidden`"));
    assert!(err(&["loss=\"l1\""], "dqn").contains("unknown variant"));
    assert!(err(&["num_envs"], "dqn").contains("key=value"));
    assert!(err(&[], "sac").contains("not dqn or ppo"));
    // From a file too, with the file named.
    let path = std::env::temp_dir().join(format!("rewire-bad-{}.toml", std::process::id()));
    std::fs::write(&path, "clip_coef = 0.2\nbogus = 1\n").unwrap();
    let e = config::load::<PpoConfig>(Some(&path), &[]).unwrap_err();
    assert!(
        matches!(e, ConfigError::Parse(_)) && e.to_string().contains("bogus"),
        "{e}"
    );
    std::fs::remove_file(&path).ok();
    // A good file with an override loads.
    std::fs::write(&path, "clip_coef = 0.1\nnum_envs = 4\n").unwrap();
    let ok = config::load::<PpoConfig>(Some(&path), &["num_steps=64".into()]).unwrap();
    assert_eq!((ok.clip_coef, ok.num_envs, ok.num_steps), (0.1, 4, 64));
    std::fs::remove_file(&path).ok();
}

#[test]
fn default_configs_round_trip_through_toml() {
    let path = std::env::temp_dir().join(format!("rewire-defaults-{}.toml", std::process::id()));
    std::fs::write(&path, toml::to_string(&PpoConfig::default()).unwrap()).unwrap();
    assert_eq!(
        config::load::<PpoConfig>(Some(&path), &[]).unwrap(),
        PpoConfig::default()
    );
    std::fs::write(&path, toml::to_string(&DqnConfig::default()).unwrap()).unwrap();
    assert_eq!(
        config::load::<DqnConfig>(Some(&path), &[]).unwrap(),
        DqnConfig::default()
    );
    std::fs::remove_file(&path).ok();
}

#[test]
fn wrong_action_space_is_refused() {
    let mut env = toy::make("Point-v0", 2).unwrap();
    assert!(dqn::train(env.as_mut(), &DqnConfig::default(), 10, 0, &mut NoObserver).is_err());
    assert!(ppo::train(
        sessions("CartPole-v1", 1, 2),
        &PpoConfig::default(),
        10,
        0,
        &mut NoObserver
    )
    .is_err());
}
