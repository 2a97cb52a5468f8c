//! What a learning fleet's aircraft saw, did and got, one flight (spawn to removal) at a time:
//! the unit GAE runs over and the payload actors stream to learners.

use crate::observation::FEATURES;

/// One aircraft's decision and what followed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Step {
    /// Ownship features.
    pub own: [f32; FEATURES],
    /// Real intruders' features.
    pub intr: Vec<[f32; FEATURES]>,
    /// Action index.
    pub action: u8,
    /// Log-probability of the action under the acting policy.
    pub logp: f32,
    /// Value estimate of the acting policy.
    pub value: f32,
    /// Reward received.
    pub reward: f32,
}

/// One aircraft's whole flight, in time order; it always ends in the episode (arrival, NMAC or
/// truncation), so nothing is bootstrapped past its last step.
pub type Flight = Vec<Step>;

/// Transitions in a set of flights.
pub fn transitions(flights: &[Flight]) -> usize {
    flights.iter().map(Vec::len).sum()
}
