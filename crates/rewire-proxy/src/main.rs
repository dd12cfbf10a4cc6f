use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use rewire_proxy::{Passthrough, ProxyConfig};

/// The rewire man-in-the-middle: serves the Env gRPC service to an agent and forwards it to an
/// envserver, rewriting rewards on the way.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Address to serve the Env service on (port 0 picks a free port).
    #[arg(long, env = "REWIRE_PROXY_LISTEN", default_value = "127.0.0.1:50052")]
    listen: SocketAddr,
    /// The envserver to forward to.
    #[arg(
        long,
        env = "REWIRE_PROXY_UPSTREAM",
        default_value = "http://127.0.0.1:50051"
    )]
    upstream: String,
    /// Write every forwarded transition (s, a, r, r̄) to one CSV file per session here.
    #[arg(long, env = "REWIRE_PROXY_AUDIT_DIR")]
    audit_dir: Option<std::path::PathBuf>,
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let listener = tokio::net::TcpListener::bind(args.listen)
        .await
        .with_context(|| format!("cannot listen on {}", args.listen))?;
    // The supervisor reads this line to learn the port.
    println!("rewire-proxy listening on {}", listener.local_addr()?);
    let config = ProxyConfig {
        upstream: args.upstream,
        audit_dir: args.audit_dir,
    };
    rewire_proxy::run(listener, config, Arc::new(Passthrough), shutdown_signal()).await?;
    tracing::info!("rewire-proxy stopped");
    Ok(())
}

/// Resolves on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("cannot install the SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = terminate.recv() => {}
    }
}
