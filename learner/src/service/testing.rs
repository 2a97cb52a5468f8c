//! Learners for the service's unit tests: a fresh trainer, its training task idle, no
//! listeners.

use prometheus_client::registry::Registry;
use skysep_sim::model::NetSpec;
use tokio_util::sync::CancellationToken;

use crate::ppo::{PpoConfig, Trainer};
use crate::service::settings::LearnerSettings;
use crate::service::state::LearnerService;

/// A fresh network's trainer at `version`.
pub(super) fn trainer(version: u64) -> Trainer {
    let mut t = Trainer::new(
        NetSpec::default(),
        PpoConfig::default(),
        0,
        tch::Device::Cpu,
    );
    t.version = version;
    t
}

/// A learner with `settings` (inside a Tokio runtime: it starts its training task).
pub(super) fn learner(settings: LearnerSettings) -> LearnerService {
    let (svc, _task) = LearnerService::start(
        trainer(0),
        settings,
        &mut Registry::default(),
        CancellationToken::new(),
    )
    .expect("learner");
    svc
}
