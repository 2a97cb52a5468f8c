//! Actor sessions: assignments out (each learning fleet's part with a signed ticket), reports
//! in (each episode counted once and journaled), leases that expire, episodes lost and rerun.

use std::collections::HashSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

use skysep_node::tensorboard::{self, EventWriter};
use skysep_proto::convert;
use skysep_proto::v1::{self};
use skysep_sim::Scenario;
use skysep_sim::metrics::pair_names;
use tokio::sync::{broadcast, mpsc};
use tonic::{Status, Streaming};

use crate::campaign::{Finished, LearnerView, Next, Phase};
use crate::service::settings::TICKET_GRACE;
use crate::service::state::{CoordinatorService, lock_err, unix_ms};

/// What a ticket lets its holder ask of `fleet`'s learner in the episode of `seed`: that
/// episode's decision steps, the fleet's aircraft in it (under a traffic mix, those of the
/// multiple the seed draws) and its configuration's speed change over one step, in the
/// units of the speed feature (docs/privacy.md).
fn grant_bounds(
    sc: &Scenario,
    seed: u64,
    fleet: &str,
    config: &str,
    claims: &mut v1::TicketClaims,
) {
    let sc = sc.for_episode(seed).map_or(sc, |v| &**v);
    claims.max_steps = sc.horizon_steps;
    claims.max_rows = sc
        .fleet_index(fleet)
        .map_or(0, |f| sc.fleets[f].aircraft() as u32);
    claims.max_speed_change = sc.config(config).map_or(0.0, |c| {
        (c.accel_mps2 * sc.timing.dt_s / sc.observation.speed_scale_mps) as f32
    });
    claims.command_delay_steps = sc.disturbance.command_delay_steps;
}

impl CoordinatorService {
    /// Signs a ticket for each learning fleet of `a`, held by `actor` (under TLS).
    pub(super) fn sign_tickets(&self, actor: &str, a: &mut v1::Assignment) {
        let Some(signer) = &self.inner.tickets else {
            return;
        };
        let expires = unix_ms()
            + (Duration::from_secs(self.inner.settings.campaign.lease_s) + TICKET_GRACE).as_millis()
                as u64;
        let sc = &self.inner.settings.scenario;
        for fa in &mut a.fleets {
            let (Some(p), false) = (&fa.policy, fa.learner_address.is_empty()) else {
                continue;
            };
            let mut claims = v1::TicketClaims {
                episode_id: a.episode_id.clone(),
                fleet: p.fleet.clone(),
                learner_generation: fa.learner_generation,
                seed: a.seed,
                actor_id: actor.to_string(),
                expires_unix_ms: expires,
                ..Default::default()
            };
            grant_bounds(sc, a.seed, &p.fleet, &p.config, &mut claims);
            fa.ticket = Some(signer.sign(claims));
        }
    }

    /// The next assignment for `actor`, if any episode can run now.
    pub(super) fn take_assignment(&self, actor: &str) -> Option<v1::Assignment> {
        let mut a = self.take_unsigned(actor)?;
        self.sign_tickets(actor, &mut a);
        Some(a)
    }

    pub(super) fn take_unsigned(&self, actor: &str) -> Option<v1::Assignment> {
        let mut guard = self.inner.state.lock().ok()?;
        let s = &mut *guard;
        let (learners, versions) = (&s.learners, &s.versions);
        let view = |f: &str| {
            let l = learners.get(f)?;
            Some(LearnerView {
                address: l.address.clone(),
                act_socket: l.act_socket.clone(),
                generation: l.generation,
                weights_version: *versions.get(f)?,
            })
        };
        match s.campaign.take(actor, self.inner.started.elapsed(), view) {
            Next::Assign(a) => Some(a),
            Next::Wait => None,
            Next::CheckLearners => {
                tokio::spawn(self.clone().await_learners());
                None
            }
        }
    }

    /// Puts the episodes back in the queue (their actor is gone or failed them).
    pub(super) fn lose(&self, ids: impl IntoIterator<Item = String>) {
        let Ok(mut s) = self.inner.state.lock() else {
            return;
        };
        let n = s.campaign.lose(ids);
        drop(s);
        if n > 0 {
            self.inner.metrics.lost.inc_by(n);
            self.bump();
        }
    }

