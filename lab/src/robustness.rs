//! `skysep robustness`: how much of each policy's safety survives disturbances — NMACs per
//! episode against the level of each disturbance (docs/scenario.md#disturbances), for every
//! policy combination given, as a CSV and a PNG.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::Args;
use plotters::prelude::*;
use skysep_sim::Scenario;
use skysep_sim::disturbance::Disturbance;
use skysep_sim::metrics::Summary;
use skysep_sim::policy::{ActionMode, PolicySpec, RuleParams};

use crate::eval::{self, Progress};
use crate::experiment::plan::paper_name;
use crate::plot::{COLORS, decimals, legend, register_font, whole, with_legend_room};
use crate::request::ScenarioArgs;

/// `skysep robustness`.
#[derive(Args, Debug, Clone)]
pub struct RobustnessArgs {
    /// A `skysep train` or `skysep eval` run directory whose policies (and scenario) to test;
    /// repeatable.
    #[arg(long, value_name = "DIR")]
    pub run: Vec<PathBuf>,
    /// A policy combination, fleet A's spec + fleet B's (e.g. `rule-based:X+rule-based:Y`,
    /// `ppoa2c:X@A.safetensors+ppoa2c:Y@B.safetensors`), in --scenario; repeatable.
    #[arg(long, value_name = "SPEC+SPEC")]
    pub combo: Vec<String>,
    /// The scenario file (the built-in Frisco layout when absent).
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Episodes per point.
    #[arg(long, default_value_t = 300)]
    pub episodes: u64,
    /// Base seed of the episodes (the same episodes at every level).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Position-noise levels, metres (1σ per axis).
    #[arg(long, value_delimiter = ',', default_value = "0,5,10,20,40")]
    pub noise: Vec<f64>,
    /// Observation-delay levels, decision steps.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3")]
    pub obs_delay: Vec<u32>,
    /// Command-delay levels, decision steps.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3")]
    pub cmd_delay: Vec<u32>,
    /// Wind levels, m/s (per-route along-track wind in [−w, w]).
    #[arg(long, value_delimiter = ',', default_value = "0,2,5,10")]
    pub wind: Vec<f64>,
    /// Every point with dead reckoning of delayed reports (docs/scenario.md#disturbances).
    #[arg(long)]
    pub dead_reckoning: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Output directory.
    #[arg(long, value_name = "DIR", default_value = "runs/robustness")]
    pub out: PathBuf,
}

/// One policy combination under test.
struct Subject {
    label: String,
    scenario: Arc<Scenario>,
    policies: Vec<PolicySpec>,
    rule: RuleParams,
}

/// One measured point.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Point {
    /// Which combination.
    pub policies: String,
    /// Which disturbance (`position_noise_m`, `observation_delay_steps`, `command_delay_steps`,
    /// `wind_mps`, or `noise10_delay1`: 10 m of noise with a one-step observation delay).
    pub axis: String,
    /// Its level.
    pub level: f64,
    /// NMACs per episode.
    pub nmac_total: f64,
    /// Arrivals per episode.
    pub successes: f64,
    /// Aircraft still flying at the horizon per episode.
    pub truncated: f64,
    /// Episodes.
    pub episodes: usize,
}

const AXES: [(&str, &str); 4] = [
    ("position_noise_m", "position noise σ (m)"),
    (
        "observation_delay_steps",
        "observation delay (decision steps)",
    ),
    (
        "command_delay_steps",
        "speed-command delay (decision steps)",
    ),
    ("wind_mps", "along-track wind, up to (m/s)"),
];

