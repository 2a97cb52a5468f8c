//! Fleet policies: one decision for every active aircraft of a fleet at once. The contract is
//! [`decide::Policy`]; the kinds are `random`, `rule` and `ppoa2c`, and `spec` names and builds
//! them.

pub mod decide;
pub mod ppoa2c;
pub mod random;
pub mod rule;
pub mod spec;

pub use decide::Policy;
pub use ppoa2c::{ActionMode, Ppoa2cPolicy, Ppoa2cWeights, Sampler, choose};
pub use random::RandomPolicy;
pub use rule::{RuleParams, RulePolicy};
pub use spec::{PolicyKind, PolicySpec, SpecError};
