//! Aggregating an experiment: `table.md`, `table.csv`, the figures and `report.md`.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use skysep_sim::Scenario;

use super::figures::{self, Band, Panel};
use super::plan::{Combination, ExperimentPlan};
use super::results::{self, CellData};
use super::table::{self, Column, PaperTable};

/// Distance from an NMAC's midpoint under which it counts as "at a route origin", metres.
const ORIGIN_RADIUS_M: f64 = 1000.0;

/// Writes every aggregate of the finished cells into `out`; returns the files written.
pub fn write_all(
    plan: &ExperimentPlan,
    out: &Path,
    invocation_s: f64,
) -> anyhow::Result<Vec<PathBuf>> {
    let data = results::load(plan, out)?;
    let paper = PaperTable::shipped();
    let cols = table::columns(plan, &data);
    let mut written = Vec::new();
    let md = table::markdown(&cols, &paper);
    std::fs::write(out.join("table.md"), &md)?;
    written.push(out.join("table.md"));
    std::fs::write(out.join("table.csv"), table::csv_text(&cols, &paper)?)?;
    written.push(out.join("table.csv"));
    let figs = out.join("figures");
    std::fs::create_dir_all(&figs)?;
    let mut figure_notes = Vec::new();
    for (name, what, result) in draw_figures(plan, &data, &figs) {
        match result {
            Ok(()) => {
                written.push(figs.join(&name));
                figure_notes.push((name, what));
            }
            Err(e) => tracing::warn!("figure {name} not drawn: {e}"),
        }
    }
    let report = report_text(plan, &data, &cols, &paper, &md, &figure_notes, invocation_s);
    std::fs::write(out.join("report.md"), report)?;
    written.push(out.join("report.md"));
    Ok(written)
}

type Drawn = (String, String, anyhow::Result<()>);

