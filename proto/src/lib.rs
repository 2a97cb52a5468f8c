//! The skysep wire contract and the plumbing every skysep process shares.
//!
//! `v1` is package `skysep.v1`, generated from `proto/skysep/v1/skysep.proto` by
//! tonic-prost-build (never edited by hand); `convert` maps it to and from the domain types
//! of `skysep-sim`, with the checks every receiver applies. Around it: how servers are served
//! (health, reflection, graceful drain), how clients connect (deadlines, keepalives,
//! backoff), who peers are and what they may call (`identity`, `tls`, `authz`, `ticket`,
//! `pki`; docs/security.md), the logs and Prometheus endpoint each process exposes, and the
//! TensorBoard event files learners and coordinators write (`tensorboard`).

pub mod authz;
pub mod client;
pub mod convert;
pub mod https;
pub mod identity;
pub mod pki;
pub mod server;
pub mod telemetry;
pub mod tensorboard;
pub mod ticket;
pub mod tls;

/// Package `skysep.v1`: learner and coordinator services and every message between processes.
#[allow(missing_docs, clippy::all, clippy::unwrap_used)]
pub mod v1 {
    tonic::include_proto!("skysep.v1");
}

/// Encoded `FileDescriptorSet` of `skysep.v1`, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("skysep_v1_descriptor");

/// Features per ownship or intruder row in this version of the contract.
pub const FEATURES: u32 = skysep_sim::model::FEATURES as u32;

/// Largest gRPC message any skysep server decodes (a 20-aircraft episode chunk is ~100 KiB).
pub const MAX_MESSAGE_BYTES: usize = 8 * 1024 * 1024;
