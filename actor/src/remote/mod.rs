//! A private fleet's policy as an actor sees it (docs/privacy.md): the actor holds no
//! weights, and every decision comes from the fleet's learner over `Act` (the Act connection
//! under TLS, else the `Act` stream).
//!
//! The rollout is vectorised, as SEED RL's actors are: a [`Group`] is one thread that
//! advances many episodes in step. Each cycle it gathers the observations of every episode's
//! private aircraft into one request per learner, runs the shared learning fleets' forward
//! while the learners decide (it needs only this step's observations), waits for the answers
//! (all learners at once), then steps every episode with them. One request per cycle, not per
//! episode; each
//! group has its own single-threaded runtime and connections, so a round trip is written,
//! read and decoded on the group's thread without waking another. An actor runs a few
//! groups per set of private learners, so that one
//! simulates while another waits for its decisions (docs/privacy.md#speed).
//!
//! Groups are keyed by the private learners their episodes need: a slow learner holds up
//! only episodes that wait for it anyway. Every round trip has a deadline; a broken stream
//! or a refusal fails the episodes it concerns (the coordinator re-issues them), and the
//! group goes on with the others.
//!
//! Files: `episode` (what the worker hands over and gets back), `policy` (the private
//! fleet's policy in the episode), `link` (one learner's connection or stream), `cycle` (one group's
//! step of all its episodes), `group` (the threads), `spare` (how many, from the host's
//! idle cores).

mod cycle;
mod episode;
mod group;
mod link;
mod policy;
pub mod spare;
#[cfg(test)]
mod testing;

pub use episode::{
    ACT_STEP_DEADLINE, ActCounters, ActDial, Connector, LearnerKey, LocalFleet, Outcome,
    PrivateEpisode, PrivateFleet, Route,
};
pub use group::{Groups, govern};
pub use policy::{DecisionSlot, RemotePolicy};
