//! `skysep compare`: several runs' held-out evaluations side by side — a Markdown table and a
//! trade-off figure of fairness F_t against NMACs and against each company's mission time
//! (what a setting such as `--fairness` or `psi_progress` trades; docs/learning.md#fairness).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use plotters::prelude::*;

use crate::plot::{COLORS, register_font};

/// `skysep compare`.
#[derive(Args, Debug, Clone)]
pub struct CompareArgs {
    /// A run directory (its `eval/summary.json`), optionally `DIR=LABEL`; repeatable, in the
    /// order of the setting being varied.
    #[arg(long = "run", value_name = "DIR[=LABEL]", required = true)]
    pub runs: Vec<String>,
    /// The figure (PNG).
    #[arg(long, value_name = "FILE", default_value = "runs/compare.png")]
    pub out: PathBuf,
}

/// One run's headline numbers.
struct Row {
    label: String,
    nmac: f64,
    successes: f64,
    times: Vec<(String, f64)>,
    fairness: f64,
}

fn load(spec: &str) -> anyhow::Result<Row> {
    let (dir, label) = match spec.split_once('=') {
        Some((d, l)) => (PathBuf::from(d), l.to_string()),
        None => {
            let d = PathBuf::from(spec);
            let l = d
                .file_name()
                .map_or_else(|| spec.to_string(), |n| n.to_string_lossy().into());
            (d, l)
        }
    };
    let path = [dir.join("eval/summary.json"), dir.join("summary.json")]
        .into_iter()
        .find(|p| p.is_file())
        .with_context(|| format!("--run {}: no eval/summary.json", dir.display()))?;
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path)?)
        .with_context(|| format!("--run {}", path.display()))?;
    let s = &v["summary"];
    let num = |x: &serde_json::Value, what: &str| {
        x.as_f64()
            .with_context(|| format!("--run {}: no {what}", path.display()))
    };
    let times = s["fleets"]
        .as_array()
        .map(|fs| {
            fs.iter()
                .filter_map(|f| {
                    Some((
                        f["name"].as_str()?.to_string(),
                        f["mission_time_min"].as_f64()?,
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    Ok(Row {
        label,
        nmac: num(&s["nmac_total"]["mean"], "nmac_total")?,
        successes: num(&s["successes"]["mean"], "successes")?,
        times,
        fairness: num(&s["fairness_pct"], "fairness_pct")?,
    })
}

/// `skysep compare`.
pub fn run_compare(args: CompareArgs) -> anyhow::Result<()> {
    let rows = args
        .runs
        .iter()
        .map(|r| load(r))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if rows.is_empty() {
        bail!("--run: at least one");
    }
    let names: Vec<String> = rows[0].times.iter().map(|t| t.0.clone()).collect();
    print!("| run | NMAC / episode | N_s / 20 |");
    for n in &names {
        print!(" T̄_{n} (min) |");
    }
    println!(" F_t (%) |");
    println!("|---|---:|---:|{}---:|", "---:|".repeat(names.len()));
    for r in &rows {
        print!("| {} | {:.3} | {:.2} |", r.label, r.nmac, r.successes);
        for t in &r.times {
            print!(" {:.2} |", t.1);
        }
        println!(" {:.1} |", r.fairness);
    }
    figure(&rows, &names, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn figure(rows: &[Row], names: &[String], path: &Path) -> anyhow::Result<()> {
    register_font();
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    let root = BitMapBackend::new(path, (1400, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    let f_lo = rows.iter().map(|r| r.fairness).fold(100.0, f64::min);
    let f_hi = rows.iter().map(|r| r.fairness).fold(0.0, f64::max);
    let (f_lo, f_hi) = ((f_lo - 5.0).max(0.0), (f_hi + 5.0).min(100.0));
    // Left: NMACs against fairness, one point per run, joined in the order given.
    let n_hi = rows.iter().map(|r| r.nmac).fold(0.05, f64::max) * 1.15;
    let mut chart = ChartBuilder::on(&panels[0])
        .caption("NMACs against fairness F_t", ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(f_lo..f_hi, 0.0..n_hi)?;
    chart
        .configure_mesh()
        .x_desc("F_t (%)")
        .y_desc("NMACs per episode")
        .label_style(("sans-serif", 14))
        .draw()?;
    let pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.fairness, r.nmac)).collect();
    chart.draw_series(LineSeries::new(
        pts.iter().copied(),
        COLORS[0].stroke_width(2),
    ))?;
    for (r, &p) in rows.iter().zip(&pts) {
        chart.draw_series(std::iter::once(Circle::new(p, 6, COLORS[0].filled())))?;
        chart.draw_series(std::iter::once(Text::new(
            r.label.clone(),
            (p.0, p.1 + n_hi * 0.03),
            ("sans-serif", 14),
        )))?;
    }
    // Right: each company's mission time against fairness.
    let t_hi = rows
        .iter()
        .flat_map(|r| r.times.iter().map(|t| t.1))
        .fold(1.0, f64::max)
        * 1.15;
    let mut chart = ChartBuilder::on(&panels[1])
        .caption("Mission time against fairness F_t", ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(f_lo..f_hi, 0.0..t_hi)?;
    chart
        .configure_mesh()
        .x_desc("F_t (%)")
        .y_desc("mean mission time (min)")
        .label_style(("sans-serif", 14))
        .draw()?;
    for (k, n) in names.iter().enumerate() {
        let c = COLORS[k % COLORS.len()];
        let pts: Vec<(f64, f64)> = rows
            .iter()
            .filter_map(|r| r.times.get(k).map(|t| (r.fairness, t.1)))
            .collect();
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))?
            .label(format!("company {n}"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 6, c.filled())))?;
        for (r, &p) in rows.iter().zip(&pts) {
            chart.draw_series(std::iter::once(Text::new(
                r.label.clone(),
                (p.0, p.1 + t_hi * 0.03),
                ("sans-serif", 13),
            )))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_without_an_evaluation_is_named_in_the_error() {
        let err = load("/nonexistent/run").err().unwrap().to_string();
        assert!(err.contains("/nonexistent/run"), "{err}");
    }

    #[test]
    fn a_label_can_be_given_after_the_directory() {
        let dir = std::env::temp_dir().join(format!("skysep-compare-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("eval")).unwrap();
        let summary = serde_json::json!({"summary": {
            "nmac_total": {"mean": 0.1, "std": 0.0}, "successes": {"mean": 19.5, "std": 0.0},
            "fleets": [{"name": "A", "mission_time_min": 6.0}, {"name": "B", "mission_time_min": 8.0}],
            "fairness_pct": 75.0}});
        std::fs::write(dir.join("eval/summary.json"), summary.to_string()).unwrap();
        let r = load(&format!("{}=κ 1", dir.display())).unwrap();
        assert_eq!(r.label, "κ 1");
        assert_eq!(
            r.times,
            vec![("A".to_string(), 6.0), ("B".to_string(), 8.0)]
        );
        assert_eq!(r.fairness, 75.0);
        let png = dir.join("f.png");
        figure(&[r], &["A".into(), "B".into()], &png).unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
