//! skysep's rollout worker: the airspace simulator of the paper's Frisco scenario (any
//! layout, any number of fleets), the fixed baseline policies, pure-Rust PPOA2C inference,
//! episode metrics, and the `skysep-actor` network worker around them.
//!
//! The simulator, policies and metrics are plain deterministic code with no I/O and no
//! libtorch: the same seed gives the same episode on any machine and any number of threads.
//! `wire` converts them to the `skysep.v1` messages and `worker` is the only module that
//! touches the network.

pub mod metrics;
pub mod policy;
pub mod rollout;
pub mod scenario;
pub mod sim;
pub mod trajectory;
pub mod wire;
pub mod worker;

pub use scenario::Scenario;
pub use sim::{Action, Env};
