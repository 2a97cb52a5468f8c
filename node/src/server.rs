//! Serving a gRPC service the skysep way: on a bound listener (so tests can use port 0), with
//! gRPC health and reflection beside it, mutual TLS and the authorization layer in front of
//! it, bounded streams per connection, and a drain deadline at shutdown.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::server::NamedService;
use tonic::service::Routes;
use tonic::transport::server::TcpIncoming;

use crate::authz::{AuthzLayer, CallLimits, Rules};
use crate::tls::Transport;

/// How a server is guarded.
#[derive(Debug)]
pub struct Guard {
    /// TLS or plaintext.
    pub transport: Transport,
    /// Who may call what (ignored under plaintext).
    pub rules: Rules,
    /// Concurrent HTTP/2 streams one connection may open (`--max-streams-per-connection`).
    pub streams_per_connection: u32,
    /// Per-caller bounds of the authorization layer.
    pub calls: CallLimits,
    /// A second listener that serves only gRPC health, in plaintext, for probes that cannot
    /// speak TLS (Kubernetes' native gRPC probes); `--health-listen`.
    pub health_listener: Option<TcpListener>,
}

/// Whether servers started from now on turn Nagle off on accepted sockets (the default). Only
/// `skysep bench service` turns it off, to measure what it costs.
static TCP_NODELAY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Sets [`TCP_NODELAY`] for servers started after this call.
pub fn set_tcp_nodelay(on: bool) {
    TCP_NODELAY.store(on, std::sync::atomic::Ordering::SeqCst);
}

/// Default of [`Guard::streams_per_connection`].
pub const STREAMS_PER_CONNECTION: u32 = 256;

impl Guard {
    /// Plaintext, every call allowed, default bounds: the embedded run on loopback and tests.
    pub fn insecure() -> Self {
        Self::new(Transport::Insecure, Rules::default())
    }

    /// `transport` with `rules` and the default bounds.
    pub fn new(transport: Transport, rules: Rules) -> Self {
        Self {
            transport,
            rules,
            streams_per_connection: STREAMS_PER_CONNECTION,
            calls: CallLimits::default(),
            health_listener: None,
        }
    }
}

/// How long in-flight calls get to finish after shutdown is requested.
pub const DRAIN_DEADLINE: Duration = Duration::from_secs(5);

/// Errors while serving.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Building the reflection service failed.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The listener failed.
    #[error("listener: {0}")]
    Io(#[from] std::io::Error),
    /// The TLS configuration was refused.
    #[error("tls: {0}")]
    Tls(String),
}

/// Binds `addr` (port 0 picks a free one) and returns the listener and its real address.
pub async fn bind(addr: SocketAddr) -> std::io::Result<(TcpListener, SocketAddr)> {
    let l = TcpListener::bind(addr).await?;
    let a = l.local_addr()?;
    Ok((l, a))
}

/// Serves `routes` plus health (reporting `service_name` serving) and reflection on
/// `listener` until `shutdown` fires, then drains for at most [`DRAIN_DEADLINE`].
pub async fn serve<S: NamedService>(
    listener: TcpListener,
    routes: Routes,
    shutdown: CancellationToken,
    guard: Guard,
) -> Result<(), ServeError> {
    serve_with_health::<S>(listener, routes, shutdown, CancellationToken::new(), guard).await
}

/// [`serve`], with gRPC health turning to NOT_SERVING (for `S` and the whole server) once
/// `failing` fires: the process still answers, and says it is broken.
pub async fn serve_with_health<S: NamedService>(
    listener: TcpListener,
    routes: Routes,
    shutdown: CancellationToken,
    failing: CancellationToken,
    mut guard: Guard,
) -> Result<(), ServeError> {
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_service_status(S::NAME, tonic_health::ServingStatus::Serving)
        .await;
    reporter
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;
    let watch = shutdown.clone();
    tokio::spawn(async move {
        tokio::select! {
            _ = failing.cancelled() => {
                for name in [S::NAME, ""] {
                    reporter
                        .set_service_status(name, tonic_health::ServingStatus::NotServing)
                        .await;
                }
            }
            _ = watch.cancelled() => {}
        }
    });
    // Both reflection versions: grpcurl and other tools ask for v1 or fall back to v1alpha.
    let builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(skysep_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    if let Some(l) = guard.health_listener.take() {
        // Health only, plaintext: it says SERVING or NOT_SERVING and nothing else.
        let plain = tonic::transport::Server::builder()
            .add_service(health.clone())
            .serve_with_incoming_shutdown(
                TcpIncoming::from(l).with_nodelay(Some(true)),
                shutdown.clone().cancelled_owned(),
            );
        tokio::spawn(async move {
            if let Err(e) = plain.await {
                tracing::warn!(error = %e, "health listener failed");
            }
        });
    }
    let routes = routes
        .add_service(health)
        .add_service(builder().build_v1()?)
        .add_service(builder().build_v1alpha()?);
    // Nagle off on every accepted socket: `Server::tcp_nodelay` applies only to listeners
    // tonic binds itself, and with Nagle on a small trailing frame waits for the peer's
    // delayed ACK (~40 ms: the weights broadcast's tail).
    let nodelay = TCP_NODELAY.load(std::sync::atomic::Ordering::SeqCst);
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(nodelay));
    let drain = shutdown.clone();
    let mut builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .max_concurrent_streams(guard.streams_per_connection);
    if let Some(tls) = guard.transport.server_config() {
        builder = builder
            .tls_config(tls)
            .map_err(|e| ServeError::Tls(e.to_string()))?;
    }
    let authz = AuthzLayer::new(S::NAME, guard.transport.is_tls(), guard.rules, guard.calls);
    let server = builder
        .layer(authz)
        .add_routes(routes)
        .serve_with_incoming_shutdown(incoming, async move { drain.cancelled().await });
    tokio::pin!(server);
    tokio::select! {
        r = &mut server => r?,
        _ = shutdown.cancelled() => {
            // Streams that never end on their own (weights, sessions) watch the same token;
            // whatever is still running after the deadline is dropped.
            match tokio::time::timeout(DRAIN_DEADLINE, &mut server).await {
                Ok(r) => r?,
                Err(_) => tracing::warn!("drain deadline passed; dropping open calls"),
            }
        }
    }
    Ok(())
}
