//! The log every rewire program writes: `tracing` to stderr, filtered by `RUST_LOG` (default
//! `info`), coloured only when stderr is a terminal, so that a log file or `docker compose
//! logs` carries no escape codes.

use std::io::IsTerminal;

/// Installs the global subscriber; call once, first thing in `main`.
pub fn init() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}