fn draw_figures(plan: &ExperimentPlan, data: &[Vec<CellData>], figs: &Path) -> Vec<Drawn> {
    let sc = &plan.scenario;
    let mut out: Vec<Drawn> = Vec::new();
    // Fig. 1 with where evaluation NMACs happened: the learnable combinations' (up to
    // three); fixed ones only when no learned one collided (random ones bury the map).
    let overlay = |learnable: bool| -> Vec<(String, Vec<(f64, f64)>)> {
        plan.combinations
            .iter()
            .zip(data)
            .filter(|(c, _)| c.learnable() == learnable)
            .filter_map(|(c, cells)| {
                let pts: Vec<(f64, f64)> = cells
                    .iter()
                    .flat_map(|x| x.eval.iter().flat_map(|r| &r.nmac_events))
                    .map(|e| (e.midpoint.x, e.midpoint.y))
                    .collect();
                let seeds = if cells.len() == 1 {
                    "1 seed".to_string()
                } else {
                    format!("{} seeds", cells.len())
                };
                let label = format!("NMACs, {} ({seeds})", c.display());
                (!pts.is_empty()).then_some((label, pts))
            })
            .take(3)
            .collect()
    };
    let mut overlays = overlay(true);
    if overlays.is_empty() {
        overlays = overlay(false);
    }
    out.push((
        "map.png".into(),
        "the scenario: routes by company, waypoints, bottlenecks (ringed) and where evaluation NMACs happened".into(),
        figures::map(sc, &overlays, &figs.join("map.png")),
    ));
    // Fig. 2: average reward per aircraft per training episode, mean and band over seeds.
    let bands: Vec<Band> = plan
        .combinations
        .iter()
        .zip(data)
        .filter(|(c, cells)| c.learnable() && !cells.is_empty())
        .map(|(c, cells)| {
            let per_seed: Vec<Vec<f64>> = cells
                .iter()
                .filter_map(|cell| cell.train.as_ref())
                .map(|fleets| mean_over_fleets(fleets.iter().map(|f| f.ret.as_slice())))
                .collect();
            Band::of(&c.display(), &per_seed, 50)
        })
        .collect();
    if !bands.is_empty() {
        out.push((
            "training_reward.png".into(),
            "average return per aircraft per training episode (50-episode mean; line: mean over seeds, band: min–max)".into(),
            figures::bands(
                &figs.join("training_reward.png"),
                &[Panel {
                    title: "return per aircraft, training".into(),
                    bands,
                }],
                1100,
            ),
        ));
    }
    // Fig. 3: per fleet, for each learnable combination.
    for (c, cells) in plan.combinations.iter().zip(data) {
        if !c.learnable() || cells.is_empty() {
            continue;
        }
        let curves: Vec<&Vec<results::FleetCurve>> =
            cells.iter().filter_map(|x| x.train.as_ref()).collect();
        type Get = fn(&results::FleetCurve) -> &Vec<f64>;
        let metrics: [(&str, Get); 3] = [
            ("return per aircraft", |f| &f.ret),
            ("arrivals per fleet (of 10)", |f| &f.successes),
            ("aircraft lost to NMACs", |f| &f.nmacs),
        ];
        let panels: Vec<Panel> = metrics
            .iter()
            .map(|(title, get)| Panel {
                title: format!("{}: {title}", c.display()),
                bands: sc
                    .fleets
                    .iter()
                    .enumerate()
                    .map(|(f, fl)| {
                        let per_seed: Vec<Vec<f64>> = curves
                            .iter()
                            .filter_map(|cs| cs.get(f))
                            .map(|x| get(x).clone())
                            .collect();
                        Band::of(
                            &format!("company {} ({})", fl.name, c.policies[f]),
                            &per_seed,
                            50,
                        )
                    })
                    .collect(),
            })
            .collect();
        let name = format!("curves-{}.png", c.dir_name());
        let path = figs.join(&name);
        out.push((
            name,
            format!("{}: per company, return, arrivals and NMAC losses per training episode (mean and min–max over seeds)", c.display()),
            figures::bands(&path, &panels, 620),
        ));
    }
    // Mission times per fleet, every combination.
    let groups: Vec<(String, Vec<figures::Series>)> = plan
        .combinations
        .iter()
        .zip(data)
        .filter(|(_, cells)| !cells.is_empty())
        .map(|(c, cells)| {
            let fleets = sc
                .fleets
                .iter()
                .enumerate()
                .map(|(f, fl)| {
                    let v = cells
                        .iter()
                        .flat_map(|x| &x.eval)
                        .filter_map(|r| {
                            let e = r.fleets.get(f)?;
                            (e.successes > 0)
                                .then(|| e.mission_time_sum_s / e.successes as f64 / 60.0)
                        })
                        .collect();
                    (fl.name.clone(), v)
                })
                .collect();
            (c.display(), fleets)
        })
        .collect();
    out.push((
        "mission_times.png".into(),
        "per evaluation episode, mean mission time of each company's arrived aircraft (box: quartiles, whiskers: 5–95 %)".into(),
        figures::boxes(&figs.join("mission_times.png"), "mission time per company (evaluation)", "minutes", &groups),
    ));
    out
}

/// Per-episode mean of several fleets' series (over the episodes all have).
fn mean_over_fleets<'a>(series: impl Iterator<Item = &'a [f64]>) -> Vec<f64> {
    let s: Vec<&[f64]> = series.collect();
    let n = s.iter().map(|x| x.len()).min().unwrap_or(0);
    (0..n)
        .map(|i| s.iter().map(|x| x[i]).sum::<f64>() / s.len() as f64)
        .collect()
}

