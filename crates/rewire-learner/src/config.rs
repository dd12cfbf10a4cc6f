//! Hyperparameters: one struct per algorithm ([`crate::dqn::DqnConfig`],
//! [`crate::ppo::PpoConfig`]), read from TOML with every key optional (defaults documented on
//! the fields) and unknown keys rejected, then overridden by `--set key=value` flags, then
//! validated.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Serialize;

/// A configuration that is wrong, with a message that names the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML did not parse or named an unknown key or a value of the wrong type.
    #[error("{0}")]
    Parse(String),
    /// A `--set` flag is not `key=value`.
    #[error("--set {0:?}: expected key=value")]
    BadSet(String),
    /// A value is out of range.
    #[error("invalid value for `{key}`: {reason}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// Validation shared by the configs.
pub trait Validate {
    /// Checks ranges and consistency; the error names the offending key.
    fn validate(&self) -> Result<(), ConfigError>;
}

/// Loads a config: defaults, then the TOML file (if any), then `sets` (`key=value`, the value in
/// TOML syntax; a bare word is taken as a string), then [`Validate::validate`].
pub fn load<T>(file: Option<&Path>, sets: &[String]) -> Result<T, ConfigError>
where
    T: DeserializeOwned + Serialize + Validate,
{
    from_table(read_table(file)?, sets)
}

/// The TOML table of `file`, empty when there is none.
pub fn read_table(file: Option<&Path>) -> Result<toml::Table, ConfigError> {
    let Some(path) = file else {
        return Ok(toml::Table::new());
    };
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })?;
    text.parse::<toml::Table>()
        .map_err(|e| ConfigError::Parse(format!("{}: {e}", path.display())))
}

/// [`load`] from an already parsed TOML table.
pub fn from_table<T>(mut table: toml::Table, sets: &[String]) -> Result<T, ConfigError>
where
    T: DeserializeOwned + Serialize + Validate,
{
    for set in sets {
        let (key, value) = set
            .split_once('=')
            .ok_or_else(|| ConfigError::BadSet(set.clone()))?;
        let key = key.trim();
        if key.is_empty() {
            return Err(ConfigError::BadSet(set.clone()));
        }
        let value = value.trim();
        let parsed = format!("v = {value}")
            .parse::<toml::Table>()
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        table.insert(key.to_string(), parsed);
    }
    let config: T = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse(e.to_string().trim().to_string()))?;
    config.validate()?;
    Ok(config)
}

/// Checks `ok`, else an [`ConfigError::Invalid`] for `key`.
pub(crate) fn check(
    ok: bool,
    key: &'static str,
    reason: impl FnOnce() -> String,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            key,
            reason: reason(),
        })
    }
}

/// The metric record of one update, written as one JSON line and shown on the progress bar.
/// Names follow CleanRL (`charts/episodic_return`, `losses/value_loss`, `charts/SPS`, …).
#[derive(Debug, Clone, Serialize)]
pub struct UpdateMetrics {
    /// Environment steps (transitions, all envs) so far.
    pub env_steps: u64,
    /// Seconds since training started.
    pub wall_s: f64,
    /// `(name, value)` pairs.
    pub values: Vec<(&'static str, f64)>,
}

impl UpdateMetrics {
    /// The value of a metric, if recorded.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
    }

    /// One JSON object: `{"env_steps": …, "wall_s": …, "<name>": …}`.
    pub fn to_json(&self) -> serde_json::Value {
        let mut map = serde_json::Map::new();
        map.insert("env_steps".into(), self.env_steps.into());
        map.insert("wall_s".into(), self.wall_s.into());
        for (name, value) in &self.values {
            let v = serde_json::Number::from_f64(*value).map(serde_json::Value::Number);
            map.insert((*name).into(), v.unwrap_or(serde_json::Value::Null));
        }
        serde_json::Value::Object(map)
    }
}

/// What a training loop reports to, and asks, its caller: metrics files, progress bars and the
/// Learner service's progress stream all implement this.
pub trait Observer {
    /// Called after every update.
    fn on_update(&mut self, metrics: &UpdateMetrics);
    /// Polled between updates; `true` stops training early (the result is still returned).
    fn should_stop(&self) -> bool {
        false
    }
}

/// An observer that ignores everything.
pub struct NoObserver;

impl Observer for NoObserver {
    fn on_update(&mut self, _: &UpdateMetrics) {}
}
