//! How a service tells its launcher where it listens: once bound, it prints one line per
//! listener on stdout, `NAME MARKER ADDR` (`rewire-proxy listening on 127.0.0.1:40123`), and the
//! launcher (the `rewire` supervisor, the test kit) waits for the markers in order. The Python
//! envserver prints the same [`LISTENING`] line.

use std::fmt::Display;

/// The marker of a service's main (Env or Learner) listener.
pub const LISTENING: &str = "listening on ";

/// The marker of rewire-proxy's Attack control listener, printed after [`LISTENING`].
pub const CONTROL: &str = "control on ";

/// The envserver's arguments after the Python interpreter: a free port on loopback.
pub const ENVSERVER_ARGS: [&str; 6] = [
    "-m",
    "rewire_envserver",
    "--host",
    "127.0.0.1",
    "--port",
    "0",
];

/// The line `service` prints for its listener at `addr`: `{service} {marker}{addr}`.
pub fn line(service: &str, marker: &str, addr: impl Display) -> String {
    format!("{service} {marker}{addr}")
}

/// The address a line announces after `marker`, if it is such a line.
pub fn announced<'a>(line: &'a str, marker: &str) -> Option<&'a str> {
    line.split_once(marker).map(|(_, addr)| addr.trim())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_announced_address_reads_back() {
        let addr: std::net::SocketAddr = "127.0.0.1:40123".parse().unwrap();
        let printed = line("rewire-proxy", CONTROL, addr);
        assert_eq!(printed, "rewire-proxy control on 127.0.0.1:40123");
        assert_eq!(announced(&printed, CONTROL), Some("127.0.0.1:40123"));
        assert_eq!(announced(&printed, LISTENING), None);
        // Through a log prefix, as tracing writes it.
        let logged = format!("INFO service: {}", line("rewire-learner", LISTENING, addr));
        assert_eq!(announced(&logged, LISTENING), Some("127.0.0.1:40123"));
    }

    #[test]
    fn the_envserver_prints_the_same_line() {
        let main = include_str!("../../../envserver/rewire_envserver/__main__.py");
        assert!(main.contains(&format!("rewire-envserver {LISTENING}{{")));
    }
}
