//! What a running service holds, from `/proc/PID` (Linux): for the leak tests and for
//! `rewire bench load`, which watch the services they launched.

use serde::Serialize;

/// Open fds and resident memory of a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Usage {
    /// Entries of `/proc/PID/fd`.
    pub fds: usize,
    /// `VmRSS` of `/proc/PID/status`, KiB.
    pub rss_kib: u64,
}

/// The open fds and resident memory of process `pid` now.
pub fn usage(pid: u32) -> std::io::Result<Usage> {
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))?.count();
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let rss_kib = status
        .lines()
        .find_map(|line| line.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .ok_or_else(|| std::io::Error::other("no VmRSS in /proc/PID/status"))?;
    Ok(Usage { fds, rss_kib })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_holds_fds_and_memory() {
        let now = usage(std::process::id()).unwrap();
        assert!(now.fds >= 3 && now.rss_kib > 0, "{now:?}");
        assert!(usage(u32::MAX).is_err());
    }
}
