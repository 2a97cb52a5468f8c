//! What a safety campaign shows a person: one campaign's tables (`table.md` in its
//! directory), and `skysep safety report`, several campaigns side by side as a table and a
//! figure of the NMAC rate per flight-hour against traffic with its intervals and the
//! 1e-6 per flight-hour line (docs/safety.md#the-report).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use plotters::prelude::*;

use super::CampaignSummary;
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

/// A rate as the tables print it: `k / h fh = r [lo, hi]`.
fn rate_cells(r: &Rate) -> [String; 3] {
    [
        r.events.to_string(),
        format!("{:.3e}", r.per_flight_hour),
        format!("[{:.2e}, {:.2e}]", r.interval.lo, r.interval.hi),
    ]
}

/// The combination as one label: `A: spec + B: spec`.
pub fn combo_label(s: &CampaignSummary) -> String {
    s.policies
        .iter()
        .map(|(f, p)| format!("{f}: {p}"))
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
        "| {} | {:.0} | {k} | {r} | {ci} | {:.3e} | [{:.2e}, {:.2e}] | {} ({:.3e}) | [{:.2e}, {:.2e}] | {:.0} s |\n\n",
        e.episodes,
        e.flight_hours,
        e.per_episode,
        e.per_episode_interval.lo,
        e.per_episode_interval.hi,
        e.episodes_with_nmac,
        e.episode_nmac_fraction,
        e.episode_nmac_fraction_interval.lo,
        e.episode_nmac_fraction_interval.hi,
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
    Ok(vec![table, png])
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
            "| {} | {} | {}× | {} | {} | {:.0} | {k} | {r} | {ci} | {:.3e} | {:.0} s | `{}` |\n",
            combo_label(s),
            s.scenario,
            s.traffic,
            disturbance_label(&s.disturbance),
            e.episodes,
            e.flight_hours,
            e.per_episode,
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

/// The rate against traffic, one series per policy combination (and disturbance), on a log
/// axis; a campaign without NMACs shows its upper end as a downward triangle.
fn rate_figure(runs: &[(PathBuf, CampaignSummary)], path: &Path) -> anyhow::Result<()> {
    register_font();
    let mut series: Vec<(String, Vec<&CampaignSummary>)> = Vec::new();
    for (_, s) in runs {
        let key = format!("{} ({})", combo_label(s), disturbance_label(&s.disturbance));
        match series.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(s),
            None => series.push((key, vec![s])),
        }
    }
    for (_, v) in &mut series {
        v.sort_by_key(|s| s.traffic);
    }
    let his = runs.iter().map(|(_, s)| s.estimate.rate.interval.hi);
    let los = runs
        .iter()
        .map(|(_, s)| s.estimate.rate.interval.lo)
        .filter(|&x| x > 0.0);
    let ymax = his.fold(REFERENCE_NMAC_PER_FH, f64::max) * 3.0;
    let ymin = los
        .chain(runs.iter().map(|(_, s)| s.estimate.rate.interval.hi))
        .fold(REFERENCE_NMAC_PER_FH, f64::min)
        / 3.0;
    let xmax = runs.iter().map(|(_, s)| s.traffic).max().unwrap_or(1) as f64;
    let root = BitMapBackend::new(path, (1100, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "NMACs per flight-hour against traffic (exact 95 % intervals)",
            ("sans-serif", 24),
        )
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(80)
        .build_cartesian_2d(0.5..xmax + 0.5, (ymin..ymax).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("traffic (× the scenario's)")
        .y_desc("NMACs per flight-hour")
        .x_labels(xmax as usize + 1)
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .label_style(("sans-serif", 15))
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            [
                (0.5, REFERENCE_NMAC_PER_FH),
                (xmax + 0.5, REFERENCE_NMAC_PER_FH),
            ],
            BLACK.stroke_width(1),
        ))?
        .label("1e-6 NMACs per flight-hour (~1e-7 MACs at 10:1)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK.stroke_width(1)));
    let n = series.len().max(1) as f64;
    for (k, (label, pts)) in series.iter().enumerate() {
        let c = COLORS[k % COLORS.len()];
        // Spread the series a little along x so their bars do not hide each other.
        let dx = 0.12 * (k as f64 - (n - 1.0) / 2.0);
        let xy: Vec<(f64, &CampaignSummary)> =
            pts.iter().map(|s| (s.traffic as f64 + dx, *s)).collect();
        let seen: Vec<(f64, f64)> = xy
            .iter()
            .filter(|(_, s)| s.estimate.rate.events > 0)
            .map(|(x, s)| (*x, s.estimate.rate.per_flight_hour))
            .collect();
        chart
            .draw_series(LineSeries::new(seen.iter().copied(), c.stroke_width(2)))?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
        for (x, s) in &xy {
            let r = &s.estimate.rate;
            let lo = if r.interval.lo > 0.0 {
                r.interval.lo
            } else {
                ymin
            };
            chart.draw_series(std::iter::once(ErrorBar::new_vertical(
                *x,
                lo,
                r.per_flight_hour.max(lo),
                r.interval.hi,
                c.stroke_width(2),
                10,
            )))?;
            if r.events > 0 {
                chart.draw_series(std::iter::once(Circle::new(
                    (*x, r.per_flight_hour),
                    5,
                    c.filled(),
                )))?;
            } else {
                chart.draw_series(std::iter::once(TriangleMarker::new(
                    (*x, r.interval.hi),
                    7,
                    c.filled(),
                )))?;
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()?;
    root.present()?;
    Ok(())
}
