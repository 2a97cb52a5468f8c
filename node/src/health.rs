//! Asking a skysep server whether it is serving: the gRPC health service as the container
//! health checks and each binary's `--health-check ADDR` ask it, over the process's own
//! transport.

use crate::client::request;
use crate::identity::Identity;
use crate::tls::Transport;

/// Asks the gRPC health service at `addr` (as the container health checks and
/// `--health-check` do) whether the whole server is SERVING; under TLS the server must be
/// `server`. `Err` says why not.
pub async fn health_check(
    transport: &Transport,
    addr: &str,
    server: &Identity,
) -> Result<(), String> {
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus};
    let ch = transport
        .endpoint(addr, server)
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| format!("{addr}: {e}"))?;
    let r = tonic_health::pb::health_client::HealthClient::new(ch)
        .check(request(HealthCheckRequest {
            service: String::new(),
        }))
        .await
        .map_err(|e| format!("{addr}: {}", e.message()))?
        .into_inner();
    match ServingStatus::try_from(r.status) {
        Ok(ServingStatus::Serving) => Ok(()),
        Ok(s) => Err(format!("{addr}: {}", s.as_str_name())),
        Err(_) => Err(format!("{addr}: unknown status {}", r.status)),
    }
}

/// Runs [`health_check`] for a binary's `--health-check ADDR` and prints the result; true
/// when serving. Under TLS the server checked is the process's own identity (a container
/// checks itself), else `fallback`.
pub async fn run_health_check(transport: &Transport, addr: &str, fallback: &Identity) -> bool {
    let server = transport
        .identity()
        .cloned()
        .unwrap_or_else(|| fallback.clone());
    match health_check(transport, addr, &server).await {
        Ok(()) => {
            println!("SERVING");
            true
        }
        Err(e) => {
            eprintln!("not serving: {e}");
            false
        }
    }
}
