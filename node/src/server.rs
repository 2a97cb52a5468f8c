//! Serving a gRPC service the skysep way: on a bound listener (so tests can use port 0), with
//! gRPC health and reflection beside it, mutual TLS and the authorization layer in front of
//! it, bounded streams per connection, and a drain deadline at shutdown. A server may serve a
//! protocol beside gRPC on the same TLS port, picked by ALPN ([`SideProtocol`]: the learner's
//! Act connection), and that protocol alone on a Unix socket for clients on its host; TLS then
//! ends here rather than in tonic.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use futures::future::BoxFuture;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::{TcpListener, TcpStream, UnixListener};
use tokio::sync::mpsc;
use tokio_rustls::server::TlsStream;
use tokio_util::sync::CancellationToken;
use tonic::server::NamedService;
use tonic::service::Routes;
use tonic::transport::server::TcpIncoming;

use crate::authz::{AuthzLayer, CallLimits, Rules};
use crate::identity::Peer;
use crate::tls::{TlsFiles, Transport};

/// A [`SideProtocol`] connection after its TLS handshake, over TCP or a Unix socket.
pub trait SideIo: AsyncRead + AsyncWrite + Unpin + Send {}

impl<T: AsyncRead + AsyncWrite + Unpin + Send> SideIo for T {}

/// Which listener a [`SideProtocol`] connection came in on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SideListener {
    /// The server's TCP port, beside gRPC.
    Port,
    /// The Unix socket ([`Guard::side_socket`]).
    Socket,
}

/// Serves one connection of a [`SideProtocol`]: the stream after its handshake, whom the
/// protocol's rule admitted (or the refusal, for the protocol to say in its own terms before
/// it closes), and where it came in.
pub type SideServe = Arc<
    dyn Fn(Box<dyn SideIo>, Result<Peer, tonic::Status>, SideListener) -> BoxFuture<'static, ()>
        + Send
        + Sync,
>;

/// A protocol served beside gRPC on the same TLS port, chosen by the client's ALPN (the
/// learner's Act connection, [`crate::act_wire`]). Its connections are authorized by the rule
/// of one gRPC path and counted against the caller's open calls as long as they last.
pub struct SideProtocol {
    /// The ALPN protocol name that selects it.
    pub alpn: &'static [u8],
    /// The gRPC path whose rule admits its callers.
    pub path: &'static str,
    /// Serves one connection; it must end on the server's shutdown by itself.
    pub serve: SideServe,
}

impl std::fmt::Debug for SideProtocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SideProtocol")
            .field("alpn", &String::from_utf8_lossy(self.alpn))
            .field("path", &self.path)
            .finish()
    }
}

/// Handshaken HTTP/2 connections waiting for tonic to take them.
const HANDSHAKES: usize = 64;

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
    /// A protocol beside gRPC on the same port, chosen by ALPN (TLS only; ignored under
    /// plaintext).
    pub side: Option<SideProtocol>,
    /// A Unix socket that serves `side` alone, over the same TLS, to clients on this host
    /// (ignored without `side` or under plaintext).
    pub side_socket: Option<UnixListener>,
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
            side: None,
            side_socket: None,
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
    let drain = shutdown.clone();
    let builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .max_concurrent_streams(guard.streams_per_connection);
    let authz = AuthzLayer::new(S::NAME, guard.transport.is_tls(), guard.rules, guard.calls);
    let stop = async move { drain.cancelled().await };
    let server: BoxFuture<'static, Result<(), tonic::transport::Error>> =
        match (&guard.transport, guard.side) {
            // TLS ends here, not in tonic, so that ALPN can pick the side protocol.
            (Transport::Tls(files), Some(side)) => {
                let incoming = accept_tls(
                    listener,
                    guard.side_socket,
                    files,
                    nodelay,
                    side,
                    authz.clone(),
                    shutdown.clone(),
                )
                .map_err(ServeError::Tls)?;
                Box::pin(
                    builder
                        .layer(authz)
                        .add_routes(routes)
                        .serve_with_incoming_shutdown(incoming, stop),
                )
            }
            (transport, _) => {
                let mut builder = builder;
                if let Some(tls) = transport.server_config() {
                    builder = builder
                        .tls_config(tls)
                        .map_err(|e| ServeError::Tls(e.to_string()))?;
                }
                let incoming = TcpIncoming::from(listener).with_nodelay(Some(nodelay));
                Box::pin(
                    builder
                        .layer(authz)
                        .add_routes(routes)
                        .serve_with_incoming_shutdown(incoming, stop),
                )
            }
        };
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

