//! Logs and metrics: tracing to stderr as text or JSON, a Prometheus `/metrics` endpoint,
//! and the HTTP(S) serving other pages (the coordinator's dashboard) share.

use std::net::SocketAddr;
use std::sync::Arc;

use prometheus_client::registry::Registry;
use tokio_util::sync::CancellationToken;

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

impl std::str::FromStr for LogFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "text" => Ok(Self::Text),
            "json" => Ok(Self::Json),
            o => Err(format!("unknown log format `{o}` (text or json)")),
        }
    }
}

/// Installs the global tracing subscriber (`RUST_LOG` filters, default `info`). Later calls
/// in the same process are no-ops, so embedded servers can share one.
pub fn init_logs(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Text => b.try_init(),
        LogFormat::Json => b.json().try_init(),
    };
}

/// The `/metrics` route: `registry` as Prometheus text.
pub fn metrics_router(registry: Arc<Registry>) -> axum::Router {
    use axum::routing::get;
    axum::Router::new().route(
        "/metrics",
        get(move || {
            let r = Arc::clone(&registry);
            async move {
                let mut s = String::new();
                match prometheus_client::encoding::text::encode(&mut s, &r) {
                    Ok(()) => (
                        [(
                            "content-type",
                            "application/openmetrics-text; version=1.0.0; charset=utf-8",
                        )],
                        s,
                    ),
                    Err(e) => (
                        [("content-type", "text/plain")],
                        format!("# encode error {e}"),
                    ),
                }
            }
        }),
    )
}

/// Serves `registry` as Prometheus text at `http://addr/metrics` until `shutdown`; returns the
/// bound address (port 0 picks one).
pub async fn serve_metrics(
    addr: SocketAddr,
    registry: Arc<Registry>,
    shutdown: CancellationToken,
) -> std::io::Result<SocketAddr> {
    serve_http(addr, metrics_router(registry), shutdown).await
}

/// Serves `app` in plaintext HTTP on `addr` until `shutdown`; returns the bound address.
pub async fn serve_http(
    addr: SocketAddr,
    app: axum::Router,
    shutdown: CancellationToken,
) -> std::io::Result<SocketAddr> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    tokio::spawn(async move {
        let r = axum::serve(listener, app)
            .with_graceful_shutdown(async move { shutdown.cancelled().await })
            .await;
        if let Err(e) = r {
            tracing::warn!(error = %e, "HTTP endpoint stopped");
        }
    });
    Ok(bound)
}

/// Serves `app` over mutual TLS to operators only (see [`crate::https`]) on `addr` until
/// `shutdown`; returns the bound address.
pub async fn serve_operators(
    addr: SocketAddr,
    app: axum::Router,
    files: &crate::tls::TlsFiles,
    shutdown: CancellationToken,
) -> Result<SocketAddr, String> {
    use axum::serve::Listener;
    let listener = crate::https::bind_operators(addr, files, shutdown.clone()).await?;
    let bound = listener.local_addr().map_err(|e| e.to_string())?;
    tokio::spawn(async move {
        let r = axum::serve(listener, app)
            .with_graceful_shutdown(async move { shutdown.cancelled().await })
            .await;
        if let Err(e) = r {
            tracing::warn!(error = %e, "HTTPS endpoint stopped");
        }
    });
    Ok(bound)
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn terminated() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
