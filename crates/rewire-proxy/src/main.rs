use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use rewire_attack::Method;
use rewire_proxy::{AttackHook, Control, LoadedConfig, ProxyConfig, RewardHook, UpdateMode};
use rewire_settings::startup;
use serde::{Deserialize, Serialize};

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The rewire man-in-the-middle: serves the Env gRPC service to an agent and forwards it to an
/// envserver, rewriting rewards on the way with a reward-poisoning attacker.
///
/// Every flag can also come from its environment variable or from the --config file.
#[derive(Parser, Serialize, Deserialize)]
#[command(version)]
#[serde(deny_unknown_fields)]
struct Args {
    /// TOML file of these settings, keys = long flag names in snake_case (`audit_dir = "audit"`).
    /// Flags and environment variables beat it; its relative paths start from its folder.
    #[arg(long, env = "REWIRE_PROXY_CONFIG", value_name = "FILE")]
    config: Option<PathBuf>,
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
    /// The attack method: none, bilevel, neighbourhood, minmax, random, trojdrl, badrl or sleepernets
    /// [default: the config's method, else none].
    #[arg(long, env = "REWIRE_PROXY_ATTACK")]
    attack: Option<Method>,
    /// TOML attack config (method, target policy, trigger, bad action, hyperparameters).
    #[arg(long, env = "REWIRE_PROXY_ATTACK_CONFIG")]
    attack_config: Option<PathBuf>,
    /// Address of the Attack control service (port 0 picks a free port). Any address other than
    /// loopback requires --control-token.
    #[arg(
        long,
        env = "REWIRE_PROXY_CONTROL_LISTEN",
        default_value = "127.0.0.1:50053"
    )]
    control_listen: SocketAddr,
    /// Token the control service requires as `authorization: Bearer TOKEN`.
    #[arg(long, env = "REWIRE_CONTROL_TOKEN", hide_env_values = true)]
    control_token: Option<String>,
    /// Write every forwarded transition (s, a, r, r̄) to one CSV file per session here.
    #[arg(long, env = "REWIRE_PROXY_AUDIT_DIR")]
    audit_dir: Option<PathBuf>,
    /// When the attacker's round updates take effect: background (as soon as they finish),
    /// deterministic (exactly at the next round's end: the same seed gives the same rewards,
    /// whatever the timing) or inline (on the stream).
    #[arg(long, env = "REWIRE_PROXY_UPDATE_MODE", value_enum, default_value_t)]
    #[serde(default)]
    update_mode: UpdateMode,
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> anyhow::Result<()> {
    rewire_settings::logging::init();
    let args: Args = rewire_settings::parse("config")?;
    let loaded = match &args.attack_config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            let base = path.parent().map(PathBuf::from).unwrap_or_default();
            LoadedConfig::from_toml(&text, &base, args.attack)
                .with_context(|| format!("attack config {}", path.display()))?
        }
        None => match args.attack {
            None | Some(Method::None) => LoadedConfig::none(),
            Some(method) => anyhow::bail!(
                "--attack {} needs --attack-config (target policy, trigger, bad action)",
                method.name()
            ),
        },
    };
    let method = loaded.method();
    let attack = Arc::new(AttackHook::with_mode(loaded, args.update_mode));

    let listener = tokio::net::TcpListener::bind(args.listen)
        .await
        .with_context(|| format!("cannot listen on {}", args.listen))?;
    let control_listener = tokio::net::TcpListener::bind(args.control_listen)
        .await
        .with_context(|| format!("cannot listen on {}", args.control_listen))?;
    // Before the announcement: whoever reads it may send SIGTERM at once.
    let stop = rewire_settings::shutdown_signal();
    // The supervisor reads these lines to learn the ports.
    let addr = listener.local_addr()?;
    println!(
        "{}",
        startup::line("rewire-proxy", startup::LISTENING, addr)
    );
    let addr = control_listener.local_addr()?;
    println!("{}", startup::line("rewire-proxy", startup::CONTROL, addr));
    tracing::info!(attack = method.name(), upstream = %args.upstream, "rewire-proxy up");
    let config = ProxyConfig {
        upstream: args.upstream,
        audit_dir: args.audit_dir,
    };
    let control = Control {
        listener: control_listener,
        token: args.control_token,
        attack: attack.clone(),
        base_dir: std::env::current_dir()?,
    };
    let hook: Arc<dyn RewardHook> = attack;
    rewire_proxy::run(listener, config, hook, Some(control), stop).await?;
    tracing::info!("rewire-proxy stopped");
    Ok(())
}
