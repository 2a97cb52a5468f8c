//! `skysep eval`: run fixed-policy episodes on all cores and write the Table I column.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use skysep_sim::Scenario;
use skysep_sim::batch::evaluate;
use skysep_sim::metrics::{EpisodeRecord, Summary, pair_names};
use skysep_sim::policy::{ActionMode, Ppoa2cWeights, RuleParams};
use skysep_sim::scenario::AircraftConfig;
use skysep_sim::setup::EpisodeSetup;

use skysep_sim::policy::PolicySpec;

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// The scenario.
    pub scenario: Arc<Scenario>,
    /// Policy of each fleet, in scenario order.
    pub policies: Vec<PolicySpec>,
    /// Resolved configuration of each fleet.
    pub configs: Vec<AircraftConfig>,
    /// Rule-based thresholds.
    pub rule: RuleParams,
    /// Loaded weights of each ppoa2c fleet (None for fixed policies).
    pub weights: Vec<Option<Arc<Ppoa2cWeights>>>,
    /// How ppoa2c policies pick actions.
    pub mode: ActionMode,
    /// Number of episodes.
    pub episodes: u64,
    /// Base seed; episode i uses `skysep_sim::seed::eval_episode(seed, i)`.
    pub seed: u64,
    /// Worker threads.
    pub threads: usize,
}

impl EvalPlan {
    /// The set-up every episode of the plan flies.
    pub fn setup(&self) -> EpisodeSetup {
        EpisodeSetup::new(Arc::clone(&self.scenario), self.rule).with_slots(
            &self.policies,
            &self.weights,
            self.mode,
        )
    }

    /// Whether every fleet's policy can be built.
    pub fn check(&self) -> anyhow::Result<()> {
        self.setup().build()?;
        Ok(())
    }
}

