//! An HTTP router served to operators only, over mutual TLS with the process's own
//! certificate and CA (docs/security.md#the-dashboard): a connection whose client certificate
//! the CA did not sign, or that names anyone but an operator (of the platform or of a
//! company), is closed after the handshake and never reaches a handler.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, mpsc};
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
    // ring, as tonic's TLS in every skysep process (its lack of post-quantum key exchange is
    // why rustls deprecates the constructor; the gRPC ports have the same provider).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut roots = rustls::RootCertStore::empty();
    for c in CertificateDer::pem_slice_iter(&files.ca_pem) {
        roots
            .add(c.map_err(|e| format!("ca.pem: {e}"))?)
            .map_err(|e| format!("ca.pem: {e}"))?;
    }
    let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(
        Arc::new(roots),
        Arc::clone(&provider),
    );
    let verifier = if client_optional {
        verifier.allow_unauthenticated()
    } else {
        verifier
    }
    .build()
    .map_err(|e| format!("client verifier: {e}"))?;
    let certs = CertificateDer::pem_slice_iter(&files.cert_pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("cert.pem: {e}"))?;
    let key = PrivateKeyDer::from_pem_slice(&files.key_pem).map_err(|e| format!("key.pem: {e}"))?;
    rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_client_cert_verifier(verifier)
        .with_single_cert(certs, key)
        .map_err(|e| format!("cert.pem/key.pem: {e}"))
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
                r = tcp.accept() => match r {
                    Ok(c) => c,
                    Err(e) => {
                        tracing::debug!(error = %e, "dashboard accept failed");
                        continue;
                    }
                },
                _ = shutdown.cancelled() => return,
            };
            let acceptor = acceptor.clone();
            let tx = tx.clone();
            tokio::spawn(async move {
                let _permit = permit;
                let stream =
                    match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(sock)).await {
                        Ok(Ok(s)) => s,
                        Ok(Err(e)) => {
                            tracing::info!(%peer, error = %e, "dashboard: TLS handshake refused");
                            return;
                        }
                        Err(_) => return,
                    };
                match operator_of(&stream) {
                    Ok(_) => {
                        let _ = tx.send((stream, peer)).await;
                    }
                    Err(why) => {
                        tracing::info!(%peer, %why, "dashboard: connection refused (operators only)");
                    }
                }
            });
        }
    });
    Ok(OperatorListener { rx, local })
}
