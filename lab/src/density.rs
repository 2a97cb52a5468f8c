//! `skysep density`: the study beyond the paper's traffic — NMACs per flight-hour, arrivals and
//! fairness per company against traffic density, for every policy combination given, as a
//! CSV, a Markdown table and a PNG (docs/dense.md#the-density-study).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use plotters::prelude::*;
use skysep_sim::Scenario;
use skysep_sim::metrics::{EpisodeRecord, Summary};
use skysep_sim::policy::{ActionMode, PolicySpec, RuleParams};

use crate::eval::{self, Progress};
use crate::plot::{COLORS, decimals, legend, register_font, with_legend_room};
use crate::request::ScenarioArgs;

/// `skysep density`.
#[derive(Args, Debug, Clone)]
pub struct DensityArgs {
    /// A policy combination: one policy per company in scenario order, joined by `+`
    /// (`rule-based:X+rule-based:Y+...`, `ppoa2c:X@A.safetensors+...`), optionally
    /// labelled `LABEL=...`; repeatable.
    #[arg(long, value_name = "[LABEL=]SPEC+SPEC...", required = true)]
    pub combo: Vec<String>,
    /// The scenario file (the built-in Frisco layout when absent).
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Traffic multiples of the scenario's: each company's aircraft per route and the launch
    /// slots times m (the launches keep their spacing), the horizon longer by the launch
    /// window added.
    #[arg(long, value_delimiter = ',', default_value = "1,2,5,10",
          value_parser = clap::value_parser!(u32).range(1..=100))]
    pub densities: Vec<u32>,
    /// Observe the layout as this scenario file does (its scales, clearance and follower
    /// slot; the layout's intruder cap stays): the file the learned policies were trained on.
    #[arg(long, value_name = "FILE")]
    pub observe_as: Option<PathBuf>,
    /// Episodes per point.
    #[arg(long, default_value_t = 100)]
    pub episodes: u64,
    /// Base seed of the episodes (held-out evaluation seeds; the same at every point).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Output directory.
    #[arg(long, value_name = "DIR", default_value = "runs/density")]
    pub out: PathBuf,
}

/// One policy combination under test.
#[derive(Debug, Clone)]
struct Subject {
    label: String,
    policies: Vec<PolicySpec>,
}

/// One measured point: a combination at a traffic multiple.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Point {
    /// Which combination.
    pub policies: String,
    /// The traffic multiple m.
    pub density: u32,
    /// Aircraft per episode.
    pub aircraft: u32,
    /// Aircraft in the air on average over the episode's steps.
    pub alive_mean: f64,
    /// NMACs per episode.
    pub nmac_per_episode: f64,
    /// NMACs per hour flown.
    pub nmac_per_flight_hour: f64,
    /// Arrivals per episode (N_s).
    pub arrivals: f64,
    /// Arrivals as a share of the aircraft, percent.
    pub arrivals_pct: f64,
    /// Aircraft still flying at the horizon, per episode.
    pub truncated: f64,
    /// F_t of the fastest against the slowest company, percent.
    pub fairness_pct: Option<f64>,
    /// Jain's index of the companies' mean mission times, percent.
    pub jain_pct: Option<f64>,
    /// Episodes.
    pub episodes: usize,
    /// Wall time of the point, seconds.
    pub seconds: f64,
}

/// One company at one point.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CompanyPoint {
    /// Which combination.
    pub policies: String,
    /// The traffic multiple m.
    pub density: u32,
    /// The company.
    pub company: String,
    /// Its policy.
    pub policy: String,
    /// Its aircraft per episode.
    pub aircraft: u32,
    /// Its arrivals as a share of its aircraft, percent.
    pub arrivals_pct: f64,
    /// Its aircraft lost to NMACs per hour it flew.
    pub nmac_losses_per_flight_hour: f64,
    /// Its mean mission time, minutes.
    pub mission_time_min: Option<f64>,
}

