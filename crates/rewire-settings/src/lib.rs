//! A service's settings from four layers: flags beat environment variables, which beat a TOML
//! file, which beats the built-in defaults.
//!
//! clap already resolves flags over environment variables over defaults. This crate slides a
//! file in under the first two: [`from_matches`] takes what clap parsed and, for every key of
//! the file whose flag came neither from the command line nor from the environment, puts the
//! file's value in place of the default. `--help` is clap's own and lists the built-in defaults.
//!
//! The file's keys are the long flag names in snake_case (`--audit-dir` → `audit_dir`), with
//! the values the flags take as TOML types (strings, integers, booleans, arrays for repeatable
//! flags). A repeatable flag given on the command line replaces the file's array.
//! - Unknown keys are refused, naming the key; so is the config flag itself (no nesting).
//! - A relative path resolves against the file's folder, not the working directory. A path is
//!   the value of an argument with a path value hint (clap infers it for `PathBuf` fields).
//! - Secrets never appear in an error: an argument with `hide_env_values` is a secret, its file
//!   value must be a string and is never echoed; a syntax error gives line and column, never
//!   the offending line of the file.
//!
//! The settings struct derives `clap::Parser` (or `clap::Args` for a subcommand), `Serialize`
//! and `Deserialize` with `#[serde(deny_unknown_fields)]`: the merge serialises what clap parsed
//! to a TOML table, overlays the file's keys and deserialises the result, so every value of the
//! file gets the field's own type check.
//!
//! [`shutdown_signal`] is the other thing every rewire service shares: the signals it stops on;
//! [`startup`], the lines it prints once bound, which its launcher reads; and [`process`], what
//! a launched service holds, which its launcher watches; [`logging`], the log they all write.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod logging;
pub mod process;
pub mod startup;

use std::path::{Path, PathBuf};

use clap::parser::ValueSource;
use clap::{ArgMatches, Parser, ValueHint};
use serde::de::DeserializeOwned;
use serde::Serialize;

/// Why the settings could not be resolved.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// clap could not build the settings from its matches.
    #[error(transparent)]
    Args(#[from] clap::Error),
    /// The file cannot be read.
    #[error("cannot read the config file {}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not TOML.
    #[error("{}:{line}:{column}: {message}", path.display())]
    Syntax {
        /// The file.
        path: PathBuf,
        /// 1-based line of the error.
        line: usize,
        /// 1-based column of the error.
        column: usize,
        /// What is wrong (never the text of the line).
        message: String,
    },
    /// A key that is no flag of the service.
    #[error("{}: unknown key `{key}`{hint} (the keys are {known})", path.display())]
    UnknownKey {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// A hint (keys use `_`), or empty.
        hint: String,
        /// The accepted keys, comma separated.
        known: String,
    },
    /// A secret that is not a string.
    #[error("{}: `{key}` must be a string (its value is secret and not shown)", path.display())]
    Secret {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
    },
    /// A value of the wrong type or form.
    #[error("{}: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the key.
        message: String,
    },
}

/// Parses the process's arguments like [`Parser::parse`] (clap errors, `--help` and
/// `--version` exit), then layers the file named by the argument with id `config` (the field
/// name, e.g. `"config"`), if one was given, under the flags and environment variables.
pub fn parse<T>(config: &str) -> Result<T, Error>
where
    T: Parser + clap::Args + Serialize + DeserializeOwned,
{
    from_matches(&T::command().get_matches(), config)
}

/// Builds `T` from clap's `matches`, with the TOML file of the argument `config` (a `PathBuf`
/// argument of `T`; its id is the field name) layered under the flags and environment
/// variables. Use it for a subcommand's matches; [`parse`] does it for the whole command line.
pub fn from_matches<T>(matches: &ArgMatches, config: &str) -> Result<T, Error>
where
    T: clap::Args + clap::FromArgMatches + Serialize + DeserializeOwned,
{
    let parsed = T::from_arg_matches(matches)?;
    let Some(path) = matches.get_one::<PathBuf>(config) else {
        return Ok(parsed);
    };
    let command = T::augment_args(clap::Command::new("settings"));
    let args: Vec<&clap::Arg> = command
        .get_arguments()
        .filter(|a| a.get_long().is_some() && a.get_id() != config)
        .collect();
    let invalid = |message: String| Error::Invalid {
        path: path.clone(),
        message,
    };
    let mut table = toml::Table::try_from(&parsed).map_err(|e| invalid(one_line(&e)))?;
    let base = path.parent().unwrap_or(Path::new(""));
    for (key, mut value) in read(path)? {
        let Some(arg) = args.iter().find(|a| a.get_id() == key.as_str()) else {
            return Err(unknown_key(path, key, &args));
        };
        if arg.is_hide_env_values_set() && !value.is_str() {
            return Err(Error::Secret {
                path: path.clone(),
                key,
            });
        }
        if matches!(
            arg.get_value_hint(),
            ValueHint::AnyPath | ValueHint::FilePath | ValueHint::DirPath
        ) {
            resolve_paths(&mut value, base);
        }
        let given = matches!(
            matches.value_source(&key),
            Some(ValueSource::CommandLine | ValueSource::EnvVariable)
        );
        if !given {
            table.insert(key, value);
        }
    }
    table.try_into().map_err(|e| invalid(one_line(&e)))
}

