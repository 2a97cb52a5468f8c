//! skysep's rollout worker (`skysep-actor`): holds a session with the coordinator, runs the
//! episodes it is assigned on the simulator of `skysep-sim` (several at once, one per slot),
//! streams each learning fleet's transitions to that fleet's learner only, and reports every
//! episode. A private fleet's aircraft it drives through that fleet's learner (`remote`),
//! holding none of its weights. Pure Rust, no libtorch; the domain code it runs lives in
//! `skysep-sim`.

pub mod remote;
pub mod worker;
