//! An HTTP router served to operators only, over mutual TLS with the process's own
//! certificate and CA (docs/security.md#the-dashboard): a connection whose client certificate
//! the CA did not sign, or that names anyone but an operator (of the platform or of a
//! company), is closed after the handshake and never reaches a handler.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio_rustls::TlsAcceptor;
use tokio_rustls::server::TlsStream;
use tokio_util::sync::CancellationToken;

use crate::identity::Identity;
use crate::tls::{TlsFiles, identity_of_der};

/// Handshakes in progress at once, at most; more connections wait in the kernel's backlog.
const HANDSHAKES: usize = 64;
/// A handshake that takes longer is dropped.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// The rustls server side: own certificate, and a client certificate from the CA required.
pub fn server_config(files: &TlsFiles) -> Result<rustls::ServerConfig, String> {
    config(files, false)
}

/// As [`server_config`], with the client certificate optional at the handshake, as on the
/// gRPC ports (the authorization layer refuses calls without one; health needs none).
pub fn grpc_server_config(files: &TlsFiles) -> Result<rustls::ServerConfig, String> {
    config(files, true)
}

fn config(files: &TlsFiles, client_optional: bool) -> Result<rustls::ServerConfig, String> {
    let provider = ring_provider();
    let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(
        Arc::new(ca_roots(files)?),
        Arc::clone(&provider),
    );
    let verifier = if client_optional {
        verifier.allow_unauthenticated()
    } else {
        verifier
    }
    .build()
    .map_err(|e| format!("client verifier: {e}"))?;
    let (certs, key) = own_chain(files)?;
    rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_client_cert_verifier(verifier)
        .with_single_cert(certs, key)
        .map_err(|e| format!("cert.pem/key.pem: {e}"))
}

/// ring, as tonic's TLS in every skysep process (its lack of post-quantum key exchange is
/// why rustls deprecates the constructor; the gRPC ports have the same provider).
pub(crate) fn ring_provider() -> Arc<rustls::crypto::CryptoProvider> {
    #[allow(deprecated)]
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The CA certificates of `files`, as rustls roots.
pub(crate) fn ca_roots(files: &TlsFiles) -> Result<rustls::RootCertStore, String> {
    let mut roots = rustls::RootCertStore::empty();
    for c in CertificateDer::pem_slice_iter(&files.ca_pem) {
        roots
            .add(c.map_err(|e| format!("ca.pem: {e}"))?)
            .map_err(|e| format!("ca.pem: {e}"))?;
    }
    Ok(roots)
}

/// This process's certificate chain and key.
pub(crate) fn own_chain(
    files: &TlsFiles,
) -> Result<(Vec<CertificateDer<'static>>, PrivateKeyDer<'static>), String> {
    let certs = CertificateDer::pem_slice_iter(&files.cert_pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("cert.pem: {e}"))?;
    let key = PrivateKeyDer::from_pem_slice(&files.key_pem).map_err(|e| format!("key.pem: {e}"))?;
    Ok((certs, key))
}

/// Where [`accept_tls`] takes connections from.
pub(crate) trait Listener: Send + Sync + 'static {
    /// An accepted connection, before its handshake.
    type Io: Send + 'static;
    /// Whom it came from, for logs.
    type Addr: std::fmt::Display + Send + Sync + 'static;
    /// The next connection.
    fn accept(&self) -> impl Future<Output = std::io::Result<(Self::Io, Self::Addr)>> + Send;
}

/// A TCP listener, and whether its accepted sockets turn Nagle off.
pub(crate) struct Tcp {
    pub(crate) listener: TcpListener,
    pub(crate) nodelay: bool,
}

impl Listener for Tcp {
    type Io = TcpStream;
    type Addr = SocketAddr;

    async fn accept(&self) -> std::io::Result<(TcpStream, SocketAddr)> {
        let (sock, peer) = self.listener.accept().await?;
        let _ = sock.set_nodelay(self.nodelay);
        Ok((sock, peer))
    }
}

