//! What a training run is asked to do, checked and resolved: the scenario, each fleet's
//! policy and configuration, PPO and network settings, checks, checkpoints and the run
//! directory. Built by `job::train_job` from a request; read by the loops and validation.

use std::path::PathBuf;
use std::sync::Arc;

use skysep_learner::PpoConfig;
use skysep_sim::Scenario;
use skysep_sim::model::NetSpec;
use skysep_sim::policy::{PolicySpec, RuleParams};
use skysep_sim::scenario::AircraftConfig;
use tch::Device;

/// What to train.
#[derive(Debug, Clone)]
pub struct TrainPlan {
    /// The scenario.
    pub scenario: Arc<Scenario>,
    /// Policy of each fleet.
    pub policies: Vec<PolicySpec>,
    /// Configuration of each fleet.
    pub configs: Vec<AircraftConfig>,
    /// Rule-based thresholds for fixed rule-based fleets.
    pub rule: RuleParams,
    /// Training episodes.
    pub episodes: u64,
    /// Base seed.
    pub seed: u64,
    /// PPO hyperparameters.
    pub ppo: PpoConfig,
    /// `ppo` was given by the user: it also replaces a resumed checkpoint's settings.
    pub ppo_explicit: bool,
    /// Network sizes of fresh learners.
    pub net: NetSpec,
    /// Learner device.
    pub device: Device,
    /// Checkpoint every this many episodes (and at the end).
    pub checkpoint_every: u64,
    /// Validation checks every this many episodes (0: none; see [`crate::validation`]).
    pub validate_every: u64,
    /// Validation episodes per check.
    pub validation_episodes: u64,
    /// Fairness κ of the campaign (embedded runs; 0: off).
    pub fairness: f64,
    /// Run directory.
    pub out: PathBuf,
    /// Cores the run may use (the learners split them).
    pub cores: usize,
    /// Companies whose weights stay with their learners (embedded runs; docs/privacy.md).
    pub private: Vec<String>,
}
