//! Checkpoint selection on validation episodes (docs/learning.md#checkpoint-selection): every
//! `every` training episodes the learners' current weights fly a fixed set of validation
//! episodes (greedy; seeds disjoint from training's and from the held-out evaluation's), and
//! the best weights so far are kept beside the final ones.
//!
//! The rule: checks that lose at most [`NOT_HOME_BUDGET`] aircraft per episode (to NMACs or
//! truncation: a checkpoint that is safe because it never arrives is not good) beat those that
//! lose more; among them the one whose slowest company is fastest wins (that time bounds both
//! the slower mission time and fairness), then the one with fewer aircraft not home. Among
//! checks over the budget: fewest aircraft not home, then fewest NMACs, then the shortest mean
//! mission time.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use skysep_sim::metrics::Summary;
use skysep_sim::policy::{ActionMode, Ppoa2cWeights};

use crate::eval::{self, EvalPlan, Progress};
use crate::train::plan::TrainPlan;

/// Aircraft not home per validation episode that a check may lose and still compete on speed
/// (about 0.1 NMACs per episode, under half the paper's 0.22; on 200 validation episodes two
/// checks closer than ~0.05 are not told apart anyway).
pub const NOT_HOME_BUDGET: f64 = 0.2;

/// Default episodes between validations.
pub const DEFAULT_EVERY: u64 = 100;
/// Default validation episodes per check.
pub const DEFAULT_EPISODES: u64 = 50;

/// How a set of weights did on the validation episodes.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Point {
    /// Training episodes finished when the weights were taken.
    pub episode: u64,
    /// Policy version of each company (0 for fixed policies).
    pub versions: Vec<u64>,
    /// NMACs per episode.
    pub nmac_total: f64,
    /// Arrivals per episode.
    pub successes: f64,
    /// Aircraft not home per episode (lost to NMACs or still flying at the horizon).
    pub not_home: f64,
    /// Mean mission time over companies, minutes (∞ when nobody arrived).
    pub mission_time_min: f64,
    /// Mean mission time of the slowest company, minutes (∞ when one has no arrival).
    pub slowest_mission_min: f64,
    /// Arrivals per episode of each company.
    pub fleet_successes: Vec<f64>,
    /// NMAC losses per episode of each company.
    pub fleet_nmac_losses: Vec<f64>,
    /// The best so far when it was taken.
    pub best: bool,
}

impl Point {
    /// Whether `self` is strictly better than `other` by the rule of this module.
    pub fn better_than(&self, other: &Point) -> bool {
        let within = |p: &Point| p.not_home <= NOT_HOME_BUDGET;
        match (within(self), within(other)) {
            (true, false) => true,
            (false, true) => false,
            (true, true) => self
                .slowest_mission_min
                .total_cmp(&other.slowest_mission_min)
                .then(self.not_home.total_cmp(&other.not_home))
                .is_lt(),
            (false, false) => {
                let key = |p: &Point| (p.not_home, p.nmac_total, p.mission_time_min);
                let (a, b) = (key(self), key(other));
                a.0.total_cmp(&b.0)
                    .then(a.1.total_cmp(&b.1))
                    .then(a.2.total_cmp(&b.2))
                    .is_lt()
            }
        }
    }
}

/// Runs the validation checks of one training run.
pub struct Validator {
    plan: EvalPlan,
    /// Episodes between checks.
    pub every: u64,
    points: Vec<Point>,
    best: Option<usize>,
    /// Training episodes finished at the last check.
    last: u64,
    out: PathBuf,
    fleet_names: Vec<String>,
}

/// Path of the selected weights of company `name` in run directory `out`.
pub fn best_path(out: &Path, name: &str) -> PathBuf {
    out.join("checkpoints")
        .join(format!("{name}.best.safetensors"))
}

