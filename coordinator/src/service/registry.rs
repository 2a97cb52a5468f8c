//! The learner registry: a company's learner registers (its identity checked, an older one
//! superseded), the coordinator follows it, and the campaign waits for its learners.

use std::time::Duration;

use skysep_node::authz::require_company;
use skysep_node::client::request;
use skysep_node::identity::{Identity, Peer};
use skysep_node::ticket::TicketSigner;
use skysep_proto::v1::{self, learner_client::LearnerClient};
use tokio_util::sync::CancellationToken;
use tonic::Status;

use crate::service::state::{CoordinatorService, Follow, LearnerEntry, lock_err, unix_ms};

impl CoordinatorService {
    /// A channel to `fleet`'s learner at `address` (under TLS it must present that learner's
    /// certificate).
    pub(super) fn learner_channel(
        &self,
        fleet: &str,
        address: &str,
    ) -> Result<tonic::transport::Channel, Status> {
        self.inner
            .settings
            .transport
            .channel(address, &Identity::learner(fleet))
            .map_err(|e| Status::invalid_argument(e.to_string()))
    }

    /// Waits until every learning fleet's learner has trained on all it committed and its
    /// final weights are cached, then opens evaluation.
    pub(super) async fn await_learners(self) {
        let learned = match self.inner.state.lock() {
            Ok(s) => s.campaign.learning_fleets(),
            Err(_) => return,
        };
        loop {
            let mut ready = true;
            for fleet in &learned {
                let (addr, cached) = match self.inner.state.lock() {
                    Ok(s) => (
                        s.learners.get(fleet).map(|l| l.address.clone()),
                        s.versions.get(fleet).copied(),
                    ),
                    Err(_) => return,
                };
                let Some(addr) = addr else {
                    ready = false;
                    break;
                };
                let info = match self.learner_channel(fleet, &addr) {
                    Ok(ch) => {
                        LearnerClient::new(ch)
                            .info(request(v1::InfoRequest {}))
                            .await
                    }
                    Err(e) => Err(e),
                };
                match info {
                    Ok(i) if i.get_ref().queued == 0 && cached == Some(i.get_ref().version) => {}
                    _ => {
                        ready = false;
                        break;
                    }
                }
            }
            if ready {
                if let Ok(mut s) = self.inner.state.lock() {
                    s.campaign.open_eval();
                }
                tracing::info!("training done; every learner is up to date; evaluating");
                self.bump();
                return;
            }
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(100)) => {}
                _ = self.inner.shutdown.cancelled() => return,
            }
        }
    }

    /// Registers (or refreshes, or swaps) fleet `fleet`'s learner at `address` (with its Act
    /// socket `act_socket`, "" for none).
    pub(super) async fn register(
        &self,
        peer: &Peer,
        fleet: &str,
        address: &str,
        started_ms: u64,
        act_socket: &str,
    ) -> Result<v1::RegisterLearnerResponse, Status> {
        // Only company F's learner may register (and so swap) F's learner.
        if let Peer::Verified(id) = peer
            && *id != Identity::learner(fleet)
        {
            require_company(peer, fleet, "register a learner")?;
            if !matches!(id, Identity::Learner { .. }) {
                return Err(Status::permission_denied(format!(
                    "{id} may not register a learner for company `{fleet}`: rule `only company {fleet}'s learner`"
                )));
            }
        }
        let ticket_key = self
            .inner
            .tickets
            .as_ref()
            .map(TicketSigner::public_key)
            .unwrap_or_default();
        let e = &self.inner.settings.campaign;
        let Some(co) = e.fleets.iter().find(|c| c.name == fleet) else {
            let known: Vec<&str> = e.fleets.iter().map(|c| c.name.as_str()).collect();
            return Err(Status::not_found(format!(
                "unknown fleet `{fleet}` (this campaign has: {})",
                known.join(", ")
            )));
        };
        if !co.policy.is_learnable() {
            return Err(Status::failed_precondition(format!(
                "fleet `{fleet}` flies the fixed {} policy and takes no learner",
                co.policy.as_str()
            )));
        }
        if !(address.starts_with("http://") || address.starts_with("https://")) {
            return Err(Status::invalid_argument(format!(
                "address `{address}`: expected http://host:port"
            )));
        }
        if !act_socket.is_empty() {
            skysep_node::act_wire::check_socket_path(act_socket)
                .map_err(|e| Status::invalid_argument(format!("act_socket: {e}")))?;
        }
        {
            let mut s = self.inner.state.lock().map_err(lock_err)?;
            if let Some(l) = s.learners.get_mut(fleet) {
                // The same process again is a refresh. A process started later at the same
                // address (restarted in place, as under compose) is a new learner: its
                // versions may have gone back to its checkpoint's, so it gets a new
                // generation and actors wait for its weights.
                let restarted = l.started_ms > 0 && started_ms > l.started_ms;
                if l.address == address && !restarted {
                    l.started_ms = l.started_ms.max(started_ms);
                    return Ok(v1::RegisterLearnerResponse {
                        generation: l.generation,
                        info: None,
                        ticket_key,
                    });
                }
                // A swap has one owner: the learner started later. The older one learns it
                // here, before anything is dialled, and stops registering.
                if started_ms > 0 && l.started_ms > 0 && started_ms < l.started_ms {
                    return Err(superseded(peer, fleet, address, l));
                }
            }
        }
        // A new learner: check that it is who it says before routing episodes to it (under
        // TLS its server certificate must be F's learner's, too).
        let ch = self.learner_channel(fleet, address)?;
        let info = LearnerClient::new(ch)
            .info(request(v1::InfoRequest {}))
            .await
            .map_err(|e| {
                Status::unavailable(format!(
                    "learner at {address} did not answer Info: {}",
                    e.message()
                ))
            })?
            .into_inner();
        if info.fleet != fleet {
            return Err(Status::failed_precondition(format!(
                "learner at {address} trains fleet `{}`, not `{fleet}`",
                info.fleet
            )));
        }
        if info.weights_private && !co.is_private() {
            return Err(Status::failed_precondition(format!(
                "learner at {address} keeps fleet `{fleet}`'s weights private (--private), but this campaign shares them: set weights = \"private\" for `{fleet}` in the campaign file"
            )));
        }
        if info.features != skysep_proto::FEATURES {
            return Err(Status::failed_precondition(format!(
                "learner at {address} uses {} features; this coordinator {}",
                info.features,
                skysep_proto::FEATURES
            )));
        }
        let stop = CancellationToken::new();
        let generation = {
            let mut s = self.inner.state.lock().map_err(lock_err)?;
            // Checked again under the lock: a later learner may have registered meanwhile.
            if let Some(l) = s.learners.get(fleet)
                && l.address != address
                && started_ms > 0
                && started_ms < l.started_ms
            {
                return Err(superseded(peer, fleet, address, l));
            }
            let g = s.generations.entry(fleet.to_string()).or_insert(0);
            *g += 1;
            let g = *g;
            if let Some(old) = s.learners.insert(
                fleet.to_string(),
                LearnerEntry {
                    address: address.to_string(),
                    act_socket: act_socket.to_string(),
                    generation: g,
                    registered_ms: unix_ms(),
                    started_ms,
                    stop: stop.clone(),
                },
            ) {
                old.stop.cancel();
            }
            // New assignments wait for the new learner's weights (or version).
            s.weights.remove(fleet);
            s.versions.remove(fleet);
            s.campaign.learner_replaced(fleet);
            g
        };
        tracing::info!(
            target: "skysep::audit",
            event = "registered",
            peer = %peer,
            %fleet,
            %address,
            generation,
            version = info.version,
            swap = generation > 1,
            "learner registered"
        );
        let follow = Follow {
            fleet: fleet.to_string(),
            address: address.to_string(),
            generation,
            private: co.is_private(),
        };
        tokio::spawn(self.clone().follow(follow, stop));
        self.bump();
        Ok(v1::RegisterLearnerResponse {
            generation,
            info: Some(info),
            ticket_key,
        })
    }
}

