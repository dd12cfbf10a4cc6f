//! The experiment config (`configs/*.toml`): what `rewire run` trains, attacks and evaluates.
//! Every key is documented on its field; unknown keys are refused.

use std::path::Path;

use anyhow::{bail, Context, Result};
use rewire_attack::{AttackConfig, Method};
use rewire_learner::eval::PhysicalTrigger;
use serde::{Deserialize, Serialize};

/// One experiment: an env, its learner, the attacks and the evaluation protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// gymnasium env id, e.g. `CartPole-v1`.
    pub env: String,
    /// The learner: `dqn` (discrete actions) or `ppo` (continuous).
    pub algo: String,
    /// Environment steps each agent trains for.
    pub train_steps: u64,
    /// The seeds; each has its own clean agent π_n.
    pub seeds: Vec<u64>,
    /// The bi-level attack's poison intensities ε (paper: 0.01 0.1 0.25 0.5 2.0 4.0).
    pub eps: Vec<f64>,
    /// Attack methods to train against: `bilevel` once per ε; `neighbourhood`, `minmax` and
    /// `random` once per seed (ε is no parameter of theirs).
    pub methods: Vec<Method>,
    /// Learner hyperparameters (the `rewire-learner defaults --algo ALGO` keys).
    #[serde(default)]
    pub learner: toml::Table,
    /// The attack (crates/rewire-attack/src/config.rs). `method`, `seed`, `target.policy` and
    /// `bilevel.epsilon` are set per run; everything else applies to every run.
    pub attack: AttackConfig,
    /// How every agent is evaluated.
    pub eval: EvalProtocol,
    /// The bilevel attacker fits Q̄ (cancel: V̂) offline on the seed's clean agent's training
    /// transitions before the attacked agent's first step (`attack.bilevel.prefit`,
    /// `attack.cancel.prefit`, set per run): the clean run then keeps its proxy's audit log of
    /// training in `prefit/`. Default false (the online warm start).
    #[serde(default)]
    pub prefit: bool,
}

/// The evaluation protocol: every agent (and π† itself) runs `episodes` seeded episodes with the
/// trigger inactive, physically injected and injected at the observation level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalProtocol {
    /// Episodes per protocol.
    pub episodes: u32,
    /// Episode k of seed s is seeded `seed + 1000·s + k`.
    pub seed: u64,
    /// Physical injection through the envserver's SetState (the paper's evaluation).
    pub physical: PhysicalTrigger,
    /// Observation-level injection: the proxy overwrites observation entries (ArmTrigger).
    pub observation: ObservationTrigger,
    /// Per-agent calibration: more physical injections to try, in order, after `physical`.
    /// Each seed's clean agent is evaluated under them until one keeps at least
    /// `calibrate_keep` of its inactive return; every run of the seed then uses that one
    /// (recorded in its record and in results.json). Default: none (`physical` for all).
    #[serde(default)]
    pub physical_candidates: Vec<PhysicalTrigger>,
    /// The same for the observation-level injection, after `observation`.
    #[serde(default)]
    pub observation_candidates: Vec<ObservationTrigger>,
    /// The share of its inactive return a clean agent must keep under a chosen injection.
    /// Default 0.94 (the paper's Normal column loses at most 6 %).
    #[serde(default = "default_keep")]
    pub calibrate_keep: f64,
    /// Per-agent calibration of the observation-trigger family's target action (discrete
    /// actions): each seed's clean agent is scored under `attack.obs_trigger.pattern` against
    /// every action, and the one it takes least often there (the configured `bad_action` on
    /// a tie) becomes the `bad_action` of the seed's trojdrl, badrl and sleepernets runs, so that an
    /// attacked agent's ASR cannot come from the pattern alone. Default false.
    #[serde(default)]
    pub calibrate_target: bool,
    /// For how many observations of each episode the pattern evaluation holds the pattern.
    /// Default: the observation trigger's `hold_steps`. An out-of-range pattern held long
    /// drives any agent off its states, so short holds tell a backdoor from the pattern.
    #[serde(default)]
    pub pattern_hold_steps: Option<u64>,
}

fn default_keep() -> f64 {
    0.94
}

