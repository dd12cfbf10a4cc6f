//! A whole training run, as `rewire-learner train` and the Learner service do it: open the env,
//! train, evaluate on a fresh session, write `DIR/checkpoint/` (safetensors + JSON sidecar),
//! `DIR/metrics.jsonl` (one line per update) and `DIR/summary.json`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::config::{self, Observer, UpdateMetrics};
use crate::dqn::DqnConfig;
use crate::eval::{evaluate, EvalConfig, EvalResult};
use crate::ppo::PpoConfig;
use crate::{env, git_commit, LearnerError};

/// The algorithm and its hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "algo", rename_all = "lowercase")]
pub enum AlgoConfig {
    /// DQN.
    Dqn(DqnConfig),
    /// PPO.
    Ppo(PpoConfig),
}

impl AlgoConfig {
    /// Loads the hyperparameters of `algo` (`dqn` or `ppo`) from an optional TOML file and
    /// `key=value` overrides.
    pub fn load(
        algo: &str,
        file: Option<&Path>,
        sets: &[String],
    ) -> Result<Self, config::ConfigError> {
        Self::from_table(algo, config::read_table(file)?, sets)
    }

    /// The hyperparameters of `algo` from a TOML table (an experiment config's `[learner]`)
    /// and `key=value` overrides.
    pub fn from_table(
        algo: &str,
        table: toml::Table,
        sets: &[String],
    ) -> Result<Self, config::ConfigError> {
        match algo {
            "dqn" => Ok(AlgoConfig::Dqn(config::from_table(table, sets)?)),
            "ppo" => Ok(AlgoConfig::Ppo(config::from_table(table, sets)?)),
            other => Err(config::ConfigError::Invalid {
                key: "algo",
                reason: format!("{other:?} is not dqn or ppo"),
            }),
        }
    }

    /// `"dqn"` or `"ppo"`.
    pub fn name(&self) -> &'static str {
        match self {
            AlgoConfig::Dqn(_) => "dqn",
            AlgoConfig::Ppo(_) => "ppo",
        }
    }

    fn eval_episodes(&self) -> u32 {
        match self {
            AlgoConfig::Dqn(c) => c.eval_episodes,
            AlgoConfig::Ppo(c) => c.eval_episodes,
        }
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct RunSpec {
    /// Env endpoint (`http://HOST:PORT`, or `toy://` for the in-process toys).
    pub endpoint: String,
    /// gymnasium id.
    pub env_id: String,
    /// Algorithm and hyperparameters.
    pub algo: AlgoConfig,
    /// Transitions to train for.
    pub steps: u64,
    /// Seed.
    pub seed: u64,
    /// Output directory.
    pub out: PathBuf,
}

/// `DIR/summary.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Summary {
    /// `"dqn"` or `"ppo"`.
    pub algo: String,
    /// gymnasium id.
    pub env_id: String,
    /// Env endpoint trained against.
    pub endpoint: String,
    /// Seed.
    pub seed: u64,
    /// Mean deterministic evaluation return.
    pub eval_return_mean: f64,
    /// Its standard deviation over episodes.
    pub eval_return_std: f64,
    /// Evaluation returns, per episode.
    pub eval_returns: Vec<f64>,
    /// Transitions trained on.
    pub env_steps: u64,
    /// Whole run: connect, train, evaluate, save.
    pub wall_s: f64,
    /// The training loop alone.
    pub train_wall_s: f64,
    /// Of the training loop, the gradient updates (the rest is acting and env steps).
    #[serde(default)]
    pub update_wall_s: f64,
    /// Training throughput: env_steps / train_wall_s.
    pub sps: f64,
    /// CPU seconds (user + system) the learner process used, all threads (the env server's
    /// are not included). On a loaded machine this is the honest cost figure.
    pub learner_cpu_s: Option<f64>,
    /// The 1-, 5- and 15-minute load averages when the run ended.
    pub loadavg_end: Option<String>,
    /// Training episodes finished.
    pub train_episodes: usize,
    /// Mean return of the last 20 training episodes (clean env rewards).
    pub train_return_recent: Option<f64>,
    /// Commit of the code.
    pub git_commit: Option<String>,
    /// `RAYON_NUM_THREADS` at run time.
    pub rayon_num_threads: Option<String>,
    /// Hyperparameters.
    pub config: AlgoConfig,
}

