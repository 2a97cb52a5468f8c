//! skysep's domain core: the shared airspace of several companies' drone fleets, as plain
//! deterministic data-in/data-out code with no I/O, no network and no libtorch.
//!
//! - the scenario ([`scenario`]: a TOML file or the built-in Frisco layout, validated into
//!   [`Scenario`]; [`layout`] generates city layouts as scenario files);
//! - the simulator: [`geometry`] of the routes, [`dynamics`] of one step, [`separation`]
//!   (continuous NMAC detection), [`observation`] (front intruders, normalised features),
//!   [`neighbours`] (who is near whom, on a grid), [`reward`] (facts to terms), [`disturbance`] (noise, delays and wind, off by default), the [`draws`] an episode's seed makes,
//!   and [`env`], which steps all of them together;
//! - the fleet [`policy`]s (random, rule-based, PPOA2C inference) and the network contract
//!   they share with the learner ([`model`]);
//! - [`setup`] (one episode's fleets, built alike by everyone who flies or re-flies it),
//!   [`rollout`] (whole episodes), [`batch`] (many episodes in one thread, their learned
//!   fleets decided by one forward), [`stepper`] (episodes stepped by a caller, e.g. Python,
//!   with flat observation arrays), the columnar [`trajectory`] they record, the episode
//!   [`metrics`], the [`track`] of an episode (what a replay draws), and every seed
//!   derivation ([`seed`]).
//!
//! The same seed gives the same episode on any machine and any number of threads. The
//! services (`skysep-actor`, `skysep-learner`, `skysep-coordinator`) wrap this crate;
//! docs/architecture.md shows how.

pub mod action;
pub mod aircraft;
pub mod batch;
pub mod disturbance;
pub mod draws;
pub mod dynamics;
pub mod env;
pub mod geometry;
pub mod layout;
pub mod metrics;
pub mod model;
pub mod neighbours;
pub mod observation;
pub mod policy;
pub mod reward;
pub mod rollout;
pub mod scenario;
pub mod seed;
pub mod separation;
pub mod setup;
pub mod stepper;
pub mod track;
pub mod trajectory;

pub use action::Action;
pub use env::{AircraftState, Env, FrontEntry, NmacEvent, Outcome, Status};
pub use scenario::Scenario;
