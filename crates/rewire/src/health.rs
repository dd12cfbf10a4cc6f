//! `rewire health`: one grpc.health.v1 Check, for container health checks. Exits 0 when the
//! server reports SERVING; otherwise non-zero with a one-line reason (refused, timed out, not
//! serving, unknown service).

use std::time::Duration;

use anyhow::{anyhow, bail, Result};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};

/// Flags of `rewire health`.
#[derive(Debug, clap::Args)]
pub struct HealthArgs {
    /// The server to probe, http://HOST:PORT.
    #[arg(long)]
    endpoint: String,
    /// The service to ask about, e.g. rewire.v1.Env [default: the server as a whole].
    #[arg(long, default_value = "", hide_default_value = true)]
    service: String,
    /// Give up after this many seconds (connecting and answering together).
    #[arg(long, default_value_t = 3.0)]
    timeout_s: f64,
}

/// Probes once; `Ok` iff SERVING. The error is the whole reason on one line.
pub async fn run(args: &HealthArgs) -> Result<()> {
    let what = format!(
        "{} {}",
        args.endpoint,
        if args.service.is_empty() {
            "(server)"
        } else {
            &args.service
        }
    );
    let timeout = Duration::try_from_secs_f64(args.timeout_s)
        .ok()
        .filter(|t| !t.is_zero())
        .ok_or_else(|| anyhow!("--timeout-s {} is not a positive duration", args.timeout_s))?;
    // One deadline for connecting and answering, so a timeout always reads the same.
    let status = tokio::time::timeout(timeout, check(&args.endpoint, &args.service))
        .await
        .map_err(|_| anyhow!("{what}: no answer within {timeout:?}"))?
        .map_err(|reason| anyhow!("{what}: {reason}"))?;
    if status != ServingStatus::Serving {
        bail!("{what}: {}", status.as_str_name());
    }
    println!("{what}: SERVING");
    Ok(())
}

async fn check(endpoint: &str, service: &str) -> Result<ServingStatus, String> {
    let channel = tonic::transport::Endpoint::from_shared(endpoint.to_string())
        .map_err(|e| format!("not an endpoint URL: {}", chain(&e)))?
        .connect()
        .await
        .map_err(|e| chain(&e))?;
    let request = HealthCheckRequest {
        service: service.to_string(),
    };
    let response = HealthClient::new(channel)
        .check(request)
        .await
        .map_err(|status| format!("{:?}: {}", status.code(), status.message()))?;
    Ok(response.into_inner().status())
}

/// An error and its sources joined with ": ", without the repeats of sources that quote their
/// own source.
fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut parts = vec![e.to_string()];
    let mut source = e.source();
    while let Some(s) = source {
        parts.push(s.to_string());
        source = s.source();
    }
    let kept: Vec<&str> = (0..parts.len())
        .filter(|&i| {
            parts
                .get(i + 1)
                .is_none_or(|next| !next.contains(&parts[i]))
        })
        .map(|i| parts[i].as_str())
        .collect();
    kept.join(": ")
}