/// Accepts connections on `listener` until `shutdown` and hands each to `on_conn` with a
/// handshake permit, which the connection drops once its handshake is over: at most
/// [`HANDSHAKES`] connections hold one at once, and more wait in the kernel's backlog. `what`
/// names the listener in logs.
pub(crate) fn accept_permitted<L, F>(
    listener: L,
    what: &'static str,
    shutdown: CancellationToken,
    mut on_conn: F,
) where
    L: Listener,
    F: FnMut(L::Io, L::Addr, OwnedSemaphorePermit) + Send + 'static,
{
    let permits = Arc::new(Semaphore::new(HANDSHAKES));
    tokio::spawn(async move {
        loop {
            let permit = tokio::select! {
                p = Arc::clone(&permits).acquire_owned() => match p {
                    Ok(p) => p,
                    Err(_) => return,
                },
                _ = shutdown.cancelled() => return,
            };
            let (sock, peer) = tokio::select! {
                r = listener.accept() => match r {
                    Ok(c) => c,
                    Err(e) => {
                        // Out of descriptors and the like: the open connections go on.
                        tracing::debug!(error = %e, "{what}: accept failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                },
                _ = shutdown.cancelled() => return,
            };
            on_conn(sock, peer, permit);
        }
    });
}

/// The TLS handshake of `sock` from `peer`, within [`HANDSHAKE_TIMEOUT`]; `None` (logged) if
/// it failed or took too long.
pub(crate) async fn handshake<IO>(
    acceptor: &TlsAcceptor,
    sock: IO,
    what: &str,
    peer: &impl std::fmt::Display,
) -> Option<TlsStream<IO>>
where
    IO: AsyncRead + AsyncWrite + Unpin,
{
    match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(sock)).await {
        Ok(Ok(s)) => Some(s),
        Ok(Err(e)) => {
            tracing::info!(%peer, error = %e, "{what}: TLS handshake refused");
            None
        }
        Err(_) => None,
    }
}

/// Accepts connections on `listener` until `shutdown` and hands each to `on_stream` after its
/// TLS handshake, in its own task ([`accept_permitted`], [`handshake`]).
pub(crate) fn accept_tls<L, F, Fut>(
    listener: L,
    acceptor: TlsAcceptor,
    what: &'static str,
    shutdown: CancellationToken,
    on_stream: F,
) where
    L: Listener,
    L::Io: AsyncRead + AsyncWrite + Unpin,
    F: Fn(TlsStream<L::Io>, L::Addr) -> Fut + Clone + Send + 'static,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    accept_permitted(listener, what, shutdown, move |sock, peer, permit| {
        let (acceptor, on_stream) = (acceptor.clone(), on_stream.clone());
        tokio::spawn(async move {
            let Some(stream) = handshake(&acceptor, sock, what, &peer).await else {
                return;
            };
            drop(permit);
            on_stream(stream, peer).await;
        });
    });
}

/// Whom a finished handshake authenticated, if an operator.
fn operator_of(stream: &TlsStream<TcpStream>) -> Result<Identity, String> {
    let der = stream
        .get_ref()
        .1
        .peer_certificates()
        .and_then(|c| c.first())
        .ok_or("no client certificate")?;
    let id = identity_of_der(der.as_ref())?;
    match id {
        Identity::Operator { .. } => Ok(id),
        other => Err(format!("{other} is not an operator")),
    }
}

/// Accepted, authenticated operator connections, for `axum::serve`.
pub struct OperatorListener {
    rx: mpsc::Receiver<(TlsStream<TcpStream>, SocketAddr)>,
    local: SocketAddr,
}

impl axum::serve::Listener for OperatorListener {
    type Io = TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.rx.recv().await {
            Some(c) => c,
            // The acceptor stopped (shutdown): nothing more will come.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}

/// Binds `addr` and hands operators' connections to the returned listener until `shutdown`.
pub async fn bind_operators(
    addr: SocketAddr,
    files: &TlsFiles,
    shutdown: CancellationToken,
) -> Result<OperatorListener, String> {
    let acceptor = TlsAcceptor::from(Arc::new(server_config(files)?));
    let tcp = TcpListener::bind(addr)
        .await
        .map_err(|e| format!("bind {addr}: {e}"))?;
    let local = tcp.local_addr().map_err(|e| e.to_string())?;
    let (tx, rx) = mpsc::channel(HANDSHAKES);
    accept_tls(
        Tcp {
            listener: tcp,
            nodelay: true,
        },
        acceptor,
        "dashboard",
        shutdown,
        move |stream, peer| {
            let tx = tx.clone();
            async move {
                match operator_of(&stream) {
                    Ok(_) => {
                        let _ = tx.send((stream, peer)).await;
                    }
                    Err(why) => {
                        tracing::info!(%peer, %why, "dashboard: connection refused (operators only)");
                    }
                }
            }
        },
    );
    Ok(OperatorListener { rx, local })
}
