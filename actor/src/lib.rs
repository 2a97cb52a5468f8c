//! skysep's rollout-worker library: the airspace simulator of the paper's Frisco scenario
//! (any layout, any number of fleets), the fixed baseline policies, and episode metrics.
//!
//! Everything here is plain deterministic code with no I/O and no libtorch: the same seed
//! gives the same episode on any machine and any number of threads. Services wrap it.

pub mod metrics;
pub mod policy;
pub mod rollout;
pub mod scenario;
pub mod sim;

pub use scenario::Scenario;
pub use sim::{Action, Env};
