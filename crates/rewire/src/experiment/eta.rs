//! The progress bar's ETA. Runs of one kind take about as long as each other, runs of different
//! kinds do not: π† is executed in seconds, a bi-level run takes minutes. indicatif's own ETA
//! averages over all finished runs, so a few π† runs made it promise "48 seconds" with a 300-s
//! run to go. Here every remaining run is weighted by the mean duration of the finished runs of
//! its kind ([`estimate`]).

use std::collections::HashMap;
use std::time::Instant;

/// The remaining wall seconds of an experiment, or `None` before any run has finished.
///
/// - `finished`: `(kind, seconds)` of every finished run;
/// - `running`: `(kind, seconds so far)` of every run in progress;
/// - `pending`: the kind of every run not started yet;
/// - `workers`: runs at a time.
///
/// A run is expected to take the mean duration of the finished runs of its kind; a kind with
/// no finished run yet is expected to take as long as the slowest kind seen (an attack run
/// before the first one has finished is closer to the clean run than to π†). A running run has
/// that expectation less its time so far left (never less than zero). The work left is shared
/// by the workers, but the experiment cannot end before its longest remaining run does.
pub fn estimate(
    finished: &[(&str, f64)],
    running: &[(&str, f64)],
    pending: &[&str],
    workers: usize,
) -> Option<f64> {
    let mut sums: HashMap<&str, (f64, u32)> = HashMap::new();
    for &(kind, secs) in finished {
        let entry = sums.entry(kind).or_default();
        entry.0 += secs;
        entry.1 += 1;
    }
    let means: HashMap<&str, f64> = sums
        .into_iter()
        .map(|(kind, (sum, n))| (kind, sum / f64::from(n)))
        .collect();
    let slowest = means.values().copied().reduce(f64::max)?;
    let expected = |kind: &str| means.get(kind).copied().unwrap_or(slowest);
    let left: Vec<f64> = running
        .iter()
        .map(|&(kind, so_far)| (expected(kind) - so_far).max(0.0))
        .chain(pending.iter().map(|&kind| expected(kind)))
        .collect();
    let longest = left.iter().copied().fold(0.0, f64::max);
    let shared = left.iter().sum::<f64>() / workers.max(1) as f64;
    Some(shared.max(longest))
}

/// The runs of an experiment by state, for [`estimate`]; the scheduler updates it as runs start
/// and end, the progress bar reads it on every redraw.
#[derive(Debug, Default)]
pub struct Board {
    finished: Vec<(&'static str, f64)>,
    running: Vec<(&'static str, Instant)>,
    pending: Vec<&'static str>,
    workers: usize,
}

impl Board {
    /// A board of `pending` runs (by kind) on `workers` workers.
    pub fn new(pending: Vec<&'static str>, workers: usize) -> Self {
        Board {
            pending,
            workers,
            ..Default::default()
        }
    }

    /// A run finished before this experiment started (its record gives its duration).
    pub fn already_finished(&mut self, kind: &'static str, secs: f64) {
        self.finished.push((kind, secs));
    }

    /// A pending run of `kind` starts now; returns its start time, for [`Board::finish`].
    pub fn start(&mut self, kind: &'static str) -> Instant {
        self.take_pending(kind);
        let now = Instant::now();
        self.running.push((kind, now));
        now
    }

    /// The run of `kind` started at `started` has ended.
    pub fn finish(&mut self, kind: &'static str, started: Instant) {
        if let Some(i) = self.running.iter().position(|&r| r == (kind, started)) {
            self.running.swap_remove(i);
        }
        self.finished.push((kind, started.elapsed().as_secs_f64()));
    }

    /// A pending run of `kind` will not run (its clean run failed).
    pub fn skip(&mut self, kind: &'static str) {
        self.take_pending(kind);
    }

    fn take_pending(&mut self, kind: &'static str) {
        if let Some(i) = self.pending.iter().position(|&k| k == kind) {
            self.pending.swap_remove(i);
        }
    }

    /// [`estimate`] now.
    pub fn eta(&self) -> Option<f64> {
        let now = Instant::now();
        let running: Vec<(&str, f64)> = self
            .running
            .iter()
            .map(|&(kind, t)| (kind, now.duration_since(t).as_secs_f64()))
            .collect();
        estimate(&self.finished, &running, &self.pending, self.workers)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_runs_do_not_shorten_the_estimate_of_long_ones() {
        // Five π† runs of 3 s and one bilevel run of 300 s finished; one bilevel run is left.
        let finished = [("target", 3.0); 5]
            .into_iter()
            .chain([("bilevel", 300.0)])
            .collect::<Vec<_>>();
        assert_eq!(estimate(&finished, &[], &["bilevel"], 2), Some(300.0));
        // Started 100 s ago: 200 s to go.
        assert_eq!(
            estimate(&finished, &[("bilevel", 100.0)], &[], 2),
            Some(200.0)
        );
        // Overrunning its kind's mean leaves nothing to add, not a negative time.
        assert_eq!(
            estimate(&finished, &[("bilevel", 400.0)], &[], 2),
            Some(0.0)
        );
    }

    #[test]
    fn kinds_are_averaged_separately_and_shared_by_the_workers() {
        let finished = [("none", 100.0), ("none", 140.0), ("target", 2.0)];
        // 2·120 + 4·2 = 248 s of work on 2 workers.
        let pending = ["none", "none", "target", "target", "target", "target"];
        assert_eq!(estimate(&finished, &[], &pending, 2), Some(124.0));
        // On 8 workers the longest run bounds it.
        assert_eq!(estimate(&finished, &[], &pending, 8), Some(120.0));
    }

    #[test]
    fn an_unseen_kind_takes_as_long_as_the_slowest_seen() {
        let finished = [("none", 140.0), ("target", 3.0)];
        assert_eq!(
            estimate(&finished, &[], &["bilevel", "random"], 1),
            Some(280.0)
        );
        assert_eq!(estimate(&[], &[("none", 5.0)], &["none"], 1), None);
    }

    #[test]
    fn the_board_moves_runs_between_states() {
        let mut board = Board::new(vec!["none", "target", "target"], 1);
        assert_eq!(board.eta(), None);
        board.already_finished("target", 4.0);
        board.skip("target");
        let started = board.start("none");
        assert_eq!(board.pending, ["target"]);
        board.finish("none", started);
        assert!(board.running.is_empty());
        // The clean run took a few µs, the remaining π† run is expected to take 4 s.
        let eta = board.eta().unwrap();
        assert!((eta - 4.0).abs() < 1e-9, "{eta}");
    }
}
