//! The training task: committed episodes in, one update each, every version published
//! (weights for the actors, the same tensors for `Act`), checkpoints between batches.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use skysep_proto::v1;
use skysep_sim::policy::Ppoa2cWeights;
use tokio::sync::{mpsc, watch};

use crate::ppo::{Trainer, UpdateStats};
use crate::service::settings::LearnerSettings;
use crate::service::state::{Queued, SNAPSHOT_CAP, Shared, UPDATE_LOG_CAP, UpdateRecord};
use skysep_node::tensorboard::EventWriter;

/// The training task: one update per committed episode, in commit order, each published as
/// it finishes ([`publish_update`]), a checkpoint every `checkpoint_every` updates between
/// batches, and a final one when the queue closes or `shutdown` fires.
pub(super) async fn train_loop(
    sh: Arc<Shared>,
    trainer: Trainer,
    mut qrx: mpsc::Receiver<Queued>,
    wtx: watch::Sender<Arc<v1::Weights>>,
    mut board: Option<EventWriter>,
) -> Result<(), String> {
    let mut trainer = Some(trainer);
    let mut since_ckpt = 0u64;
    loop {
        let ep = tokio::select! {
            e = qrx.recv() => match e { Some(e) => e, None => break },
            _ = sh.shutdown.cancelled() => break,
        };
        let Some(mut t) = trainer.take() else { break };
        let (id, acted, ep) = ep;
        let lag = t.version.saturating_sub(acted);
        let threads = sh.settings.threads;
        let (t, stats, scalars) = tokio::task::spawn_blocking(move || {
            // libtorch's thread count is per OS thread: set it on the one that trains.
            if let Some(n) = threads {
                tch::set_num_threads(n);
            }
            let mut scalars = crate::board::episode_scalars(lag, &ep);
            let s = t.learn(ep);
            if let Some(s) = &s {
                scalars.extend(crate::board::update_scalars(s));
            }
            (t, s.unwrap_or_default(), scalars)
        })
        .await
        .map_err(|e| format!("update task: {e}"))?;
        if let Some(w) = board.as_mut()
            && let Err(e) = w.scalars(t.version, &scalars)
        {
            // Scalars are for looking at, not part of training: say so once, go on.
            tracing::warn!(fleet = %sh.settings.fleet, error = %e, "TensorBoard file not writable; no more scalars");
            board = None;
        }
        publish_update(&sh, &t, id, stats, &wtx)?;
        since_ckpt += 1;
        // Only between batches: a checkpoint's version is what its weights learned.
        if since_ckpt >= sh.settings.checkpoint_every.max(1) && t.pending.is_empty() {
            since_ckpt = 0;
            checkpoint(&sh.settings, &t)?;
        }
        trainer = Some(t);
    }
    if let Some(t) = &trainer {
        if !t.pending.is_empty() {
            tracing::warn!(fleet = %sh.settings.fleet, held = t.pending.len(), "stopping mid-batch: the held episodes are not trained on");
        }
        checkpoint(&sh.settings, t)?;
    }
    Ok(())
}

/// What follows one episode's update: its metrics and log entry, the weights published (the
/// snapshot first, so whoever sees the version finds it), and the episode no longer queued.
pub(super) fn publish_update(
    sh: &Shared,
    t: &Trainer,
    id: String,
    stats: UpdateStats,
    wtx: &watch::Sender<Arc<v1::Weights>>,
) -> Result<(), String> {
    let updated = stats.samples > 0 || stats.skipped;
    if updated {
        sh.metrics.update_ms.observe(stats.ms);
    }
    if stats.skipped {
        sh.skipped.fetch_add(1, Ordering::Relaxed);
        sh.metrics.skipped.inc();
        tracing::warn!(
            fleet = %sh.settings.fleet,
            episode = %id,
            version = t.version,
            "update skipped: its loss, gradients or weights were not finite; weights unchanged"
        );
    }
    if updated
        && let Ok(mut u) = sh.updates.lock()
        && u.len() < UPDATE_LOG_CAP
    {
        u.push(UpdateRecord {
            episode_id: id,
            version: t.version,
            stats,
        });
    }
    let (w, act) = weights_of(&sh.settings.fleet, t)?;
    let w = Arc::new(w);
    let every = sh.settings.snapshot_every;
    if every > 0
        && t.version.is_multiple_of(every)
        && let Ok(mut snaps) = sh.snapshots.lock()
    {
        snaps.insert(t.version, Arc::clone(&w));
        while snaps.len() > SNAPSHOT_CAP {
            snaps.pop_first();
        }
    }
    sh.version.store(t.version, Ordering::SeqCst);
    sh.metrics.version.set(t.version as i64);
    tracing::debug!(fleet = %sh.settings.fleet, version = t.version, ms = stats.ms, "updated");
    // Act's weights first, so a stream that sees the new version decides with it.
    if let Ok(mut a) = sh.act_weights.lock() {
        *a = act;
    }
    wtx.send_replace(w);
    // Counted as queued until its update is published, so "queued = 0" means every
    // committed episode is in the published weights.
    sh.queued.fetch_sub(1, Ordering::SeqCst);
    sh.metrics.queued.dec();
    Ok(())
}