/// The combinations, each checked against the scenario's companies.
fn subjects(args: &DensityArgs, sc: &Scenario) -> anyhow::Result<Vec<Subject>> {
    let mut out: Vec<Subject> = Vec::new();
    for c in &args.combo {
        let (label, specs) = match c.split_once('=') {
            Some((l, rest)) if !l.contains(':') => (Some(l.trim().to_string()), rest),
            _ => (None, c.as_str()),
        };
        let policies = crate::request::parse_combo(specs, sc)
            .map_err(|e| anyhow::anyhow!("--combo {c}: {e}"))?;
        let label = label.unwrap_or_else(|| crate::experiment::plan::paper_name(&policies));
        if label.is_empty() || out.iter().any(|s| s.label == label) {
            bail!("--combo {c}: its label {label:?} is empty or given twice; label it with LABEL=");
        }
        out.push(Subject { label, policies });
    }
    Ok(out)
}

/// Aircraft in the air on average over the episodes' steps.
fn alive_mean(records: &[EpisodeRecord]) -> f64 {
    let steps: u64 = records.iter().map(|r| u64::from(r.steps)).sum();
    let aircraft_steps: u64 = records
        .iter()
        .flat_map(|r| &r.fleets)
        .map(|f| f.aircraft_steps)
        .sum();
    if steps == 0 {
        0.0
    } else {
        aircraft_steps as f64 / steps as f64
    }
}

fn pct(x: f64, of: u32) -> f64 {
    if of == 0 {
        0.0
    } else {
        x / f64::from(of) * 100.0
    }
}

