//! The Act connection's wire (docs/privacy.md#the-act-connection): `Act` without HTTP/2, for
//! the round trip a private company pays every decision step. A TLS connection to the
//! learner's gRPC port that negotiates the ALPN protocol [`ALPN`] carries length-prefixed
//! protobuf messages: each a 4-byte big-endian length, then that many bytes. Same certificates,
//! same authorization rule and the same messages as the `Act` stream; what it saves is
//! HTTP/2's framing, flow control and per-message tasks on both sides. A learner may also serve
//! it on a Unix socket, which an actor on the same host dials instead of TCP: the same TLS on
//! a cheaper kernel path.

use std::sync::Arc;

use rustls::pki_types::ServerName;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpStream, UnixStream};

use crate::identity::Identity;
use crate::server::SideIo;
use crate::tls::TlsFiles;

/// The ALPN protocol name of the Act connection.
pub const ALPN: &[u8] = b"skysep-act/1";

/// The gRPC path whose authorization rule admits an Act connection.
pub const ACT_PATH: &str = "/skysep.v1.Learner/Act";

/// Why a frame could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The length prefix is over the limit: the connection is not read further.
    #[error("a frame of {len} bytes is over the limit of {max} bytes")]
    TooLong {
        /// The length announced.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The connection failed or ended inside a frame.
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Reads one frame into `buf` (its previous content replaced); `false` at a clean end of the
/// connection before a frame's first byte. A length over `max` is refused before anything of
/// the body is read or allocated.
pub async fn read_frame<R: AsyncRead + Unpin>(
    r: &mut R,
    max: usize,
    buf: &mut Vec<u8>,
) -> Result<bool, FrameError> {
    let mut len = [0u8; 4];
    let first = r.read(&mut len).await?;
    if first == 0 {
        return Ok(false);
    }
    r.read_exact(&mut len[first..]).await?;
    let len = u32::from_be_bytes(len) as usize;
    if len > max {
        return Err(FrameError::TooLong { len, max });
    }
    buf.clear();
    buf.resize(len, 0);
    r.read_exact(buf).await?;
    Ok(true)
}

/// Writes `msg` as one frame and flushes it (TLS records are written at the flush).
pub async fn write_frame<W: AsyncWrite + Unpin>(
    w: &mut W,
    msg: &impl prost::Message,
    buf: &mut Vec<u8>,
) -> std::io::Result<()> {
    let len = u32::try_from(msg.encoded_len())
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidInput, "message over 4 GiB"))?;
    buf.clear();
    buf.reserve(4 + len as usize);
    buf.extend_from_slice(&len.to_be_bytes());
    msg.encode(buf)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    w.write_all(buf).await?;
    w.flush().await
}

