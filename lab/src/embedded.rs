//! `skysep train` as the embedded all-in-one run: the coordinator, one learner per learnable
//! fleet and the actors start in this process on loopback ports, and talk gRPC exactly as
//! separate processes do. With lockstep and one actor slot (the default), episode k acts
//! with policy version k, like the synchronous loop of [`crate::train::run`].
//!
//! Every party has a throwaway identity from a CA that lives only in this process's memory,
//! and they talk mutual TLS with tickets, as separate processes do; the dashboard needs the
//! per-run token in the URL this run logs. Another user of the machine reaches the loopback
//! ports but can call nothing (docs/security.md#the-embedded-run).

use std::collections::HashMap;
use std::io::Write;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use skysep_actor::worker::{self, WorkerSettings, WorkerStats};
use skysep_coordinator::{CampaignSpec, Company, Pairing, Phase};
use skysep_learner::node::{self as learner_node, NodeAddrs};
use skysep_learner::service::LearnerSettings;
use skysep_node::identity::Identity;
use tokio_util::sync::CancellationToken;

use crate::eval::Progress;
use crate::train::{
    FleetRow, TrainOutcome, TrainPlan, checkpoint_path, csv_header, labels, make_trainer, write_row,
};
use crate::validation::Validator;

/// How the embedded run is laid out.
#[derive(Debug, Clone, Copy)]
pub struct Layout {
    /// Actor workers.
    pub actors: u32,
    /// Episode slots per actor.
    pub slots: u32,
    /// Lockstep episodes (see [`CampaignSpec::lockstep`]).
    pub lockstep: bool,
    /// Learners refuse episodes older than this many versions.
    pub max_policy_lag: u64,
    /// Cores this run may use (libtorch threads are split among its learners).
    pub cores: usize,
    /// Serve the coordinator's metrics and dashboard here (port 0 picks one), if anywhere.
    pub dashboard: Option<std::net::SocketAddr>,
}

/// Runs the training of `plan` through the services; writes what [`crate::train::run`] does.
pub fn run(plan: &TrainPlan, layout: Layout, progress: &Progress) -> anyhow::Result<TrainOutcome> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(run_async(plan, layout, progress))
}

