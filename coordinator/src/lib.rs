//! skysep's coordinator: the registry of companies' learners and of actors; it pairs fleet
//! policies per episode (learned, rule-based, random; any configuration), hands out
//! assignments with seeds, relays each learner's weights to actors, and collects episode
//! reports. Pure Rust, no libtorch.
//!
//! [`spec`] is the campaign file, [`campaign`] its accounting (synchronous, unit-tested),
//! [`journal`] the record of finished episodes it resumes from, [`pairing`] who flies which
//! slot; [`service`] serves them over gRPC and [`node`] runs the `skysep-coordinator` process.

pub mod campaign;
pub mod journal;
pub mod node;
pub mod pairing;
pub mod service;
pub mod spec;

pub use campaign::{Campaign, Finished, Phase};
pub use service::{CoordinatorService, CoordinatorSettings};
pub use spec::{CampaignSpec, Company, Pairing, WeightsMode};
