//! Test helpers of the private rollout: an episode with one private fleet, as the worker
//! hands it to a group.

use std::sync::Arc;

use skysep_proto::v1::{self, learner_client::LearnerClient};
use skysep_sim::Env;
use skysep_sim::policy::Policy;
use skysep_sim::rollout::Episode;
use tokio::sync::oneshot;

use crate::remote::episode::{Outcome, PrivateEpisode, PrivateFleet, Route};
use crate::remote::policy::RemotePolicy;

/// A private episode of PPOA2C(X) (fleet 0, through the group) against Rule-based(Y), its
/// learner at an address nobody serves.
pub(super) fn private_episode(seed: u64) -> (PrivateEpisode, oneshot::Receiver<Outcome>) {
    let sc = Arc::new(skysep_sim::Scenario::frisco());
    let configs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
    let (remote, slot) = RemotePolicy::new(skysep_sim::seed::policy(seed, 0));
    let policies: Vec<Box<dyn Policy>> = vec![
        Box::new(remote),
        Box::new(skysep_sim::policy::RulePolicy::new(Default::default())),
    ];
    let episode = Episode::start(Env::new(sc, configs), policies, vec![true, false], 0, seed);
    let (reply, rx) = oneshot::channel();
    let pf = PrivateFleet {
        index: 0,
        learner: ("A".into(), "http://127.0.0.1:1".into(), String::new()),
        connect: Arc::new(|| {
            let ch = tonic::transport::Endpoint::from_static("http://127.0.0.1:1").connect_lazy();
            Ok(Route {
                grpc: LearnerClient::new(ch),
                connection: None,
            })
        }),
        open: v1::ActOpen {
            fleet: "A".into(),
            seed: skysep_sim::seed::policy(seed, 0),
            ..Default::default()
        },
        slot,
    };
    let e = PrivateEpisode {
        episode,
        private: vec![pf],
        local: vec![],
        reply,
    };
    (e, rx)
}
