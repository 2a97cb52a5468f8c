//! What a safety campaign shows a person: one campaign's tables (`table.md` in its
//! directory), and `skysep safety report`, several campaigns side by side as a table and a
//! figure of the NMAC rate per flight-hour against traffic with its intervals and the
//! 1e-6 per flight-hour line, and of each campaign's rate per bottleneck
//! (docs/safety.md#the-report).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use plotters::prelude::*;

use super::interval::interval_cell;
use super::summary::CampaignSummary;
use super::tally::Rate;
use crate::plot::{COLORS, register_font};

/// The reference line of the figure: ~1e-7 mid-air collisions per flight-hour (a target
/// level of safety used in UTM collision-risk work) at the usual ~10:1 NMAC:MAC ratio.
pub const REFERENCE_NMAC_PER_FH: f64 = 1e-6;

/// `skysep safety report`.
#[derive(Args, Debug, Clone)]
pub struct ReportArgs {
    /// A campaign directory of `skysep safety run` (repeatable).
    #[arg(long, value_name = "DIR", required = true)]
    pub run: Vec<PathBuf>,
    /// Where to write table.md and rate.png.
    #[arg(long, value_name = "DIR", default_value = "runs/safety/report")]
    pub out: PathBuf,
}

/// A rate's cells: events, per flight-hour, interval.
fn rate_cells(r: &Rate) -> [String; 3] {
    [
        r.events.to_string(),
        super::interval::sci(r.per_flight_hour),
        interval_cell(&r.interval),
    ]
}

/// The combination as one label, `A: spec + B: spec`, each weights file by its name only
/// (`summary.json` has the paths).
pub fn combo_label(s: &CampaignSummary) -> String {
    s.policies
        .iter()
        .map(|(f, p)| {
            let short = match p.split_once('@') {
                Some((kind, path)) => {
                    let name = Path::new(path)
                        .file_stem()
                        .map_or(path.into(), |n| n.to_string_lossy());
                    format!("{kind}@{name}")
                }
                None => p.clone(),
            };
            format!("{f}: {short}")
        })
        .collect::<Vec<_>>()
        .join(" + ")
}

/// One campaign's tables: the whole, per bottleneck, per company pair and per company.
pub fn run_table(s: &CampaignSummary) -> String {
    let e = &s.estimate;
    let pct = 100.0 * e.confidence;
    let mut t = format!(
        "# Safety campaign: {}\n\nScenario `{}` at {}× traffic, seed {}, {} actions; every interval is exact at {pct:.0} % (Garwood for counts, Clopper–Pearson for the share of episodes; docs/safety.md).\n\n",
        combo_label(s),
        s.scenario,
        s.traffic,
        s.seed,
        s.ppoa2c_actions
    );
    t.push_str(&format!(
        "| episodes | flight-hours | NMACs | per flight-hour | {pct:.0} % interval | per episode | {pct:.0} % interval | episodes with an NMAC | {pct:.0} % interval | wall time |\n|---:|---:|---:|---:|---|---:|---|---:|---|---:|\n"
    ));
    let [k, r, ci] = rate_cells(&e.rate);
    t.push_str(&format!(
        "| {} | {:.0} | {k} | {r} | {ci} | {} | {} | {} ({}) | {} | {:.0} s |\n\n",
        e.episodes,
        e.flight_hours,
        super::interval::sci(e.per_episode),
        interval_cell(&e.per_episode_interval),
        e.episodes_with_nmac,
        super::interval::sci(e.episode_nmac_fraction),
        interval_cell(&e.episode_nmac_fraction_interval),
        s.wall_s
    ));
    for (title, rows) in [
        ("Per bottleneck (over all flight-hours)", &e.bottlenecks),
        ("Per company pair (over all flight-hours)", &e.pairs),
    ] {
        t.push_str(&format!(
            "{title}:\n\n| | NMACs | per flight-hour | {pct:.0} % interval |\n|---|---:|---:|---|\n"
        ));
        for b in rows.iter() {
            let [k, r, ci] = rate_cells(b);
            t.push_str(&format!("| {} | {k} | {r} | {ci} |\n", b.name));
        }
        t.push('\n');
    }
    t.push_str(&format!(
        "Per company (NMACs it took part in, over its own flight-hours):\n\n| company | flight-hours | NMACs | per flight-hour | {pct:.0} % interval | aircraft lost | arrived | mission time (min) |\n|---|---:|---:|---:|---|---:|---:|---:|\n"
    ));
    for c in &e.companies {
        let [k, r, ci] = rate_cells(&c.rate);
        t.push_str(&format!(
            "| {} | {:.0} | {k} | {r} | {ci} | {} | {:.4} % | {} |\n",
            c.rate.name,
            c.rate.flight_hours,
            c.aircraft_lost,
            100.0 * c.arrived_fraction,
            c.mission_time_min.map_or("–".into(), |m| format!("{m:.2}"))
        ));
    }
    t
}

