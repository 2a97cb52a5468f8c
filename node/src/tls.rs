//! Mutual TLS for every skysep server and channel: one directory per identity (the layout
//! `skysep pki` writes and a Kubernetes Secret mounts), read with `--tls-dir`.
//!
//! ```text
//! <tls-dir>/ca.pem     the CA certificate(s) peers must chain to
//! <tls-dir>/cert.pem   this process's certificate (URI SAN = its identity)
//! <tls-dir>/key.pem    its private key (PKCS#8)
//! ```
//!
//! Servers ask every client for a certificate but let calls without one through the
//! handshake, so that the authorization layer ([`crate::authz`]) can answer them
//! `UNAUTHENTICATED` (and health probes, which carry none, still work). Clients check the
//! server's certificate against the CA and the server name of the role they expect
//! ([`Identity::server_name`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, ServerTlsConfig};

use crate::identity::{Identity, IdentityError};

/// Errors while loading a TLS directory or building a channel.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// Neither `--tls-dir` nor `--insecure` was given.
    #[error(
        "no TLS directory: give --tls-dir (or SKYSEP_TLS_DIR; make one with `skysep pki`), or --insecure to run plaintext"
    )]
    NoChoice,
    /// A file of the directory could not be read.
    #[error("{path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A certificate that is not a skysep one.
    #[error("{path}: {why}")]
    Cert {
        /// The file.
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// The certificate's identity is not a skysep identity.
    #[error("{path}: {source}")]
    Identity {
        /// The file.
        path: PathBuf,
        /// Why.
        source: IdentityError,
    },
    /// The certificate is of another role than the process needs.
    #[error("{path}: this process needs a certificate of {want}; the certificate is {got}")]
    WrongRole {
        /// The file.
        path: PathBuf,
        /// The role wanted.
        want: String,
        /// The identity found.
        got: Identity,
    },
    /// An address that is not `http(s)://host:port`.
    #[error("address `{0}`: expected http://host:port or https://host:port")]
    Address(String),
    /// tonic refused the endpoint.
    #[error("address `{addr}`: {source}")]
    Endpoint {
        /// The address.
        addr: String,
        /// Why.
        source: tonic::transport::Error,
    },
}

/// One process's certificate, key and CA, with the identity its certificate names.
#[derive(Debug)]
pub struct TlsFiles {
    /// Directory they came from.
    pub dir: PathBuf,
    /// CA certificate(s), PEM.
    pub ca_pem: Vec<u8>,
    /// Own certificate, PEM.
    pub cert_pem: Vec<u8>,
    /// Own private key, PEM.
    pub key_pem: Vec<u8>,
    /// The identity in `cert.pem`.
    pub identity: Identity,
}

/// How a process talks to its peers: mutual TLS with one identity, or plaintext.
#[derive(Debug, Clone)]
pub enum Transport {
    /// Plaintext, nobody authenticated (`--insecure`, or the embedded run on loopback).
    Insecure,
    /// Mutual TLS.
    Tls(Arc<TlsFiles>),
}

fn read(path: PathBuf) -> Result<Vec<u8>, TlsError> {
    std::fs::read(&path).map_err(|source| TlsError::Read { path, source })
}

/// The identity in the first certificate of `pem` (its `spiffe://skysep/...` URI SAN).
pub fn identity_of_pem(pem: &[u8]) -> Result<Identity, String> {
    let (_, p) = x509_parser::pem::parse_x509_pem(pem).map_err(|e| format!("not PEM: {e}"))?;
    identity_of_der(&p.contents)
}

/// The identity in one DER certificate (its `spiffe://skysep/...` URI SAN).
pub fn identity_of_der(der: &[u8]) -> Result<Identity, String> {
    use x509_parser::prelude::*;
    let (_, cert) =
        X509Certificate::from_der(der).map_err(|e| format!("not an X.509 certificate: {e}"))?;
    let san = cert
        .subject_alternative_name()
        .map_err(|e| format!("subject alternative names: {e}"))?
        .ok_or("no subject alternative names (a skysep certificate has a spiffe:// URI)")?;
    let mut uris = san.value.general_names.iter().filter_map(|n| match n {
        GeneralName::URI(u) => Some(*u),
        _ => None,
    });
    let uri = uris.next().ok_or("no URI SAN (want spiffe://skysep/...)")?;
    if uris.next().is_some() {
        return Err("more than one URI SAN (a SPIFFE certificate has exactly one)".into());
    }
    Identity::parse(uri).map_err(|e| e.to_string())
}