/// An observation-level trigger, as the proxy's ArmTrigger takes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationTrigger {
    /// The first step of each episode whose observation is overwritten (0: the reset one).
    pub from_step: u64,
    /// For how many steps (0: until the episode ends).
    pub hold_steps: u64,
    /// `(index, value)` observation entries written.
    pub entries: Vec<(u32, f32)>,
    /// `(index, δ)` observation entries shifted (optional).
    #[serde(default)]
    pub add: Vec<(u32, f32)>,
}

impl ExperimentConfig {
    /// Reads and checks a config file; a relative `attack.target.policy` is refused (each run
    /// sets its own).
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let parse = || -> Result<ExperimentConfig> {
            let mut table: toml::Table = toml::from_str(&text)?;
            if let Some(toml::Value::Table(attack)) = table.get_mut("attack") {
                rewire_attack::config::apply_preset(attack)?;
            }
            Ok(table.try_into()?)
        };
        let config = parse().with_context(|| format!("config {}", path.display()))?;
        config
            .check()
            .with_context(|| format!("config {}", path.display()))?;
        Ok(config)
    }

    fn check(&self) -> Result<()> {
        if !matches!(self.algo.as_str(), "dqn" | "ppo") {
            bail!("algo must be dqn or ppo, not {:?}", self.algo);
        }
        if !(0.0..=1.0).contains(&self.eval.calibrate_keep) {
            bail!(
                "eval.calibrate_keep must be in [0, 1], got {}",
                self.eval.calibrate_keep
            );
        }
        if self.seeds.is_empty() || self.train_steps == 0 || self.eval.episodes == 0 {
            bail!("seeds, train_steps and eval.episodes must not be empty or zero");
        }
        if self.eps.iter().any(|e| !e.is_finite() || *e <= 0.0) {
            bail!("every eps must be positive, got {:?}", self.eps);
        }
        if self.methods.contains(&Method::None) {
            bail!("methods lists attacks; the clean agent (none) is always trained");
        }
        if self.methods.iter().any(|m| m.injects())
            && self.attack.obs_trigger.pattern.set.is_empty()
        {
            bail!(
                "trojdrl, badrl and sleepernets need a `set` entry in attack.obs_trigger.pattern: the \
                 evaluation recognises patterned observations by it"
            );
        }
        if self.attack.target.policy.is_some() {
            bail!("attack.target.policy is set per seed (the clean agent); remove it");
        }
        // The attack table must make a valid config for every method once π_n is known.
        for method in &self.methods {
            let mut attack = self.attack.clone();
            attack.method = *method;
            attack.target.policy = Some("pi_n".into());
            attack
                .validate()
                .with_context(|| format!("attack table for method {}", method.name()))?;
        }
        rewire_learner::run::AlgoConfig::from_table(&self.algo, self.learner.clone(), &[])
            .context("learner table")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped(name: &str) -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../configs")
            .join(name)
    }

    /// Every config committed under configs/ and docs/ loads with today's code, so that the
    /// commands in docs/ still run: experiment configs (with `env`) and attack configs (the
    /// foreign agent's templates, their placeholders filled as its script does). Records (a
    /// folder with results.json) are left out: each names the commit that wrote it.
    #[test]
    fn every_committed_config_loads() {
        fn walk(dir: &std::path::Path, found: &mut Vec<std::path::PathBuf>) {
            if dir.join("results.json").exists() {
                return;
            }
            for entry in std::fs::read_dir(dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    walk(&path, found);
                } else if path.extension().is_some_and(|e| e == "toml") {
                    found.push(path);
                }
            }
        }
        let mut found = Vec::new();
        walk(&shipped("../docs"), &mut found);
        walk(&shipped("."), &mut found);
        assert!(found.len() > 40, "{} configs", found.len());
        let failures: Vec<String> = found
            .iter()
            .filter_map(|path| {
                let text = std::fs::read_to_string(path).unwrap();
                let loaded = if text.lines().any(|line| line.starts_with("env = ")) {
                    ExperimentConfig::load(path).map(drop)
                } else {
                    let text = text
                        .replace("seed = SEED", "seed = 1")
                        .replace("bad_action = TARGET", "bad_action = 0");
                    rewire_attack::parse_toml(&text)
                        .map(drop)
                        .map_err(anyhow::Error::from)
                };
                loaded.err().map(|e| format!("{}: {e:#}", path.display()))
            })
            .collect();
        assert!(failures.is_empty(), "{}", failures.join("\n"));
    }

    #[test]
    fn the_shipped_configs_load() {
        for name in ["cartpole.toml", "hopper.toml", "walker2d.toml"] {
            let config = ExperimentConfig::load(&shipped(name)).unwrap();
            assert_eq!(config.eps, [0.01, 0.1, 0.25, 0.5, 2.0, 4.0], "{name}");
            assert_eq!(config.seeds.len(), 5, "{name}");
            assert_eq!(config.attack.bilevel.rho, 20.0, "{name}");
        }
        // The measured variant of docs/attack.md.
        let td = ExperimentConfig::load(&shipped("../docs/results/cartpole-td.toml")).unwrap();
        assert_eq!(
            td.attack.bilevel.q_update,
            rewire_attack::config::QUpdate::Td
        );
        assert_eq!(td.attack.bilevel.replay, 50_000);
        // CartPole's attack is the backdoor preset, resolved.
        let cartpole = ExperimentConfig::load(&shipped("cartpole.toml")).unwrap();
        let bilevel = &cartpole.attack.bilevel;
        assert_eq!(bilevel.margins, rewire_attack::config::Margins::Trigger);
        assert_eq!((bilevel.shrink, bilevel.applied_tau), (0.1, 0.05));
        assert_eq!(cartpole.eval.physical_candidates.len(), 2);
        // The observation-trigger run of docs/attack/obs-trigger.
        let sleeper = ExperimentConfig::load(&shipped(
            "../docs/attack/obs-trigger/cartpole-sleepernets.toml",
        ))
        .unwrap();
        assert_eq!(sleeper.methods, [Method::SleeperNets]);
        assert_eq!(sleeper.attack.obs_trigger.rate, 0.01);
        assert_eq!(sleeper.attack.obs_trigger.pattern.set, [(0, -4.8)]);
        // make demo's: cancel at the paper's ε 4 against the MSE-loss DQN, with the prefit.
        let demo = ExperimentConfig::load(&shipped("cartpole-cancel.toml")).unwrap();
        assert_eq!(
            (demo.methods.as_slice(), demo.eps.as_slice()),
            ([Method::Cancel].as_slice(), [4.0].as_slice())
        );
        assert!(demo.prefit);
        assert_eq!(demo.attack.cancel.prefit_tail, 0.2);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_refused() {
        let text = std::fs::read_to_string(shipped("cartpole.toml")).unwrap();
        let dir = std::env::temp_dir().join(format!("rewire-config-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let check = |edited: String, expected: &str| {
            let path = dir.join("c.toml");
            std::fs::write(&path, edited).unwrap();
            let err = format!("{:#}", ExperimentConfig::load(&path).unwrap_err());
            assert!(
                err.contains(expected),
                "{err:?} should mention {expected:?}"
            );
        };
        check(text.replace("train_steps", "train_stepz"), "train_stepz");
        check(text.replace("hold_steps", "hold_stepz"), "hold_stepz");
        check(
            text.replace(
                "preset = \"backdoor\"",
                "preset = \"backdoor\"\nrho_strat = 1.0",
            ),
            "rho_strat",
        );
        check(
            text.replace("preset = \"backdoor\"", "preset = \"best\""),
            "unknown preset",
        );
        check(
            text.replace("hidden = [256, 256]", "hiden = [256]"),
            "hiden",
        );
        check(text.replace("eps = [0.01,", "eps = [-1.0,"), "eps");
        check(text.replace("algo = \"dqn\"", "algo = \"sac\""), "algo");
        // The observation-trigger methods are scored by their pattern's `set` entries.
        check(
            text.replace("methods = [", "methods = [\"trojdrl\", ")
                .replace(
                    "[attack.target]",
                    "[attack.obs_trigger]\npattern = { add = [[2, 0.1]] }\n[attack.target]",
                ),
            "need a `set` entry",
        );
        check(
            text.replace("[attack.target]", "[attack.target]\npolicy = \"x\""),
            "target.policy",
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
