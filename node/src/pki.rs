//! `skysep pki`: a small certificate authority for skysep deployments (rcgen). `init` makes a
//! CA in `<pki>/ca/`; `issue` makes one identity's directory (`ca.pem`, `cert.pem`,
//! `key.pem`: the layout [`crate::tls`] reads) with its SPIFFE URI SAN and, for the roles that
//! serve, the server name clients check. `dev` makes a whole local deployment's set at once,
//! keeping what already exists. Keys are ECDSA P-256, written owner-readable only.

use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose, SanType,
};

use crate::identity::Identity;
use crate::tls::{TlsFiles, Transport};

/// Errors of the CA.
#[derive(Debug, thiserror::Error)]
pub enum PkiError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// rcgen failed.
    #[error("certificate: {0}")]
    Rcgen(#[from] rcgen::Error),
    /// Refusing to overwrite a CA.
    #[error(
        "{0} already holds a CA; pass --force to replace it (every certificate it issued stops working)"
    )]
    Exists(PathBuf),
    /// A name that is not valid in a certificate.
    #[error("{0}")]
    Name(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PkiError + '_ {
    move |source| PkiError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write(path: &Path, data: &[u8], secret: bool) -> Result<(), PkiError> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(io(d))?;
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, data).map_err(io(&tmp))?;
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(0o600)).map_err(io(&tmp))?;
    }
    #[cfg(not(unix))]
    let _ = secret;
    std::fs::rename(&tmp, path).map_err(io(path))
}

fn validity(p: &mut CertificateParams, days: u32) {
    let now = time::OffsetDateTime::now_utc();
    // An hour back: peers whose clocks lag a little still accept a certificate just made.
    p.not_before = now - time::Duration::hours(1);
    p.not_after = now + time::Duration::days(i64::from(days));
}

/// A CA's certificate (PEM) and key, valid for `days`.
fn new_ca(days: u32) -> Result<(String, KeyPair), PkiError> {
    let mut p = CertificateParams::default();
    validity(&mut p, days);
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, "skysep CA");
    p.distinguished_name = dn;
    p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let key = KeyPair::generate()?;
    let cert = p.self_signed(&key)?;
    Ok((cert.pem(), key))
}

/// Makes a CA in `dir` (`ca.pem`, `ca.key`), valid for `days`; refuses to replace one unless
/// `force`.
pub fn init(dir: &Path, days: u32, force: bool) -> Result<(), PkiError> {
    let cert_path = dir.join("ca.pem");
    if cert_path.exists() && !force {
        return Err(PkiError::Exists(dir.to_path_buf()));
    }
    let (pem, key) = new_ca(days)?;
    write(&dir.join("ca.key"), key.serialize_pem().as_bytes(), true)?;
    write(&cert_path, pem.as_bytes(), false)
}

/// A certificate for `identity` signed by `issuer` and its key, both PEM: the identity's URI
/// SAN and, for the roles that serve, its server name and `extra_dns`.
fn leaf(
    issuer: &Issuer<'_, KeyPair>,
    identity: &Identity,
    extra_dns: &[String],
    days: u32,
) -> Result<(String, String), PkiError> {
    let mut p = CertificateParams::default();
    validity(&mut p, days);
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, identity.uri());
    p.distinguished_name = dn;
    let bad = |e: rcgen::Error| PkiError::Name(format!("{identity}: {e}"));
    p.subject_alt_names
        .push(SanType::URI(identity.uri().try_into().map_err(bad)?));
    let mut usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
    if let Some(name) = identity.server_name() {
        usages.push(ExtendedKeyUsagePurpose::ServerAuth);
        let names = std::iter::once(name).chain(extra_dns.iter().cloned());
        for n in names {
            let n = n.clone();
            p.subject_alt_names.push(SanType::DnsName(
                n.clone()
                    .try_into()
                    .map_err(|e| PkiError::Name(format!("--dns `{n}`: {e}")))?,
            ));
        }
    } else if !extra_dns.is_empty() {
        return Err(PkiError::Name(format!(
            "{identity} does not serve; --dns applies to the coordinator and learners only"
        )));
    }
    p.extended_key_usages = usages;
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    let key = KeyPair::generate()?;
    let cert = p.signed_by(&key, issuer)?;
    Ok((cert.pem(), key.serialize_pem()))
}

