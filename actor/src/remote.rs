//! A private fleet's policy as an actor sees it (docs/privacy.md): the actor holds no
//! weights, and every decision is one round trip on the fleet's learner's `Act` stream. It
//! runs on the episode's own blocking thread and waits on the runtime from there, so a slow
//! learner holds up only the slot whose episode it is deciding; each wait is bounded by a
//! deadline, and a broken stream fails the episode (the runner stops it; the coordinator
//! re-issues it).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use skysep_proto::convert::{LOGP_RANGE, VALUE_RANGE};
use skysep_proto::v1::{self, act_request, act_response, learner_client::LearnerClient};
use skysep_sim::model::FEATURES;
use skysep_sim::policy::Policy;
use skysep_sim::{Action, Env};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// Deadline of one `Act` round trip (open or step).
pub const ACT_STEP_DEADLINE: Duration = Duration::from_secs(10);

/// Round trips an actor made, for `skysep bench service` and the metrics.
#[derive(Debug, Default)]
pub struct ActCounters {
    /// Decisions received.
    pub steps: AtomicU64,
    /// Their round trips, summed (ns).
    pub rtt_ns: AtomicU64,
    /// Rows of the learner's forwards they were batched into, summed.
    pub batch_rows: AtomicU64,
    /// Rows this actor sent, summed.
    pub rows: AtomicU64,
}

/// A fleet policy deciding through its learner's `Act`.
pub struct RemotePolicy {
    handle: tokio::runtime::Handle,
    tx: mpsc::Sender<v1::ActRequest>,
    inbound: tonic::Streaming<v1::ActResponse>,
    /// The sampling seed the stream was opened with (the runner must reset to it).
    seed: u64,
    /// The version the learner pinned for this episode.
    pub version: u64,
    step: u32,
    logp: Vec<f32>,
    values: Vec<f32>,
    failure: Option<String>,
    stop: CancellationToken,
    counters: Arc<ActCounters>,
}

impl RemotePolicy {
    /// Opens `open`'s stream on `client` and waits (at most [`ACT_STEP_DEADLINE`]) for the
    /// learner to pin a version.
    pub async fn open(
        mut client: LearnerClient<tonic::transport::Channel>,
        open: v1::ActOpen,
        stream_deadline: Duration,
        stop: CancellationToken,
        counters: Arc<ActCounters>,
    ) -> Result<Self, tonic::Status> {
        let seed = open.seed;
        let (tx, rx) = mpsc::channel(2);
        let first = v1::ActRequest {
            msg: Some(act_request::Msg::Open(open)),
        };
        tx.send(first)
            .await
            .map_err(|_| tonic::Status::internal("act channel closed"))?;
        let mut req = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
        req.set_timeout(stream_deadline);
        let opened = async {
            let mut inbound = client.act(req).await?.into_inner();
            match inbound.message().await? {
                Some(v1::ActResponse {
                    msg: Some(act_response::Msg::Opened(o)),
                }) => Ok((inbound, o.policy_version)),
                _ => Err(tonic::Status::internal(
                    "learner did not answer the Act open with opened",
                )),
            }
        };
        let (inbound, version) = tokio::select! {
            r = tokio::time::timeout(ACT_STEP_DEADLINE, opened) => r.map_err(|_| tonic::Status::deadline_exceeded(format!("Act open: no answer in {} s", ACT_STEP_DEADLINE.as_secs())))??,
            _ = stop.cancelled() => return Err(tonic::Status::cancelled("session ended")),
        };
        Ok(Self {
            handle: tokio::runtime::Handle::current(),
            tx,
            inbound,
            seed,
            version,
            step: 0,
            logp: Vec::new(),
            values: Vec::new(),
            failure: None,
            stop,
            counters,
        })
    }

    /// One round trip: `step` out, its decision back, within the deadline.
    fn round_trip(&mut self, step: v1::ActStep, rows: usize) -> Result<v1::ActDecision, String> {
        let (tx, inbound, stop) = (&self.tx, &mut self.inbound, &self.stop);
        let want = self.step;
        let t0 = Instant::now();
        let r = self.handle.block_on(async {
            let trip = async {
                tx.send(v1::ActRequest {
                    msg: Some(act_request::Msg::Step(step)),
                })
                .await
                .map_err(|_| "Act stream closed".to_string())?;
                match inbound.message().await {
                    Ok(Some(v1::ActResponse {
                        msg: Some(act_response::Msg::Decision(d)),
                    })) => Ok(d),
                    Ok(_) => Err("learner ended the Act stream".to_string()),
                    Err(st) => Err(format!("{:?}: {}", st.code(), st.message())),
                }
            };
            tokio::select! {
                r = tokio::time::timeout(ACT_STEP_DEADLINE, trip) => r.map_err(|_| format!("no decision in {} s", ACT_STEP_DEADLINE.as_secs()))?,
                _ = stop.cancelled() => Err("session ended".to_string()),
            }
        })?;
        let c = &self.counters;
        c.steps.fetch_add(1, Ordering::Relaxed);
        c.rtt_ns
            .fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        c.batch_rows
            .fetch_add(u64::from(r.batch_rows), Ordering::Relaxed);
        c.rows.fetch_add(rows as u64, Ordering::Relaxed);
        check_decision(&r, want, rows)?;
        Ok(r)
    }
}

