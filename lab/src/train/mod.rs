//! `skysep train`: in one process, episodes run, each learnable fleet's learner updates on its
//! own fleet's transitions only, and new weights go back to the acting policies as
//! safetensors bytes (the same path they take between processes). What a run is asked to do
//! is [`plan`].

pub mod plan;

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use skysep_learner::{Trainer, UpdateStats, load_checkpoint, save_checkpoint};
use skysep_node::tensorboard::{EventWriter, episode_scalars, write_owned};
use skysep_sim::Scenario;
use skysep_sim::metrics::{EpisodeRecord, Summary};
use skysep_sim::policy::{ActionMode, Ppoa2cPolicy, Ppoa2cWeights};
use skysep_sim::rollout::Runner;
use skysep_sim::setup::EpisodeSetup;

use crate::eval::Progress;

pub use plan::TrainPlan;

/// Per-fleet numbers of one training episode.
#[derive(Debug, Clone, Default)]
pub struct FleetRow {
    /// Policy version that acted this episode.
    pub version: u64,
    /// Update statistics (None for fixed policies).
    pub update: Option<UpdateStats>,
}

/// Result of a training run.
pub struct TrainOutcome {
    /// Per-episode records.
    pub records: Vec<EpisodeRecord>,
    /// Checkpoint of each learnable fleet.
    pub checkpoints: Vec<Option<PathBuf>>,
    /// The checkpoints validation selected, if it ran.
    pub selected: Option<Vec<Option<PathBuf>>>,
    /// Every validation check.
    pub validation: Vec<crate::validation::Point>,
    /// Wall time, seconds.
    pub wall_s: f64,
}

/// Fleet `f`'s trainer: from its checkpoint if the spec names one (with the checkpoint's
/// PPO settings unless `--ppo` was given), else fresh.
pub fn make_trainer(plan: &TrainPlan, f: usize) -> anyhow::Result<Trainer> {
    Ok(match &plan.policies[f].checkpoint {
        Some(p) => {
            let mut t = load_checkpoint(p, plan.device)
                .with_context(|| format!("fleet {}", plan.scenario.fleets[f].name))?
                .0;
            if plan.ppo_explicit {
                t.cfg = plan.ppo;
            }
            t
        }
        None => Trainer::new(
            plan.net,
            plan.ppo,
            skysep_sim::seed::trainer(plan.seed, f),
            plan.device,
        ),
    })
}

/// Checkpoint labels of fleet `f`.
pub fn labels(plan: &TrainPlan, f: usize) -> HashMap<String, String> {
    HashMap::from([
        ("fleet".to_string(), plan.scenario.fleets[f].name.clone()),
        ("config".to_string(), plan.policies[f].config.clone()),
        ("scenario".to_string(), plan.scenario.name.clone()),
    ])
}

pub(crate) fn publish(trainer: &Trainer) -> anyhow::Result<Arc<Ppoa2cWeights>> {
    let bytes = trainer.net.to_safetensors(trainer.version)?;
    Ok(Arc::new(Ppoa2cWeights::from_safetensors(&bytes)?))
}

/// TensorBoard directory of run directory `out`: one subdirectory per fleet
/// (docs/observability.md#tensorboard).
pub fn tensorboard_dir(out: &Path) -> PathBuf {
    out.join("tb")
}

/// Checkpoint path of fleet `name` in run directory `out`.
pub fn checkpoint_path(out: &Path, name: &str) -> PathBuf {
    out.join("checkpoints").join(format!("{name}.safetensors"))
}

