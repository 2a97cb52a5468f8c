//! The authorization layer in front of every skysep server: it finds who is calling (the
//! verified certificate's identity), decides the call by the server's rule table before any
//! handler runs, bounds how many calls one identity may have open, and writes refusals to the
//! audit log. Handlers find the caller as a [`Peer`] in the request's extensions
//! ([`crate::identity::peer_of`]) for the checks that need the message (the fleet of a
//! registration or a chunk).
//!
//! Decisions (docs/security.md has the whole table):
//! - health (`grpc.health.v1.Health`) answers anyone, so probes need no certificate;
//! - under TLS a call without a client certificate is `UNAUTHENTICATED`;
//! - a certificate the rule does not allow is `PERMISSION_DENIED`, naming the identity and
//!   the rule; a method with no rule is refused the same way;
//! - reflection answers any verified identity;
//! - under `--insecure` every call is allowed (and nothing is authenticated).

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use futures::future::BoxFuture;
use tonic::body::Body;
use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};

use crate::identity::{Identity, Peer};

/// Who may call one method.
pub struct Rule {
    /// The rule in words, as the refusal quotes it.
    pub text: String,
    allow: Box<dyn Fn(&Identity) -> bool + Send + Sync>,
}

impl Rule {
    /// A rule allowing the identities `allow` accepts.
    pub fn new(
        text: impl Into<String>,
        allow: impl Fn(&Identity) -> bool + Send + Sync + 'static,
    ) -> Self {
        Self {
            text: text.into(),
            allow: Box::new(allow),
        }
    }
}

impl std::fmt::Debug for Rule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.text)
    }
}

/// A server's rule table: gRPC path (`/skysep.v1.Learner/PushEpisode`) → rule.
#[derive(Debug, Default)]
pub struct Rules {
    table: HashMap<String, Rule>,
}

impl Rules {
    /// Adds the rule of `path`.
    pub fn allow(mut self, path: &str, rule: Rule) -> Self {
        self.table.insert(path.to_string(), rule);
        self
    }

    /// The decision on `who` calling `path`: `Err` is the refusal.
    pub fn decide(&self, path: &str, who: &Identity) -> Result<(), tonic::Status> {
        if path.starts_with("/grpc.reflection.") {
            return Ok(());
        }
        match self.table.get(path) {
            Some(r) if (r.allow)(who) => Ok(()),
            Some(r) => Err(tonic::Status::permission_denied(format!(
                "{who} may not call {path}: rule `{}`",
                r.text
            ))),
            None => Err(tonic::Status::permission_denied(format!(
                "{who} may not call {path}: no rule allows it"
            ))),
        }
    }
}

/// Bounds the layer applies to every caller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CallLimits {
    /// Calls (unary or streaming, open until their response ends) one identity may have at
    /// once across all its connections; plaintext peers count by IP address.
    pub per_identity: usize,
}

impl Default for CallLimits {
    fn default() -> Self {
        Self { per_identity: 512 }
    }
}

/// The key calls are counted under.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum Caller {
    Identity(Identity),
    Ip(IpAddr),
}

#[derive(Debug, Default)]
struct Open {
    calls: Mutex<HashMap<Caller, usize>>,
}

/// Holds one open call of a caller; dropped when the response body (or the connection of a
/// protocol beside gRPC, [`crate::server::SideProtocol`]) ends.
pub struct OpenCall {
    open: Arc<Open>,
    caller: Caller,
}

impl Drop for OpenCall {
    fn drop(&mut self) {
        if let Ok(mut m) = self.open.calls.lock()
            && let Some(n) = m.get_mut(&self.caller)
        {
            *n -= 1;
            if *n == 0 {
                m.remove(&self.caller);
            }
        }
    }
}

/// The tower layer (added with `Server::builder().layer(...)`).
#[derive(Clone)]
pub struct AuthzLayer {
    inner: Arc<LayerState>,
}

struct LayerState {
    tls: bool,
    rules: Rules,
    limits: CallLimits,
    open: Arc<Open>,
    server: String,
}

