//! `skysep-lab`: the study tools behind the `skysep` CLI. Each job here takes a request value
//! and writes its outputs: training (`train`, the synchronous loop; `embedded`, the services
//! in one process) with checkpoint selection (`validation`), evaluation (`eval`), whole studies
//! (`experiment`), PPO's warm start by cloning the rule-based policy (`imitate`), robustness and density sweeps, comparisons, replays and the BlueSky export,
//! safety campaigns (`safety`), figures (`plot`), the benchmarks and the chaos harness. The CLI (`src/`) parses flags into
//! these requests, calls the job and prints what it returns.
//!
//! An application library: its errors are `anyhow` errors whose messages name the flag or the
//! file at fault, since every caller shows them to a person.

pub mod bench;
pub mod bench_flood;
pub mod bench_service;
pub mod bluesky;
pub mod chaos;
pub mod compare;
pub mod density;
pub mod embedded;
pub mod eval;
pub mod experiment;
pub mod imitate;
pub mod job;
pub mod journal_check;
pub mod load;
pub mod plot;
pub mod replay;
pub mod request;
pub mod robustness;
pub mod safety;
pub mod train;
pub mod validation;