/// Reads a campaign directory's `summary.json`.
pub fn load_summary(dir: &Path) -> anyhow::Result<CampaignSummary> {
    let p = dir.join("summary.json");
    let bytes = std::fs::read(&p).with_context(|| format!("--run: cannot read {}", p.display()))?;
    let s: CampaignSummary = serde_json::from_slice(&bytes)
        .with_context(|| format!("--run: {} is not a safety campaign's summary", p.display()))?;
    if s.kind != "safety" {
        bail!("--run: {} is not a safety campaign's summary", p.display());
    }
    Ok(s)
}

/// `skysep safety report`: table.md and rate.png of the campaigns named.
pub fn run_report(args: &ReportArgs) -> anyhow::Result<Vec<PathBuf>> {
    let runs = args
        .run
        .iter()
        .map(|d| load_summary(d).map(|s| (d.clone(), s)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("--out: creating {}", args.out.display()))?;
    let table = args.out.join("table.md");
    std::fs::write(&table, comparison_table(&runs))?;
    let png = args.out.join("rate.png");
    rate_figure(&runs, &png)?;
    let bpng = args.out.join("bottlenecks.png");
    bottleneck_figure(&runs, &bpng)?;
    Ok(vec![table, png, bpng])
}

/// Several campaigns, one row each.
pub fn comparison_table(runs: &[(PathBuf, CampaignSummary)]) -> String {
    let mut t = String::from(
        "| policies | scenario | traffic | disturbance | episodes | flight-hours | NMACs | per flight-hour | 95 % interval | per episode | wall time | campaign |\n|---|---|---:|---|---:|---:|---:|---:|---|---:|---:|---|\n",
    );
    for (dir, s) in runs {
        let e = &s.estimate;
        let [k, r, ci] = rate_cells(&e.rate);
        t.push_str(&format!(
            "| {} | {} | {}× | {} | {} | {:.0} | {k} | {r} | {ci} | {} | {:.0} s | `{}` |\n",
            combo_label(s),
            s.scenario,
            s.traffic,
            disturbance_label(&s.disturbance),
            e.episodes,
            e.flight_hours,
            super::interval::sci(e.per_episode),
            s.wall_s,
            dir.display()
        ));
    }
    t
}

fn disturbance_label(d: &skysep_sim::disturbance::Disturbance) -> String {
    let mut parts = Vec::new();
    if d.position_noise_m > 0.0 {
        parts.push(format!("noise {} m", d.position_noise_m));
    }
    if d.wind_mps > 0.0 {
        parts.push(format!("wind {} m/s", d.wind_mps));
    }
    if d.observation_delay_steps > 0 {
        parts.push(format!("obs. delay {}", d.observation_delay_steps));
    }
    if d.command_delay_steps > 0 {
        parts.push(format!("cmd. delay {}", d.command_delay_steps));
    }
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(", ")
    }
}

/// One series of a figure: its label and its points `(x, rate)`.
type Series<'a> = (String, Vec<(f64, &'a Rate)>);

/// The rate against traffic, one series per policy combination (and disturbance).
fn rate_figure(runs: &[(PathBuf, CampaignSummary)], path: &Path) -> anyhow::Result<()> {
    let mut series: Vec<Series> = Vec::new();
    for (_, s) in runs {
        let key = format!("{} ({})", combo_label(s), disturbance_label(&s.disturbance));
        let pt = (f64::from(s.traffic), &s.estimate.rate);
        match series.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(pt),
            None => series.push((key, vec![pt])),
        }
    }
    for (_, v) in &mut series {
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    let xmax = runs.iter().map(|(_, s)| s.traffic).max().unwrap_or(1);
    let labels: Vec<String> = (0..=xmax).map(|m| format!("{m}×")).collect();
    interval_figure(
        path,
        "NMACs per flight-hour against traffic (exact 95 % intervals)",
        "traffic (× the scenario's)",
        &labels,
        &series,
        true,
    )
}