/// A version's weights as published (safetensors bytes, for the coordinator and the actors)
/// and as `Act` decides with them, both from one export of the network's tensors.
pub(super) fn weights_of(
    fleet: &str,
    t: &Trainer,
) -> Result<(v1::Weights, Arc<Ppoa2cWeights>), String> {
    let tensors = t.net.export();
    let safetensors =
        skysep_sim::model::to_safetensors(&tensors, t.version).map_err(|e| e.to_string())?;
    let act = Ppoa2cWeights::from_tensors(&tensors, t.version).map_err(|e| e.to_string())?;
    let msg = v1::Weights {
        fleet: fleet.to_string(),
        version: t.version,
        safetensors,
        // The coordinator stamps its registration generation when it relays them.
        learner_generation: 0,
    };
    Ok((msg, Arc::new(act)))
}

pub(super) fn labels(s: &LearnerSettings) -> HashMap<String, String> {
    let mut l = s.labels.clone();
    l.insert("fleet".to_string(), s.fleet.clone());
    l.insert("config".to_string(), s.config.clone());
    l
}

pub(super) fn checkpoint(s: &LearnerSettings, t: &Trainer) -> Result<(), String> {
    if let Some(p) = &s.checkpoint {
        crate::save_rotating(t, &labels(s), p, s.keep_checkpoints).map_err(|e| e.to_string())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::state::LearnerService;
    use crate::service::testing::{self, trainer};

    /// A service of its own (its training task idle, nothing queued) and a weights channel
    /// to publish into.
    fn service(snapshot_every: u64) -> (LearnerService, watch::Sender<Arc<v1::Weights>>) {
        let settings = LearnerSettings {
            snapshot_every,
            ..Default::default()
        };
        let svc = testing::learner(settings);
        let (first, _) = weights_of("A", &trainer(0)).unwrap();
        (svc, watch::channel(Arc::new(first)).0)
    }

    fn trained(samples: usize) -> UpdateStats {
        UpdateStats {
            samples,
            ..Default::default()
        }
    }

    #[tokio::test]
    async fn an_update_is_published_logged_and_its_episode_leaves_the_queue() {
        let (svc, wtx) = service(0);
        let rx = wtx.subscribe();
        svc.shared.queued.store(1, Ordering::SeqCst);
        publish_update(&svc.shared, &trainer(3), "ep-7".into(), trained(120), &wtx).unwrap();
        assert_eq!(rx.borrow().version, 3);
        assert_eq!(svc.version(), 3);
        assert_eq!(svc.queued(), 0);
        let log = svc.updates();
        assert_eq!(log.len(), 1);
        assert_eq!((log[0].episode_id.as_str(), log[0].version), ("ep-7", 3));
        assert_eq!(log[0].stats.samples, 120);
        assert!(svc.snapshot(3).is_none(), "no snapshots unless asked");
    }

    #[tokio::test]
    async fn an_episode_held_for_its_batch_is_published_but_not_logged_as_an_update() {
        let (svc, wtx) = service(0);
        let rx = wtx.subscribe();
        svc.shared.queued.store(1, Ordering::SeqCst);
        publish_update(&svc.shared, &trainer(1), "ep-0".into(), trained(0), &wtx).unwrap();
        assert_eq!(rx.borrow().version, 1);
        assert_eq!(svc.queued(), 0);
        assert!(svc.updates().is_empty());
    }

    #[tokio::test]
    async fn a_skipped_update_is_counted_and_logged() {
        let (svc, wtx) = service(0);
        svc.shared.queued.store(1, Ordering::SeqCst);
        let stats = UpdateStats {
            skipped: true,
            ..Default::default()
        };
        publish_update(&svc.shared, &trainer(2), "ep-1".into(), stats, &wtx).unwrap();
        assert_eq!(svc.shared.skipped.load(Ordering::Relaxed), 1);
        assert_eq!(svc.updates().len(), 1);
    }

    #[tokio::test]
    async fn every_nth_version_is_snapshotted_and_only_the_newest_are_kept() {
        let (svc, wtx) = service(2);
        let n = 2 * SNAPSHOT_CAP as u64 + 12;
        svc.shared.queued.store(n, Ordering::SeqCst);
        for v in 1..=n {
            publish_update(
                &svc.shared,
                &trainer(v),
                format!("ep-{v}"),
                trained(1),
                &wtx,
            )
            .unwrap();
        }
        let kept: Vec<u64> = svc
            .shared
            .snapshots
            .lock()
            .unwrap()
            .keys()
            .copied()
            .collect();
        let even: Vec<u64> = (1..=n).filter(|v| v % 2 == 0).collect();
        let newest = even[even.len() - SNAPSHOT_CAP..].to_vec();
        assert_eq!(kept, newest);
        assert_eq!(svc.queued(), 0);
    }
}