impl Validator {
    /// A validator for `plan`'s run with `episodes` validation episodes every `every`.
    pub fn new(plan: &TrainPlan, every: u64, episodes: u64) -> Self {
        let sc = if plan.scenario.disturbance.is_none() {
            Arc::clone(&plan.scenario)
        } else {
            // Validation, like the held-out evaluation, flies the exact airspace.
            Arc::new(
                plan.scenario
                    .with_disturbance(Default::default())
                    .unwrap_or_else(|_| (*plan.scenario).clone()),
            )
        };
        Self {
            plan: EvalPlan {
                scenario: sc,
                policies: plan.policies.clone(),
                configs: plan.configs.clone(),
                rule: plan.rule,
                weights: vec![None; plan.policies.len()],
                mode: ActionMode::Greedy,
                episodes,
                seed: skysep_sim::seed::validation_base(plan.seed),
                threads: plan.cores.max(1),
            },
            every,
            points: Vec::new(),
            best: None,
            last: 0,
            out: plan.out.clone(),
            fleet_names: plan
                .scenario
                .fleets
                .iter()
                .map(|f| f.name.clone())
                .collect(),
        }
    }

    /// Whether a check is due after `finished` training episodes: another multiple of
    /// `every` was reached since the last one.
    pub fn due(&self, finished: u64) -> bool {
        self.every > 0 && finished / self.every > self.last / self.every
    }

    /// The number of training episodes after which the next check is due.
    pub fn next_due(&self) -> u64 {
        (self.last / self.every.max(1) + 1) * self.every.max(1)
    }

    /// Whether the weights after `finished` episodes were checked already.
    pub fn checked(&self, finished: u64) -> bool {
        self.points.last().is_some_and(|p| p.episode == finished)
    }

    /// Flies the validation episodes with `weights` (one per company: safetensors bytes for
    /// learning ones, None for fixed policies) and keeps them if they are the best so far.
    pub fn check(&mut self, finished: u64, weights: &[Option<Vec<u8>>]) -> anyhow::Result<&Point> {
        let mut versions = Vec::new();
        for (slot, w) in self.plan.weights.iter_mut().zip(weights) {
            *slot = match w {
                Some(bytes) => {
                    let w = Ppoa2cWeights::from_safetensors(bytes)?;
                    versions.push(w.version);
                    Some(Arc::new(w))
                }
                None => {
                    versions.push(0);
                    None
                }
            };
        }
        self.plan.check()?;
        self.last = finished;
        let records = eval::run(&self.plan, &Progress::quiet());
        let sum = Summary::of(&self.plan.scenario, &records);
        let aircraft = f64::from(sum.aircraft);
        let times: Vec<f64> = sum
            .fleets
            .iter()
            .filter_map(|f| f.mission_time_min)
            .collect();
        let mut p = Point {
            episode: finished,
            versions,
            nmac_total: sum.nmac_total.mean,
            successes: sum.successes.mean,
            not_home: aircraft - sum.successes.mean,
            mission_time_min: if times.len() == sum.fleets.len() && !times.is_empty() {
                times.iter().sum::<f64>() / times.len() as f64
            } else {
                f64::INFINITY
            },
            slowest_mission_min: if times.len() == sum.fleets.len() && !times.is_empty() {
                times.iter().copied().fold(0.0, f64::max)
            } else {
                f64::INFINITY
            },
            fleet_successes: sum.fleets.iter().map(|f| f.successes.mean).collect(),
            fleet_nmac_losses: sum
                .fleets
                .iter()
                .map(|f| f.nmac_losses_per_episode)
                .collect(),
            best: false,
        };
        let best = self.best.is_none_or(|b| p.better_than(&self.points[b]));
        if best {
            p.best = true;
            for ((name, w), spec) in self
                .fleet_names
                .iter()
                .zip(weights)
                .zip(&self.plan.policies)
            {
                if let Some(bytes) = w
                    && spec.kind.is_learnable()
                {
                    write_atomic(&best_path(&self.out, name), bytes)?;
                }
            }
            self.best = Some(self.points.len());
        }
        tracing::info!(
            episode = finished,
            nmac = p.nmac_total,
            arrivals = p.successes,
            mission_min = p.mission_time_min,
            best,
            "validation"
        );
        self.points.push(p);
        self.write_csv()?;
        Ok(&self.points[self.points.len() - 1])
    }