/// The client side of an Act connection: the CA checks the learner's certificate, ours is
/// offered, and only [`ALPN`] is asked for (a learner that does not speak it refuses the
/// handshake, and the actor uses the `Act` stream instead).
pub fn client_config(files: &TlsFiles) -> Result<rustls::ClientConfig, String> {
    let (certs, key) = crate::https::own_chain(files)?;
    let mut c = rustls::ClientConfig::builder_with_provider(crate::https::ring_provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_root_certificates(crate::https::ca_roots(files)?)
        .with_client_auth_cert(certs, key)
        .map_err(|e| format!("cert.pem/key.pem: {e}"))?;
    c.alpn_protocols = vec![ALPN.to_vec()];
    Ok(c)
}

/// An actor's end of an Act connection, over TCP or the learner's Unix socket.
pub type ActConnection = tokio_rustls::client::TlsStream<Box<dyn SideIo>>;

/// The longest Unix socket path the kernel takes (`sun_path` is 108 bytes with its NUL).
pub const MAX_SOCKET_PATH: usize = 107;

/// Why a Unix socket path cannot be one: it must be absolute, at most [`MAX_SOCKET_PATH`]
/// bytes and free of control characters. The coordinator checks what a learner advertises,
/// and an actor what an assignment says, with this.
pub fn check_socket_path(path: &str) -> Result<(), String> {
    if !path.starts_with('/') {
        return Err(format!("`{path}` is not an absolute path"));
    }
    if path.len() > MAX_SOCKET_PATH {
        return Err(format!(
            "{} bytes, over the {MAX_SOCKET_PATH} a Unix socket path may have",
            path.len()
        ));
    }
    if path.chars().any(char::is_control) {
        return Err("a control character in the path".into());
    }
    Ok(())
}

/// Dials an Act connection to the learner at `addr` (`https://host:port`) whose certificate
/// must be `server`'s; `None` when that learner does not speak it (it refused the ALPN
/// protocol), so the caller uses the `Act` stream instead. With `socket` (the learner's Unix
/// socket) it is tried first; where it cannot be reached or is not that learner's (another
/// host, a learner since restarted), TCP is used.
pub async fn connect(
    files: &TlsFiles,
    addr: &str,
    server: &Identity,
    socket: Option<&str>,
) -> Result<Option<ActConnection>, String> {
    let hostport = addr
        .strip_prefix("https://")
        .or_else(|| addr.strip_prefix("http://"))
        .unwrap_or(addr)
        .trim_end_matches('/');
    let name = server.server_name().unwrap_or_else(|| server.uri());
    let name =
        ServerName::try_from(name.clone()).map_err(|e| format!("server name `{name}`: {e}"))?;
    let connector = tokio_rustls::TlsConnector::from(Arc::new(client_config(files)?));
    if let Some(path) = socket {
        match UnixStream::connect(path).await {
            Ok(u) => match connector
                .connect(name.clone(), Box::new(u) as Box<dyn SideIo>)
                .await
            {
                Ok(c) if c.get_ref().1.alpn_protocol() == Some(ALPN) => return Ok(Some(c)),
                Ok(_) => tracing::debug!(path, "Act socket: no Act protocol; using TCP"),
                Err(e) => {
                    tracing::debug!(path, error = %e, "Act socket: handshake failed; using TCP")
                }
            },
            Err(e) => tracing::debug!(path, error = %e, "Act socket unreachable; using TCP"),
        }
    }
    let tcp = TcpStream::connect(hostport)
        .await
        .map_err(|e| format!("connect {hostport}: {e}"))?;
    tcp.set_nodelay(true)
        .map_err(|e| format!("connect {hostport}: {e}"))?;
    match connector
        .connect(name, Box::new(tcp) as Box<dyn SideIo>)
        .await
    {
        Ok(c) if c.get_ref().1.alpn_protocol() == Some(ALPN) => Ok(Some(c)),
        Ok(_) => Ok(None),
        Err(e) => match e.get_ref().and_then(|e| e.downcast_ref::<rustls::Error>()) {
            Some(rustls::Error::AlertReceived(rustls::AlertDescription::NoApplicationProtocol)) => {
                Ok(None)
            }
            _ => Err(format!("TLS to {hostport}: {e}")),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_frame_reads_back_as_written_and_a_clean_end_is_not_an_error() {
        let (mut a, mut b) = tokio::io::duplex(64);
        let msg = skysep_proto::v1::ActEnd {
            code: 4,
            message: "idle".repeat(40),
        };
        let w = tokio::spawn(async move {
            let mut buf = Vec::new();
            write_frame(&mut a, &msg, &mut buf).await.unwrap();
            write_frame(&mut a, &msg, &mut buf).await.unwrap();
            msg
        });
        let mut buf = Vec::new();
        for _ in 0..2 {
            assert!(read_frame(&mut b, 1 << 20, &mut buf).await.unwrap());
            let got = <skysep_proto::v1::ActEnd as prost::Message>::decode(&buf[..]).unwrap();
            assert_eq!(got.message.len(), 160);
        }
        let msg = w.await.unwrap();
        assert_eq!(msg.code, 4);
        assert!(
            !read_frame(&mut b, 1 << 20, &mut buf).await.unwrap(),
            "the writer is gone between frames: a clean end"
        );
    }

    #[tokio::test]
    async fn a_length_over_the_limit_is_refused_before_its_body_is_read() {
        let (mut a, mut b) = tokio::io::duplex(64);
        // Announces 4 GiB - 1 and sends nothing more: refused at once, nothing allocated.
        a.write_all(&u32::MAX.to_be_bytes()).await.unwrap();
        let mut buf = Vec::new();
        match read_frame(&mut b, 1000, &mut buf).await {
            Err(FrameError::TooLong { len, max }) => {
                assert_eq!((len, max), (u32::MAX as usize, 1000));
            }
            other => panic!("expected TooLong, got {other:?}"),
        }
        assert!(buf.capacity() < 1000);
        // Cut inside a frame: an error, not a clean end.
        a.write_all(&[0, 0, 0, 9, 1, 2]).await.unwrap();
        drop(a);
        assert!(matches!(
            read_frame(&mut b, 1000, &mut buf).await,
            Err(FrameError::Io(_))
        ));
    }

    #[test]
    fn a_socket_path_must_be_absolute_short_enough_for_the_kernel_and_without_control_characters() {
        assert!(check_socket_path("/run/skysep/act-A-0badf00d.sock").is_ok());
        let longest = format!("/{}", "s".repeat(MAX_SOCKET_PATH - 1));
        assert!(check_socket_path(&longest).is_ok());
        let e = check_socket_path(&format!("{longest}s")).unwrap_err();
        assert!(e.contains("108 bytes, over the 107"), "{e}");
        let e = check_socket_path("act.sock").unwrap_err();
        assert!(e.contains("not an absolute path"), "{e}");
        let e = check_socket_path("/run/a\u{0}b").unwrap_err();
        assert!(e.contains("control character"), "{e}");
    }
}
