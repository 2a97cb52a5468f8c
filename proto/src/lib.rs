//! The skysep wire contract, and only it.
//!
//! `v1` is package `skysep.v1`, generated from `proto/skysep/v1/skysep.proto` by
//! tonic-prost-build (never edited by hand); `convert` maps it to and from the domain types
//! of `skysep-sim`, with the checks every receiver applies. How processes serve, connect,
//! authenticate and report around it is `skysep-node`.

pub mod convert;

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
