//! Who a peer is: the SPIFFE-style identities of docs/security.md, carried as the URI SAN of
//! every skysep certificate, and the DNS name a client checks on the server it dials.
//!
//! | identity | URI SAN | server name |
//! |---|---|---|
//! | the coordinator | `spiffe://skysep/coordinator` | `coordinator.skysep` |
//! | company F's learner | `spiffe://skysep/company/F/learner` | `learner.f.skysep` |
//! | company F's operator `n` | `spiffe://skysep/company/F/operator/n` | — |
//! | platform operator `n` | `spiffe://skysep/operator/n` | — |
//! | actor `i` | `spiffe://skysep/actor/i` | — |
//!
//! One actor certificate may serve many processes (a scaled compose service, a Deployment's
//! pods): each opens its session as `<certificate id>/<instance>` ([`Identity::owns_session`]),
//! so sessions stay distinct while every one of them is held to the certificate's rights.
//!
//! Servers are checked by the DNS name their role implies, so an address can be anything (an
//! IP, a compose service, a pod): a client that dials "A's learner" accepts only a certificate
//! issued for A's learner. SPIRE or a mesh can issue the same identities (a registration entry
//! with the URI as SPIFFE ID and the server name as DNS name).

use std::fmt;

/// The trust domain of every skysep identity.
pub const TRUST_DOMAIN: &str = "skysep";

/// A peer's identity.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Identity {
    /// The coordinator.
    Coordinator,
    /// A company's learner.
    Learner {
        /// Company (fleet) name.
        company: String,
    },
    /// A rollout worker.
    Actor {
        /// Actor id (its session name at the coordinator).
        id: String,
    },
    /// A person or tool operating the service: of one company, or of the platform (`None`).
    Operator {
        /// The company it operates for; `None` for the platform operator.
        company: Option<String>,
        /// Operator name.
        name: String,
    },
}

/// The longest actor session name a coordinator takes (`ActorHello.actor_id`).
pub const MAX_SESSION_BYTES: usize = 128;

/// The session an actor process opens as instance `instance` of `base` (its certificate's id):
/// `base/instance`, checked as [`Identity::owns_session`] and the coordinator will check it.
pub fn instance_session(base: &str, instance: &str) -> Result<String, IdentityError> {
    check_name("instance", instance)?;
    let s = format!("{base}/{instance}");
    if s.len() > MAX_SESSION_BYTES {
        return Err(IdentityError::SessionTooLong(s));
    }
    Ok(s)
}

/// A name that cannot be part of an identity.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IdentityError {
    /// An actor session name longer than [`MAX_SESSION_BYTES`].
    #[error(
        "session `{0}` is longer than {MAX_SESSION_BYTES} bytes: choose a shorter instance name"
    )]
    SessionTooLong(String),
    /// Not a `spiffe://skysep/...` URI of a known role.
    #[error(
        "`{0}` is not a skysep identity (spiffe://skysep/coordinator, .../company/F/learner, .../company/F/operator/N, .../operator/N or .../actor/ID)"
    )]
    Unknown(String),
    /// A company, actor or operator name with characters outside the allowed set.
    #[error("{what} `{name}`: 1 to 64 characters of A-Z, a-z, 0-9, '-', '_' and '.' required")]
    BadName {
        /// Which name.
        what: &'static str,
        /// The name given.
        name: String,
    },
}

/// Checks a company, actor or operator name: `[A-Za-z0-9._-]{1,64}`, so it is one URI path
/// segment and (lower-cased, for companies) one DNS label.
pub fn check_name(what: &'static str, name: &str) -> Result<(), IdentityError> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'));
    // A company name is a DNS label: no dots, no underscores.
    let dns_ok = what != "company" || name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-');
    if ok && dns_ok {
        Ok(())
    } else {
        Err(IdentityError::BadName {
            what,
            name: name.to_string(),
        })
    }
}

impl Identity {
    /// Company F's learner.
    pub fn learner(company: &str) -> Self {
        Self::Learner {
            company: company.to_string(),
        }
    }

    /// Actor `id`.
    pub fn actor(id: &str) -> Self {
        Self::Actor { id: id.to_string() }
    }

    /// Whether this identity may hold the actor session `session`: an actor certificate `i`
    /// holds `i` itself and `i/<instance>` for any instance name ([`check_name`]'s set). No
    /// certificate id contains `/`, so no certificate can claim another's sessions.
    pub fn owns_session(&self, session: &str) -> bool {
        let Self::Actor { id } = self else {
            return false;
        };
        match session.strip_prefix(id.as_str()) {
            Some("") => true,
            Some(rest) => rest
                .strip_prefix('/')
                .is_some_and(|inst| check_name("instance", inst).is_ok()),
            None => false,
        }
    }

    /// The SPIFFE URI.
    pub fn uri(&self) -> String {
        let d = TRUST_DOMAIN;
        match self {
            Self::Coordinator => format!("spiffe://{d}/coordinator"),
            Self::Learner { company } => format!("spiffe://{d}/company/{company}/learner"),
            Self::Actor { id } => format!("spiffe://{d}/actor/{id}"),
            Self::Operator {
                company: Some(c),
                name,
            } => format!("spiffe://{d}/company/{c}/operator/{name}"),
            Self::Operator {
                company: None,
                name,
            } => format!("spiffe://{d}/operator/{name}"),
        }
    }