/// The file as a table; a syntax error gives its position and message only.
fn read(path: &Path) -> Result<toml::Table, Error> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
        path: path.to_path_buf(),
        source,
    })?;
    text.parse::<toml::Table>().map_err(|e| {
        let offset = e.span().map_or(0, |s| s.start);
        let before = &text[..offset.min(text.len())];
        let line = before.matches('\n').count() + 1;
        let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
        Error::Syntax {
            path: path.to_path_buf(),
            line,
            column,
            message: e.message().replace('\n', "; "),
        }
    })
}

fn unknown_key(path: &Path, key: String, args: &[&clap::Arg]) -> Error {
    let known: Vec<&str> = args.iter().map(|a| a.get_id().as_str()).collect();
    let snake = key.replace('-', "_");
    let hint = if snake != key && known.contains(&snake.as_str()) {
        format!(" (keys use `_`, not `-`: `{snake}`)")
    } else {
        String::new()
    };
    Error::UnknownKey {
        path: path.to_path_buf(),
        key,
        hint,
        known: known.join(", "),
    }
}

/// Makes relative paths (a string, or an array of them) relative to `base` instead.
fn resolve_paths(value: &mut toml::Value, base: &Path) {
    match value {
        toml::Value::String(s) if Path::new(s.as_str()).is_relative() => {
            *s = base.join(s.as_str()).to_string_lossy().into_owned();
        }
        toml::Value::Array(items) => items.iter_mut().for_each(|v| resolve_paths(v, base)),
        _ => {}
    }
}

/// toml's "message\nin `key`" on one line: "key `key`: message".
fn one_line(e: &impl std::fmt::Display) -> String {
    let text = e.to_string();
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    match lines.split_last() {
        Some((last, rest)) if last.starts_with("in `") && !rest.is_empty() => {
            format!("key {}: {}", &last[3..], rest.join(" "))
        }
        _ => lines.join(" "),
    }
}

