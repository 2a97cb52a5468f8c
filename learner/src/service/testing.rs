//! Learners for the service's unit tests: a fresh trainer, its training task idle, no
//! listeners.

use prometheus_client::registry::Registry;
use skysep_proto::v1;
use skysep_sim::model::FEATURES;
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

/// Step `step` of episode `handle` with `rows` aircraft (ids 0..rows), no intruders.
pub(super) fn act_step(handle: u32, step: u32, rows: usize) -> v1::ActStep {
    v1::ActStep {
        handle,
        step,
        features: FEATURES as u32,
        own: vec![0.5; rows * FEATURES],
        intruder_counts: vec![0; rows],
        intruders: Vec::new(),
        aircraft: (0..rows as u32).collect(),
    }
}