/// The plan for `policies` on `sc`: configurations resolved, weights loaded (from each
/// spec's `@file`), every policy built once to check it.
pub fn plan_for(
    sc: Arc<Scenario>,
    policies: Vec<PolicySpec>,
    rule: RuleParams,
    mode: ActionMode,
    episodes: u64,
    seed: u64,
    threads: usize,
) -> anyhow::Result<EvalPlan> {
    let configs = policies
        .iter()
        .map(|p| p.resolve_config(&sc).map_err(|e| anyhow::anyhow!("{e}")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let weights = policies
        .iter()
        .map(|p| crate::load::load_weights(p, "policy"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let plan = EvalPlan {
        scenario: sc,
        policies,
        configs,
        rule,
        weights,
        mode,
        episodes,
        seed,
        threads,
    };
    plan.check()?;
    Ok(plan)
}

/// Runs the plan's episodes on `threads` workers (policies must build: see
/// [`EvalPlan::check`]). Records come back in episode order, so the result does not depend on
/// the thread count ([`skysep_sim::batch::evaluate`]).
pub fn run(plan: &EvalPlan, progress: &Progress) -> Vec<EpisodeRecord> {
    let records = evaluate(
        &plan.setup(),
        plan.episodes,
        plan.seed,
        plan.threads,
        &mut |_| progress.inc(),
    )
    .unwrap_or_default(); // validated by EvalPlan::check
    progress.finish();
    records
}

/// Worker threads for `--threads`: the number given (at least 1), else all cores.
pub fn threads(given: Option<usize>) -> anyhow::Result<usize> {
    match given {
        Some(0) => anyhow::bail!("--threads: must be at least 1"),
        Some(t) => Ok(t),
        None => Ok(std::thread::available_parallelism().map_or(1, |n| n.get())),
    }
}

/// A progress bar on a terminal, periodic log lines otherwise.
pub struct Progress {
    bar: Option<ProgressBar>,
    total: u64,
    done: AtomicU64,
    start: Instant,
    label: String,
    /// Shared by several stages (an experiment's runs): `finish` leaves it open.
    shared: bool,
    /// Seconds after `start` of the last periodic log line.
    last_log_s: AtomicU64,
    /// What the work found so far (a running estimate), shown beside the count.
    note: std::sync::Mutex<String>,
}

impl Progress {
    /// Progress over `total` units of work.
    pub fn new(label: &str, total: u64) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {per_sec} ETA {eta}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            b.set_message(label.to_string());
            b
        });
        Self {
            bar,
            total,
            done: AtomicU64::new(0),
            start: Instant::now(),
            label: label.to_string(),
            shared: false,
            last_log_s: AtomicU64::new(0),
            note: std::sync::Mutex::new(String::new()),
        }
    }

    /// Progress over several stages that each call [`Progress::finish`]; [`Progress::close`]
    /// ends it.
    pub fn shared(label: &str, total: u64) -> Self {
        Self {
            shared: true,
            ..Self::new(label, total)
        }
    }

    /// No bar and no log lines (work counted elsewhere, or not worth showing).
    pub fn quiet() -> Self {
        Self {
            bar: None,
            ..Self::new("", 0)
        }
    }

    /// One more unit done.
    pub fn inc(&self) {
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        if let Some(b) = &self.bar {
            b.inc(1);
        } else if (self.total >= 10 && done.is_multiple_of(self.total / 10)) || self.log_due() {
            let el = self.start.elapsed().as_secs_f64();
            let eta = el / done as f64 * (self.total - done) as f64;
            let note = self.note.lock().map(|n| n.clone()).unwrap_or_default();
            tracing::info!(
                "{}: {done}/{} ({:.0}%), {el:.1} s elapsed, ETA {eta:.1} s{}{note}",
                self.label,
                self.total,
                100.0 * done as f64 / self.total as f64,
                if note.is_empty() { "" } else { "; " },
            );
        }
    }

    /// Shows `note` (what the work has found so far) beside the count from now on.
    pub fn set_message(&self, note: &str) {
        if let Some(b) = &self.bar {
            b.set_message(format!("{} {note}", self.label));
        }
        if let Ok(mut n) = self.note.lock() {
            *n = note.to_string();
        }
    }

    /// A shared (long) progress also logs at least once a minute.
    fn log_due(&self) -> bool {
        if !self.shared {
            return false;
        }
        let now = self.start.elapsed().as_secs();
        let last = self.last_log_s.load(Ordering::Relaxed);
        now >= last + 60
            && self
                .last_log_s
                .compare_exchange(last, now, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
    }

    /// This stage is done (a shared progress stays open).
    pub fn finish(&self) {
        if !self.shared {
            self.close();
        }
    }

    /// All done.
    pub fn close(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

/// Writes `episodes.csv`, `episodes.json`, `scenario.toml`, `summary.json`, `summary.csv`,
/// `table.md`, `companies.md`.
pub fn write_outputs(
    dir: &Path,
    plan: &EvalPlan,
    records: &[EpisodeRecord],
    summary: &Summary,
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("creating output directory {}", dir.display()))?;
    let sc = &plan.scenario;
    let mut written = Vec::new();

    let path = dir.join("episodes.csv");
    let mut w =
        csv::Writer::from_path(&path).with_context(|| format!("writing {}", path.display()))?;
    let mut header: Vec<String> = ["episode", "seed", "steps", "nmac_total"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    header.extend(pair_names(sc).iter().map(|p| format!("nmac_{p}")));
    header.extend(sc.bottlenecks.iter().map(|b| format!("nmac_{}", b.name)));
    header.extend(["successes".to_string(), "reward_per_step".to_string()]);
    for f in &sc.fleets {
        for col in [
            "successes",
            "nmac_losses",
            "truncated",
            "reward_sum",
            "aircraft_steps",
            "mission_time_mean_min",
        ] {
            header.push(format!("{}_{col}", f.name));
        }
    }
    w.write_record(&header)?;
    for r in records {
        let mut row = vec![
            r.episode.to_string(),
            r.seed.to_string(),
            r.steps.to_string(),
            r.nmac_total.to_string(),
        ];
        row.extend(r.nmac_pairs.iter().map(u32::to_string));
        row.extend(r.nmac_bottlenecks.iter().map(u32::to_string));
        row.push(r.successes().to_string());
        row.push(format!("{:.6e}", r.reward_per_step()));
        for f in &r.fleets {
            row.push(f.successes.to_string());
            row.push(f.nmac_losses.to_string());
            row.push(f.truncated.to_string());
            row.push(format!("{:.6}", f.reward_sum));
            row.push(f.aircraft_steps.to_string());
            row.push(if f.successes > 0 {
                format!("{:.4}", f.mission_time_sum_s / f.successes as f64 / 60.0)
            } else {
                String::new()
            });
        }
        w.write_record(&row)?;
    }
    w.flush()?;
    written.push(path);

    let path = dir.join("episodes.json");
    std::fs::write(&path, serde_json::to_vec_pretty(records)?)?;
    written.push(path);

    // What `skysep replay --run` re-simulates in.
    let path = dir.join("scenario.toml");
    std::fs::write(&path, sc.to_toml())?;
    written.push(path);

    let meta = serde_json::json!({
        "scenario": sc.name,
        "policies": sc.fleets.iter().zip(&plan.policies).map(|(f, p)| (f.name.clone(), p.to_string())).collect::<std::collections::BTreeMap<_, _>>(),
        "ppoa2c_actions": format!("{:?}", plan.mode).to_lowercase(),
        "episodes": plan.episodes,
        "seed": plan.seed,
        "rule_params": plan.rule,
        "skysep_version": env!("CARGO_PKG_VERSION"),
        "summary": summary,
    });
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&meta)?)?;
    written.push(path);

    let rows = summary.table_rows();
    let path = dir.join("summary.csv");
    let mut w = csv::Writer::from_path(&path)?;
    w.write_record(["metric", "value"])?;
    for (k, v) in &rows {
        w.write_record([k, v])?;
    }
    w.flush()?;
    written.push(path);

    let path = dir.join("table.md");
    let mut f = std::fs::File::create(&path)?;
    f.write_all(markdown_table(plan, &rows).as_bytes())?;
    written.push(path);

    let path = dir.join("companies.md");
    std::fs::write(&path, companies_table(summary))?;
    written.push(path);
    Ok(written)
}

/// One row per company (`Summary::company_rows`) as a Markdown table.
pub fn companies_table(summary: &Summary) -> String {
    let mut s = String::new();
    for (k, row) in summary.company_rows().iter().enumerate() {
        s.push_str(&format!("| {} |\n", row.join(" | ")));
        if k == 0 {
            s.push_str(&format!("|---|{}\n", "---:|".repeat(row.len() - 1)));
        }
    }
    s
}

/// The summary as a two-column Markdown table headed by the policy combination.
pub fn markdown_table(plan: &EvalPlan, rows: &[(String, String)]) -> String {
    let combo: Vec<String> = plan
        .scenario
        .fleets
        .iter()
        .zip(&plan.policies)
        .map(|(f, p)| format!("{}: {p}", f.name))
        .collect();
    let mut s = format!("| metric | {} |\n|---|---:|\n", combo.join(" + "));
    for (k, v) in rows {
        s.push_str(&format!("| {k} | {v} |\n"));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use skysep_sim::policy::PolicySpec;

    fn plan(threads: usize, spec_a: &str, spec_b: &str) -> EvalPlan {
        let sc = Arc::new(Scenario::frisco());
        let policies: Vec<PolicySpec> = vec![spec_a.parse().unwrap(), spec_b.parse().unwrap()];
        let configs = policies
            .iter()
            .map(|p| p.resolve_config(&sc).unwrap())
            .collect();
        EvalPlan {
            scenario: sc,
            policies,
            configs,
            rule: RuleParams::default(),
            weights: vec![None, None],
            mode: ActionMode::Greedy,
            episodes: 24,
            seed: 5,
            threads,
        }
    }

    #[test]
    fn same_seed_same_metrics_whatever_the_thread_count() {
        for (a, b) in [("random:X", "random:Y"), ("rule-based:X", "rule-based:Y")] {
            let quiet = Progress::quiet();
            let one = run(&plan(1, a, b), &quiet);
            let three = run(&plan(3, a, b), &quiet);
            assert_eq!(one.len(), 24);
            assert_eq!(one, three, "{a} + {b}");
            assert!(one.iter().enumerate().all(|(i, r)| r.episode == i as u64));
            let s1 = Summary::of(&Scenario::frisco(), &one);
            assert_eq!(s1, Summary::of(&Scenario::frisco(), &three));
            // Different seeds do give different episodes.
            let mut other = plan(2, a, b);
            other.seed = 6;
            assert_ne!(run(&other, &quiet), one);
        }
    }
}
