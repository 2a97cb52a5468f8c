//! The weights relay: each learner followed, each new version relayed to every actor (a
//! private company's version only).

use std::sync::Arc;

use skysep_node::client::Backoff;
use skysep_proto::v1::{self, learner_client::LearnerClient};
use skysep_sim::policy::Ppoa2cWeights;
use tokio_util::sync::CancellationToken;
use tonic::Status;

use crate::service::state::{CoordinatorService, FleetLabel, Follow};

impl CoordinatorService {
    /// Follows a learner while it is `fleet`'s current learner: its weights (relayed to
    /// actors), or for a private fleet only its versions.
    pub(super) async fn follow(self, f: Follow, stop: CancellationToken) {
        let mut backoff = Backoff::default();
        let token = self.inner.shutdown.child_token();
        loop {
            let r: Result<(), Status> = async {
                let ch = self.learner_channel(&f.fleet, &f.address)?;
                let mut client = LearnerClient::new(ch);
                if f.private {
                    let mut s = client
                        .watch_version(v1::WatchVersionRequest {})
                        .await?
                        .into_inner();
                    backoff.reset();
                    while let Some(v) = s.message().await? {
                        if v.fleet != f.fleet {
                            return Err(Status::failed_precondition("version of another fleet"));
                        }
                        if !self.publish(&f, v.version, None) {
                            return Ok(());
                        }
                    }
                    return Ok(());
                }
                let mut s = client
                    .watch_weights(v1::WatchWeightsRequest {})
                    .await?
                    .into_inner();
                backoff.reset();
                while let Some(w) = s.message().await? {
                    if w.fleet != f.fleet {
                        return Err(Status::failed_precondition("weights of another fleet"));
                    }
                    if let Err(e) = Ppoa2cWeights::from_safetensors(&w.safetensors) {
                        tracing::warn!(fleet = %f.fleet, error = %e, "learner sent unreadable weights; ignored");
                        continue;
                    }
                    let w = Arc::new(v1::Weights {
                        learner_generation: f.generation,
                        ..w
                    });
                    if !self.publish(&f, w.version, Some(w)) {
                        return Ok(());
                    }
                }
                Ok(())
            }
            .await;
            if let Err(e) = r {
                tracing::debug!(fleet = %f.fleet, error = %e, "learner stream ended");
            }
            let delay = backoff.next_delay();
            tokio::select! {
                _ = tokio::time::sleep(delay) => {}
                _ = stop.cancelled() => return,
                _ = token.cancelled() => return,
            }
        }
    }

    /// Records `f`'s new `version` (and relays its `weights`, if shared); false once its
    /// learner is no longer the fleet's current one.
    pub(super) fn publish(
        &self,
        f: &Follow,
        version: u64,
        weights: Option<Arc<v1::Weights>>,
    ) -> bool {
        {
            let Ok(mut st) = self.inner.state.lock() else {
                return false;
            };
            if st.learners.get(&f.fleet).map(|l| l.generation) != Some(f.generation) {
                return false;
            }
            st.versions.insert(f.fleet.clone(), version);
            let top = st.max_relayed.entry(f.fleet.clone()).or_insert(0);
            *top = (*top).max(version);
            if let Some(w) = weights {
                st.weights.insert(f.fleet.clone(), Arc::clone(&w));
                Self::keep_weights(
                    st.weight_history.entry(f.fleet.clone()).or_default(),
                    Arc::clone(&w),
                );
                // Broadcast inside the same critical section as the generation check: a
                // swapped-out learner's last weights then can't reach actors after its
                // successor's (the actor keeps the last weights it is sent).
                self.inner
                    .metrics
                    .relayed
                    .get_or_create(&FleetLabel {
                        fleet: f.fleet.clone(),
                    })
                    .inc();
                let _ = self.inner.weights_tx.send(w);
            }
        }
        self.inner
            .metrics
            .versions
            .get_or_create(&FleetLabel {
                fleet: f.fleet.clone(),
            })
            .set(version as i64);
        self.bump();
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio_util::sync::CancellationToken;

    use crate::service::cache::WEIGHTS_KEPT;
    use crate::service::state::LearnerEntry;
    use crate::service::testing::coordinator;

    fn weights(version: u64) -> Arc<v1::Weights> {
        Arc::new(v1::Weights {
            fleet: "A".into(),
            version,
            safetensors: vec![1, 2, 3],
            learner_generation: 0,
        })
    }

    #[test]
    fn only_the_current_learner_generations_versions_are_relayed_and_the_last_few_kept() {
        let c = coordinator("ppoa2c", 10);
        c.inner.state.lock().unwrap().learners.insert(
            "A".into(),
            LearnerEntry {
                address: "http://127.0.0.1:1".into(),
                act_socket: String::new(),
                generation: 2,
                registered_ms: 0,
                started_ms: 0,
                stop: CancellationToken::new(),
            },
        );
        let mut relayed = c.inner.weights_tx.subscribe();
        let follow = |generation| Follow {
            fleet: "A".into(),
            address: "http://127.0.0.1:1".into(),
            generation,
            private: false,
        };
        // A swapped-out learner (generation 1) is no longer followed: nothing relayed.
        assert!(!c.publish(&follow(1), 7, Some(weights(7))));
        assert!(relayed.try_recv().is_err());
        assert!(!c.inner.state.lock().unwrap().versions.contains_key("A"));
        for v in 1..=(WEIGHTS_KEPT as u64 + 2) {
            assert!(c.publish(&follow(2), v, Some(weights(v))));
            assert_eq!(relayed.try_recv().unwrap().version, v);
        }
        // A private fleet's version notice moves the version, relays no weights.
        let private = Follow {
            private: true,
            ..follow(2)
        };
        assert!(c.publish(&private, 3, None));
        assert!(relayed.try_recv().is_err());
        let st = c.inner.state.lock().unwrap();
        assert_eq!(st.versions["A"], 3);
        assert_eq!(
            st.max_relayed["A"],
            WEIGHTS_KEPT as u64 + 2,
            "the highest ever known"
        );
        let kept: Vec<u64> = st.weight_history["A"].iter().map(|w| w.version).collect();
        assert_eq!(kept, (3..=(WEIGHTS_KEPT as u64 + 2)).collect::<Vec<_>>());
    }
}
