//! Runs an experiment's cells (combination × seed), keeping finished ones: a cell is done
//! when its `cell.json` exists and matches the plan, so a stopped experiment resumes where
//! it stopped and a finished one is only re-aggregated.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use skysep_learner::device::DeviceChoice;

use super::plan::{Combination, ExperimentPlan};
use crate::eval::Progress;
use crate::request::{EvalRequest, FleetArgs, ScenarioArgs, TrainRequest};

/// The code this binary was built from (`git describe --always --dirty`).
pub fn code_version() -> &'static str {
    option_env!("SKYSEP_GIT_DESCRIBE").unwrap_or("unknown")
}

/// What a finished cell records, so that any cell of the table can be re-run alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellRecord {
    /// The combination, e.g. `ppoa2c:X+rule-based:Y`.
    pub combination: String,
    /// Seed.
    pub seed: u64,
    /// Training episodes (0: a fixed combination, evaluated only).
    pub episodes: u64,
    /// Evaluation episodes.
    pub eval_episodes: u64,
    /// Seconds spent training.
    pub train_wall_s: f64,
    /// Seconds for the whole cell.
    pub wall_s: f64,
    /// `git describe` of the code that ran it.
    pub code_version: String,
    /// skysep version.
    pub skysep_version: String,
    /// The command that re-runs this cell alone (from the experiment directory's parent
    /// working directory, as this run was started).
    pub command: String,
    /// Directory holding the evaluation (`episodes.json`, `summary.json`, ...).
    pub eval_dir: PathBuf,
}

/// One combination × seed.
#[derive(Debug, Clone)]
pub struct Cell {
    /// Index into the plan's combinations.
    pub combination: usize,
    /// Seed.
    pub seed: u64,
    /// Its directory.
    pub dir: PathBuf,
}

/// How to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Cells at a time.
    pub jobs: usize,
    /// Cores in all (split among the jobs).
    pub cores: usize,
    /// Learner device.
    pub device: DeviceChoice,
}

/// Files the experiment directory holds besides its cells.
pub struct Inputs {
    /// Scenario TOML every cell uses.
    pub scenario: PathBuf,
    /// PPO TOML (None: defaults).
    pub ppo: Option<PathBuf>,
    /// Rule-based thresholds TOML (None: defaults).
    pub rule: Option<PathBuf>,
}

/// Every cell in run order: fixed combinations first (quick), then by seed, so a stopped
/// experiment has every combination at its first seeds rather than some at all five.
pub fn cells(plan: &ExperimentPlan, out: &Path) -> Vec<Cell> {
    let mut cells = Vec::new();
    let cell = |c: usize, seed: u64| Cell {
        combination: c,
        seed,
        dir: out
            .join("cells")
            .join(plan.combinations[c].dir_name())
            .join(format!("s{seed}")),
    };
    for (c, comb) in plan.combinations.iter().enumerate() {
        if !comb.learnable() {
            cells.extend(plan.seeds.iter().map(|&s| cell(c, s)));
        }
    }
    for &s in &plan.seeds {
        for (c, comb) in plan.combinations.iter().enumerate() {
            if comb.learnable() {
                cells.push(cell(c, s));
            }
        }
    }
    cells
}

/// The record of a finished cell that matches the plan (None: run it).
pub fn finished(plan: &ExperimentPlan, cell: &Cell) -> Option<CellRecord> {
    let text = std::fs::read(cell.dir.join("cell.json")).ok()?;
    let r: CellRecord = serde_json::from_slice(&text).ok()?;
    let comb = &plan.combinations[cell.combination];
    let episodes = if comb.learnable() { plan.episodes } else { 0 };
    (r.combination == comb.label
        && r.seed == cell.seed
        && r.episodes == episodes
        && r.eval_episodes == plan.eval_episodes)
        .then_some(r)
}

/// Writes the inputs every cell shares into `out`.
pub fn write_inputs(plan: &ExperimentPlan, out: &Path) -> anyhow::Result<Inputs> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("experiment.toml"), &plan.source)?;
    let scenario = out.join("scenario.toml");
    std::fs::write(&scenario, plan.scenario.to_toml())?;
    let write = |name: &str, text: &Option<String>| -> anyhow::Result<Option<PathBuf>> {
        text.as_ref()
            .map(|t| {
                let p = out.join(name);
                std::fs::write(&p, t)?;
                Ok(p)
            })
            .transpose()
    };
    Ok(Inputs {
        ppo: write("ppo.toml", &plan.ppo_toml)?,
        rule: write("rule.toml", &plan.rule_toml)?,
        scenario,
    })
}

/// Outcome of [`run`].
#[derive(Debug)]
pub struct RunReport {
    /// Cells run now.
    pub ran: usize,
    /// Cells kept from before.
    pub kept: usize,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
}

