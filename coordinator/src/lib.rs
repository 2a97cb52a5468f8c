//! skysep's coordinator: the registry of companies' learners and of actors; it pairs fleet
//! policies per episode (learned, rule-based, random; any configuration), hands out
//! assignments with seeds, relays each learner's weights to actors, and collects episode
//! reports. Pure Rust, no libtorch.

pub mod experiment;
pub mod node;
pub mod pairing;
pub mod service;

pub use experiment::{Company, Experiment, Kind, Pairing};
pub use service::{CoordinatorService, CoordinatorSettings, Finished, Phase};
