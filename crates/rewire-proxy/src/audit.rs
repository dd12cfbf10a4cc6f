//! The audit log: every forwarded transition, clean and poisoned reward side by side.
//!
//! One CSV file per session (`session-000042.csv`, readable by pandas and polars), so that each
//! file has fixed columns: `session,env,t,s_0..,a_0..,r,r_bar,triggered,terminated,truncated,injected,asr_online`
//! (`injected`: s carries a trigger pattern the attacker wrote, so counting those rows gives the
//! observation-trigger attacks' poisoned steps exactly; `asr_online`: their online attack
//! success rate after the step, empty for the other methods).
//! A step's rows are written with one `write` before its result is forwarded, so a crash of the
//! proxy loses nothing that reached the agent: rows == transitions forwarded.

use std::fmt::Write as _;
use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use rewire_attack::{Action, ActionSpace, Recorded};

use crate::hook::{ActionRef, Rewrite, Transition};

/// Where the sessions' audit files go.
#[derive(Debug, Clone)]
pub struct AuditLog {
    dir: PathBuf,
}

impl AuditLog {
    /// Creates `dir` if needed.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        Ok(AuditLog {
            dir: dir.to_path_buf(),
        })
    }

    /// The audit file of one session.
    pub fn path(&self, session: u64) -> PathBuf {
        self.dir.join(format!("session-{session:06}.csv"))
    }

    pub(crate) fn open(
        &self,
        session: u64,
        obs_dim: usize,
        action_dim: usize,
    ) -> std::io::Result<SessionAudit> {
        let mut file = File::create(self.path(session))?;
        let mut header = String::from("session,env,t");
        for i in 0..obs_dim {
            let _ = write!(header, ",s_{i}");
        }
        for i in 0..action_dim {
            let _ = write!(header, ",a_{i}");
        }
        header.push_str(",r,r_bar,triggered,terminated,truncated,injected,asr_online\n");
        file.write_all(header.as_bytes())?;
        Ok(SessionAudit {
            file,
            rows: String::new(),
        })
    }
}

/// One session's audit file.
pub(crate) struct SessionAudit {
    file: File,
    rows: String,
}

impl SessionAudit {
    /// Appends one step's rows (unbuffered: on disk before the step is forwarded).
    pub(crate) fn record(
        &mut self,
        transitions: &[Transition<'_>],
        rewrites: &[Rewrite],
        asr_online: Option<f64>,
    ) -> std::io::Result<()> {
        self.rows.clear();
        let asr = asr_online.map_or(String::new(), |a| a.to_string());
        for (t, rewrite) in transitions.iter().zip(rewrites) {
            let _ = write!(self.rows, "{},{},{}", t.session, t.env, t.t);
            for x in t.obs {
                let _ = write!(self.rows, ",{x}");
            }
            match t.action {
                ActionRef::Discrete(a) => {
                    let _ = write!(self.rows, ",{a}");
                }
                ActionRef::Continuous(a) => {
                    for x in a {
                        let _ = write!(self.rows, ",{x}");
                    }
                }
            }
            let _ = writeln!(
                self.rows,
                ",{},{},{},{},{},{},{asr}",
                t.reward,
                rewrite.reward,
                u8::from(rewrite.triggered),
                u8::from(t.terminated),
                u8::from(t.truncated),
                u8::from(t.injected)
            );
        }
        self.file.write_all(self.rows.as_bytes())
    }
}

/// Why an audit directory cannot be read back as a recording.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// A file cannot be read.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A file is not an audit file of this env.
    #[error("{path}: {msg}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        msg: String,
    },
}

/// One audit row, parsed.
struct Row {
    t: u64,
    obs: Vec<f32>,
    action: Action,
    reward: f64,
    terminated: bool,
    truncated: bool,
    injected: bool,
}

