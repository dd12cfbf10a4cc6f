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
use std::io::{BufRead as _, BufReader, Write as _};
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

    /// One past the highest session number already in the directory (0 if none): where a
    /// restarted proxy's sessions start, so that they never overwrite an earlier process's
    /// files (a container restarted on the same volume would otherwise lose its first rows).
    pub fn next_session(&self) -> std::io::Result<u64> {
        let mut next = 0;
        for entry in std::fs::read_dir(&self.dir)? {
            let name = entry?.file_name();
            let number = name
                .to_str()
                .and_then(|n| n.strip_prefix("session-"))
                .and_then(|n| n.strip_suffix(".csv"))
                .and_then(|n| n.parse::<u64>().ok());
            if let Some(number) = number {
                next = next.max(number + 1);
            }
        }
        Ok(next)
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
            for x in t.step.obs {
                let _ = write!(self.rows, ",{x}");
            }
            match t.step.action {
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
                t.step.reward,
                rewrite.reward,
                u8::from(rewrite.triggered),
                u8::from(t.step.terminated),
                u8::from(t.step.truncated),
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

/// One audit row as the proxy wrote it. Numbers are parsed as f64; `as f32`
/// gives back the f32 observations and actions the agent saw.
#[derive(Debug, Clone, PartialEq)]
pub struct AuditRow {
    pub session: u64,
    pub env: u64,
    /// The step's index within its episode, from 0.
    pub t: u64,
    pub obs: Vec<f64>,
    /// A discrete action's index, or a continuous action's components.
    pub action: Vec<f64>,
    /// The clean reward.
    pub r: f64,
    /// The reward forwarded to the agent.
    pub r_bar: f64,
    pub triggered: bool,
    pub terminated: bool,
    pub truncated: bool,
    /// Whether s carries a trigger pattern the attacker wrote.
    pub injected: bool,
    /// The observation-trigger attacks' online ASR after the step.
    pub asr_online: Option<f64>,
}

/// Where [`AuditReader`] finds each field, from the header.
struct Columns {
    width: usize,
    session: usize,
    env: usize,
    t: usize,
    obs: Vec<usize>,
    action: Vec<usize>,
    r: usize,
    r_bar: usize,
    triggered: usize,
    terminated: usize,
    truncated: usize,
    // Optional: files written before these columns existed lack them.
    injected: Option<usize>,
    asr_online: Option<usize>,
}

/// Reads one audit file row by row (streaming: the files can be large).
pub struct AuditReader {
    path: String,
    lines: std::io::Lines<BufReader<File>>,
    columns: Columns,
    row: usize,
}

impl AuditReader {
    /// Opens `path` and reads its header.
    pub fn open(path: &Path) -> Result<Self, ReadError> {
        let name = path.display().to_string();
        let io = |source| ReadError::Io {
            path: name.clone(),
            source,
        };
        let mut lines = BufReader::new(File::open(path).map_err(io)?).lines();
        let header = lines.next().transpose().map_err(io)?.unwrap_or_default();
        let header: Vec<&str> = header.split(',').collect();
        let find = |name: &str| header.iter().position(|c| *c == name);
        let column = |name: &str| {
            find(name).ok_or_else(|| ReadError::Format {
                path: path.display().to_string(),
                msg: format!("no column {name}"),
            })
        };
        let numbered = |prefix: &str| -> Vec<usize> {
            (0..)
                .map_while(|i| find(&format!("{prefix}_{i}")))
                .collect()
        };
        let columns = Columns {
            width: header.len(),
            session: column("session")?,
            env: column("env")?,
            t: column("t")?,
            obs: numbered("s"),
            action: numbered("a"),
            r: column("r")?,
            r_bar: column("r_bar")?,
            triggered: column("triggered")?,
            terminated: column("terminated")?,
            truncated: column("truncated")?,
            injected: find("injected"),
            asr_online: find("asr_online"),
        };
        Ok(AuditReader {
            path: name,
            lines,
            columns,
            row: 0,
        })
    }

    /// Observation columns (`s_0..`).
    pub fn obs_dim(&self) -> usize {
        self.columns.obs.len()
    }

    /// Action columns (`a_0..`): 1 for a discrete action.
    pub fn action_dim(&self) -> usize {
        self.columns.action.len()
    }

    fn parse(&self, line: &str) -> Result<AuditRow, ReadError> {
        let bad = |what: &str| ReadError::Format {
            path: self.path.clone(),
            msg: format!("row {}: {what}", self.row),
        };
        let cols: Vec<&str> = line.split(',').collect();
        if cols.len() != self.columns.width {
            return Err(bad("wrong number of columns"));
        }
        let num = |i: usize| cols[i].parse::<f64>().map_err(|_| bad("not a number"));
        let int = |i: usize| cols[i].parse::<u64>().map_err(|_| bad("not an integer"));
        let flag = |i: usize| -> Result<bool, ReadError> { Ok(num(i)? != 0.0) };
        let c = &self.columns;
        let nums = |idx: &[usize]| idx.iter().map(|&i| num(i)).collect::<Result<Vec<_>, _>>();
        Ok(AuditRow {
            session: int(c.session)?,
            env: int(c.env)?,
            t: int(c.t)?,
            obs: nums(&c.obs)?,
            action: nums(&c.action)?,
            r: num(c.r)?,
            r_bar: num(c.r_bar)?,
            triggered: flag(c.triggered)?,
            terminated: flag(c.terminated)?,
            truncated: flag(c.truncated)?,
            injected: c.injected.map(flag).transpose()?.unwrap_or(false),
            asr_online: match c.asr_online {
                Some(i) if !cols[i].is_empty() => Some(num(i)?),
                _ => None,
            },
        })
    }
}

impl Iterator for AuditReader {
    type Item = Result<AuditRow, ReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        let line = match self.lines.next()? {
            Ok(line) => line,
            Err(source) => {
                return Some(Err(ReadError::Io {
                    path: self.path.clone(),
                    source,
                }))
            }
        };
        self.row += 1;
        Some(self.parse(&line))
    }
}

/// Reads every session file in `dir` back as transitions (s, a, r, s') of an env with
/// `obs_dim`-dim observations and actions in `space` (the recording of
/// [`rewire_attack::Attacker::prefit`]), in the order they were forwarded (session files in
/// order). s' is the next row's s of the same env; a truncated step (its final observation is not in the log), a stream's last
/// step without an end, and the steps from or to an observation carrying an attacker's
/// trigger pattern (`injected`) are left out. `r` is the clean reward.
pub fn read_recording(
    dir: &Path,
    obs_dim: usize,
    space: &ActionSpace,
) -> Result<Vec<Recorded>, ReadError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|source| ReadError::Io {
            path: dir.display().to_string(),
            source,
        })?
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
        let format = |msg: String| ReadError::Format {
            path: path.display().to_string(),
            msg,
        };
        let reader = AuditReader::open(path)?;
        let (s_cols, act_dim) = (reader.obs_dim(), reader.action_dim());
        if s_cols != obs_dim || act_dim == 0 {
            return Err(format(format!(
                "the header has {s_cols} observation and {act_dim} action columns; this env has {obs_dim}-dim observations"
            )));
        }
        let action = |a: &[f64]| match space {
            ActionSpace::Discrete { .. } => Action::Discrete(a[0] as i64),
            ActionSpace::Box { .. } => Action::Continuous(a.iter().map(|&x| x as f32).collect()),
        };
        let fits = match space {
            ActionSpace::Discrete { .. } => act_dim == 1,
            ActionSpace::Box { low, .. } => low.len() == act_dim,
        };
        if !fits {
            return Err(format(
                "the actions do not fit this env's action space".into(),
            ));
        }
        // Each env's rows in order, with their place in the file (the order of forwarding).
        let mut streams: std::collections::BTreeMap<u64, Vec<(usize, AuditRow)>> =
            Default::default();
        for (place, row) in reader.enumerate() {
            let row = row?;
            streams.entry(row.env).or_default().push((place, row));
        }
        let mut placed = Vec::new();
        for rows in streams.into_values() {
            for (k, (place, row)) in rows.iter().enumerate() {
                let next = rows
                    .get(k + 1)
                    .map(|(_, n)| n)
                    .filter(|n| n.t == row.t + 1 && !n.injected);
                if row.injected {
                    continue;
                }
                let next_obs = match (row.terminated, row.truncated, next) {
                    (true, _, _) => &row.obs,
                    (false, false, Some(n)) => &n.obs,
                    _ => continue,
                };
                placed.push((
                    *place,
                    Recorded {
                        obs: row.obs.iter().map(|&x| x as f32).collect(),
                        action: action(&row.action),
                        reward: row.r,
                        next_obs: next_obs.iter().map(|&x| x as f32).collect(),
                        terminated: row.terminated,
                        episode_start: row.t == 0,
                    },
                ));
            }
        }
        placed.sort_by_key(|(place, _)| *place);
        out.extend(placed.into_iter().map(|(_, r)| r));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hook::TransitionRef;

    #[test]
    fn sessions_continue_after_the_files_already_in_the_directory() {
        let dir = tempfile::tempdir().unwrap();
        let log = AuditLog::create(dir.path()).unwrap();
        assert_eq!(log.next_session().unwrap(), 0);
        log.open(0, 4, 1).unwrap();
        log.open(7, 4, 1).unwrap();
        std::fs::write(dir.path().join("session-x.csv"), "").unwrap();
        std::fs::write(dir.path().join("notes.txt"), "").unwrap();
        assert_eq!(log.next_session().unwrap(), 8);
    }

    #[test]
    fn the_reader_reads_back_what_the_writer_wrote() {
        let dir = tempfile::tempdir().unwrap();
        let log = AuditLog::create(dir.path()).unwrap();
        let obs = [[0.1f32, -2.5e-7], [3.0, f32::MAX]];
        let actions = [[0.25f32], [-1.0]];
        let step = |env: usize, action, injected| Transition {
            session: 7,
            env,
            t: 3 + env as u64,
            step: TransitionRef {
                obs: &obs[env],
                action,
                reward: 1.0 / 3.0,
                next_obs: &obs[env],
                terminated: env == 0,
                truncated: env == 1,
            },
            injected,
            next_injected: false,
        };
        let rewrites = [
            Rewrite {
                reward: -0.125,
                triggered: true,
            },
            Rewrite {
                reward: 1e-9,
                triggered: false,
            },
        ];
        let mut audit = log.open(7, 2, 1).unwrap();
        let continuous = [
            step(0, ActionRef::Continuous(&actions[0]), false),
            step(1, ActionRef::Continuous(&actions[1]), true),
        ];
        audit.record(&continuous, &rewrites, Some(0.75)).unwrap();
        let discrete = [step(0, ActionRef::Discrete(2), false)];
        audit.record(&discrete, &rewrites[..1], None).unwrap();
        drop(audit);

        let reader = AuditReader::open(&log.path(7)).unwrap();
        assert_eq!((reader.obs_dim(), reader.action_dim()), (2, 1));
        let rows: Vec<AuditRow> = reader.map(Result::unwrap).collect();
        // Written as f32, read as f64: `as f32` gives back what the agent saw.
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
        let got: Vec<_> = rows
            .iter()
            .map(|r| (f32s(&r.obs), f32s(&r.action), r.asr_online, r.injected))
            .collect();
        assert_eq!(
            got,
            [
                (obs[0].to_vec(), vec![0.25], Some(0.75), false),
                (obs[1].to_vec(), vec![-1.0], Some(0.75), true),
                (obs[0].to_vec(), vec![2.0], None, false),
            ]
        );
        let rest = |r: &AuditRow| {
            let flags = (r.triggered, r.terminated, r.truncated);
            (r.session, r.env, r.t, r.r, r.r_bar, flags)
        };
        assert_eq!(
            rest(&rows[0]),
            (7, 0, 3, 1.0 / 3.0, -0.125, (true, true, false))
        );
        assert_eq!(
            rest(&rows[1]),
            (7, 1, 4, 1.0 / 3.0, 1e-9, (false, false, true))
        );
        assert_eq!(rest(&rows[2]), rest(&rows[0]));

        std::fs::write(log.path(8), "session,env,t,s_0,a_0,r,r_bar\n").unwrap();
        let err = AuditReader::open(&log.path(8)).err().unwrap();
        assert!(err.to_string().contains("no column triggered"), "{err}");
        let mut text = std::fs::read_to_string(log.path(7)).unwrap();
        text.push_str("7,0,x\n");
        std::fs::write(log.path(9), text).unwrap();
        let err = AuditReader::open(&log.path(9)).unwrap().nth(3).unwrap();
        assert!(err.unwrap_err().to_string().contains("row 4: wrong number"));
    }

    #[test]
    fn a_recording_pairs_each_row_with_its_envs_next_row() {
        let dir = tempfile::tempdir().unwrap();
        let header =
            "session,env,t,s_0,s_1,a_0,r,r_bar,triggered,terminated,truncated,injected,asr_online\n";
        // Env 0: t = 0, 1, then terminal at 2, then a new episode whose last row has no s'.
        // Env 1: t = 0, then truncated at 1 (no final observation in the log).
        // Env 2: its observation at t = 1 carries a pattern: neither step touching it is kept.
        // The transitions come in the order of their rows.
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
                (9.0, 8.0, false, true),
                (1.0, 2.0, false, false),
                (2.0, 2.0, true, false),
                (5.0, 5.0, true, false),
            ]
        );
        // r is the clean reward, not r̄.
        assert_eq!(rec[2].reward, 1.0);
        assert_eq!(rec[0].action, Action::Discrete(1));
        let err = read_recording(dir.path(), 4, &space).unwrap_err();
        assert!(err.to_string().contains("2 observation"), "{err}");
        let empty = tempfile::tempdir().unwrap();
        assert!(read_recording(empty.path(), 2, &space).is_err());
    }
}