/// Issues `identity` a certificate signed by the CA in `ca_dir`, into `out`
/// (`ca.pem`, `cert.pem`, `key.pem`), valid for `days`, with `extra_dns` as further DNS names.
pub fn issue(
    ca_dir: &Path,
    identity: &Identity,
    out: &Path,
    extra_dns: &[String],
    days: u32,
) -> Result<(), PkiError> {
    let ca_pem_path = ca_dir.join("ca.pem");
    let ca_key_path = ca_dir.join("ca.key");
    let ca_pem = std::fs::read_to_string(&ca_pem_path).map_err(io(&ca_pem_path))?;
    let ca_key = std::fs::read_to_string(&ca_key_path).map_err(io(&ca_key_path))?;
    let ca_key = KeyPair::from_pem(&ca_key)?;
    let issuer = Issuer::from_ca_cert_pem(&ca_pem, ca_key)?;
    let (cert, key) = leaf(&issuer, identity, extra_dns, days)?;
    write(&out.join("key.pem"), key.as_bytes(), true)?;
    write(&out.join("cert.pem"), cert.as_bytes(), false)?;
    write(&out.join("ca.pem"), ca_pem.as_bytes(), false)
}

/// A CA that exists only in this process's memory, for the embedded run: its services get
/// throwaway identities no other process can hold, because the CA's key is never written
/// anywhere (docs/security.md#the-embedded-run).
pub struct Ephemeral {
    ca_pem: String,
    issuer: Issuer<'static, KeyPair>,
}

impl std::fmt::Debug for Ephemeral {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ephemeral").finish_non_exhaustive()
    }
}

/// How long the embedded run's certificates are valid: far longer than any run.
const EPHEMERAL_DAYS: u32 = 3650;

impl Ephemeral {
    /// A fresh CA with a fresh key.
    pub fn new() -> Result<Self, PkiError> {
        let (ca_pem, key) = new_ca(EPHEMERAL_DAYS)?;
        let issuer = Issuer::from_ca_cert_pem(&ca_pem, key)?;
        Ok(Self { ca_pem, issuer })
    }

    /// A certificate and key for `identity` from this CA, as a TLS directory's contents.
    pub fn files(&self, identity: &Identity) -> Result<TlsFiles, PkiError> {
        let (cert, key) = leaf(&self.issuer, identity, &[], EPHEMERAL_DAYS)?;
        Ok(TlsFiles {
            dir: PathBuf::from(format!("<in-memory {}>", identity.dir_name())),
            ca_pem: self.ca_pem.clone().into_bytes(),
            cert_pem: cert.into_bytes(),
            key_pem: key.into_bytes(),
            identity: identity.clone(),
        })
    }

    /// [`Ephemeral::files`] as a mutual-TLS transport.
    pub fn transport(&self, identity: &Identity) -> Result<Transport, PkiError> {
        Ok(Transport::Tls(std::sync::Arc::new(self.files(identity)?)))
    }
}

