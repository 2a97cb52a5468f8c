//! The live dashboard (docs/observability.md#the-dashboard): one self-contained page and the
//! JSON it polls, served beside `/metrics`. Everything on it is what the coordinator already
//! holds (its campaign, the finished episodes, the learners it follows, the shared weights it
//! relays), plus each learner's `Info`, asked at most once per [`INFO_EVERY`] however many
//! pages poll. The latest episode is re-simulated from its seed, policies and the relayed
//! weights that flew it, and shown only if that gives exactly the record its actor reported;
//! an episode with a private company's fleet cannot be (its weights never come here).

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::Router;
use axum::http::header;
use axum::response::{Html, IntoResponse};
use axum::routing::get;
use serde_json::{Value, json};
use skysep_proto::v1;
use skysep_sim::policy::{ActionMode, PolicySpec, Ppoa2cWeights, RuleParams};
use skysep_sim::rollout::Runner;
use skysep_sim::setup::EpisodeSetup;

use super::cache::*;
use super::state::CoordinatorService;

const PAGE: &str = include_str!("dashboard.html");
use crate::campaign::{Finished, Phase};

/// The routes: `/` (the page), `/api/state` (campaign, curves, learners, NMACs) and
/// `/api/latest` (the latest episode's track, when it can be re-simulated).
pub fn router(svc: CoordinatorService) -> Router {
    let state_svc = svc.clone();
    let latest_svc = svc;
    Router::new()
        .route(
            "/",
            get(|| async { ([(header::CACHE_CONTROL, "no-store")], Html(PAGE)) }),
        )
        .route(
            "/api/state",
            get(move || {
                let svc = state_svc.clone();
                async move { json_text(svc.dashboard_state_text().await) }
            }),
        )
        .route(
            "/api/latest",
            get(move || {
                let svc = latest_svc.clone();
                async move {
                    let v = tokio::task::spawn_blocking(move || svc.dashboard_latest())
                        .await
                        .unwrap_or_else(|e| json!({"error": e.to_string()}));
                    json_response(v)
                }
            }),
        )
}

fn json_response(v: Value) -> impl IntoResponse {
    json_text(Arc::new(v.to_string()))
}

fn json_text(text: Arc<String>) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "application/json"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        String::clone(&text),
    )
}

/// Evenly thinned indices of `n` points, at most `max`, always with the last one.
pub fn thin(n: usize, max: usize) -> Vec<usize> {
    if n <= max {
        return (0..n).collect();
    }
    if max < 2 {
        return vec![n - 1];
    }
    let mut v: Vec<usize> = (0..max - 1).map(|k| k * (n - 1) / (max - 1)).collect();
    v.push(n - 1);
    v.dedup();
    v
}

/// Per company, its training curves over finished training episodes (in episode order).
pub fn curves(finished: &[Finished], companies: &[String]) -> Value {
    let mut out = serde_json::Map::new();
    for c in companies {
        let mut rows: Vec<(u64, &skysep_sim::metrics::FleetEpisode)> = finished
            .iter()
            .filter(|f| f.phase == Phase::Train)
            .filter_map(|f| {
                let slot = f.fleets.iter().position(|x| x == c)?;
                Some((f.record.episode, f.record.fleets.get(slot)?))
            })
            .collect();
        rows.sort_by_key(|r| r.0);
        let keep = thin(rows.len(), CURVE_POINTS);
        let pick = |g: &dyn Fn(&skysep_sim::metrics::FleetEpisode) -> Option<f64>| -> Vec<Value> {
            keep.iter()
                .map(|&i| g(rows[i].1).map_or(Value::Null, |x| json!(x)))
                .collect()
        };
        out.insert(
            c.clone(),
            json!({
                "episode": keep.iter().map(|&i| rows[i].0).collect::<Vec<_>>(),
                "return": pick(&|f| Some(f.reward_sum / f64::from(f.aircraft.max(1)))),
                "arrivals": pick(&|f| Some(f64::from(f.successes))),
                "nmac_losses": pick(&|f| Some(f64::from(f.nmac_losses))),
                "mission_min": pick(&|f| (f.successes > 0).then(|| f.mission_time_sum_s / f64::from(f.successes) / 60.0)),
            }),
        );
    }
    Value::Object(out)
}

impl CoordinatorService {
    /// [`CoordinatorService::dashboard_state`] as JSON text, reused for [`STATE_EVERY`].
    pub async fn dashboard_state_text(&self) -> Arc<String> {
        if let Ok(cache) = self.inner.dashboard.cache.lock()
            && let Some((at, text)) = &cache.state
            && at.elapsed() < STATE_EVERY
        {
            return Arc::clone(text);
        }
        let text = Arc::new(self.dashboard_state().await.to_string());
        if let Ok(mut cache) = self.inner.dashboard.cache.lock() {
            cache.state = Some((Instant::now(), Arc::clone(&text)));
        }
        text
    }