/// Reads every session file in `dir` back as transitions (s, a, r, s') of an env with
/// `obs_dim`-dim observations and actions in `space` (the recording of
/// [`rewire_attack::Attacker::prefit`]). The rows of one env follow each other, so s' is the
/// next row's s; a truncated step (its final observation is not in the log), a stream's last
/// step without an end, and the steps from or to an observation carrying an attacker's
/// trigger pattern (`injected`) are left out. `r` is the clean reward.
pub fn read_recording(
    dir: &Path,
    obs_dim: usize,
    space: &ActionSpace,
) -> Result<Vec<Recorded>, ReadError> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| ReadError::Io { path, source }
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("session-") && n.ends_with(".csv"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(ReadError::Format {
            path: dir.display().to_string(),
            msg: "no session-*.csv audit files".into(),
        });
    }
    let mut out = Vec::new();
    for path in &files {
        let text = std::fs::read_to_string(path).map_err(io(path.as_path()))?;
        let format = |msg: String| ReadError::Format {
            path: path.display().to_string(),
            msg,
        };
        let mut streams: std::collections::BTreeMap<u64, Vec<Row>> = Default::default();
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
        let act_dim = header.iter().filter(|c| c.starts_with("a_")).count();
        let s_cols = header.iter().filter(|c| c.starts_with("s_")).count();
        if s_cols != obs_dim || act_dim == 0 {
            return Err(format(format!(
                "the header has {s_cols} observation and {act_dim} action columns; this env has {obs_dim}-dim observations"
            )));
        }
        let column = |name: &str| {
            header
                .iter()
                .position(|c| *c == name)
                .ok_or_else(|| format(format!("no column {name}")))
        };
        let (env_col, t_col, s0, a0) =
            (column("env")?, column("t")?, column("s_0")?, column("a_0")?);
        let (r_col, terminated_col) = (column("r")?, column("terminated")?);
        let truncated_col = column("truncated")?;
        // A patterned observation is not the env's state.
        let injected_col = header.iter().position(|c| *c == "injected");
        for (k, line) in lines.enumerate() {
            let bad = |what: &str| format(format!("row {}: {what}", k + 1));
            let cols: Vec<&str> = line.split(',').collect();
            if cols.len() != header.len() {
                return Err(bad("wrong number of columns"));
            }
            let num = |i: usize| cols[i].parse::<f64>().map_err(|_| bad("not a number"));
            let flag = |i: usize| -> Result<bool, ReadError> { Ok(num(i)? != 0.0) };
            let env = num(env_col)? as u64;
            let obs = (0..obs_dim)
                .map(|i| num(s0 + i).map(|v| v as f32))
                .collect::<Result<Vec<_>, _>>()?;
            let action = match space {
                ActionSpace::Discrete { .. } if act_dim == 1 => Action::Discrete(num(a0)? as i64),
                ActionSpace::Box { low, .. } if low.len() == act_dim => Action::Continuous(
                    (0..act_dim)
                        .map(|i| num(a0 + i).map(|v| v as f32))
                        .collect::<Result<_, _>>()?,
                ),
                _ => return Err(bad("the actions do not fit this env's action space")),
            };
            streams.entry(env).or_default().push(Row {
                t: num(t_col)? as u64,
                obs,
                action,
                reward: num(r_col)?,
                terminated: flag(terminated_col)?,
                truncated: flag(truncated_col)?,
                injected: injected_col.map(flag).transpose()?.unwrap_or(false),
            });
        }
        for rows in streams.into_values() {
            for (k, row) in rows.iter().enumerate() {
                let next = rows.get(k + 1).filter(|n| n.t == row.t + 1 && !n.injected);
                if row.injected {
                    continue;
                }
                let next_obs = match (row.terminated, row.truncated, next) {
                    (true, _, _) => row.obs.clone(),
                    (false, false, Some(n)) => n.obs.clone(),
                    _ => continue,
                };
                out.push(Recorded {
                    obs: row.obs.clone(),
                    action: row.action.clone(),
                    reward: row.reward,
                    next_obs,
                    terminated: row.terminated,
                    episode_start: row.t == 0,
                });
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_pairs_each_row_with_its_envs_next_row() {
        let dir = tempfile::tempdir().unwrap();
        let header =
            "session,env,t,s_0,s_1,a_0,r,r_bar,triggered,terminated,truncated,injected,asr_online\n";
        // Env 0: t = 0, 1, then terminal at 2, then a new episode whose last row has no s'.
        // Env 1: t = 0, then truncated at 1 (no final observation in the log).
        // Env 2: its observation at t = 1 carries a pattern: neither step touching it is kept.
        let rows = "\
1,0,0,0.0,0.5,1,1,1,0,0,0,0,
1,1,0,9.0,9.5,0,1,1,0,0,0,0,
1,2,0,7.0,7.5,0,1,1,0,0,0,0,
1,0,1,1.0,1.5,0,1,0.5,1,0,0,0,
1,1,1,8.0,8.5,1,1,1,0,0,1,0,
1,2,1,6.0,6.5,0,1,1,0,0,0,1,0.5
1,0,2,2.0,2.5,1,0,0,0,1,0,0,
1,2,2,5.0,5.5,0,1,1,0,1,0,0,
1,0,0,3.0,3.5,0,1,1,0,0,0,0,
";
        std::fs::write(
            dir.path().join("session-000001.csv"),
            [header, rows].concat(),
        )
        .unwrap();
        let space = ActionSpace::discrete(2);
        let rec = read_recording(dir.path(), 2, &space).unwrap();
        let got: Vec<_> = rec
            .iter()
            .map(|r| (r.obs[0], r.next_obs[0], r.terminated, r.episode_start))
            .collect();
        assert_eq!(
            got,
            [
                (0.0, 1.0, false, true),
                (1.0, 2.0, false, false),
                (2.0, 2.0, true, false),
                (9.0, 8.0, false, true),
                (5.0, 5.0, true, false),
            ]
        );
        // r is the clean reward, not r̄.
        assert_eq!(rec[1].reward, 1.0);
        assert_eq!(rec[0].action, Action::Discrete(1));
        let err = read_recording(dir.path(), 4, &space).unwrap_err();
        assert!(err.to_string().contains("2 observation"), "{err}");
        let empty = tempfile::tempdir().unwrap();
        assert!(read_recording(empty.path(), 2, &space).is_err());
    }
}