/// One local deployment's certificates under `pki`: a CA (if none), the coordinator, each
/// company's learner and operator, the actors `actor_ids` and a platform operator `ops`.
/// Identities whose directory exists are kept. Returns the directories made.
pub fn dev(
    pki: &Path,
    companies: &[String],
    actor_ids: &[String],
    days: u32,
) -> Result<Vec<PathBuf>, PkiError> {
    let ca = pki.join("ca");
    let mut made = Vec::new();
    if !ca.join("ca.pem").exists() {
        init(&ca, days.max(1) * 10, false)?;
        made.push(ca.clone());
    }
    let mut ids = vec![
        Identity::Coordinator,
        Identity::Operator {
            company: None,
            name: "ops".into(),
        },
    ];
    for c in companies {
        crate::identity::check_name("company", c).map_err(|e| PkiError::Name(e.to_string()))?;
        ids.push(Identity::learner(c));
        ids.push(Identity::Operator {
            company: Some(c.clone()),
            name: "ops".into(),
        });
    }
    for a in actor_ids {
        crate::identity::check_name("actor", a).map_err(|e| PkiError::Name(e.to_string()))?;
        ids.push(Identity::actor(a));
    }
    for id in ids {
        let out = pki.join(id.dir_name());
        if out.join("cert.pem").exists() {
            continue;
        }
        issue(&ca, &id, &out, &[], days)?;
        made.push(out);
    }
    Ok(made)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_issued_certificate_names_its_identity_and_loads_as_a_tls_dir() {
        let d = std::env::temp_dir().join(format!("skysep-pki-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        init(&d.join("ca"), 10, false).unwrap();
        assert!(matches!(
            init(&d.join("ca"), 10, false),
            Err(PkiError::Exists(_))
        ));
        let id = Identity::learner("A");
        issue(&d.join("ca"), &id, &d.join("la"), &["learner-a".into()], 5).unwrap();
        let files = crate::tls::TlsFiles::load(&d.join("la")).unwrap();
        assert_eq!(files.identity, id);
        assert!(
            issue(
                &d.join("ca"),
                &Identity::actor("x"),
                &d.join("ax"),
                &["h".into()],
                5
            )
            .is_err()
        );
        let made = dev(&d, &["A".into(), "B".into()], &["a1".into()], 5).unwrap();
        // The CA existed (A's learner was issued elsewhere, so `dev` makes its own).
        assert!(!made.contains(&d.join("ca")));
        assert!(made.contains(&d.join("learner-b")));
        assert!(made.contains(&d.join("actor-a1")));
        assert!(
            dev(&d, &["A".into(), "B".into()], &["a1".into()], 5)
                .unwrap()
                .is_empty()
        );
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let m = std::fs::metadata(d.join("la/key.pem"))
                .unwrap()
                .permissions()
                .mode();
            assert_eq!(m & 0o777, 0o600);
        }
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn an_ephemeral_ca_issues_identities_that_no_other_ca_vouches_for() {
        let ca = Ephemeral::new().unwrap();
        let other = Ephemeral::new().unwrap();
        let id = Identity::learner("A");
        let f = ca.files(&id).unwrap();
        assert_eq!(f.identity, id);
        assert_eq!(crate::tls::identity_of_pem(&f.cert_pem).unwrap(), id);
        assert!(ca.transport(&Identity::Coordinator).unwrap().is_tls());
        let g = other.files(&id).unwrap();
        assert_ne!(f.ca_pem, g.ca_pem, "each run has its own CA");
        assert_ne!(f.key_pem, g.key_pem);
        // The leaf verifies under its own CA only (rustls' verifier, as the servers use).
        use rustls::pki_types::CertificateDer;
        use rustls::pki_types::pem::PemObject;
        let leaf = CertificateDer::from_pem_slice(&f.cert_pem).unwrap();
        for (ca_pem, ok) in [(&f.ca_pem, true), (&g.ca_pem, false)] {
            let mut roots = rustls::RootCertStore::empty();
            roots
                .add(CertificateDer::from_pem_slice(ca_pem).unwrap())
                .unwrap();
            #[allow(deprecated)]
            let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
            let v = rustls::server::WebPkiClientVerifier::builder_with_provider(
                std::sync::Arc::new(roots),
                provider,
            )
            .build()
            .unwrap();
            let r = v.verify_client_cert(&leaf, &[], rustls::pki_types::UnixTime::now());
            assert_eq!(r.is_ok(), ok, "{r:?}");
        }
    }
}