    /// Takes back episodes held past their lease; they are re-issued.
    pub(super) fn expire_leases(&self) {
        let Ok(mut s) = self.inner.state.lock() else {
            return;
        };
        let ids = s.campaign.expire(self.inner.started.elapsed());
        drop(s);
        if !ids.is_empty() {
            tracing::warn!(
                episodes = ids.len(),
                first = %ids[0],
                "episodes held past their lease; taken back and re-issued"
            );
            self.inner.metrics.lost.inc_by(ids.len() as u64);
            self.bump();
        }
    }

    /// Records a report; `Err` means the report is malformed.
    pub(super) fn complete(&self, actor: &str, r: &v1::EpisodeReport) -> Result<bool, Status> {
        let sc = &self.inner.settings.scenario;
        let rec = convert::record(
            r,
            sc.fleets.len(),
            pair_names(sc).len(),
            sc.bottlenecks.len(),
        )
        .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let t_s = self.inner.started.elapsed().as_secs_f64();
        let mut s = self.inner.state.lock().map_err(lock_err)?;
        // Actors act with the weights this coordinator relayed (or a private learner's Act,
        // whose versions it follows), so no report can name a version above the highest it
        // knows for that fleet, in any generation (a fabricated 10^12 is refused).
        for fr in &r.fleets {
            if let Some(&top) = s.max_relayed.get(&fr.fleet)
                && fr.policy_version > top
            {
                return Err(Status::invalid_argument(format!(
                    "report {}: fleet {} policy_version {} is above any version published for it ({top})",
                    r.episode_id, fr.fleet, fr.policy_version
                )));
            }
        }
        let lags: Vec<(String, u64)> = r
            .fleets
            .iter()
            .filter_map(|fr| {
                let top = *s.max_relayed.get(&fr.fleet)?;
                Some((fr.fleet.clone(), top.saturating_sub(fr.policy_version)))
            })
            .collect();
        let done = s
            .campaign
            .complete(actor, r, rec, t_s)
            .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let Some(f) = done else {
            tracing::warn!(episode = %r.episode_id, %actor, "report for an episode not outstanding; ignored");
            return Ok(false);
        };
        if let Ok(mut j) = self.inner.journal.lock()
            && let Some(j) = j.as_mut()
            && let Err(e) = j.append(f)
        {
            // The campaign's record of what is done can no longer be trusted to survive a
            // restart: stop now and say why, rather than run on and lose it.
            drop(s);
            self.fail(format!("journal write failed, stopping: {e}"));
            return Err(Status::unavailable("coordinator journal failed"));
        }
        self.board(f);
        if f.phase == Phase::Train {
            for (fleet, lag) in lags {
                let q = s.lags.entry(fleet).or_default();
                q.push_back(lag);
                if q.len() > crate::service::cache::LAG_WINDOW {
                    q.pop_front();
                }
            }
        }
        let (n, total) = (s.campaign.done(), s.campaign.target());
        drop(s);
        if n % 100 == 0 || n == total {
            tracing::info!(done = n, total, "episodes");
        }
        self.inner.metrics.episodes.inc();
        self.bump();
        Ok(true)
    }

    /// Writes a finished episode's scalars into each of its companies' TensorBoard files.
    pub(super) fn board(&self, f: &Finished) {
        let Some(dir) = &self.inner.settings.tensorboard else {
            return;
        };
        let Ok(mut board) = self.inner.board.lock() else {
            return;
        };
        let prefix = match f.phase {
            Phase::Train => "episode",
            Phase::Eval => "eval",
        };
        for (slot, company) in f.fleets.iter().enumerate() {
            let Some(fe) = f.record.fleets.get(slot) else {
                continue;
            };
            let w = match board.entry(company.clone()) {
                std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
                std::collections::hash_map::Entry::Vacant(v) => {
                    match EventWriter::create(&dir.join(company), "coordinator") {
                        Ok(w) => v.insert(w),
                        Err(e) => {
                            tracing::warn!(%company, error = %e, "TensorBoard file not created");
                            continue;
                        }
                    }
                }
            };
            let version = f.versions.get(slot).copied().unwrap_or(0);
            let mut scalars = tensorboard::episode_scalars(prefix, fe, version);
            scalars.push((
                format!("{prefix}/nmac_total"),
                f64::from(f.record.nmac_total),
            ));
            if let Err(e) = tensorboard::write_owned(w, f.record.episode, &scalars) {
                tracing::warn!(%company, error = %e, "TensorBoard scalars not written");
            }
        }
    }