    /// The page's view of the campaign now.
    pub async fn dashboard_state(&self) -> Value {
        let info = self.learner_info().await;
        let Ok(s) = self.inner.state.lock() else {
            return json!({"error": "coordinator state lock poisoned"});
        };
        let c = &s.campaign;
        let spec = c.spec();
        let finished = c.finished();
        let elapsed = self.inner.started.elapsed().as_secs_f64();
        // Rate over the last minute of finished episodes (the whole run when shorter).
        let recent: Vec<f64> = finished
            .iter()
            .rev()
            .map(|f| f.t_s)
            .take_while(|&t| t >= elapsed - 60.0)
            .collect();
        let rate = match recent.last() {
            Some(&first) if recent.len() >= 2 && elapsed > first => {
                recent.len() as f64 / (elapsed - first).max(1e-3)
            }
            _ => 0.0,
        };
        let left = c.target().saturating_sub(c.done());
        let companies: Vec<String> = spec.fleets.iter().map(|f| f.name.clone()).collect();
        let lag = |company: &str| -> Option<f64> {
            let q = s.lags.get(company).filter(|q| !q.is_empty())?;
            Some(q.iter().sum::<u64>() as f64 / q.len() as f64)
        };
        let nmacs: Vec<Value> = finished
            .iter()
            .rev()
            .flat_map(|f| {
                f.record.nmac_events.iter().map(move |n| {
                    json!({
                        "episode": f.record.episode,
                        "phase": match f.phase { Phase::Train => "train", Phase::Eval => "eval" },
                        "t_s": n.t_s, "x": n.midpoint.x, "y": n.midpoint.y, "d_min_m": n.d_min_m,
                        "companies": [f.fleets.get(n.fleets.0), f.fleets.get(n.fleets.1)],
                    })
                })
            })
            .take(RECENT_NMACS)
            .collect();
        let mut actors: Vec<Value> = s
            .actors
            .iter()
            .map(|(id, slots)| json!({"id": id, "slots": slots}))
            .collect();
        actors.sort_by(|a, b| a["id"].as_str().cmp(&b["id"].as_str()));
        json!({
            "campaign": {
                "done": c.done(), "target": c.target(), "lost": c.lost(), "finished": c.is_finished(),
                "train_target": spec.episodes, "eval_target": spec.eval_episodes,
                "elapsed_s": elapsed, "episodes_per_s": rate,
                "eta_s": if rate > 0.0 { json!(left as f64 / rate) } else { Value::Null },
                "lockstep": spec.lockstep,
            },
            "companies": spec.fleets.iter().map(|f| {
                let l = s.learners.get(&f.name);
                json!({
                    "name": f.name, "policy": f.policy.to_string(), "config": f.config,
                    "private": f.is_private(),
                    "learner": l.map(|l| json!({"address": l.address, "generation": l.generation})),
                    "version": s.versions.get(&f.name),
                    "policy_lag": lag(&f.name),
                    "info": info.get(&f.name),
                })
            }).collect::<Vec<_>>(),
            "actors": actors,
            "curves": curves(finished, &companies),
            "nmacs": nmacs,
            "scenario": self.scenario_view(),
            "latest_episode": finished.last().map(|f| json!({"id": f.episode_id, "episode": f.record.episode})),
        })
    }