    /// Parses a SPIFFE URI of one of the roles above.
    pub fn parse(uri: &str) -> Result<Self, IdentityError> {
        let unknown = || IdentityError::Unknown(uri.to_string());
        let rest = uri
            .strip_prefix("spiffe://")
            .and_then(|r| r.strip_prefix(TRUST_DOMAIN))
            .and_then(|r| r.strip_prefix('/'))
            .ok_or_else(unknown)?;
        let parts: Vec<&str> = rest.split('/').collect();
        let id = match parts.as_slice() {
            ["coordinator"] => Self::Coordinator,
            ["company", c, "learner"] => {
                check_name("company", c)?;
                Self::learner(c)
            }
            ["company", c, "operator", n] => {
                check_name("company", c)?;
                check_name("operator", n)?;
                Self::Operator {
                    company: Some(c.to_string()),
                    name: n.to_string(),
                }
            }
            ["operator", n] => {
                check_name("operator", n)?;
                Self::Operator {
                    company: None,
                    name: n.to_string(),
                }
            }
            ["actor", i] => {
                check_name("actor", i)?;
                Self::actor(i)
            }
            _ => return Err(unknown()),
        };
        Ok(id)
    }

    /// The DNS name a client checks on this identity's server certificate, for the roles that
    /// serve (coordinator and learners).
    pub fn server_name(&self) -> Option<String> {
        match self {
            Self::Coordinator => Some(format!("coordinator.{TRUST_DOMAIN}")),
            Self::Learner { company } => Some(format!(
                "learner.{}.{TRUST_DOMAIN}",
                company.to_ascii_lowercase()
            )),
            _ => None,
        }
    }

    /// The company this identity belongs to, if any.
    pub fn company(&self) -> Option<&str> {
        match self {
            Self::Learner { company } => Some(company),
            Self::Operator {
                company: Some(c), ..
            } => Some(c),
            _ => None,
        }
    }

    /// The default directory name of this identity under a PKI folder (`pki/<name>/`).
    pub fn dir_name(&self) -> String {
        match self {
            Self::Coordinator => "coordinator".into(),
            Self::Learner { company } => format!("learner-{}", company.to_ascii_lowercase()),
            Self::Actor { id } => format!("actor-{id}"),
            Self::Operator {
                company: Some(c),
                name,
            } => format!("operator-{}-{name}", c.to_ascii_lowercase()),
            Self::Operator {
                company: None,
                name,
            } => format!("operator-{name}"),
        }
    }
}

impl fmt::Display for Identity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.uri())
    }
}

/// The peer of one call, as the authorization layer found it (in the request's extensions).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Peer {
    /// Plaintext (`--insecure`): nobody is authenticated.
    Insecure,
    /// A verified certificate with this identity.
    Verified(Identity),
}

impl Peer {
    /// The identity, if verified.
    pub fn identity(&self) -> Option<&Identity> {
        match self {
            Self::Insecure => None,
            Self::Verified(i) => Some(i),
        }
    }
}

impl fmt::Display for Peer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Insecure => f.write_str("(insecure peer)"),
            Self::Verified(i) => i.fmt(f),
        }
    }
}

/// The [`Peer`] the authorization layer attached to `req` (`Insecure` when none was).
pub fn peer_of<T>(req: &tonic::Request<T>) -> Peer {
    req.extensions()
        .get::<Peer>()
        .cloned()
        .unwrap_or(Peer::Insecure)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_role_round_trips_through_its_uri() {
        for id in [
            Identity::Coordinator,
            Identity::learner("A"),
            Identity::actor("actor-7.node_2"),
            Identity::Operator {
                company: Some("B".into()),
                name: "ops".into(),
            },
            Identity::Operator {
                company: None,
                name: "root".into(),
            },
        ] {
            assert_eq!(Identity::parse(&id.uri()), Ok(id.clone()), "{id}");
        }
    }

    #[test]
    fn foreign_or_malformed_uris_are_not_identities() {
        for bad in [
            "spiffe://other/coordinator",
            "spiffe://skysep/coordinator/x",
            "spiffe://skysep/company/A/actor",
            "spiffe://skysep/company//learner",
            "spiffe://skysep/company/A.B/learner",
            "spiffe://skysep/actor/a b",
            "https://skysep/coordinator",
            "",
        ] {
            assert!(Identity::parse(bad).is_err(), "{bad} parsed");
        }
    }

    #[test]
    fn an_actor_certificate_owns_its_id_and_its_instances_only() {
        let pool = Identity::actor("pool");
        assert!(pool.owns_session("pool"));
        assert!(pool.owns_session("pool/3f2a9c1b"));
        assert!(pool.owns_session("pool/actor-7.node_2"));
        for other in [
            "poo", "pool2", "pool/", "pool/a/b", "pool/a b", "node-1", "pool.x",
        ] {
            assert!(!pool.owns_session(other), "{other}");
        }
        assert!(!Identity::learner("A").owns_session("A"));
    }

    #[test]
    fn an_instance_session_is_owned_by_its_base_and_fits_the_coordinators_limit() {
        let s = instance_session("pool", "pod-7").unwrap();
        assert!(Identity::actor("pool").owns_session(&s));
        let long = "x".repeat(64);
        assert!(matches!(
            instance_session(&long, &long),
            Err(IdentityError::SessionTooLong(_))
        ));
        assert!(instance_session("pool", "a b").is_err());
        assert!(instance_session("pool", "").is_err());
    }

    #[test]
    fn servers_are_named_by_role_and_company() {
        assert_eq!(
            Identity::learner("A").server_name().as_deref(),
            Some("learner.a.skysep")
        );
        assert_eq!(
            Identity::Coordinator.server_name().as_deref(),
            Some("coordinator.skysep")
        );
        assert_eq!(Identity::actor("a").server_name(), None);
    }
}