/// Runs every unfinished cell, `jobs` at a time, with one shared progress and ETA.
pub fn run(plan: &ExperimentPlan, out: &Path, opts: &RunOptions) -> anyhow::Result<RunReport> {
    let start = Instant::now();
    let inputs = write_inputs(plan, out)?;
    let all = cells(plan, out);
    let todo: Vec<&Cell> = all.iter().filter(|c| finished(plan, c).is_none()).collect();
    let kept = all.len() - todo.len();
    // Progress counts training episodes: evaluation is quick beside them.
    let units: u64 = todo
        .iter()
        .filter(|c| plan.combinations[c.combination].learnable())
        .map(|_| plan.episodes)
        .sum();
    tracing::info!(
        cells = all.len(),
        kept,
        to_run = todo.len(),
        out = %out.display(),
        "experiment {}: {} combinations × {} seeds",
        plan.name,
        plan.combinations.len(),
        plan.seeds.len()
    );
    let progress = Progress::shared("experiment", units);
    let jobs = opts.jobs.clamp(1, todo.len().max(1));
    let cores = (opts.cores / jobs).max(1);
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let errors = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                while !failed.load(Ordering::Relaxed) {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(cell) = todo.get(i) else { break };
                    if let Err(e) = run_cell(plan, &inputs, cell, opts, cores, &progress) {
                        failed.store(true, Ordering::Relaxed);
                        let comb = &plan.combinations[cell.combination].label;
                        if let Ok(mut v) = errors.lock() {
                            v.push(e.context(format!("cell {comb} seed {}", cell.seed)));
                        }
                    }
                }
            });
        }
    });
    progress.close();
    if let Some(e) = errors.into_inner().ok().and_then(|mut v| v.pop()) {
        return Err(e);
    }
    Ok(RunReport {
        ran: todo.len(),
        kept,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

fn fleet_args(plan: &ExperimentPlan, comb: &Combination) -> FleetArgs {
    FleetArgs {
        a: None,
        b: None,
        fleet: plan
            .scenario
            .fleets
            .iter()
            .zip(&comb.policies)
            .map(|(f, p)| (f.name.clone(), p.clone()))
            .collect(),
    }
}

fn run_cell(
    plan: &ExperimentPlan,
    inputs: &Inputs,
    cell: &Cell,
    opts: &RunOptions,
    cores: usize,
    progress: &Progress,
) -> anyhow::Result<()> {
    let start = Instant::now();
    let comb = &plan.combinations[cell.combination];
    let _ = std::fs::remove_file(cell.dir.join("cell.json"));
    tracing::info!(seed = cell.seed, dir = %cell.dir.display(), "cell {} starts", comb.display());
    let scenario = ScenarioArgs {
        scenario: Some(inputs.scenario.clone()),
    };
    let fleets = fleet_args(plan, comb);
    let (train_wall_s, eval_dir, cmd) = if comb.learnable() {
        let req = TrainRequest {
            scenario,
            fleets,
            episodes: plan.episodes,
            seed: cell.seed,
            eval_episodes: plan.eval_episodes,
            device: opts.device,
            ppo: inputs.ppo.clone(),
            rule_params: inputs.rule.clone(),
            out: Some(cell.dir.clone()),
            // libtorch rounds differently with another thread count: pin it for the re-run.
            threads: Some(cores),
            // Private where that company learns in this cell (a fixed policy has no weights).
            private: plan
                .scenario
                .fleets
                .iter()
                .zip(&comb.policies)
                .filter(|(f, p)| p.kind.is_learnable() && plan.private.contains(&f.name))
                .map(|(f, _)| f.name.clone())
                .collect(),
            fairness: plan.fairness,
            validate_every: plan.validate_every,
            validation_episodes: plan.validation_episodes,
            // Cells run side by side in this process: one dashboard each would only confuse.
            no_dashboard: true,
            ..TrainRequest::default()
        };
        let done = crate::job::train_job(&req, Some(progress), cores)?;
        (
            done.train_wall_s,
            cell.dir.join("eval"),
            req.to_command_line(),
        )
    } else {
        let eval_dir = cell.dir.join("eval");
        let req = EvalRequest {
            scenario,
            fleets,
            episodes: plan.eval_episodes,
            seed: cell.seed,
            threads: Some(cores),
            rule_params: inputs.rule.clone(),
            out: Some(eval_dir.clone()),
            ..EvalRequest::default()
        };
        crate::job::eval_job(&req, true)?;
        (0.0, eval_dir, req.to_command_line())
    };
    let record = CellRecord {
        combination: comb.label.clone(),
        seed: cell.seed,
        episodes: if comb.learnable() { plan.episodes } else { 0 },
        eval_episodes: plan.eval_episodes,
        train_wall_s,
        wall_s: start.elapsed().as_secs_f64(),
        code_version: code_version().to_string(),
        skysep_version: env!("CARGO_PKG_VERSION").to_string(),
        command: cmd.join(" "),
        eval_dir,
    };
    // Atomically: a cell.json on disk always means a finished cell.
    let tmp = cell.dir.join("cell.json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(&record)?)?;
    std::fs::rename(&tmp, cell.dir.join("cell.json"))?;
    tracing::info!(
        seed = cell.seed,
        wall_s = format!("{:.1}", record.wall_s),
        "cell {} done",
        comb.display()
    );
    Ok(())
}