impl AuthzLayer {
    /// The layer of a server called `server` (for the audit log) with `rules`; `tls` false
    /// (plaintext) allows every call.
    pub fn new(server: &str, tls: bool, rules: Rules, limits: CallLimits) -> Self {
        Self {
            inner: Arc::new(LayerState {
                tls,
                rules,
                limits,
                open: Arc::default(),
                server: server.to_string(),
            }),
        }
    }

    /// The decision for one call: the peer, or the refusal.
    fn admit(
        &self,
        path: &str,
        ext: &http::Extensions,
    ) -> Result<(Peer, Option<OpenCall>), tonic::Status> {
        let st = &self.inner;
        if path.starts_with("/grpc.health.v1.Health/") {
            return Ok((Peer::Insecure, None));
        }
        if st.tls {
            let certs = ext
                .get::<TlsConnectInfo<TcpConnectInfo>>()
                .and_then(|i| i.peer_certs());
            return self.admit_certs(path, certs.as_deref().map(|c| c.as_slice()));
        }
        let ip = ext
            .get::<TcpConnectInfo>()
            .and_then(|i| i.remote_addr())
            .map(|a| a.ip())
            .unwrap_or(IpAddr::from([0, 0, 0, 0]));
        self.count(path, Peer::Insecure, Caller::Ip(ip))
    }

    /// The decision on a caller of `path` under TLS whose verified chain is `certs` (leaf
    /// first): the rule of `path` decides its identity, and the call is counted against it.
    pub fn admit_certs(
        &self,
        path: &str,
        certs: Option<&[rustls::pki_types::CertificateDer<'static>]>,
    ) -> Result<(Peer, Option<OpenCall>), tonic::Status> {
        let st = &self.inner;
        let (peer, caller) = {
            let Some(leaf) = certs.and_then(|c| c.first()) else {
                return Err(self.refuse(
                    path,
                    "(no certificate)",
                    tonic::Status::unauthenticated(format!(
                        "{path}: a client certificate is required (mutual TLS; see docs/security.md)"
                    )),
                ));
            };
            let id = crate::tls::identity_of_der(leaf).map_err(|why| {
                self.refuse(
                    path,
                    "(unreadable certificate)",
                    tonic::Status::unauthenticated(format!("client certificate: {why}")),
                )
            })?;
            st.rules
                .decide(path, &id)
                .map_err(|s| self.refuse(path, &id.uri(), s))?;
            (Peer::Verified(id.clone()), Caller::Identity(id))
        };
        self.count(path, peer, caller)
    }

    /// Counts one more open call of `caller`, within the per-identity bound.
    fn count(
        &self,
        path: &str,
        peer: Peer,
        caller: Caller,
    ) -> Result<(Peer, Option<OpenCall>), tonic::Status> {
        let st = &self.inner;
        let mut m = st
            .open
            .calls
            .lock()
            .map_err(|_| tonic::Status::internal("authz lock poisoned"))?;
        let n = m.entry(caller.clone()).or_insert(0);
        if *n >= st.limits.per_identity {
            let who = match &caller {
                Caller::Identity(i) => i.uri(),
                Caller::Ip(ip) => ip.to_string(),
            };
            drop(m);
            tracing::warn!(
                target: "skysep::audit",
                event = "limit",
                server = %st.server,
                rpc = path,
                peer = %who,
                limit = "calls_per_identity",
                value = st.limits.per_identity,
                "call refused: too many open calls"
            );
            return Err(tonic::Status::resource_exhausted(format!(
                "{who} has {} calls open on this server (the limit, --max-calls-per-identity)",
                st.limits.per_identity
            )));
        }
        *n += 1;
        Ok((
            peer,
            Some(OpenCall {
                open: Arc::clone(&st.open),
                caller,
            }),
        ))
    }

    fn refuse(&self, path: &str, who: &str, s: tonic::Status) -> tonic::Status {
        tracing::warn!(
            target: "skysep::audit",
            event = "refused",
            server = %self.inner.server,
            rpc = path,
            peer = who,
            code = ?s.code(),
            reason = s.message(),
            "call refused"
        );
        s
    }
}

impl<S> tower::Layer<S> for AuthzLayer {
    type Service = Authz<S>;
    fn layer(&self, inner: S) -> Authz<S> {
        Authz {
            layer: self.clone(),
            inner,
        }
    }
}

/// The service the layer wraps around a server's routes.
#[derive(Clone)]
pub struct Authz<S> {
    layer: AuthzLayer,
    inner: S,
}

impl<S> tower::Service<http::Request<Body>> for Authz<S>
where
    S: tower::Service<http::Request<Body>, Response = http::Response<Body>>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = BoxFuture<'static, Result<Self::Response, Self::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<Body>) -> Self::Future {
        match self.layer.admit(req.uri().path(), req.extensions()) {
            Err(status) => Box::pin(async move { Ok(status.into_http()) }),
            Ok((peer, open)) => {
                req.extensions_mut().insert(peer);
                // The ready service handles this call; a fresh clone waits for the next.
                let clone = self.inner.clone();
                let mut inner = std::mem::replace(&mut self.inner, clone);
                let fut = inner.call(req);
                Box::pin(async move {
                    let resp = fut.await?;
                    Ok(match open {
                        None => resp,
                        Some(open) => resp.map(|b| {
                            Body::new(Guarded {
                                body: b,
                                _open: open,
                            })
                        }),
                    })
                })
            }
        }
    }
}