/// Runs the training loop; writes `episodes.csv` and checkpoints into `plan.out`.
pub fn run(plan: &TrainPlan, progress: &Progress) -> anyhow::Result<TrainOutcome> {
    let start = Instant::now();
    let sc = &plan.scenario;
    let nf = sc.fleets.len();
    let mut trainers: Vec<Option<Box<Trainer>>> = Vec::new();
    let mut setup = EpisodeSetup::new(Arc::clone(sc), plan.rule);
    for (f, spec) in plan.policies.iter().enumerate() {
        if spec.kind.is_learnable() {
            let trainer = make_trainer(plan, f)?;
            setup = setup.slot(spec.clone(), Some(publish(&trainer)?), ActionMode::Sample);
            trainers.push(Some(Box::new(trainer)));
        } else {
            setup = setup.slot(spec.clone(), None, ActionMode::Greedy);
            trainers.push(None);
        }
    }
    let (mut env, mut policies) = setup.build()?;
    let record: Vec<bool> = trainers.iter().map(Option::is_some).collect();
    let learnable = record.iter().filter(|&&r| r).count();
    // Learnable fleets update in parallel, one libtorch thread each; a single one gets all.
    tch::set_num_threads((plan.cores / learnable.max(1)).max(1) as i32);

    std::fs::create_dir_all(&plan.out)?;
    let mut csv = std::io::BufWriter::new(std::fs::File::create(plan.out.join("episodes.csv"))?);
    writeln!(csv, "{}", csv_header(sc).join(","))?;

    // The same scalars the services write: episode outcomes (the coordinator's) and update
    // statistics (the learner's), one directory per fleet.
    let mut boards = Vec::new();
    for (f, fleet) in sc.fleets.iter().enumerate() {
        let dir = tensorboard_dir(&plan.out).join(&fleet.name);
        boards.push(Some(EventWriter::create(&dir, "train").with_context(
            || {
                format!(
                    "fleet {}: TensorBoard directory {}",
                    sc.fleets[f].name,
                    dir.display()
                )
            },
        )?));
    }
    let mut runner = Runner::default();
    let mut records = Vec::new();
    let mut validator = (plan.validate_every > 0).then(|| {
        crate::validation::Validator::new(plan, plan.validate_every, plan.validation_episodes)
    });
    let weights_now = |trainers: &[Option<Box<Trainer>>]| -> anyhow::Result<Vec<Option<Vec<u8>>>> {
        trainers
            .iter()
            .map(|t| {
                t.as_ref()
                    .map(|t| t.net.to_safetensors(t.version))
                    .transpose()
                    .map_err(anyhow::Error::from)
            })
            .collect()
    };
    for ep in 0..plan.episodes {
        let seed = skysep_sim::seed::train_episode(plan.seed, ep);
        let versions: Vec<u64> = trainers
            .iter()
            .map(|t| t.as_ref().map_or(0, |t| t.version))
            .collect();
        let (rec, mut flights) = runner.run_recording(&mut env, &mut policies, &record, ep, seed);
        let board_flights: Vec<Option<skysep_sim::trajectory::Transitions>> = flights
            .iter()
            .zip(&record)
            .map(|(fl, &r)| r.then(|| fl.clone()))
            .collect();

        // Each learner trains on its own fleet's flights only, in parallel.
        let mut rows = vec![FleetRow::default(); nf];
        let threads = ((plan.cores / learnable.max(1)).max(1)) as i32;
        let stats: Vec<(usize, Option<UpdateStats>)> = std::thread::scope(|scope| {
            let handles: Vec<_> = trainers
                .iter_mut()
                .zip(flights.iter_mut())
                .enumerate()
                .filter_map(|(f, (t, fl))| t.as_mut().map(|t| (f, t, std::mem::take(fl))))
                .map(|(f, t, fl)| {
                    (
                        f,
                        scope.spawn(move || {
                            // libtorch's thread count is per OS thread.
                            tch::set_num_threads(threads);
                            t.learn(fl)
                        }),
                    )
                })
                .collect();
            handles
                .into_iter()
                .filter_map(|(f, h)| h.join().ok().map(|s| (f, s)))
                .collect()
        });
        for (f, s) in stats {
            if s.is_some_and(|s| s.skipped) {
                tracing::warn!(
                    fleet = %sc.fleets[f].name,
                    episode = ep,
                    "update skipped: its loss, gradients or weights were not finite; weights unchanged"
                );
            }
            rows[f].update = s;
        }
        for (f, t) in trainers.iter_mut().enumerate() {
            rows[f].version = versions[f];
            if let Some(trainer) = t {
                policies[f] = Box::new(Ppoa2cPolicy::new(publish(trainer)?, ActionMode::Sample));
                let boundary = trainer.pending.is_empty()
                    && (ep + 1).is_multiple_of(plan.checkpoint_every.max(1));
                if boundary || ep + 1 == plan.episodes {
                    save_checkpoint(
                        trainer,
                        &labels(plan, f),
                        &checkpoint_path(&plan.out, &sc.fleets[f].name),
                    )?;
                }
            }
        }
        for (f, board) in boards.iter_mut().enumerate() {
            let Some(w) = board else { continue };
            let mut scalars = episode_scalars("episode", &rec.fleets[f], versions[f]);
            scalars.push(("episode/nmac_total".into(), f64::from(rec.nmac_total)));
            let mut ok = write_owned(w, ep, &scalars).is_ok();
            if let Some(fl) = &board_flights[f] {
                let mut scalars = skysep_learner::board::episode_scalars(0, fl);
                if let Some(u) = &rows[f].update {
                    scalars.extend(skysep_learner::board::update_scalars(u));
                }
                ok &= w.scalars(versions[f] + 1, &scalars).is_ok();
            }
            if !ok {
                tracing::warn!(fleet = %sc.fleets[f].name, "TensorBoard file not writable; no more scalars");
                *board = None;
            }
        }
        write_row(&mut csv, &rec, &rows)?;
        records.push(rec);
        progress.inc();
        if let Some(v) = &mut validator
            && (v.due(ep + 1) || ep + 1 == plan.episodes)
        {
            v.check(ep + 1, &weights_now(&trainers)?)?;
        }
    }
    progress.finish();
    csv.flush()?;
    let checkpoints = record
        .iter()
        .enumerate()
        .map(|(f, &r)| r.then(|| checkpoint_path(&plan.out, &sc.fleets[f].name)))
        .collect();
    Ok(TrainOutcome {
        records,
        checkpoints,
        selected: validator.as_ref().and_then(|v| v.selected()),
        validation: validator.map(|v| v.points().to_vec()).unwrap_or_default(),
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// Columns of `episodes.csv`.
pub fn csv_header(sc: &Scenario) -> Vec<String> {
    let mut header = vec![
        "episode".to_string(),
        "seed".into(),
        "steps".into(),
        "nmac_total".into(),
        "successes".into(),
    ];
    for fl in &sc.fleets {
        for c in [
            "return",
            "nmacs",
            "successes",
            "mission_time_min",
            "policy_version",
            "policy_loss",
            "value_loss",
            "entropy",
            "approx_kl",
            "clip_frac",
            "update_ms",
        ] {
            header.push(format!("{}_{c}", fl.name));
        }
    }
    header
}

/// One `episodes.csv` row.
pub fn write_row(
    csv: &mut impl Write,
    rec: &EpisodeRecord,
    rows: &[FleetRow],
) -> anyhow::Result<()> {
    let mut cols = vec![
        rec.episode.to_string(),
        rec.seed.to_string(),
        rec.steps.to_string(),
        rec.nmac_total.to_string(),
        rec.successes().to_string(),
    ];
    for (fl, row) in rec.fleets.iter().zip(rows) {
        cols.push(format!("{:.6}", fl.reward_sum / fl.aircraft.max(1) as f64));
        cols.push(fl.nmac_losses.to_string());
        cols.push(fl.successes.to_string());
        cols.push(if fl.successes > 0 {
            format!("{:.4}", fl.mission_time_sum_s / fl.successes as f64 / 60.0)
        } else {
            String::new()
        });
        cols.push(row.version.to_string());
        match &row.update {
            Some(u) => {
                for v in [
                    u.policy_loss,
                    u.value_loss,
                    u.entropy,
                    u.approx_kl,
                    u.clip_frac,
                ] {
                    cols.push(format!("{v:.6e}"));
                }
                cols.push(format!("{:.2}", u.ms));
            }
            None => cols.extend(std::iter::repeat_n(String::new(), 6)),
        }
    }
    writeln!(csv, "{}", cols.join(","))?;
    Ok(())
}

/// Mean over a trailing window, for progress lines and plots.
pub fn trailing_summary(sc: &Scenario, records: &[EpisodeRecord], window: usize) -> Summary {
    let lo = records.len().saturating_sub(window);
    Summary::of(sc, &records[lo..])
}