/// What the actor requires of a decision before acting on it (the learner is another
/// company's process: its answer is input like any other).
fn check_decision(d: &v1::ActDecision, step: u32, rows: usize) -> Result<(), String> {
    if d.step != step {
        return Err(format!("decision for step {}, expected {step}", d.step));
    }
    if d.actions.len() != rows || d.logp.len() != rows || d.value.len() != rows {
        return Err(format!(
            "decision has {}/{}/{} actions/logp/value for {rows} aircraft",
            d.actions.len(),
            d.logp.len(),
            d.value.len()
        ));
    }
    if let Some(i) = d.actions.iter().position(|&a| a > 2) {
        return Err(format!("decision.actions[{i}] = {}", d.actions[i]));
    }
    for (name, v, (lo, hi)) in [
        ("logp", &d.logp, LOGP_RANGE),
        ("value", &d.value, VALUE_RANGE),
    ] {
        if let Some(i) = v.iter().position(|x| !(lo..=hi).contains(x)) {
            return Err(format!(
                "decision.{name}[{i}] = {} is outside [{lo}, {hi}]",
                v[i]
            ));
        }
    }
    Ok(())
}

impl Policy for RemotePolicy {
    fn name(&self) -> &str {
        "ppoa2c"
    }

    fn reset(&mut self, seed: u64) {
        // The learner samples with the seed of the open; the runner's must be the same.
        if seed != self.seed && self.failure.is_none() {
            self.failure = Some(format!(
                "policy seed {seed} differs from the Act stream's {}",
                self.seed
            ));
        }
    }

    fn act(&mut self, env: &Env, ids: &[usize], out: &mut [Action]) {
        self.logp.clear();
        self.values.clear();
        if self.failure.is_some() || ids.is_empty() {
            // No aircraft: no decision (local inference draws nothing either).
            out.iter_mut().for_each(|o| *o = Action::Hold);
            self.logp.resize(ids.len(), 0.0);
            self.values.resize(ids.len(), 0.0);
            return;
        }
        let mut own = Vec::with_capacity(ids.len() * FEATURES);
        let mut counts = Vec::with_capacity(ids.len());
        let mut intruders = Vec::new();
        for &i in ids {
            own.extend_from_slice(env.ownship_features(i));
            let n = env.intruder_count(i);
            counts.push(n as u32);
            intruders.extend(env.intruder_features(i)[..n].iter().flatten());
        }
        let step = v1::ActStep {
            step: self.step,
            features: FEATURES as u32,
            own,
            intruder_counts: counts,
            intruders,
        };
        match self.round_trip(step, ids.len()) {
            Ok(d) => {
                for (o, &a) in out.iter_mut().zip(&d.actions) {
                    *o = Action::ALL[a as usize];
                }
                self.logp = d.logp;
                self.values = d.value;
                self.step += 1;
            }
            Err(e) => {
                self.failure = Some(format!("Act step {}: {e}", self.step));
                out.iter_mut().for_each(|o| *o = Action::Hold);
                self.logp.resize(ids.len(), 0.0);
                self.values.resize(ids.len(), 0.0);
            }
        }
    }

    fn learning_outputs(&self) -> Option<(&[f32], &[f32])> {
        Some((&self.logp, &self.values))
    }

    fn failure(&self) -> Option<String> {
        self.failure.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decision() -> v1::ActDecision {
        v1::ActDecision {
            step: 3,
            actions: vec![0, 2],
            logp: vec![-0.5, -1.0],
            value: vec![0.1, -3.0],
            batch_rows: 2,
        }
    }

    #[test]
    fn a_decision_must_answer_this_step_for_every_aircraft_within_range() {
        assert!(check_decision(&decision(), 3, 2).is_ok());
        assert!(
            check_decision(&decision(), 4, 2)
                .unwrap_err()
                .contains("step 3")
        );
        assert!(
            check_decision(&decision(), 3, 3)
                .unwrap_err()
                .contains("3 aircraft")
        );
        let mut d = decision();
        d.actions[1] = 3;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("actions[1]"));
        let mut d = decision();
        d.logp[0] = 0.5;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("logp[0]"));
        let mut d = decision();
        d.value[1] = f32::NAN;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("value[1]"));
    }
}