async fn run_async(
    plan: &TrainPlan,
    layout: Layout,
    progress: &Progress,
) -> anyhow::Result<TrainOutcome> {
    let start = Instant::now();
    let sc = &plan.scenario;
    let loopback = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
    let shutdown = CancellationToken::new();
    let _stop_all = shutdown.clone().drop_guard();
    let fleets: Vec<Company> = sc
        .fleets
        .iter()
        .zip(&plan.policies)
        .map(|(f, p)| {
            let mut c = Company::new(f.name.clone(), p.kind, p.config.clone());
            if plan.private.contains(&f.name) {
                c.weights = skysep_coordinator::WeightsMode::Private;
            }
            c
        })
        .collect();
    let campaign = CampaignSpec {
        scenario: None,
        episodes: plan.episodes,
        eval_episodes: 0,
        seed: plan.seed,
        pairing: Pairing::Fixed,
        lockstep: layout.lockstep,
        lease_s: skysep_coordinator::spec::DEFAULT_LEASE_S,
        fairness: plan.fairness,
        fleets,
    };
    campaign.check(sc, "embedded run")?;
    let pki = skysep_node::pki::Ephemeral::new()?;
    // The private learners' Act sockets, in a new directory of a random name that only this
    // user may open, gone with the run however it ends (docs/privacy.md#the-act-socket).
    let act_sockets = tempfile::Builder::new()
        .prefix("skysep-act-")
        .permissions(std::os::unix::fs::PermissionsExt::from_mode(0o700))
        .tempdir()
        .context("making the Act sockets' directory")?;
    let http_token = match layout.dashboard {
        Some(_) => Some(skysep_node::telemetry::new_token().map_err(anyhow::Error::msg)?),
        None => None,
    };
    let service_dir = plan.out.join("service");
    // A fresh run: earlier episodes in this directory are not resumed.
    let _ = std::fs::remove_file(service_dir.join("episodes.jsonl"));
    let coord = skysep_coordinator::node::start_local(
        campaign,
        Arc::clone(sc),
        Some(service_dir),
        skysep_coordinator::node::LocalOptions {
            tensorboard: Some(crate::train::tensorboard_dir(&plan.out)),
            http: layout.dashboard,
            http_token: http_token.clone(),
            transport: pki.transport(&Identity::Coordinator)?,
        },
        shutdown.clone(),
    )
    .await?;
    if let (Some(a), Some(t)) = (coord.metrics_addr, &http_token) {
        tracing::info!(
            "dashboard: http://{a}/?token={t} (metrics at http://{a}/metrics with `Authorization: Bearer <the token>`)"
        );
    }
    let coord_addr = format!("http://{}", coord.addr);

    let learnable = plan
        .policies
        .iter()
        .filter(|p| p.kind.is_learnable())
        .count();
    tch::set_num_threads((layout.cores / learnable.max(1)).max(1) as i32);
    let mut learners = HashMap::new();
    for (f, spec) in plan.policies.iter().enumerate() {
        if !spec.kind.is_learnable() {
            continue;
        }
        let name = sc.fleets[f].name.clone();
        let node = learner_node::start(
            make_trainer(plan, f)?,
            LearnerSettings {
                fleet: name.clone(),
                config: spec.config.clone(),
                max_policy_lag: layout.max_policy_lag,
                checkpoint: Some(checkpoint_path(&plan.out, &name)),
                checkpoint_every: plan.checkpoint_every,
                labels: labels(plan, f),
                private: plan.private.contains(&name),
                tensorboard: Some(crate::train::tensorboard_dir(&plan.out).join(&name)),
                threads: Some((layout.cores / learnable.max(1)).max(1) as i32),
                snapshot_every: plan.validate_every,
                ..Default::default()
            },
            NodeAddrs {
                listen: loopback,
                advertise: None,
                coordinator: Some(coord_addr.clone()),
                metrics: None,
                transport: pki.transport(&Identity::learner(&name))?,
                health: None,
                // Only a private company's actors ask its learner through Act.
                act_socket_dir: plan
                    .private
                    .contains(&name)
                    .then(|| act_sockets.path().to_path_buf()),
            },
            shutdown.clone(),
        )
        .await?;
        learners.insert(name, node);
    }
    let stats = Arc::new(WorkerStats::default());
    let mut actors = Vec::new();
    for i in 0..layout.actors.max(1) {
        actors.push(tokio::spawn(worker::run(
            WorkerSettings {
                coordinator: coord_addr.clone(),
                actor_id: format!("embedded-{i}"),
                slots: layout.slots.max(1),
                exit_when_finished: true,
                transport: pki.transport(&Identity::actor(&format!("embedded-{i}")))?,
                act_groups: skysep_actor::worker::DEFAULT_ACT_GROUPS,
                act_stream_only: false,
            },
            Arc::clone(&stats),
            shutdown.clone(),
        )));
    }
    // Progress from the coordinator's count of finished episodes.
    let svc = coord.service.clone();
    let mut seen = 0;
    let mut validator = (plan.validate_every > 0).then(|| {
        crate::validation::Validator::new(plan, plan.validate_every, plan.validation_episodes)
    });
    while !svc.is_finished() {
        tokio::time::sleep(Duration::from_millis(200)).await;
        if let Some(why) = svc.fatal() {
            anyhow::bail!("coordinator: {why}");
        }
        // A service that failed cancels the run's token; its own error says why.
        if shutdown.is_cancelled() {
            for (f, l) in learners {
                if let Ok(Err(e)) = l.done.await {
                    anyhow::bail!("learner {f}: {e}");
                }
            }
            anyhow::bail!("a service stopped before the campaign finished");
        }
        let n = svc.finished_len();
        for _ in seen..n {
            progress.inc();
        }
        seen = n;
        if let Some(v) = validator.take() {
            validator = Some(checks_due(v, plan, &learners, n as u64).await?);
        }
    }
    progress.finish();
    for a in actors {
        let _ = a.await;
    }
    // Learners publish their last updates, then checkpoint at shutdown.
    for l in learners.values() {
        while l.service.queued() > 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    // Checks the polling above did not reach (a fast campaign ends between two polls), then
    // the final weights, which are a candidate too.
    if let Some(v) = validator.take() {
        validator = Some(checks_due(v, plan, &learners, plan.episodes).await?);
    }
    if let Some(v) = validator.take() {
        validator = Some(if v.checked(plan.episodes) {
            v
        } else {
            validate(v, plan, &learners, plan.episodes).await?
        });
    }
    let updates: HashMap<String, HashMap<String, skysep_learner::UpdateStats>> = learners
        .iter()
        .map(|(f, l)| {
            (
                f.clone(),
                l.service
                    .updates()
                    .into_iter()
                    .map(|u| (u.episode_id, u.stats))
                    .collect(),
            )
        })
        .collect();
    shutdown.cancel();
    for (f, l) in learners {
        l.done
            .await
            .map_err(|e| anyhow::anyhow!("learner {f}: {e}"))??;
    }
    coord.done.await??;

    let mut finished: Vec<_> = svc
        .finished()
        .into_iter()
        .filter(|f| f.phase == Phase::Train)
        .collect();
    finished.sort_by_key(|f| f.record.episode);
    let mut csv = std::io::BufWriter::new(std::fs::File::create(plan.out.join("episodes.csv"))?);
    writeln!(csv, "{}", csv_header(sc).join(","))?;
    for f in &finished {
        let rows: Vec<FleetRow> = sc
            .fleets
            .iter()
            .enumerate()
            .map(|(i, fl)| FleetRow {
                version: f.versions.get(i).copied().unwrap_or(0),
                update: updates
                    .get(&fl.name)
                    .and_then(|u| u.get(&f.episode_id))
                    .copied(),
            })
            .collect();
        write_row(&mut csv, &f.record, &rows)?;
    }
    csv.flush()?;
    let checkpoints = plan
        .policies
        .iter()
        .enumerate()
        .map(|(f, p)| {
            p.kind
                .is_learnable()
                .then(|| checkpoint_path(&plan.out, &sc.fleets[f].name))
        })
        .collect();
    Ok(TrainOutcome {
        records: finished.into_iter().map(|f| f.record).collect(),
        checkpoints,
        selected: validator.as_ref().and_then(|v| v.selected()),
        validation: validator.map(|v| v.points().to_vec()).unwrap_or_default(),
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// Each company's weights at version `at` for the check due after `at` training episodes
/// (`None` for fixed policies), once every learner has published them; `None` while one has
/// not. A learner that skips episodes (more companies than slots) may never reach `at` in
/// time: once `finished` is a full interval past it, its current weights stand in.
fn snapshots(
    learners: &HashMap<String, learner_node::LearnerNode>,
    plan: &TrainPlan,
    at: u64,
    finished: u64,
) -> Option<Vec<Option<Vec<u8>>>> {
    let ready = learners
        .values()
        .all(|l| l.service.version() >= at || finished >= at + plan.validate_every.max(1));
    if !ready {
        return None;
    }
    Some(
        plan.scenario
            .fleets
            .iter()
            .map(|f| {
                learners.get(&f.name).map(|l| {
                    l.service.snapshot(at).map_or_else(
                        || l.service.weights_watch().borrow().safetensors.to_vec(),
                        |w| w.safetensors.to_vec(),
                    )
                })
            })
            .collect(),
    )
}

/// Every check due after `finished` training episodes whose weights every learner has
/// published, in order (more than one when checks fell behind).
async fn checks_due(
    mut v: Validator,
    plan: &TrainPlan,
    learners: &HashMap<String, learner_node::LearnerNode>,
    finished: u64,
) -> anyhow::Result<Validator> {
    while v.due(finished) {
        let at = v.next_due();
        match snapshots(learners, plan, at, finished) {
            Some(w) => v = check(v, at, w).await?,
            None => break,
        }
    }
    Ok(v)
}

/// One validation check of `weights`, off the async threads.
async fn check(
    mut v: Validator,
    at: u64,
    weights: Vec<Option<Vec<u8>>>,
) -> anyhow::Result<Validator> {
    tokio::task::spawn_blocking(move || {
        v.check(at, &weights)?;
        Ok(v)
    })
    .await?
}

/// One validation check of the learners' current weights, off the async threads.
async fn validate(
    v: Validator,
    plan: &TrainPlan,
    learners: &HashMap<String, learner_node::LearnerNode>,
    finished: u64,
) -> anyhow::Result<Validator> {
    let weights: Vec<Option<Vec<u8>>> = plan
        .scenario
        .fleets
        .iter()
        .map(|f| {
            learners
                .get(&f.name)
                .map(|l| l.service.weights_watch().borrow().safetensors.to_vec())
        })
        .collect();
    check(v, finished, weights).await
}