    pub(super) async fn session(
        self,
        hello: v1::ActorHello,
        mut inbound: Streaming<v1::ActorMessage>,
        tx: mpsc::Sender<Result<v1::CoordinatorMessage, Status>>,
    ) {
        use v1::actor_message::Msg as In;
        use v1::coordinator_message::Msg as Out;
        let inner = Arc::clone(&self.inner);
        let actor = hello.actor_id.clone();
        let slots = hello.slots.clamp(1, 256) as usize;
        // A peer that stops reading fills the session's channel; the send then waits at most
        // the session timeout, so a reader that has gone quiet is dropped like a silent one.
        let send_timeout = inner.settings.session_timeout;
        let send = |m: Out| {
            let tx = tx.clone();
            let actor = actor.clone();
            async move {
                let msg = Ok(v1::CoordinatorMessage { msg: Some(m) });
                match tokio::time::timeout(send_timeout, tx.send(msg)).await {
                    Ok(r) => r.is_ok(),
                    Err(_) => {
                        tracing::warn!(%actor, "actor stopped reading past the session timeout; dropping it");
                        false
                    }
                }
            }
        };
        if let Ok(mut s) = inner.state.lock() {
            s.actors.insert(actor.clone(), slots as u32);
            inner.metrics.actors.set(s.actors.len() as i64);
        }
        tracing::info!(%actor, slots, "actor connected");
        let mut weights_rx = inner.weights_tx.subscribe();
        let cached: Vec<Arc<v1::Weights>> = inner
            .state
            .lock()
            .map(|s| s.weights.values().cloned().collect())
            .unwrap_or_default();
        let mut ok = send(Out::Start(v1::SessionStart {
            scenario_toml: inner.scenario_toml.clone(),
            session_timeout_ms: inner.settings.session_timeout.as_millis() as u64,
            rule_params_toml: String::new(),
        }))
        .await;
        for w in cached {
            ok = ok && send(Out::Weights((*w).clone())).await;
        }
        let mut running: HashSet<String> = HashSet::new();
        let mut work = inner.work.subscribe();
        let mut hb = tokio::time::interval(inner.settings.heartbeat);
        let mut last_heard = Instant::now();
        let mut told_finished = false;
        while ok {
            while running.len() < slots {
                match self.take_assignment(&actor) {
                    Some(a) => {
                        running.insert(a.episode_id.clone());
                        if !send(Out::Assignment(a)).await {
                            ok = false;
                            break;
                        }
                    }
                    None => break,
                }
            }
            if !ok {
                break;
            }
            if self.is_finished() && running.is_empty() && !told_finished {
                told_finished = send(Out::Finished(v1::Finished {})).await;
            }
            tokio::select! {
                m = inbound.message() => match m {
                    Ok(Some(v1::ActorMessage { msg: Some(m) })) => {
                        last_heard = Instant::now();
                        match m {
                            In::Hello(_) | In::Heartbeat(_) => {}
                            In::Report(r) => match self.complete(&actor, &r) {
                                Ok(_) => { running.remove(&r.episode_id); }
                                Err(st) => {
                                    tracing::warn!(%actor, error = %st.message(), "bad report; closing session");
                                    let _ = tx.try_send(Err(st));
                                    break;
                                }
                            },
                            In::Failed(f) => {
                                // Only the episodes this session holds: an actor can't cancel
                                // another's.
                                if running.remove(&f.episode_id) {
                                    tracing::warn!(%actor, episode = %f.episode_id, reason = %f.reason, "episode failed");
                                    self.lose([f.episode_id]);
                                } else {
                                    tracing::warn!(target: "skysep::audit", event = "refused", %actor, episode = %f.episode_id, "failure for an episode this actor does not hold; ignored");
                                }
                            }
                        }
                    }
                    Ok(Some(_)) => {
                        let _ = tx.try_send(Err(Status::invalid_argument("empty actor message")));
                        break;
                    }
                    Ok(None) | Err(_) => break,
                },
                w = weights_rx.recv() => match w {
                    Ok(w) => ok = send(Out::Weights((*w).clone())).await,
                    Err(broadcast::error::RecvError::Lagged(_)) => {
                        let cached: Vec<Arc<v1::Weights>> = inner.state.lock().map(|s| s.weights.values().cloned().collect()).unwrap_or_default();
                        for w in cached { ok = ok && send(Out::Weights((*w).clone())).await; }
                    }
                    Err(broadcast::error::RecvError::Closed) => break,
                },
                r = work.changed() => if r.is_err() { break },
                _ = hb.tick() => {
                    self.expire_leases();
                    if last_heard.elapsed() > inner.settings.session_timeout {
                        tracing::warn!(%actor, "actor silent past the session timeout; dropping it");
                        break;
                    }
                    ok = send(Out::Heartbeat(v1::Heartbeat { unix_ms: unix_ms() })).await;
                }
                _ = inner.shutdown.cancelled() => break,
            }
        }
        if !running.is_empty() {
            tracing::warn!(%actor, episodes = running.len(), "actor left with episodes running; they are lost and re-run");
        }
        self.lose(running);
        if let Ok(mut s) = inner.state.lock() {
            s.actors.remove(&actor);
            inner.metrics.actors.set(s.actors.len() as i64);
        }
        tracing::info!(%actor, "actor disconnected");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skysep_sim::rollout::Runner;
    use skysep_sim::setup::EpisodeSetup;

    use crate::service::testing::coordinator;

    #[test]
    fn a_ticket_under_a_traffic_mix_grants_the_steps_and_aircraft_of_the_multiple_its_seed_draws() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../docs/experiments/dense-grid-4x4-steady-mix-nmac5.toml"
        );
        let text = std::fs::read_to_string(path).unwrap();
        let sc = Scenario::from_toml_str(&text, path).unwrap();
        let mut seen = HashSet::new();
        for seed in 0..20 {
            let mut c = v1::TicketClaims::default();
            grant_bounds(&sc, seed, "C", "X", &mut c);
            let own = sc.for_episode(seed).unwrap();
            // C flies 2 routes: 5 aircraft per route at 1x, 25 at 5x.
            assert_eq!(c.max_rows as usize, own.fleets[2].aircraft());
            assert_eq!(c.max_steps, own.horizon_steps);
            assert!(c.max_speed_change > 0.0);
            seen.insert((c.max_rows, c.max_steps));
        }
        // Both multiples' bounds, each below the largest's where the 1x draws it.
        assert_eq!(seen.len(), 2, "{seen:?}");
        assert!(
            seen.iter()
                .any(|&(r, s)| r < sc.fleets[2].aircraft() as u32 && s < sc.horizon_steps)
        );
    }

    /// What an actor reports for `a`: the episode flown by the rule, as assigned.
    fn fly(c: &CoordinatorService, a: &v1::Assignment) -> v1::EpisodeReport {
        let sc = &c.inner.settings.scenario;
        let mut setup = EpisodeSetup::new(Arc::clone(sc), Default::default());
        for cfg in ["X", "Y"] {
            setup = setup.slot(
                skysep_sim::policy::PolicySpec::new(skysep_sim::policy::PolicyKind::RuleBased, cfg),
                None,
                skysep_sim::policy::ActionMode::Greedy,
            );
        }
        let (mut env, mut pols) = setup.build().unwrap();
        let rec = Runner::default().run(&mut env, &mut pols, a.episode, a.seed);
        convert::report(
            &rec,
            &a.episode_id,
            &["A".into(), "B".into()],
            &[0, 0],
            &[0, 0],
        )
    }

    #[tokio::test]
    async fn an_episode_lost_is_given_out_again_and_its_report_counts_once() {
        let c = coordinator("rule-based", 2);
        let a = c.take_unsigned("actor-1").expect("an assignment");
        c.lose([a.episode_id.clone()]);
        let again = c.take_unsigned("actor-2").expect("the lost episode again");
        assert_eq!((again.episode, again.seed), (a.episode, a.seed));
        let r = fly(&c, &again);
        assert!(c.complete("actor-2", &r).unwrap());
        assert!(
            !c.complete("actor-2", &r).unwrap(),
            "a second report is ignored"
        );
        assert_eq!(c.finished_len(), 1);
    }

    #[tokio::test]
    async fn a_report_naming_a_version_never_published_or_malformed_is_refused() {
        let c = coordinator("rule-based", 2);
        c.inner
            .state
            .lock()
            .unwrap()
            .max_relayed
            .insert("A".into(), 4);
        let a = c.take_unsigned("actor-1").unwrap();
        let mut r = fly(&c, &a);
        r.fleets[0].policy_version = 1_000_000_000_000;
        let e = c.complete("actor-1", &r).unwrap_err();
        assert!(
            e.message()
                .contains("above any version published for it (4)"),
            "{e:?}"
        );
        let mut short = fly(&c, &a);
        short.fleets.pop();
        assert_eq!(
            c.complete("actor-1", &short).unwrap_err().code(),
            tonic::Code::InvalidArgument
        );
        assert_eq!(c.finished_len(), 0, "nothing counted");
        assert!(c.complete("actor-1", &fly(&c, &a)).unwrap());
    }
}