    /// Every check so far.
    pub fn points(&self) -> &[Point] {
        &self.points
    }

    /// The selected checkpoints (one per company; None for fixed ones), if any check ran.
    pub fn selected(&self) -> Option<Vec<Option<PathBuf>>> {
        self.best?;
        Some(
            self.fleet_names
                .iter()
                .zip(&self.plan.policies)
                .map(|(n, p)| p.kind.is_learnable().then(|| best_path(&self.out, n)))
                .collect(),
        )
    }

    fn write_csv(&self) -> anyhow::Result<()> {
        let path = self.out.join("validation.csv");
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(&path).with_context(|| format!("{}", path.display()))?,
        );
        let mut head = vec![
            "episode".to_string(),
            "nmac_total".into(),
            "successes".into(),
            "not_home".into(),
            "mission_time_min".into(),
            "best".into(),
        ];
        for n in &self.fleet_names {
            head.push(format!("{n}_version"));
            head.push(format!("{n}_successes"));
            head.push(format!("{n}_nmac_losses"));
        }
        writeln!(f, "{}", head.join(","))?;
        for p in &self.points {
            let mut row = vec![
                p.episode.to_string(),
                format!("{:.4}", p.nmac_total),
                format!("{:.4}", p.successes),
                format!("{:.4}", p.not_home),
                format!("{:.4}", p.mission_time_min),
                u8::from(
                    self.best
                        .is_some_and(|b| self.points[b].episode == p.episode),
                )
                .to_string(),
            ];
            for k in 0..self.fleet_names.len() {
                row.push(p.versions[k].to_string());
                row.push(format!("{:.4}", p.fleet_successes[k]));
                row.push(format!("{:.4}", p.fleet_nmac_losses[k]));
            }
            writeln!(f, "{}", row.join(","))?;
        }
        f.flush()?;
        Ok(())
    }
}

/// Writes `bytes` to `path` through a temporary file, fsynced and renamed, so a crash leaves
/// the old file or the new one, never half of one.
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    let tmp = path.with_extension("tmp");
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("{}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(not_home: f64, nmac: f64, t: f64) -> Point {
        Point {
            episode: 0,
            versions: vec![],
            nmac_total: nmac,
            successes: 20.0 - not_home,
            not_home,
            mission_time_min: t,
            slowest_mission_min: t + 1.0,
            fleet_successes: vec![],
            fleet_nmac_losses: vec![],
            best: false,
        }
    }

    #[test]
    fn over_the_budget_the_rule_prefers_aircraft_home_then_fewer_nmacs_then_shorter_missions() {
        // Safe but slow enough to be truncated loses to one that brings more aircraft home.
        assert!(point(0.3, 0.02, 9.0).better_than(&point(0.5, 0.0, 7.0)));
        assert!(point(0.4, 0.0, 9.0).better_than(&point(0.4, 0.02, 7.0)));
        assert!(point(0.4, 0.0, 7.0).better_than(&point(0.4, 0.0, 7.5)));
        assert!(!point(0.4, 0.0, 7.0).better_than(&point(0.4, 0.0, 7.0)));
    }

    #[test]
    fn within_the_budget_the_faster_slowest_company_wins_then_fewer_not_home() {
        let mut slow_safe = point(0.0, 0.0, 7.0);
        slow_safe.slowest_mission_min = 8.8;
        let mut fast = point(NOT_HOME_BUDGET, 0.1, 7.0);
        fast.slowest_mission_min = 8.2;
        assert!(fast.better_than(&slow_safe) && !slow_safe.better_than(&fast));
        // Any check within the budget beats any over it, however fast.
        let mut faster_over = point(NOT_HOME_BUDGET + 0.01, 0.1, 5.0);
        faster_over.slowest_mission_min = 5.0;
        assert!(slow_safe.better_than(&faster_over) && !faster_over.better_than(&slow_safe));
        // Equal speed: fewer aircraft lost.
        let mut same = point(0.1, 0.05, 7.0);
        same.slowest_mission_min = 8.2;
        assert!(same.better_than(&fast) && !fast.better_than(&same));
    }
}