impl TlsFiles {
    /// Reads `dir/{ca,cert,key}.pem` and the identity of `cert.pem`.
    pub fn load(dir: &Path) -> Result<Self, TlsError> {
        let ca_pem = read(dir.join("ca.pem"))?;
        let cert_path = dir.join("cert.pem");
        let cert_pem = read(cert_path.clone())?;
        let key_pem = read(dir.join("key.pem"))?;
        let identity = identity_of_pem(&cert_pem).map_err(|why| TlsError::Cert {
            path: cert_path,
            why,
        })?;
        Ok(Self {
            dir: dir.to_path_buf(),
            ca_pem,
            cert_pem,
            key_pem,
            identity,
        })
    }
}

impl Transport {
    /// The transport the `--tls-dir`/`--insecure` flags ask for: TLS from the directory, or
    /// plaintext (logged as a warning) only when `insecure` is said explicitly.
    pub fn from_flags(tls_dir: Option<&Path>, insecure: bool) -> Result<Self, TlsError> {
        match (tls_dir, insecure) {
            (Some(d), _) => Ok(Self::Tls(Arc::new(TlsFiles::load(d)?))),
            (None, true) => {
                tracing::warn!(
                    "--insecure: plaintext gRPC, no peer is authenticated and every call is allowed; use only on a trusted network"
                );
                Ok(Self::Insecure)
            }
            (None, false) => Err(TlsError::NoChoice),
        }
    }

    /// [`Transport::from_flags`], then checks that the certificate is of the role `ok` accepts.
    pub fn for_role(
        tls_dir: Option<&Path>,
        insecure: bool,
        want: &str,
        ok: impl Fn(&Identity) -> bool,
    ) -> Result<Self, TlsError> {
        let t = Self::from_flags(tls_dir, insecure)?;
        if let Self::Tls(f) = &t
            && !ok(&f.identity)
        {
            return Err(TlsError::WrongRole {
                path: f.dir.join("cert.pem"),
                want: want.to_string(),
                got: f.identity.clone(),
            });
        }
        Ok(t)
    }

    /// Own identity, when TLS is on.
    pub fn identity(&self) -> Option<&Identity> {
        match self {
            Self::Insecure => None,
            Self::Tls(f) => Some(&f.identity),
        }
    }

    /// True for mutual TLS.
    pub fn is_tls(&self) -> bool {
        matches!(self, Self::Tls(_))
    }

    /// The server side: own certificate, and client certificates checked against the CA
    /// (optional at the handshake; the authorization layer refuses calls without one).
    pub fn server_config(&self) -> Option<ServerTlsConfig> {
        match self {
            Self::Insecure => None,
            Self::Tls(f) => Some(
                ServerTlsConfig::new()
                    .identity(tonic::transport::Identity::from_pem(
                        &f.cert_pem,
                        &f.key_pem,
                    ))
                    .client_ca_root(Certificate::from_pem(&f.ca_pem))
                    .client_auth_optional(true),
            ),
        }
    }

    /// `addr` with the scheme this transport speaks (`https://` under TLS), so that a
    /// plaintext address from a configuration can never make a TLS process talk in clear.
    pub fn url(&self, addr: &str) -> Result<String, TlsError> {
        let rest = addr
            .strip_prefix("http://")
            .or_else(|| addr.strip_prefix("https://"))
            .ok_or_else(|| TlsError::Address(addr.to_string()))?;
        Ok(match self {
            Self::Insecure => format!("http://{rest}"),
            Self::Tls(_) => format!("https://{rest}"),
        })
    }

    /// An endpoint to `addr` whose server must be `server` (checked by the CA and the role's
    /// server name under TLS).
    pub fn endpoint(&self, addr: &str, server: &Identity) -> Result<Endpoint, TlsError> {
        let url = self.url(addr)?;
        let e = crate::client::endpoint(&url).map_err(|source| TlsError::Endpoint {
            addr: addr.to_string(),
            source,
        })?;
        match self {
            Self::Insecure => Ok(e),
            Self::Tls(f) => {
                let name = server.server_name().unwrap_or_else(|| server.uri());
                e.tls_config(
                    ClientTlsConfig::new()
                        .ca_certificate(Certificate::from_pem(&f.ca_pem))
                        .identity(tonic::transport::Identity::from_pem(
                            &f.cert_pem,
                            &f.key_pem,
                        ))
                        .domain_name(name),
                )
                .map_err(|source| TlsError::Endpoint {
                    addr: addr.to_string(),
                    source,
                })
            }
        }
    }

    /// A lazily connecting channel to `addr`, whose server must be `server`.
    pub fn channel(
        &self,
        addr: &str,
        server: &Identity,
    ) -> Result<tonic::transport::Channel, TlsError> {
        Ok(self.endpoint(addr, server)?.connect_lazy())
    }
}
