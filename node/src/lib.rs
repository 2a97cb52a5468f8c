//! What every skysep process does around the contract: who its peers are and what they may
//! call, and how it serves, connects and reports.
//!
//! Identity and trust (docs/security.md): `identity` (SPIFFE-style names of the roles),
//! `tls` (mutual TLS material and the identity in a peer's certificate), `authz` (the
//! per-call rules and cost bounds, as a tower layer), `ticket` (the coordinator's signed
//! episode grants), `pki` (issuing a deployment's certificates). Serving and connecting:
//! `server` (health, reflection, authorization and graceful drain around a tonic service),
//! `client` (deadlines, keepalives, backoff), `act_wire` (the Act connection's frames beside gRPC), `health` (is a server serving), `https` (operators-only HTTPS for the
//! dashboard and metrics). Reporting: `telemetry` (logs and the Prometheus endpoint) and
//! `tensorboard` (event files learners and coordinators write). The wire contract itself is
//! `skysep-proto`.

pub mod act_wire;
pub mod authz;
pub mod client;
pub mod health;
pub mod https;
pub mod identity;
pub mod pki;
pub mod server;
pub mod telemetry;
pub mod tensorboard;
pub mod ticket;
pub mod tls;
