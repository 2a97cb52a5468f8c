//! What a campaign directory's `summary.json` records: what ran and its estimate.

use serde::{Deserialize, Serialize};
use skysep_sim::policy::RuleParams;

use super::tally::Estimate;

/// What `summary.json` of a campaign directory records: what ran (the fields `skysep replay
/// --run` reads, as an evaluation's) and its estimate.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CampaignSummary {
    /// Always `safety`.
    pub kind: String,
    /// The scenario's name.
    pub scenario: String,
    /// Policy spec per company.
    pub policies: std::collections::BTreeMap<String, String>,
    /// `greedy` or `sample`.
    pub ppoa2c_actions: String,
    /// Base seed.
    pub seed: u64,
    /// Rule-based thresholds.
    pub rule_params: RuleParams,
    /// Traffic multiple of the scenario file.
    pub traffic: u32,
    /// Disturbance levels flown, as the scenario records them.
    pub disturbance: skysep_sim::disturbance::Disturbance,
    /// Worker threads of the last call.
    pub threads: usize,
    /// Seconds spent running, over all calls.
    pub wall_s: f64,
    /// The result.
    pub estimate: Estimate,
}