/// Accepts TLS connections on `listener` until `shutdown` (handshakes bounded as on the
/// dashboard's port, [`crate::https::accept_tls`]): those that negotiated `side`'s ALPN are
/// authorized by its rule and served by it, the rest (HTTP/2) are handed to tonic through the
/// returned stream. `socket`, if any, serves `side` alone.
fn accept_tls(
    listener: TcpListener,
    socket: Option<UnixListener>,
    files: &TlsFiles,
    nodelay: bool,
    side: SideProtocol,
    authz: AuthzLayer,
    shutdown: CancellationToken,
) -> Result<
    impl futures::Stream<Item = Result<TlsStream<TcpStream>, std::io::Error>> + Send + 'static,
    String,
> {
    let mut config = crate::https::grpc_server_config(files)?;
    config.alpn_protocols = vec![side.alpn.to_vec()];
    let only_side = tokio_rustls::TlsAcceptor::from(Arc::new(config.clone()));
    config.alpn_protocols.insert(0, b"h2".to_vec());
    let acceptor = tokio_rustls::TlsAcceptor::from(Arc::new(config));
    let side = Arc::new(side);
    if let Some(socket) = socket {
        accept_side_socket(
            socket,
            only_side,
            Arc::clone(&side),
            authz.clone(),
            shutdown.clone(),
        );
    }
    let (tx, rx) = mpsc::channel(HANDSHAKES);
    crate::https::accept_tls(
        crate::https::Tcp { listener, nodelay },
        acceptor,
        "gRPC port",
        shutdown,
        move |stream, _peer| {
            let (tx, side, authz) = (tx.clone(), Arc::clone(&side), authz.clone());
            async move {
                if stream.get_ref().1.alpn_protocol() == Some(side.alpn) {
                    serve_side(stream, &side, &authz, SideListener::Port).await;
                } else {
                    let _ = tx.send(Ok(stream)).await;
                }
            }
        },
    );
    Ok(tokio_stream::wrappers::ReceiverStream::new(rx))
}

/// The Act socket's connections leave the server's runtime before their handshake: they are
/// served on threads of their own.
impl crate::https::Listener for UnixListener {
    type Io = std::os::unix::net::UnixStream;
    type Addr = &'static str;

    async fn accept(&self) -> std::io::Result<(Self::Io, &'static str)> {
        let (sock, _) = UnixListener::accept(self).await?;
        Ok((sock.into_std()?, "a local process"))
    }
}

/// Accepts `side`'s Unix socket until `shutdown` (handshakes bounded as on the port). Each
/// connection gets a thread of its own, with a single-threaded runtime, from its TLS handshake
/// on: the kernel wakes that thread when a request arrives, so it is not queued behind the
/// server's other tasks (docs/privacy.md#the-act-socket).
fn accept_side_socket(
    socket: UnixListener,
    acceptor: tokio_rustls::TlsAcceptor,
    side: Arc<SideProtocol>,
    authz: AuthzLayer,
    shutdown: CancellationToken,
) {
    const WHAT: &str = "Act socket";
    crate::https::accept_permitted(socket, WHAT, shutdown, move |sock, peer, permit| {
        let (acceptor, side, authz) = (acceptor.clone(), Arc::clone(&side), authz.clone());
        let serve = move || {
            let rt = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    tracing::warn!(error = %e, "{WHAT}: no runtime for a connection");
                    return;
                }
            };
            rt.block_on(async move {
                let Ok(sock) = tokio::net::UnixStream::from_std(sock) else {
                    return;
                };
                let Some(stream) = crate::https::handshake(&acceptor, sock, WHAT, &peer).await
                else {
                    return;
                };
                drop(permit);
                // A client that asked for no protocol got none: it is not ours.
                if stream.get_ref().1.alpn_protocol() == Some(side.alpn) {
                    serve_side(stream, &side, &authz, SideListener::Socket).await;
                }
            });
        };
        if let Err(e) = std::thread::Builder::new()
            .name("act-socket".into())
            .spawn(serve)
        {
            tracing::warn!(error = %e, "{WHAT}: no thread for a connection");
        }
    });
}

/// Serves one handshaken connection of `side`: admitted by its rule, and counted as an open
/// call of its caller while it lasts.
async fn serve_side<S: SideIo + 'static>(
    stream: tokio_rustls::server::TlsStream<S>,
    side: &SideProtocol,
    authz: &AuthzLayer,
    on: SideListener,
) {
    let (peer, open) = match authz.admit_certs(side.path, stream.get_ref().1.peer_certificates()) {
        Ok((p, open)) => (Ok(p), open),
        Err(st) => (Err(st), None),
    };
    (side.serve)(Box::new(stream), peer, on).await;
    drop(open);
}