/// `skysep density`.
pub fn run_density(args: DensityArgs) -> anyhow::Result<()> {
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    let threads = eval::threads(args.threads)?;
    let mut base = args.scenario.load()?;
    if let Some(f) = &args.observe_as {
        let text = std::fs::read_to_string(f)
            .with_context(|| format!("--observe-as: cannot read {}", f.display()))?;
        let other = Scenario::from_toml_str(&text, &f.display().to_string())?;
        base = Arc::new(base.with_observation_of(&other)?);
    }
    let subjects = subjects(&args, &base)?;
    let mut densities = args.densities.clone();
    densities.sort_unstable();
    densities.dedup();
    let scenarios = densities
        .iter()
        .map(|&m| {
            base.with_traffic_times(m)
                .map(Arc::new)
                .map_err(|e| anyhow::anyhow!("--densities {m}: {e}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    // Every plan is checked before the first episode runs.
    let mut plans = Vec::new();
    for s in &subjects {
        for (&m, sc) in densities.iter().zip(&scenarios) {
            let plan = eval::plan_for(
                Arc::clone(sc),
                s.policies.clone(),
                RuleParams::default(),
                ActionMode::Greedy,
                args.episodes,
                args.seed,
                threads,
            )
            .with_context(|| format!("{} at {m}x", s.label))?;
            plans.push((s, m, plan));
        }
    }
    let progress = Progress::shared("density", args.episodes * plans.len() as u64);
    let (mut points, mut companies) = (Vec::new(), Vec::new());
    for (s, m, plan) in &plans {
        let t = Instant::now();
        let records = eval::run(plan, &progress);
        let seconds = t.elapsed().as_secs_f64();
        let sc = &plan.scenario;
        let sum = Summary::of(sc, &records);
        let n = records.len().max(1) as f64;
        let truncated = records
            .iter()
            .map(|r| r.fleets.iter().map(|f| f64::from(f.truncated)).sum::<f64>())
            .sum::<f64>()
            / n;
        let p = Point {
            policies: s.label.clone(),
            density: *m,
            aircraft: sum.aircraft,
            alive_mean: alive_mean(&records),
            nmac_per_episode: sum.nmac_total.mean,
            nmac_per_flight_hour: sum.nmac_per_flight_hour,
            arrivals: sum.successes.mean,
            arrivals_pct: pct(sum.successes.mean, sum.aircraft),
            truncated,
            fairness_pct: sum.fairness_pct,
            jain_pct: sum.jain_pct,
            episodes: records.len(),
            seconds,
        };
        tracing::info!(
            policies = %p.policies, density = p.density, aircraft = p.aircraft,
            nmac_per_flight_hour = p.nmac_per_flight_hour, arrivals_pct = p.arrivals_pct,
            seconds = p.seconds, "point"
        );
        points.push(p);
        for (f, (fs, spec)) in sum.fleets.iter().zip(&s.policies).enumerate() {
            companies.push(CompanyPoint {
                policies: s.label.clone(),
                density: *m,
                company: sc.fleets[f].name.clone(),
                policy: crate::experiment::plan::paper_name(std::slice::from_ref(spec)),
                aircraft: fs.aircraft,
                arrivals_pct: pct(fs.successes.mean, fs.aircraft),
                nmac_losses_per_flight_hour: fs.nmac_losses_per_flight_hour,
                mission_time_min: fs.mission_time_min,
            });
        }
    }
    progress.close();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let write_csv =
        |name: &str,
         rows: &mut dyn FnMut(&mut csv::Writer<std::fs::File>) -> anyhow::Result<()>|
         -> anyhow::Result<PathBuf> {
            let path = args.out.join(name);
            let mut w = csv::Writer::from_path(&path)
                .with_context(|| format!("writing {}", path.display()))?;
            rows(&mut w)?;
            w.flush()?;
            Ok(path)
        };
    let csv1 = write_csv("density.csv", &mut |w| {
        points
            .iter()
            .try_for_each(|p| w.serialize(p).map_err(Into::into))
    })?;
    let csv2 = write_csv("density-companies.csv", &mut |w| {
        companies
            .iter()
            .try_for_each(|p| w.serialize(p).map_err(Into::into))
    })?;
    let table = tables(&points, &companies, &base);
    let md = args.out.join("density.md");
    std::fs::write(&md, &table).with_context(|| format!("writing {}", md.display()))?;
    let png = args.out.join("density.png");
    figure(&points, &companies, &subjects, &png)?;
    print!("{table}");
    println!(
        "wrote {}, {}, {}, {}",
        csv1.display(),
        csv2.display(),
        md.display(),
        png.display()
    );
    Ok(())
}

fn opt_pct(x: Option<f64>) -> String {
    x.map_or("–".into(), |v| format!("{v:.1}"))
}

/// The points as one row each, then each company's arrivals and losses.
fn tables(points: &[Point], companies: &[CompanyPoint], sc: &Scenario) -> String {
    let mut t = String::from(
        "| policies | traffic | aircraft | alive (mean) | NMAC / episode | NMAC per flight-hour | arrivals | truncated | F_t (%) | J_t (%) | time (s) |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for p in points {
        t += &format!(
            "| {} | {}× | {} | {:.1} | {:.2} | {:.3} | {:.1} % | {:.2} | {} | {} | {:.1} |\n",
            p.policies,
            p.density,
            p.aircraft,
            p.alive_mean,
            p.nmac_per_episode,
            p.nmac_per_flight_hour,
            p.arrivals_pct,
            p.truncated,
            opt_pct(p.fairness_pct),
            opt_pct(p.jain_pct),
            p.seconds
        );
    }
    // The seeds of one policy together: mean [lowest, highest].
    let mut groups: Vec<&str> = Vec::new();
    for p in points {
        if !groups.contains(&group_of(&p.policies)) {
            groups.push(group_of(&p.policies));
        }
    }
    let seeded = |g: &str| -> Vec<&Point> {
        points
            .iter()
            .filter(|p| p.policies != g && group_of(&p.policies) == g)
            .collect()
    };
    if groups.iter().any(|g| !seeded(g).is_empty()) {
        t += "\nOver seeds (combinations labelled `NAME sN`): mean [lowest, highest].\n\n";
        t += "| policies | traffic | seeds | NMAC per flight-hour | arrivals (%) | worst-off company's arrivals (%) |\n";
        t += "|---|---:|---:|---:|---:|---:|\n";
        let f = |v: Option<(f64, f64, f64)>, d: usize| {
            v.map_or("–".into(), |(m, lo, hi)| {
                format!("{m:.d$} [{lo:.d$}, {hi:.d$}]")
            })
        };
        for g in &groups {
            let mut ms: Vec<u32> = seeded(g).iter().map(|p| p.density).collect();
            ms.sort_unstable();
            ms.dedup();
            for m in ms {
                let at: Vec<&Point> = seeded(g).into_iter().filter(|p| p.density == m).collect();
                let worst: Vec<f64> = at
                    .iter()
                    .filter_map(|p| {
                        companies
                            .iter()
                            .filter(|c| c.policies == p.policies && c.density == m)
                            .map(|c| c.arrivals_pct)
                            .reduce(f64::min)
                    })
                    .collect();
                t += &format!(
                    "| {g} | {m}× | {} | {} | {} | {} |\n",
                    at.len(),
                    f(
                        spread(
                            &at.iter()
                                .map(|p| p.nmac_per_flight_hour)
                                .collect::<Vec<_>>()
                        ),
                        3
                    ),
                    f(
                        spread(&at.iter().map(|p| p.arrivals_pct).collect::<Vec<_>>()),
                        1
                    ),
                    f(spread(&worst), 1),
                );
            }
        }
    }
    let names: Vec<&str> = sc.fleets.iter().map(|f| f.name.as_str()).collect();
    t += "\nPer company: arrivals (% of its aircraft) / aircraft lost to NMACs per hour it flew.\n\n";
    t += "| policies | traffic |";
    for n in &names {
        t += &format!(" {n} |");
    }
    t += "\n|---|---:|";
    t += &"---:|".repeat(names.len());
    t += "\n";
    for p in points {
        t += &format!("| {} | {}× |", p.policies, p.density);
        for n in &names {
            let c = companies
                .iter()
                .find(|c| c.policies == p.policies && c.density == p.density && c.company == *n);
            t += &c.map_or(" – |".into(), |c| {
                format!(
                    " {:.1} % / {:.2} |",
                    c.arrivals_pct, c.nmac_losses_per_flight_hour
                )
            });
        }
        t += "\n";
    }
    t
}

/// The group a combination belongs to: its label without a trailing seed (`PPOA2C s2` is
/// in `PPOA2C`), so several seeds of one policy draw as one line with their spread.
fn group_of(label: &str) -> &str {
    match label.rsplit_once(" s") {
        Some((g, n)) if !g.is_empty() && !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) => {
            g
        }
        _ => label,
    }
}

/// Mean, lowest and highest of `xs` (None for none).
fn spread(xs: &[f64]) -> Option<(f64, f64, f64)> {
    if xs.is_empty() {
        return None;
    }
    let mean = xs.iter().sum::<f64>() / xs.len() as f64;
    let lo = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some((mean, lo, hi))
}

/// Three panels against the traffic multiple, a line per group of combinations (the seeds of
/// one policy: their mean, with bars from the lowest to the highest seed): NMACs per
/// flight-hour, the arrivals of the best-off (●) and worst-off (▲) company, and F_t.
fn figure(
    points: &[Point],
    companies: &[CompanyPoint],
    subjects: &[Subject],
    path: &Path,
) -> anyhow::Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1800, 620)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 3));
    let xmax = points
        .iter()
        .map(|p| f64::from(p.density))
        .fold(1.0, f64::max);
    let mut groups: Vec<&str> = Vec::new();
    for s in subjects {
        if !groups.contains(&group_of(&s.label)) {
            groups.push(group_of(&s.label));
        }
    }
    let mut densities: Vec<u32> = points.iter().map(|p| p.density).collect();
    densities.sort_unstable();
    densities.dedup();
    // One value per combination of the group at each multiple, then their spread.
    let line = |g: &str, y: &dyn Fn(&Point) -> Option<f64>| -> Vec<(f64, (f64, f64, f64))> {
        densities
            .iter()
            .filter_map(|&m| {
                let ys: Vec<f64> = points
                    .iter()
                    .filter(|p| p.density == m && group_of(&p.policies) == g)
                    .filter_map(y)
                    .collect();
                spread(&ys).map(|v| (f64::from(m), v))
            })
            .collect()
    };
    let company_arrivals = |p: &Point, best: bool| {
        let xs = companies
            .iter()
            .filter(|c| c.policies == p.policies && c.density == p.density)
            .map(|c| c.arrivals_pct);
        if best {
            xs.fold(None, |a: Option<f64>, x| Some(a.map_or(x, |a| a.max(x))))
        } else {
            xs.fold(None, |a: Option<f64>, x| Some(a.map_or(x, |a| a.min(x))))
        }
    };
    // (legend entry, colour, triangle marker, points with their spread).
    type Series = Vec<(Option<String>, RGBColor, bool, Vec<(f64, (f64, f64, f64))>)>;
    let colour = |k: usize| COLORS[k % COLORS.len()];
    let nmac: Series = groups
        .iter()
        .enumerate()
        .map(|(k, g)| {
            let pts = line(g, &|p| Some(p.nmac_per_flight_hour));
            (Some(g.to_string()), colour(k), false, pts)
        })
        .collect();
    let mut arrivals: Series = Vec::new();
    for (k, g) in groups.iter().enumerate() {
        let best = line(g, &|p| company_arrivals(p, true));
        let worst = line(g, &|p| company_arrivals(p, false));
        arrivals.push((Some(g.to_string()), colour(k), false, best));
        arrivals.push((None, colour(k), true, worst));
    }
    let fairness: Series = groups
        .iter()
        .enumerate()
        .map(|(k, g)| {
            (
                Some(g.to_string()),
                colour(k),
                false,
                line(g, &|p| p.fairness_pct),
            )
        })
        .collect();
    let specs = [
        ("NMACs per flight-hour", "NMACs per hour flown", &nmac),
        (
            "Arrivals of the best-off (●) and worst-off (▲) company",
            "arrivals (% of the company's aircraft)",
            &arrivals,
        ),
        ("F_t, fastest against slowest company", "F_t (%)", &fairness),
    ];
    for (panel, (caption, ydesc, series)) in panels.iter().zip(specs) {
        let ys = series
            .iter()
            .flat_map(|s| s.3.iter().flat_map(|p| [p.1.1, p.1.2]));
        let (ylo, yhi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |a, y| {
            (a.0.min(y), a.1.max(y))
        });
        let (ylo, yhi) = if ylo.is_finite() {
            (ylo.min(0.0), yhi.max(ylo + 1e-3))
        } else {
            (0.0, 1.0)
        };
        let entries = series.iter().filter(|s| s.0.is_some()).count();
        let (lo, hi) = with_legend_room(ylo, yhi, entries);
        let mut chart = ChartBuilder::on(panel)
            .caption(caption, ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..xmax * 1.05, lo..hi)?;
        let y_fmt = decimals(hi - lo);
        chart
            .configure_mesh()
            .max_light_lines(1)
            .x_labels(xmax as usize + 1)
            .x_desc("traffic (× the scenario's)")
            .y_desc(ydesc)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&y_fmt)
            .label_style(("sans-serif", 14))
            .draw()?;
        for (entry, c, triangle, pts) in series.iter() {
            let c = *c;
            let drawn = chart.draw_series(LineSeries::new(
                pts.iter().map(|&(x, (m, _, _))| (x, m)),
                c.stroke_width(2),
            ))?;
            if let Some(name) = entry {
                drawn.label(name.clone()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3))
                });
            }
            chart.draw_series(pts.iter().map(|&(x, (m, lo, hi))| {
                ErrorBar::new_vertical(x, lo, m, hi, c.stroke_width(1), 8)
            }))?;
            if *triangle {
                chart.draw_series(
                    pts.iter()
                        .map(|&(x, (m, _, _))| TriangleMarker::new((x, m), 6, c.filled())),
                )?;
            } else {
                chart.draw_series(
                    pts.iter()
                        .map(|&(x, (m, _, _))| Circle::new((x, m), 4, c.filled())),
                )?;
            }
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft, 13)?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: DensityArgs,
    }

    fn args(v: &[&str]) -> DensityArgs {
        let mut all = vec!["t"];
        all.extend_from_slice(v);
        Cli::parse_from(all).args
    }

    #[test]
    fn a_combo_may_carry_a_label_and_must_name_one_policy_per_company() {
        let sc = Scenario::frisco();
        let a = args(&[
            "--combo",
            "rules=rule-based:X+rule-based:Y",
            "--combo",
            "random:X+random:Y",
        ]);
        let s = subjects(&a, &sc).unwrap();
        assert_eq!(s[0].label, "rules");
        assert_eq!(s[1].label, "Random(X)+Random(Y)");
        let err = subjects(&args(&["--combo", "rule-based:X"]), &sc)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("1 policies for the scenario's 2 fleets"),
            "{err}"
        );
        let twice = args(&[
            "--combo",
            "a=random:X+random:Y",
            "--combo",
            "a=random:Y+random:X",
        ]);
        let err = subjects(&twice, &sc).unwrap_err().to_string();
        assert!(err.contains("given twice"), "{err}");
    }

    #[test]
    fn seeds_of_one_policy_share_a_group_and_its_spread_is_mean_low_high() {
        assert_eq!(group_of("PPOA2C s12"), "PPOA2C");
        assert_eq!(group_of("Mixed s0"), "Mixed");
        assert_eq!(group_of("Rule-based"), "Rule-based");
        assert_eq!(group_of("rules s"), "rules s");
        assert_eq!(group_of(" s1"), " s1");
        assert_eq!(spread(&[1.0, 4.0, 1.0]), Some((2.0, 1.0, 4.0)));
        assert_eq!(spread(&[]), None);
    }

    #[test]
    fn the_table_gives_each_seeded_policy_one_row_per_traffic_multiple_with_its_spread() {
        let point = |label: &str, density: u32, nmac: f64| Point {
            policies: label.into(),
            density,
            aircraft: 20 * density,
            alive_mean: 1.0,
            nmac_per_episode: 0.0,
            nmac_per_flight_hour: nmac,
            arrivals: 0.0,
            arrivals_pct: 50.0,
            truncated: 0.0,
            fairness_pct: None,
            jain_pct: None,
            episodes: 1,
            seconds: 0.0,
        };
        let points = [
            point("P s0", 1, 1.0),
            point("P s0", 2, 2.0),
            point("P s1", 1, 3.0),
            point("P s1", 2, 6.0),
            point("Rule", 1, 0.5),
        ];
        let t = tables(&points, &[], &Scenario::frisco());
        let rows: Vec<&str> = t.lines().filter(|l| l.starts_with("| P | ")).collect();
        assert_eq!(
            rows,
            [
                "| P | 1× | 2 | 2.000 [1.000, 3.000] | 50.0 [50.0, 50.0] | – |",
                "| P | 2× | 2 | 4.000 [2.000, 6.000] | 50.0 [50.0, 50.0] | – |"
            ],
            "{t}"
        );
        assert!(
            !t.contains("| Rule | 1× | 1 |"),
            "unseeded policies have no spread row: {t}"
        );
    }

    #[test]
    fn a_traffic_multiple_of_zero_is_refused_by_name() {
        let e = Cli::try_parse_from(["t", "--combo", "random:X+random:Y", "--densities", "1,0"])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("--densities"), "{e}");
    }

    #[test]
    fn the_mean_alive_is_aircraft_steps_over_steps() {
        let sc = Arc::new(Scenario::frisco());
        let plan = eval::plan_for(
            Arc::clone(&sc),
            vec![
                "rule-based:X".parse().unwrap(),
                "rule-based:Y".parse().unwrap(),
            ],
            RuleParams::default(),
            ActionMode::Greedy,
            2,
            0,
            1,
        )
        .unwrap();
        let records = eval::run(&plan, &Progress::shared("t", 2));
        let m = alive_mean(&records);
        // 20 aircraft an episode, never all in the air at once, and some always.
        assert!(m > 1.0 && m < 20.0, "{m}");
    }
}