/// Shares of a column's NMACs within [`ORIGIN_RADIUS_M`] of a route origin and at the very
/// instant an aircraft spawned (None without NMACs).
fn nmac_shares(sc: &Scenario, cells: &[CellData]) -> Option<(f64, f64)> {
    let origins: Vec<_> = sc
        .routes
        .iter()
        .filter_map(|r| r.geom.points.first().copied())
        .collect();
    let events: Vec<_> = cells
        .iter()
        .flat_map(|c| c.eval.iter().flat_map(|r| &r.nmac_events))
        .collect();
    if events.is_empty() {
        return None;
    }
    let near = events
        .iter()
        .filter(|e| {
            origins
                .iter()
                .any(|o| (e.midpoint - *o).norm() < ORIGIN_RADIUS_M)
        })
        .count();
    let sp = sc.spawn;
    let at_spawn = events
        .iter()
        .filter(|e| {
            let k = (e.t_s - sp.base_s) / sp.interval_s;
            k >= -1e-9 && k < f64::from(sp.slots) && (k - k.round()).abs() < 1e-9
        })
        .count();
    let n = events.len() as f64;
    Some((near as f64 / n, at_spawn as f64 / n))
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mem = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("MemTotal"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or("unknown memory".into(), |kb| {
            format!("{:.1} GiB", kb / 1024.0 / 1024.0)
        });
    format!(
        "{cpu}, {cores} cores available, {mem}, {}",
        std::env::consts::OS
    )
}

fn hms(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    format!("{}h {:02}m {:02}s", s / 3600, s / 60 % 60, s % 60)
}

fn report_text(
    plan: &ExperimentPlan,
    data: &[Vec<CellData>],
    cols: &[Column],
    paper: &PaperTable,
    table_md: &str,
    figures: &[(String, String)],
    invocation_s: f64,
) -> String {
    let sc = &plan.scenario;
    let cells: Vec<&CellData> = data.iter().flatten().collect();
    let expected = plan.combinations.len() * plan.seeds.len();
    let cell_s: f64 = cells.iter().map(|c| c.record.wall_s).sum();
    let train_s: f64 = cells.iter().map(|c| c.record.train_wall_s).sum();
    let versions: BTreeSet<&str> = cells
        .iter()
        .map(|c| c.record.code_version.as_str())
        .collect();
    let mut s = String::new();
    let _ = writeln!(s, "# Experiment `{}`\n", plan.name);
    let _ = writeln!(
        s,
        "Generated by `skysep experiment` (skysep {}, code {}).\n",
        env!("CARGO_PKG_VERSION"),
        super::runner::code_version()
    );
    let _ = writeln!(s, "## Setup\n");
    let _ = writeln!(
        s,
        "- {} combinations × {} seeds ({:?}); learnable ones train {} episodes per seed, every cell is evaluated on {} held-out episodes (seeds disjoint from training; greedy actions for PPOA2C).",
        plan.combinations.len(),
        plan.seeds.len(),
        plan.seeds,
        plan.episodes,
        plan.eval_episodes
    );
    let _ = writeln!(
        s,
        "- Scenario `{}`: {} fleets, {} aircraft per episode{}.",
        sc.name,
        sc.fleets.len(),
        sc.aircraft_count(),
        if sc.observation.include_follower {
            ", nearest-follower observation slot on"
        } else {
            ""
        }
    );
    // The options that are not the paper's (docs/learning.md), said where they are on.
    let mut options = Vec::new();
    if sc.reward.psi_progress != 0.0 {
        options.push(format!(
            "progress shaping ψ_p = {} (docs/learning.md#progress-shaping-an-option-not-the-papers)",
            sc.reward.psi_progress
        ));
    }
    if plan.fairness != 0.0 {
        options.push(format!(
            "fairness κ = {} (docs/learning.md#fairness)",
            plan.fairness
        ));
    }
    if plan.validate_every > 0 && plan.combinations.iter().any(Combination::learnable) {
        options.push(format!(
            "checkpoint selection every {} training episodes on {} validation episodes (docs/learning.md#checkpoint-selection)",
            plan.validate_every, plan.validation_episodes
        ));
    }
    if !options.is_empty() {
        let _ = writeln!(s, "- Options beyond the paper: {}.", options.join("; "));
    }
    let _ = writeln!(
        s,
        "- PPO settings: {}.",
        plan.ppo_toml.as_deref().map_or(
            "the paper's (docs/study.md, section 5)".to_string(),
            |t| {
                let kv: Vec<&str> = t
                    .lines()
                    .map(str::trim)
                    .filter(|l| !l.starts_with('#') && !l.is_empty())
                    .collect();
                format!(
                    "`{}` over the paper's defaults (`ppo.toml`)",
                    kv.join("`, `")
                )
            }
        )
    );
    let _ = writeln!(
        s,
        "- Inputs kept beside this report: `experiment.toml`, `scenario.toml`{}.",
        if plan.ppo_toml.is_some() {
            ", `ppo.toml`"
        } else {
            ""
        }
    );
    let _ = writeln!(s, "\n## Wall time and machine\n");
    let _ = writeln!(s, "- Cells finished: {} of {expected}.", cells.len());
    let _ = write!(
        s,
        "- Sum of the cells' wall times: {} ({} of it training)",
        hms(cell_s),
        hms(train_s)
    );
    if invocation_s > 0.0 {
        let _ = write!(
            s,
            "; the last `skysep experiment` invocation took {}",
            hms(invocation_s)
        );
    }
    s.push_str(".\n");
    let _ = writeln!(s, "- Machine: {}.", machine());
    let _ = writeln!(
        s,
        "- Code: {}.",
        versions.into_iter().collect::<Vec<_>>().join(", ")
    );
    let _ = writeln!(s, "\n## Table I, ours beside the paper's\n");
    s.push_str(table_md);
    let _ = writeln!(s, "\n## Figures\n");
    for (name, what) in figures {
        let _ = writeln!(
            s,
            "- `figures/{name}`: {what}.\n\n  ![{name}](figures/{name})\n"
        );
    }
    let _ = writeln!(s, "## Against the paper\n");
    for (col, cells) in cols.iter().zip(data.iter().filter(|c| !c.is_empty())) {
        let ns_key = format!("N_s / {}", col.summary.aircraft);
        let (Some(p_ns), Some(p_nmac)) = (
            paper.number(&col.label, &ns_key),
            paper.number(&col.label, "NMAC total"),
        ) else {
            continue;
        };
        let verdict = match (col.learnable, table::meets_paper(col, paper)) {
            (true, Some(true)) => "meets or beats the paper",
            (true, _) => "**misses the paper**",
            (false, Some(true)) => "baseline, better than the paper's",
            (false, _) => "baseline, worse than the paper's",
        };
        let _ = write!(
            s,
            "- {}: N_s {:.2} (paper {p_ns:.2}), NMAC {:.3} (paper {p_nmac:.3}): {verdict}.",
            col.display, col.summary.successes.mean, col.summary.nmac_total.mean
        );
        if col.learnable && col.per_seed.len() > 1 {
            let per: Vec<String> = col
                .per_seed
                .iter()
                .zip(&col.seeds)
                .map(|(x, seed)| {
                    let times: Vec<String> = x
                        .fleets
                        .iter()
                        .map(|f| f.mission_time_min.map_or("—".into(), |t| format!("{t:.2}")))
                        .collect();
                    format!(
                        "s{seed} {:.3}/{:.2}/{}/{:.1}",
                        x.nmac_total.mean,
                        x.successes.mean,
                        times.join("/"),
                        x.fairness_pct.unwrap_or(f64::NAN)
                    )
                })
                .collect();
            let misses: Vec<String> = col
                .per_seed
                .iter()
                .zip(&col.seeds)
                .filter(|(x, _)| table::meets_paper_with(&col.label, x, paper) == Some(false))
                .map(|(_, seed)| format!("s{seed}"))
                .collect();
            let _ = write!(
                s,
                " Per seed (NMAC/N_s/T̄ per company/F_t): {}; seeds missing the paper's NMAC or N_s: {}.",
                per.join(", "),
                if misses.is_empty() {
                    "none".to_string()
                } else {
                    misses.join(", ")
                }
            );
        }
        if let Some((near, at_spawn)) = nmac_shares(sc, cells) {
            let pairs: Vec<String> = col
                .summary
                .nmac_by_pair
                .iter()
                .filter(|p| p.per_episode > 0.0)
                .map(|p| format!("{} {:.3}", p.name, p.per_episode))
                .collect();
            let _ = write!(
                s,
                " NMACs by pair: {}; {:.0} % of them within {:.0} m of a route origin, {:.0} % at the instant the second aircraft spawned.",
                pairs.join(", "),
                near * 100.0,
                ORIGIN_RADIUS_M,
                at_spawn * 100.0
            );
        }
        s.push('\n');
    }
    s.push_str(DIFFERENCES);
    let _ = writeln!(s, "\n## Re-running one cell\n");
    let _ = writeln!(
        s,
        "Each cell's `cell.json` holds the exact command, seed and code version; for example:\n"
    );
    if let Some(c) = cells
        .iter()
        .find(|c| c.record.episodes > 0)
        .or(cells.first())
    {
        let _ = writeln!(s, "```\n{}\n```", c.record.command);
    }
    s
}

/// What differs from the paper's set-up, whatever the numbers (docs/learning.md has more).
const DIFFERENCES: &str = "
### Why our numbers differ from the paper's

- **Simulator.** Ours is skysep's own (docs/study.md, sections 1–4: exact route-following kinematics, continuous
  NMAC checks within each 3 s step), not BlueSky; the policies, rewards and scenario match the
  paper, but nothing here is BlueSky's integration or its conflict geometry.