/// Resolves on SIGINT or SIGTERM: every rewire server stops on either (containers are stopped
/// with SIGTERM). The handlers are installed by this call, not at the future's first poll, so
/// a server that calls it before announcing its address cannot be killed by a signal sent
/// right after the announcement. Call it inside the runtime.
pub fn shutdown_signal() -> impl std::future::Future<Output = ()> + Send + 'static {
    use tokio::signal::unix::{signal, SignalKind};
    let mut terminate =
        signal(SignalKind::terminate()).expect("cannot install the SIGTERM handler");
    let mut interrupt = signal(SignalKind::interrupt()).expect("cannot install the SIGINT handler");
    async move {
        tokio::select! {
            _ = interrupt.recv() => {}
            _ = terminate.recv() => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;
    use serde::Deserialize;

    #[derive(Debug, Parser, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Settings {
        #[arg(long, env = "REWIRE_SETTINGS_TEST_CONFIG")]
        config: Option<PathBuf>,
        #[arg(
            long,
            env = "REWIRE_SETTINGS_TEST_LISTEN",
            default_value = "127.0.0.1:1"
        )]
        listen: std::net::SocketAddr,
        #[arg(long, default_value_t = 3)]
        workers: u32,
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        quiet: bool,
        #[arg(long = "import")]
        import: Vec<String>,
        #[arg(long, hide_env_values = true, env = "REWIRE_SETTINGS_TEST_TOKEN")]
        token: Option<String>,
    }

    fn resolve(file: &str, argv: &[&str]) -> Result<Settings, Error> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("settings.toml");
        std::fs::write(&path, file).unwrap();
        let path = path.to_str().unwrap();
        let matches = Settings::command()
            .try_get_matches_from(["test", "--config", path].iter().chain(argv))
            .unwrap();
        from_matches(&matches, "config")
    }

    #[test]
    fn the_file_replaces_defaults_and_flags_replace_the_file() {
        let file = "listen = \"127.0.0.2:9\"\nworkers = 5\nquiet = true\nimport = [\"a\"]\n";
        let s = resolve(file, &[]).unwrap();
        assert_eq!(s.listen.to_string(), "127.0.0.2:9");
        assert_eq!(
            (s.workers, s.quiet, s.import.as_slice()),
            (5, true, &["a".to_string()][..])
        );
        let s = resolve(file, &["--workers", "3", "--import", "b"]).unwrap();
        assert_eq!(
            (s.workers, s.import.as_slice()),
            (3, &["b".to_string()][..])
        );
        // Without the file, the defaults.
        let s = resolve("", &[]).unwrap();
        assert_eq!(
            (s.listen.to_string().as_str(), s.workers),
            ("127.0.0.1:1", 3)
        );
    }

    #[test]
    fn relative_paths_resolve_against_the_files_folder() {
        let s = resolve("out = \"runs/a\"", &[]).unwrap();
        let config = s.config.unwrap();
        assert_eq!(s.out.unwrap(), config.parent().unwrap().join("runs/a"));
        let s = resolve("out = \"/abs\"", &[]).unwrap();
        assert_eq!(s.out.unwrap(), Path::new("/abs"));
        // A flag's relative path stays relative to the working directory.
        let s = resolve("out = \"x\"", &["--out", "y"]).unwrap();
        assert_eq!(s.out.unwrap(), Path::new("y"));
    }

    #[test]
    fn bad_files_are_refused_with_the_key_named() {
        let e = resolve("bogus = 1", &[]).unwrap_err().to_string();
        assert!(
            e.contains("unknown key `bogus`") && e.contains("listen"),
            "{e}"
        );
        let e = resolve("config = \"other.toml\"", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown key `config`"), "{e}");
        let e = resolve("[listen]\nx = 1", &[]).unwrap_err().to_string();
        assert!(e.contains("`listen`"), "{e}");
        let e = resolve("workers = \"five\"", &[]).unwrap_err().to_string();
        assert!(e.contains("key `workers`: invalid type"), "{e}");
        let e = resolve("max-envs = 1", &[]).unwrap_err().to_string();
        assert!(e.contains("unknown key `max-envs`"), "{e}");
        let e = resolve("\n\nlisten = \"nope\"", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("key `listen`"), "{e}");
        let e = resolve("quiet = true\nimport = \"a\"", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("key `import`"), "{e}");
    }

    #[test]
    fn a_kebab_key_gets_a_hint() {
        let e = resolve("import = []\nlisten-x = 1\nout-dir = 2", &[]);
        let e = e.unwrap_err().to_string();
        assert!(
            e.contains("unknown key `listen-x`") && !e.contains("keys use"),
            "{e}"
        );
        #[derive(Debug, Parser, Serialize, Deserialize)]
        struct Kebab {
            #[arg(long)]
            config: Option<PathBuf>,
            #[arg(long)]
            audit_dir: Option<PathBuf>,
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("k.toml");
        std::fs::write(&path, "audit-dir = \"a\"").unwrap();
        let m = Kebab::command().get_matches_from(["k", "--config", path.to_str().unwrap()]);
        let e = from_matches::<Kebab>(&m, "config").unwrap_err().to_string();
        assert!(e.contains("(keys use `_`, not `-`: `audit_dir`)"), "{e}");
    }

    #[test]
    fn secrets_are_never_echoed() {
        let s = resolve("token = \"s3cret-value\"", &[]).unwrap();
        assert_eq!(s.token.as_deref(), Some("s3cret-value"));
        for file in [
            "token = 987654321",
            "token = s3cret-value",
            "token = \"s3cret-value",
            "token = [\"s3cret-value\"]",
        ] {
            let e = resolve(file, &[]).unwrap_err();
            let text = format!("{e} {e:?}");
            assert!(
                !text.contains("s3cret") && !text.contains("987654321"),
                "{text}"
            );
        }
        let e = resolve("workers = 1\n\ntoken = s3cret", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("settings.toml:3:9: "), "{e}");
    }

    #[test]
    fn a_missing_file_is_named() {
        let matches = Settings::command().get_matches_from(["t", "--config", "/nonexistent.toml"]);
        let e = from_matches::<Settings>(&matches, "config").unwrap_err();
        assert!(e.to_string().contains("/nonexistent.toml"), "{e}");
    }
}
