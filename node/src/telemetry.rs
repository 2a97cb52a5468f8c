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
    spawn_http(listener, app, shutdown);
    Ok(bound)
}

/// Serves `app` on `listener` in a task of its own until `shutdown`.
fn spawn_http(listener: tokio::net::TcpListener, app: axum::Router, shutdown: CancellationToken) {
    tokio::spawn(async move {
        let r = axum::serve(listener, app)
            .with_graceful_shutdown(async move { shutdown.cancelled().await })
            .await;
        if let Err(e) = r {
            tracing::warn!(error = %e, "HTTP endpoint stopped");
        }
    });
}

/// A fresh per-run token: 32 random bytes from the system's CSPRNG, hex.
pub fn new_token() -> Result<String, String> {
    let rng = ring::rand::SystemRandom::new();
    let bytes: [u8; 32] = ring::rand::generate(&rng)
        .map_err(|_| "no system randomness for the dashboard token".to_string())?
        .expose();
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Who may read a token-guarded HTTP endpoint: requests that carry the token as `?token=`,
/// as `Authorization: Bearer`, or in the cookie a `?token=` visit sets.
#[derive(Debug)]
struct TokenGate {
    token: String,
    /// Named after the port: browsers share cookies across a host's ports, and two runs on
    /// one machine must not overwrite each other's.
    cookie: String,
}

/// Equal in time independent of where `a` and `b` differ (a token is a secret).
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl TokenGate {
    /// The token the request offers in its query, if any.
    fn query_token<'a>(&self, req: &'a axum::extract::Request) -> Option<&'a str> {
        req.uri()
            .query()?
            .split('&')
            .find_map(|kv| kv.strip_prefix("token="))
    }

    /// True when the header or cookie carries the token.
    fn header_or_cookie(&self, req: &axum::extract::Request) -> bool {
        let h = req.headers();
        let bearer = h
            .get_all(http::header::AUTHORIZATION)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .filter_map(|v| v.strip_prefix("Bearer "))
            .any(|t| same_secret(t.trim().as_bytes(), self.token.as_bytes()));
        let prefix = format!("{}=", self.cookie);
        let cookie = h
            .get_all(http::header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .filter_map(|kv| kv.trim().strip_prefix(prefix.as_str()))
            .any(|t| same_secret(t.as_bytes(), self.token.as_bytes()));
        bearer || cookie
    }
}

async fn token_gate(
    axum::extract::State(gate): axum::extract::State<Arc<TokenGate>>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    let from_query = gate
        .query_token(&req)
        .is_some_and(|t| same_secret(t.as_bytes(), gate.token.as_bytes()));
    if !from_query && !gate.header_or_cookie(&req) {
        return (
            http::StatusCode::UNAUTHORIZED,
            "this endpoint needs its run's token: open the URL (with ?token=...) that the run logged\n",
        )
            .into_response();
    }
    let mut resp = next.run(req).await;
    if from_query {
        // The page's own requests (relative `fetch`es) then carry the cookie.
        let c = format!(
            "{}={}; Path=/; HttpOnly; SameSite=Strict",
            gate.cookie, gate.token
        );
        if let Ok(v) = http::HeaderValue::from_str(&c) {
            resp.headers_mut().append(http::header::SET_COOKIE, v);
        }
    }
    resp
}

/// Serves `app` in plaintext HTTP on `addr` until `shutdown`, answering only requests that
/// carry `token` (else 401, before any handler runs); returns the bound address. For
/// loopback endpoints a machine's other users can reach (docs/security.md#the-embedded-run).
pub async fn serve_http_with_token(
    addr: SocketAddr,
    app: axum::Router,
    token: String,
    shutdown: CancellationToken,
) -> std::io::Result<SocketAddr> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    let gate = Arc::new(TokenGate {
        token,
        cookie: format!("skysep-token-{}", bound.port()),
    });
    let app = app.layer(axum::middleware::from_fn_with_state(gate, token_gate));
    spawn_http(listener, app, shutdown);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// One HTTP/1.1 GET with `headers`, off the runtime: the status and the response's head.
    async fn get(addr: SocketAddr, path: &str, headers: &str) -> (u16, String) {
        let req =
            format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\n{headers}Connection: close\r\n\r\n");
        tokio::task::spawn_blocking(move || {
            use std::io::{Read, Write};
            let mut s = std::net::TcpStream::connect(addr).unwrap();
            s.write_all(req.as_bytes()).unwrap();
            let mut out = String::new();
            s.read_to_string(&mut out).unwrap();
            let code = out
                .split_whitespace()
                .nth(1)
                .and_then(|c| c.parse().ok())
                .unwrap_or(0);
            (code, out)
        })
        .await
        .unwrap()
    }

    #[tokio::test]
    async fn a_token_guarded_endpoint_answers_only_requests_that_carry_the_token() {
        let stop = CancellationToken::new();
        let _stop = stop.clone().drop_guard();
        let token = new_token().unwrap();
        assert_eq!(token.len(), 64);
        assert_ne!(token, new_token().unwrap(), "a fresh token per run");
        let app = axum::Router::new().route("/x", axum::routing::get(|| async { "secret" }));
        let addr = serve_http_with_token(
            SocketAddr::from(([127, 0, 0, 1], 0)),
            app,
            token.clone(),
            stop.clone(),
        )
        .await
        .unwrap();
        let cookie = format!("skysep-token-{}", addr.port());
        let wrong = "0".repeat(64);
        for (path, headers) in [
            ("/x".to_string(), String::new()),
            (format!("/x?token={wrong}"), String::new()),
            (format!("/x?token={}", &token[..63]), String::new()),
            ("/x".into(), format!("Authorization: Bearer {wrong}\r\n")),
            ("/x".into(), format!("Cookie: {cookie}={wrong}\r\n")),
            // Another run's cookie (another port) is not this run's.
            ("/x".into(), format!("Cookie: skysep-token-1={token}\r\n")),
            ("/nothing".into(), String::new()),
        ] {
            let (code, resp) = get(addr, &path, &headers).await;
            assert_eq!(code, 401, "{path} {headers}: {resp}");
            assert!(!resp.contains("secret"));
        }
        let (code, resp) = get(addr, &format!("/x?token={token}"), "").await;
        assert_eq!(code, 200, "{resp}");
        assert!(resp.contains("secret"));
        assert!(
            resp.contains(&format!(
                "{cookie}={token}; Path=/; HttpOnly; SameSite=Strict"
            )),
            "a visit with the token sets the cookie the page's own requests carry: {resp}"
        );
        for headers in [
            format!("Authorization: Bearer {token}\r\n"),
            format!("Cookie: other=1; {cookie}={token}\r\n"),
        ] {
            let (code, resp) = get(addr, "/x", &headers).await;
            assert_eq!(code, 200, "{headers}: {resp}");
            assert!(!resp.contains("set-cookie"), "{resp}");
        }
    }
}