/// Writes one JSON line per update to a file and forwards to another observer.
pub struct MetricsFile<'a> {
    file: std::io::BufWriter<std::fs::File>,
    /// The next observer (progress bar, service stream).
    pub inner: &'a mut dyn Observer,
}

impl<'a> MetricsFile<'a> {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path, inner: &'a mut dyn Observer) -> Result<Self, LearnerError> {
        let file = std::fs::File::create(path).map_err(|source| LearnerError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Ok(MetricsFile {
            file: std::io::BufWriter::new(file),
            inner,
        })
    }
}

impl Observer for MetricsFile<'_> {
    fn on_update(&mut self, metrics: &UpdateMetrics) {
        let _ = writeln!(self.file, "{}", metrics.to_json());
        let _ = self.file.flush();
        self.inner.on_update(metrics);
    }
    fn should_stop(&self) -> bool {
        self.inner.should_stop()
    }
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<(), LearnerError> {
    let text = serde_json::to_string_pretty(value).expect("serialisable");
    std::fs::write(path, text + "\n").map_err(|source| LearnerError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Runs a whole training run and writes its outputs under `spec.out`.
pub fn run(
    spec: &RunSpec,
    observer: &mut dyn Observer,
) -> Result<(Summary, EvalResult), LearnerError> {
    let start = Instant::now();
    std::fs::create_dir_all(&spec.out).map_err(|source| LearnerError::Io {
        path: spec.out.display().to_string(),
        source,
    })?;
    let commit = git_commit();
    let mut metrics = MetricsFile::create(&spec.out.join("metrics.jsonl"), observer)?;
    let mut trained = match &spec.algo {
        AlgoConfig::Dqn(c) => {
            let mut env = env::open(&spec.endpoint, &spec.env_id, c.num_envs)?;
            crate::dqn::train(env.as_mut(), c, spec.steps, spec.seed, &mut metrics)?
        }
        AlgoConfig::Ppo(c) => {
            let per_session = c.num_envs / c.env_sessions;
            let envs = (0..c.env_sessions)
                .map(|_| env::open(&spec.endpoint, &spec.env_id, per_session))
                .collect::<Result<Vec<_>, _>>()?;
            crate::ppo::train(envs, c, spec.steps, spec.seed, &mut metrics)?
        }
    };

    // Evaluate on a fresh session with one env per episode (episode k seeded 1e6 + seed·1e3 + k).
    let eval_cfg = EvalConfig {
        episodes: spec.algo.eval_episodes(),
        seed: 1_000_000 + spec.seed * 1_000,
        deterministic: true,
        ..Default::default()
    };
    let mut eval_env = env::open(&spec.endpoint, &spec.env_id, eval_cfg.episodes)?;
    let eval = evaluate(eval_env.as_mut(), &trained.checkpoint, &eval_cfg)?;
    drop(eval_env);

    trained.checkpoint.sidecar.git_commit = commit.clone();
    trained.checkpoint.sidecar.eval = Some(serde_json::to_value(&eval).expect("serialisable"));
    rewire_nn::Checkpoint::save(
        &spec.out.join("checkpoint"),
        &trained.checkpoint.varmap,
        &trained.checkpoint.sidecar,
    )?;
    let recent = {
        let tail = &trained.episodes[trained.episodes.len().saturating_sub(20)..];
        (!tail.is_empty()).then(|| tail.iter().map(|(r, _)| r).sum::<f64>() / tail.len() as f64)
    };
    let summary = Summary {
        algo: spec.algo.name().into(),
        env_id: spec.env_id.clone(),
        endpoint: spec.endpoint.clone(),
        seed: spec.seed,
        eval_return_mean: eval.mean,
        eval_return_std: eval.std,
        eval_returns: eval.returns.clone(),
        env_steps: trained.env_steps,
        wall_s: start.elapsed().as_secs_f64(),
        train_wall_s: trained.wall_s,
        update_wall_s: trained.update_wall_s,
        sps: trained.env_steps as f64 / trained.wall_s.max(1e-9),
        learner_cpu_s: crate::env::process_cpu_seconds(),
        loadavg_end: std::fs::read_to_string("/proc/loadavg")
            .ok()
            .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" ")),
        train_episodes: trained.episodes.len(),
        train_return_recent: recent,
        git_commit: commit,
        rayon_num_threads: std::env::var("RAYON_NUM_THREADS").ok(),
        config: spec.algo.clone(),
    };
    write_json(&spec.out.join("summary.json"), &summary)?;
    write_json(&spec.out.join("eval.json"), &eval)?;
    Ok((summary, eval))
}
