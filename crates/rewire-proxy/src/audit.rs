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