/// Each campaign's rate at each bottleneck (and `none`), one series per campaign.
fn bottleneck_figure(runs: &[(PathBuf, CampaignSummary)], path: &Path) -> anyhow::Result<()> {
    let names: Vec<String> = runs
        .first()
        .map(|(_, s)| {
            s.estimate
                .bottlenecks
                .iter()
                .map(|b| b.name.clone())
                .collect()
        })
        .unwrap_or_default();
    let series: Vec<Series> = runs
        .iter()
        .map(|(_, s)| {
            let label = format!(
                "{} at {}× ({})",
                combo_label(s),
                s.traffic,
                disturbance_label(&s.disturbance)
            );
            let pts = s
                .estimate
                .bottlenecks
                .iter()
                .enumerate()
                .map(|(i, b)| (i as f64 + 1.0, b))
                .collect();
            (label, pts)
        })
        .collect();
    let mut labels = vec![String::new()];
    labels.extend(names);
    interval_figure(
        path,
        "NMACs per flight-hour by bottleneck (exact 95 % intervals)",
        "bottleneck nearest the NMAC",
        &labels,
        &series,
        false,
    )
}

/// Rates with their intervals on a log axis over integer x positions named by `labels`
/// (position i is `labels[i]`), with the 1e-6 per flight-hour line; a rate of no events is
/// drawn as a downward triangle at its upper end. `join` draws each series' line.
fn interval_figure(
    path: &Path,
    caption: &str,
    x_desc: &str,
    labels: &[String],
    series: &[Series],
    join: bool,
) -> anyhow::Result<()> {
    register_font();
    let rates = || series.iter().flat_map(|(_, v)| v.iter().map(|p| p.1));
    let ymax = rates()
        .map(|r| r.interval.hi)
        .fold(REFERENCE_NMAC_PER_FH, f64::max)
        * 3.0;
    let ymin = rates()
        .flat_map(|r| [r.interval.lo, r.interval.hi])
        .filter(|&x| x > 0.0)
        .fold(REFERENCE_NMAC_PER_FH, f64::min)
        / 3.0;
    let xmax = labels.len().saturating_sub(1).max(1) as f64;
    // The legend goes below the chart, where it hides no point.
    let legend_h = 16 + 22 * (series.len() as u32 + 1);
    let root = BitMapBackend::new(path, (1100, 640 + legend_h)).into_drawing_area();
    root.fill(&WHITE)?;
    let (top, bottom) = root.split_vertically(640);
    let mut chart = ChartBuilder::on(&top)
        .caption(caption, ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(80)
        .build_cartesian_2d(0.5..xmax + 0.5, (ymin..ymax).log_scale())?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("NMACs per flight-hour")
        .x_labels(labels.len() + 1)
        .x_label_formatter(&|v| {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 1.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .label_style(("sans-serif", 15))
        .draw()?;
    chart.draw_series(LineSeries::new(
        [
            (0.5, REFERENCE_NMAC_PER_FH),
            (xmax + 0.5, REFERENCE_NMAC_PER_FH),
        ],
        BLACK.stroke_width(1),
    ))?;
    let entry = |k: usize, color: RGBColor, text: &str| -> anyhow::Result<()> {
        let y = 12 + 22 * k as i32;
        bottom.draw(&PathElement::new(
            vec![(100, y), (130, y)],
            color.stroke_width(3),
        ))?;
        bottom.draw(&Text::new(
            text.to_string(),
            (140, y - 8),
            ("sans-serif", 15).into_font(),
        ))?;
        Ok(())
    };
    entry(
        0,
        BLACK,
        "1e-6 NMACs per flight-hour (~1e-7 MACs at the usual 10:1); a triangle: no NMAC, drawn at the interval's upper end",
    )?;
    let n = series.len().max(1) as f64;
    for (k, (label, pts)) in series.iter().enumerate() {
        let c = COLORS[k % COLORS.len()];
        // Spread the series a little along x so their bars do not hide each other.
        let dx = 0.5 / n * (k as f64 - (n - 1.0) / 2.0);
        let seen: Vec<(f64, f64)> = pts
            .iter()
            .filter(|(_, r)| r.events > 0)
            .map(|(x, r)| (x + dx, r.per_flight_hour))
            .collect();
        if join {
            chart.draw_series(LineSeries::new(seen.iter().copied(), c.stroke_width(2)))?;
        }
        entry(k + 1, c, label)?;
        for (x, r) in pts {
            let x = x + dx;
            let lo = if r.interval.lo > 0.0 {
                r.interval.lo
            } else {
                ymin
            };
            chart.draw_series(std::iter::once(ErrorBar::new_vertical(
                x,
                lo,
                r.per_flight_hour.max(lo),
                r.interval.hi,
                c.stroke_width(2),
                10,
            )))?;
            if r.events > 0 {
                chart.draw_series(std::iter::once(Circle::new(
                    (x, r.per_flight_hour),
                    5,
                    c.filled(),
                )))?;
            } else {
                chart.draw_series(std::iter::once(TriangleMarker::new(
                    (x, r.interval.hi),
                    7,
                    c.filled(),
                )))?;
            }
        }
    }
    root.present()?;
    Ok(())
}