/// The refusal of a registration by a learner started before `owner`, fleet's current one
/// (written to the audit log).
pub(super) fn superseded(peer: &Peer, fleet: &str, address: &str, owner: &LearnerEntry) -> Status {
    tracing::info!(
        target: "skysep::audit",
        event = "superseded",
        peer = %peer,
        %fleet,
        %address,
        owner = %owner.address,
        generation = owner.generation,
        "registration refused: a learner started later owns the fleet"
    );
    Status::failed_precondition(format!(
        "superseded: fleet `{fleet}` is owned by the learner at {} (started later; generation {})",
        owner.address, owner.generation
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_superseded_registration_is_refused_naming_the_current_learner() {
        let owner = LearnerEntry {
            address: "https://10.0.0.2:50051".into(),
            act_socket: String::new(),
            generation: 5,
            registered_ms: 1,
            started_ms: 2,
            stop: CancellationToken::new(),
        };
        let peer = Peer::Insecure;
        let s = superseded(&peer, "A", "https://10.0.0.9:50051", &owner);
        assert_eq!(s.code(), tonic::Code::FailedPrecondition);
        assert!(
            s.message()
                .contains("fleet `A` is owned by the learner at https://10.0.0.2:50051")
                && s.message().contains("generation 5"),
            "{s:?}"
        );
    }
}