fn subjects(args: &RobustnessArgs) -> anyhow::Result<Vec<Subject>> {
    let mut out = Vec::new();
    for run in &args.run {
        let r = crate::replay::run_policies(run)?;
        // Whatever the run trained under, the sweep starts from the exact airspace.
        let sc = Arc::new(r.scenario.with_disturbance(Disturbance::default())?);
        let name = run
            .file_name()
            .map_or_else(|| run.display().to_string(), |n| n.to_string_lossy().into());
        out.push(Subject {
            label: format!("{} ({name})", paper_name(&r.policies)),
            scenario: sc,
            policies: r.policies,
            rule: r.summary.rule_params.unwrap_or_default(),
        });
    }
    let base = args.scenario.load()?;
    for c in &args.combo {
        let specs = crate::request::parse_combo(c, &base)
            .map_err(|e| anyhow::anyhow!("--combo {c}: {e}"))?;
        out.push(Subject {
            label: paper_name(&specs),
            scenario: Arc::new(base.with_disturbance(Disturbance::default())?),
            policies: specs,
            rule: RuleParams::default(),
        });
    }
    if out.is_empty() {
        bail!("give at least one --run or --combo to test");
    }
    Ok(out)
}

/// Every (axis, level, disturbance) point of the sweep, the shared zero level once.
fn levels(args: &RobustnessArgs) -> anyhow::Result<Vec<(String, f64, Disturbance)>> {
    let mut pts = vec![("exact".to_string(), 0.0, Disturbance::default())];
    let d = Disturbance::default;
    for &x in args.noise.iter().filter(|&&x| x != 0.0) {
        pts.push((
            AXES[0].0.into(),
            x,
            Disturbance {
                position_noise_m: x,
                ..d()
            },
        ));
    }
    for &x in args.obs_delay.iter().filter(|&&x| x != 0) {
        let dd = Disturbance {
            observation_delay_steps: x,
            ..d()
        };
        pts.push((AXES[1].0.into(), x as f64, dd));
    }
    for &x in args.cmd_delay.iter().filter(|&&x| x != 0) {
        let dd = Disturbance {
            command_delay_steps: x,
            ..d()
        };
        pts.push((AXES[2].0.into(), x as f64, dd));
    }
    for &x in args.wind.iter().filter(|&&x| x != 0.0) {
        pts.push((AXES[3].0.into(), x, Disturbance { wind_mps: x, ..d() }));
    }
    let headline = Disturbance {
        position_noise_m: 10.0,
        observation_delay_steps: 1,
        ..d()
    };
    pts.push(("noise10_delay1".into(), 1.0, headline));
    for p in &mut pts {
        p.2.extrapolate = args.dead_reckoning;
    }
    for (axis, _, dist) in &pts {
        dist.validate()
            .map_err(|e| anyhow::anyhow!("--{axis} level: {}", e.message))?;
    }
    Ok(pts)
}

/// `skysep robustness`.
pub fn run_robustness(args: RobustnessArgs) -> anyhow::Result<()> {
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    let threads = eval::threads(args.threads)?;
    let subjects = subjects(&args)?;
    let pts = levels(&args)?;
    let progress = Progress::shared(
        "robustness",
        args.episodes * (pts.len() * subjects.len()) as u64,
    );
    let mut points = Vec::new();
    for s in &subjects {
        for (axis, level, dist) in &pts {
            let sc = Arc::new(s.scenario.with_disturbance(*dist)?);
            let plan = eval::plan_for(
                Arc::clone(&sc),
                s.policies.clone(),
                s.rule,
                ActionMode::Greedy,
                args.episodes,
                args.seed,
                threads,
            )?;
            let records = eval::run(&plan, &progress);
            let sum = Summary::of(&sc, &records);
            let truncated = records
                .iter()
                .map(|r| r.fleets.iter().map(|f| f.truncated).sum::<u32>() as f64)
                .sum::<f64>()
                / records.len().max(1) as f64;
            let p = Point {
                policies: s.label.clone(),
                axis: axis.clone(),
                level: *level,
                nmac_total: sum.nmac_total.mean,
                successes: sum.successes.mean,
                truncated,
                episodes: records.len(),
            };
            tracing::info!(
                policies = %p.policies, axis = %p.axis, level = p.level,
                nmac = p.nmac_total, arrivals = p.successes, "point"
            );
            points.push(p);
        }
    }
    progress.close();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let csv = args.out.join("robustness.csv");
    let mut w = csv::Writer::from_path(&csv)?;
    for p in &points {
        w.serialize(p)?;
    }
    w.flush()?;
    let png = args.out.join("robustness.png");
    figure(&points, &subjects, &png)?;
    print_table(&points, &subjects);
    println!("wrote {}, {}", csv.display(), png.display());
    Ok(())
}