- **Rule-based baseline.** Ours is the paper's enhanced rule (merging routes, who reaches the
  bottleneck first, the nearest follower) with our own thresholds (docs/scenario.md). It is much
  stronger than the paper's (its rule-based columns report 0.77 and 0.53 NMACs per episode),
  which changes the mixed PPOA2C + rule-based columns too.
- **Settings.** `report.md`'s setup lists the PPO settings and scenario file the cells used;
  our best (docs/learning.md) observe the nearest follower and the route's next launch, and
  train with entropy 0.01, lr 3e-4 annealed to 0, γ 0.97, λ 0.9, because the paper's settings
  did not reach its numbers in our simulator.
- **Spread over seeds.** One 2,500-episode run of PPO lands in quite different places
  depending on its seed (the range rows above); the paper reports one number per column and
  does not say over how many training seeds.
- **Where learned fleets still collide.** Aircraft of one route spawn 5 s apart at 20 m/s,
  i.e. 100 m = d_NMAC apart (docs/study.md, section 1): a leader that brakes in its first seconds is inside
  100 m of the origin when the next aircraft appears there, and both are lost at that instant,
  before the newcomer has made a single decision (the at-spawn share above). The
  rule-based policy never brakes without an intruder close ahead; a PPOA2C fleet that has not
  learned this loses pairs at its route origins, mostly the weak fleet (Y: ±1.02 m/s²).
  What would fix it: training that reliably learns it (several seeds with model selection on
  held-out episodes, longer annealing, an entropy schedule, or initialising PPOA2C from the
  rule-based policy by behaviour cloning before PPO), or, as a scenario choice, letting the
  ownship observe its own company's launch schedule (`[observation] pending_follower_s`,
  docs/scenario.md; with γ 0.95 it removed the spawn collisions in our runs, docs/learning.md)
  or holding a launch until the origin is clear.
- **Where learned fleets fall short of 20 arrivals.** With collisions gone, a seed can still
  settle on a weak fleet (Y) that flies slowly and leaves aircraft in the air at the 18-minute
  limit (the truncated row above; such an aircraft counts as neither arrived nor lost). The
  reward makes that cheap: below 5.14 m/s it costs 1e-3 per step, against −1 for an NMAC.
  What would fix it: an observation of the time left (or of the elapsed mission time), a
  terminal cost for a truncated flight, or picking each seed's checkpoint by held-out
  arrivals instead of taking the last one.
";