    fn scenario_view(&self) -> Value {
        let sc = &self.inner.settings.scenario;
        json!({
            "name": sc.name,
            "waypoints": sc.waypoints.iter().map(|w| json!({"name": w.name, "x": w.pos.x, "y": w.pos.y})).collect::<Vec<_>>(),
            "bottlenecks": sc.bottlenecks.iter().map(|b| json!({"name": b.name, "waypoint": b.waypoint})).collect::<Vec<_>>(),
            "routes": sc.routes.iter().enumerate().map(|(k, r)| json!({
                "name": r.name,
                "slot": sc.fleets.iter().position(|f| f.routes.contains(&k)),
                "points": r.geom.points.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
        })
    }

    /// Each following learner's `Info` (as JSON), asked at most every [`INFO_EVERY`].
    async fn learner_info(&self) -> serde_json::Map<String, Value> {
        let mut learners: Vec<(String, String)> = match self.inner.state.lock() {
            Ok(s) => s
                .learners
                .iter()
                .map(|(f, l)| (f.clone(), l.address.clone()))
                .collect(),
            Err(_) => Vec::new(),
        };
        learners.sort();
        // Fresh answers from the same learners are reused: pages poll, learners train.
        if let Ok(cache) = self.inner.dashboard.cache.lock()
            && let Some((at, of, v)) = &cache.info
            && at.elapsed() < INFO_EVERY
            && *of == learners
        {
            return v.as_object().cloned().unwrap_or_default();
        }
        let mut out = serde_json::Map::new();
        for (fleet, address) in learners.clone() {
            let v = match self.learner_channel(&fleet, &address) {
                Ok(ch) => {
                    let mut client = v1::learner_client::LearnerClient::new(ch);
                    let mut req = tonic::Request::new(v1::InfoRequest {});
                    req.set_timeout(Duration::from_secs(1));
                    match tokio::time::timeout(Duration::from_secs(2), client.info(req)).await {
                        Ok(Ok(r)) => {
                            let i = r.into_inner();
                            json!({
                                "version": i.version, "queued": i.queued, "device": i.device,
                                "accepted": i.episodes_accepted, "stale": i.episodes_stale,
                                "rejected": i.episodes_rejected, "transitions": i.transitions_accepted,
                                "skipped": i.updates_skipped, "max_policy_lag": i.max_policy_lag,
                            })
                        }
                        Ok(Err(e)) => json!({"error": e.message()}),
                        Err(_) => json!({"error": "no answer within 2 s"}),
                    }
                }
                Err(e) => json!({"error": e.message()}),
            };
            out.insert(fleet, v);
        }
        if let Ok(mut cache) = self.inner.dashboard.cache.lock() {
            cache.info = Some((Instant::now(), learners, Value::Object(out.clone())));
        }
        out
    }

    /// Keeps `w` among the last [`WEIGHTS_KEPT`] relayed weights of its fleet.
    pub(crate) fn keep_weights(history: &mut VecDeque<Arc<v1::Weights>>, w: Arc<v1::Weights>) {
        history.push_back(w);
        while history.len() > WEIGHTS_KEPT {
            history.pop_front();
        }
    }

    /// The latest finished episode's track, re-simulated and checked against its record.
    pub fn dashboard_latest(&self) -> Value {
        // One re-simulation at a time; a page that waited here finds the result cached.
        let _gate = self.inner.dashboard.resim.lock();
        let (f, spec, weights) = {
            let Ok(s) = self.inner.state.lock() else {
                return json!({"error": "coordinator state lock poisoned"});
            };
            let Some(f) = s.campaign.finished().last().cloned() else {
                return json!({"error": "no episode has finished yet"});
            };
            if let Ok(cache) = self.inner.dashboard.cache.lock()
                && let Some((id, v)) = &cache.latest
                && *id == f.episode_id
            {
                return v.clone();
            }
            let spec = s.campaign.spec().clone();
            let mut weights = Vec::new();
            for (slot, company) in f.fleets.iter().enumerate() {
                let version = f.versions.get(slot).copied().unwrap_or(0);
                weights.push(
                    s.weight_history
                        .get(company)
                        .and_then(|h| h.iter().find(|w| w.version == version).cloned()),
                );
            }
            (f, spec, weights)
        };
        let v = match self.resimulate(&f, &spec, &weights) {
            Ok(track) => json!({"episode": f.record.episode, "id": f.episode_id,
                "phase": match f.phase { Phase::Train => "train", Phase::Eval => "eval" },
                "companies": f.fleets, "versions": f.versions, "track": track}),
            Err(why) => json!({"episode": f.record.episode, "id": f.episode_id, "error": why}),
        };
        if let Ok(mut cache) = self.inner.dashboard.cache.lock() {
            cache.latest = Some((f.episode_id.clone(), v.clone()));
        }
        v
    }

    fn resimulate(
        &self,
        f: &Finished,
        spec: &crate::CampaignSpec,
        weights: &[Option<Arc<v1::Weights>>],
    ) -> Result<skysep_sim::track::Track, String> {
        let sc = &self.inner.settings.scenario;
        let mode = match f.phase {
            Phase::Train => ActionMode::Sample,
            Phase::Eval => ActionMode::Greedy,
        };
        // Built as the actor built it (the same set-up, progress weights included), so the
        // episode re-flies exactly.
        let mut setup = EpisodeSetup::new(Arc::clone(sc), RuleParams::default())
            .with_progress_scales(f.progress_scales.clone());
        for (slot, company) in f.fleets.iter().enumerate() {
            let c = spec
                .fleets
                .iter()
                .find(|c| &c.name == company)
                .ok_or_else(|| format!("company {company} is not in the campaign"))?;
            let w = if c.policy.is_learnable() {
                if c.is_private() {
                    return Err(format!(
                        "company {company}'s weights are private: its episodes are not re-simulated here"
                    ));
                }
                let w = weights.get(slot).cloned().flatten().ok_or_else(|| {
                    format!("company {company}'s weights of that episode are no longer kept")
                })?;
                Some(Arc::new(
                    Ppoa2cWeights::from_safetensors(&w.safetensors).map_err(|e| e.to_string())?,
                ))
            } else {
                None
            };
            setup = setup.slot(PolicySpec::new(c.policy, c.config.clone()), w, mode);
        }
        let (mut env, mut policies) = setup
            .build()
            .map_err(|e| format!("the episode cannot be set up again: {e}"))?;
        let (rec, track) =
            Runner::default().run_tracked(&mut env, &mut policies, f.record.episode, f.record.seed);
        if rec != f.record {
            return Err("re-simulation differs from the actor's report; not shown".into());
        }
        Ok(track)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_the_ends_and_at_most_the_limit() {
        assert_eq!(thin(5, 10), vec![0, 1, 2, 3, 4]);
        let t = thin(10_000, 100);
        assert!(t.len() <= 100);
        assert_eq!(t.first(), Some(&0));
        assert_eq!(t.last(), Some(&9_999));
        assert!(t.windows(2).all(|w| w[0] < w[1]));
        assert!(thin(0, 100).is_empty());
    }
}