fn print_table(points: &[Point], subjects: &[Subject]) {
    println!("| policies | exact NMAC / N_s | 10 m noise + 1-step delay NMAC / N_s |");
    println!("|---|---:|---:|");
    for s in subjects {
        let get = |axis: &str| {
            points
                .iter()
                .find(|p| p.policies == s.label && p.axis == axis)
                .map_or("–".to_string(), |p| {
                    format!("{:.3} / {:.2}", p.nmac_total, p.successes)
                })
        };
        println!(
            "| {} | {} | {} |",
            s.label,
            get("exact"),
            get("noise10_delay1")
        );
    }
}

/// Four panels, one per disturbance: NMACs per episode against its level, a line per
/// combination (the exact point is every panel's level 0).
fn figure(points: &[Point], subjects: &[Subject], path: &Path) -> anyhow::Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 2));
    for (panel, (axis, desc)) in panels.iter().zip(AXES) {
        let series: Vec<Vec<(f64, f64)>> = subjects
            .iter()
            .map(|s| {
                let mut v: Vec<(f64, f64)> = points
                    .iter()
                    .filter(|p| p.policies == s.label && (p.axis == axis || p.axis == "exact"))
                    .map(|p| (p.level, p.nmac_total))
                    .collect();
                v.sort_by(|a, b| a.0.total_cmp(&b.0));
                v
            })
            .collect();
        let xmax = series.iter().flatten().map(|p| p.0).fold(1.0, f64::max);
        let ymax = series.iter().flatten().map(|p| p.1).fold(0.05, f64::max);
        let (lo, hi) = with_legend_room(0.0, ymax, subjects.len());
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("NMACs per episode against {desc}"),
                ("sans-serif", 20),
            )
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..xmax * 1.02, lo..hi)?;
        let steps = axis.ends_with("steps");
        let y_fmt = decimals(hi - lo);
        chart
            .configure_mesh()
            .max_light_lines(1)
            // Steps are whole numbers: one tick each.
            .x_labels(if steps { xmax as usize + 1 } else { 10 })
            .x_desc(desc)
            .y_desc("NMACs per episode")
            .x_label_formatter(&|v| if steps { whole(v) } else { format!("{v:.0}") })
            .y_label_formatter(&y_fmt)
            .label_style(("sans-serif", 14))
            .draw()?;
        for (k, (s, pts)) in subjects.iter().zip(&series).enumerate() {
            let c = COLORS[k % COLORS.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(3)))?
                .label(s.label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3))
                });
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 5, c.filled())))?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft, 14)?;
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
        args: RobustnessArgs,
    }

    fn args(extra: &[&str]) -> RobustnessArgs {
        let mut v = vec!["t", "--combo", "rule-based:X+rule-based:Y"];
        v.extend_from_slice(extra);
        Cli::parse_from(v).args
    }

    #[test]
    fn the_sweep_has_the_exact_point_once_and_the_headline_condition() {
        let pts = levels(&args(&[
            "--noise",
            "0,10",
            "--obs-delay",
            "1",
            "--cmd-delay",
            "0",
            "--wind",
            "0",
        ]))
        .unwrap();
        let axes: Vec<&str> = pts.iter().map(|p| p.0.as_str()).collect();
        assert_eq!(
            axes,
            [
                "exact",
                "position_noise_m",
                "observation_delay_steps",
                "noise10_delay1"
            ]
        );
        assert_eq!(pts[3].2.position_noise_m, 10.0);
        assert_eq!(pts[3].2.observation_delay_steps, 1);
    }

    #[test]
    fn a_level_out_of_range_is_refused() {
        let err = levels(&args(&["--noise", "5000"])).unwrap_err().to_string();
        assert!(err.contains("position_noise_m"), "{err}");
    }

    #[test]
    fn a_combo_must_name_one_policy_per_fleet() {
        let mut a = args(&[]);
        a.combo = vec!["rule-based:X".into()];
        let err = subjects(&a).err().unwrap().to_string();
        assert!(
            err.contains("1 policies for the scenario's 2 fleets"),
            "{err}"
        );
    }
}
