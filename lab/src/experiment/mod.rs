//! `skysep experiment`: the paper's whole study (or a user's own) in one command. Every
//! policy combination × seed is one *cell*: learnable combinations train then evaluate
//! (`skysep train`), fixed ones only evaluate (`skysep eval`). Finished cells are kept, so
//! a stopped experiment resumes; at the end the cells are aggregated into the paper's
//! Table I (ours beside the paper's), figures and a report.

pub mod figures;
pub mod plan;
pub mod report;
pub mod results;
pub mod runner;
pub mod table;

pub use plan::ExperimentPlan;