/// A response body that keeps its call counted until it ends.
struct Guarded {
    body: Body,
    _open: OpenCall,
}

impl http_body::Body for Guarded {
    type Data = bytes::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        self: std::pin::Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        std::pin::Pin::new(&mut self.get_mut().body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

/// Refuses unless the caller may act for `company`: under TLS the caller's identity must be
/// of that company (its learner or operator); plaintext allows it.
pub fn require_company(peer: &Peer, company: &str, what: &str) -> Result<(), tonic::Status> {
    match peer {
        Peer::Insecure => Ok(()),
        Peer::Verified(id) if id.company() == Some(company) => Ok(()),
        Peer::Verified(id) => {
            let s = tonic::Status::permission_denied(format!(
                "{id} may not {what} for company `{company}`: rule `only company {company}'s own identities`"
            ));
            tracing::warn!(
                target: "skysep::audit",
                event = "refused",
                peer = %id,
                company,
                action = what,
                reason = s.message(),
                "call refused"
            );
            Err(s)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rules() -> Rules {
        Rules::default().allow(
            "/skysep.v1.Learner/GetWeights",
            Rule::new("the coordinator", |i| *i == Identity::Coordinator),
        )
    }

    #[test]
    fn a_rule_allows_whom_it_names_and_refuses_others_naming_identity_and_rule() {
        let r = rules();
        assert!(
            r.decide("/skysep.v1.Learner/GetWeights", &Identity::Coordinator)
                .is_ok()
        );
        let e = r
            .decide("/skysep.v1.Learner/GetWeights", &Identity::actor("a1"))
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(
            e.message().contains("spiffe://skysep/actor/a1"),
            "{}",
            e.message()
        );
        assert!(
            e.message().contains("rule `the coordinator`"),
            "{}",
            e.message()
        );
    }

    #[test]
    fn a_method_without_a_rule_is_refused() {
        let e = rules()
            .decide("/skysep.v1.Learner/Other", &Identity::Coordinator)
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(e.message().contains("no rule"));
    }

    #[test]
    fn only_a_companys_own_identities_act_for_it() {
        let a = Peer::Verified(Identity::learner("A"));
        assert!(require_company(&a, "A", "register").is_ok());
        let e = require_company(&a, "B", "register").unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(require_company(&Peer::Verified(Identity::actor("x")), "A", "r").is_err());
        assert!(require_company(&Peer::Insecure, "A", "r").is_ok());
    }
}
