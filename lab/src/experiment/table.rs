//! Table I: one column per combination, pooled over seeds and episodes, each cell ours with
//! the paper's value beside it (from the shipped `assets/paper-table1.csv`).

use skysep_sim::metrics::{MeanStd, Summary};
use skysep_sim::policy::PolicySpec;

use super::plan::ExperimentPlan;
use super::results::CellData;

const PAPER_CSV: &str = include_str!("../../../assets/paper-table1.csv");

/// The paper's Table I as printed.
#[derive(Debug, Clone)]
pub struct PaperTable {
    columns: Vec<String>,
    rows: Vec<(String, Vec<String>)>,
}

impl PaperTable {
    /// The shipped transcription.
    pub fn shipped() -> Self {
        Self::parse(PAPER_CSV)
    }

    fn parse(text: &str) -> Self {
        let body: String = text
            .lines()
            .filter(|l| !l.starts_with('#'))
            .map(|l| format!("{l}\n"))
            .collect();
        let mut r = csv::Reader::from_reader(body.as_bytes());
        let columns = r
            .headers()
            .map(|h| h.iter().skip(1).map(str::to_string).collect())
            .unwrap_or_default();
        let rows = r
            .records()
            .flatten()
            .filter_map(|rec| {
                let mut it = rec.iter().map(str::to_string);
                Some((it.next()?, it.collect()))
            })
            .collect();
        Self { columns, rows }
    }

    /// The paper's value of `metric` for combination `label` (None if it has none).
    pub fn get(&self, label: &str, metric: &str) -> Option<&str> {
        let c = self.columns.iter().position(|x| x == label)?;
        let (_, vals) = self.rows.iter().find(|(m, _)| m == metric)?;
        vals.get(c).map(String::as_str).filter(|v| *v != "-")
    }

    /// The leading number of a value (`19.55 ± 0.98` → 19.55).
    pub fn number(&self, label: &str, metric: &str) -> Option<f64> {
        self.get(label, metric)?
            .split('±')
            .next()?
            .trim()
            .parse()
            .ok()
    }
}

/// One column: a combination's evaluation over all its finished seeds.
#[derive(Debug, Clone)]
pub struct Column {
    /// Combination label.
    pub label: String,
    /// The paper's way of writing it.
    pub display: String,
    /// Whether it trained.
    pub learnable: bool,
    /// Seeds it has.
    pub seeds: Vec<u64>,
    /// All its evaluation episodes pooled.
    pub summary: Summary,
    /// Per seed.
    pub per_seed: Vec<Summary>,
}

/// Columns of the plan's combinations (those with at least one finished cell).
pub fn columns(plan: &ExperimentPlan, data: &[Vec<CellData>]) -> Vec<Column> {
    let sc = &plan.scenario;
    plan.combinations
        .iter()
        .zip(data)
        .filter(|(_, cells)| !cells.is_empty())
        .map(|(comb, cells)| {
            let pooled: Vec<_> = cells.iter().flat_map(|c| c.eval.iter().cloned()).collect();
            Column {
                label: comb.label.clone(),
                display: comb.display(),
                learnable: comb.learnable(),
                seeds: cells.iter().map(|c| c.record.seed).collect(),
                summary: Summary::of(sc, &pooled),
                per_seed: cells.iter().map(|c| Summary::of(sc, &c.eval)).collect(),
            }
        })
        .collect()
}

/// Whether a column meets or beats the paper on N_s and total NMAC (None when the paper
/// has no such column).
pub fn meets_paper(col: &Column, paper: &PaperTable) -> Option<bool> {
    meets_paper_with(&col.label, &col.summary, paper)
}

/// [`meets_paper`] for one summary of column `label` (a seed's, or the pooled one).
pub fn meets_paper_with(label: &str, summary: &Summary, paper: &PaperTable) -> Option<bool> {
    let ns_key = format!("N_s / {}", summary.aircraft);
    let ns = paper.number(label, &ns_key)?;
    let nmac = paper.number(label, "NMAC total")?;
    Some(summary.successes.mean >= ns && summary.nmac_total.mean <= nmac)
}

/// Whether a column's learned fleets fly no slower than the paper's and its fairness is at
/// least the paper's: `(speed, fairness)` (None when the paper has no such column or the
/// column learns nothing). A rule-based fleet's time is the baseline's, so it is not judged.
pub fn speed_and_fairness_vs_paper(col: &Column, paper: &PaperTable) -> Option<(bool, bool)> {
    if !col.learnable {
        return None;
    }
    let learns = col
        .label
        .split('+')
        .map(|p| p.parse::<PolicySpec>().map(|p| p.kind.is_learnable()));
    let summary = &col.summary;
    let mut speed = true;
    for (f, learns) in summary.fleets.iter().zip(learns) {
        if !learns.ok()? {
            continue;
        }
        let theirs = paper.number(&col.label, &format!("T̄_{} (min)", f.name))?;
        speed &= f.mission_time_min.is_some_and(|t| t <= theirs);
    }
    let fair = summary.fairness_pct? >= paper.number(&col.label, "F_t (%)")?;
    Some((speed, fair))
}

fn range(xs: impl Iterator<Item = f64>, digits: usize) -> String {
    let v: Vec<f64> = xs.collect();
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if v.is_empty() {
        "—".into()
    } else {
        format!("{lo:.digits$}–{hi:.digits$}")
    }
}

/// Resamples for [`bootstrap`]: enough that the interval's ends move by less than the
/// digits shown.
const BOOTSTRAP_RESAMPLES: usize = 10_000;

/// The mean of `xs` and its 95 % percentile-bootstrap interval (seeded, so a report is the
/// same every time): "m [lo, hi]", or "—" without values. The spread a learned policy's
/// result is reported with (docs/experiments.md#how-the-table-is-computed).
pub fn bootstrap(xs: &[f64], digits: usize) -> String {
    use rand::{Rng, SeedableRng};
    if xs.is_empty() {
        return "—".into();
    }
    let n = xs.len();
    let mean = xs.iter().sum::<f64>() / n as f64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut means: Vec<f64> = (0..BOOTSTRAP_RESAMPLES)
        .map(|_| (0..n).map(|_| xs[rng.random_range(0..n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let lo = means[BOOTSTRAP_RESAMPLES * 25 / 1000];
    let hi = means[BOOTSTRAP_RESAMPLES * 975 / 1000 - 1];
    format!("{mean:.digits$} [{lo:.digits$}, {hi:.digits$}]")
}

/// [`bootstrap`] of one value per seed; a seed without the value (no aircraft arrived, so
/// no mission time) makes the row "—" rather than a mean over the others.
fn per_seed(c: &Column, f: impl Fn(&Summary) -> Option<f64>, digits: usize) -> String {
    let v: Option<Vec<f64>> = c.per_seed.iter().map(f).collect();
    v.map_or("—".into(), |v| bootstrap(&v, digits))
}

/// One row: the metric, then per column ours and the paper's value (if it has one).
pub type Row = (String, Vec<(String, Option<String>)>);

/// A row the paper does not have: its name and how a column computes it.
type Extra = (&'static str, fn(&Column) -> String);

/// The table as rows, in the paper's order, then rows of our own.
pub fn rows(cols: &[Column], paper: &PaperTable) -> Vec<Row> {
    let Some(first) = cols.first() else {
        return Vec::new();
    };
    let metrics: Vec<String> = first
        .summary
        .table_rows()
        .into_iter()
        .map(|(k, _)| k)
        .collect();
    let ours: Vec<Vec<(String, String)>> = cols.iter().map(|c| c.summary.table_rows()).collect();
    let mut out: Vec<Row> = metrics
        .iter()
        .map(|m| {
            let cells = cols
                .iter()
                .zip(&ours)
                .map(|(c, rows)| {
                    let v = rows
                        .iter()
                        .find(|(k, _)| k == m)
                        .map_or("—".into(), |(_, v)| v.clone());
                    (v, paper.get(&c.label, m).map(str::to_string))
                })
                .collect();
            (m.clone(), cells)
        })
        .collect();
    let extra: [Extra; 10] = [
        ("NMAC total, seeds' mean [95 % bootstrap]", |c| {
            per_seed(c, |s| Some(s.nmac_total.mean), 3)
        }),
        ("N_s, seeds' mean [95 % bootstrap]", |c| {
            per_seed(c, |s| Some(s.successes.mean), 2)
        }),
        ("T̄_A (min), seeds' mean [95 % bootstrap]", |c| {
            per_seed(c, |s| s.fleets.first()?.mission_time_min, 2)
        }),
        ("T̄_B (min), seeds' mean [95 % bootstrap]", |c| {
            per_seed(c, |s| s.fleets.get(1)?.mission_time_min, 2)
        }),
        ("F_t (%), seeds' mean [95 % bootstrap]", |c| {
            per_seed(c, |s| s.fairness_pct, 1)
        }),
        ("NMAC total, range over seeds", |c| {
            range(c.per_seed.iter().map(|s| s.nmac_total.mean), 3)
        }),
        ("N_s, range over seeds", |c| {
            range(c.per_seed.iter().map(|s| s.successes.mean), 2)
        }),
        ("truncated / episode", |c| {
            format!(
                "{:.3}",
                c.summary
                    .fleets
                    .iter()
                    .map(|f| f.truncated_per_episode)
                    .sum::<f64>()
            )
        }),
        ("NMAC total, std over episodes", |c| {
            let MeanStd { std, .. } = c.summary.nmac_total;
            format!("{std:.3}")
        }),
        ("seeds × episodes", |c| {
            format!(
                "{} × {}",
                c.seeds.len(),
                c.summary.episodes / c.seeds.len().max(1)
            )
        }),
    ];
    for (name, f) in extra {
        out.push((
            name.to_string(),
            cols.iter().map(|c| (f(c), None)).collect(),
        ));
    }
    out.push((
        "meets the paper (N_s ≥, NMAC ≤)".into(),
        cols.iter()
            .map(|c| {
                let v = match (c.learnable, meets_paper(c, paper)) {
                    (true, Some(true)) => "yes",
                    (true, Some(false)) => "**no**",
                    _ => "",
                };
                (v.to_string(), None)
            })
            .collect(),
    ));
    out.push((
        "learned fleets' T̄ ≤, F_t ≥ the paper's".into(),
        cols.iter()
            .map(|c| {
                let yes = |b: bool| if b { "yes" } else { "**no**" };
                let v = speed_and_fairness_vs_paper(c, paper).map_or(String::new(), |(t, f)| {
                    format!("T̄ {}, F_t {}", yes(t), yes(f))
                });
                (v, None)
            })
            .collect(),
    ));
    out
}

/// `table.md`: each cell `ours (paper)`.
pub fn markdown(cols: &[Column], paper: &PaperTable) -> String {
    let mut s = String::from("| metric |");
    for c in cols {
        s.push_str(&format!(" {} |", c.display));
    }
    s.push_str("\n|---|");
    s.push_str(&"---:|".repeat(cols.len()));
    s.push('\n');
    for (metric, cells) in rows(cols, paper) {
        s.push_str(&format!("| {metric} |"));
        for (ours, theirs) in cells {
            match theirs {
                Some(p) => s.push_str(&format!(" {ours} ({p}) |")),
                None => s.push_str(&format!(" {ours} |")),
            }
        }
        s.push('\n');
    }
    s.push_str(
        "\nEach cell: ours (the paper's Table I). Ours pool every seed's held-out evaluation \
         episodes; N_s is mean ± std over those episodes.\n",
    );
    s
}

/// `table.csv`: metric, then per combination `ours` and `paper` columns.
pub fn csv_text(cols: &[Column], paper: &PaperTable) -> anyhow::Result<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut header = vec!["metric".to_string()];
    for c in cols {
        header.push(c.label.clone());
        header.push(format!("{} (paper)", c.label));
    }
    w.write_record(&header)?;
    for (metric, cells) in rows(cols, paper) {
        let mut rec = vec![metric];
        for (ours, theirs) in cells {
            rec.push(ours);
            rec.push(theirs.unwrap_or_default());
        }
        w.write_record(&rec)?;
    }
    Ok(String::from_utf8(
        w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_table_reads_as_printed() {
        let p = PaperTable::shipped();
        assert_eq!(p.get("ppoa2c:X+ppoa2c:Y", "NMAC total"), Some("0.22"));
        assert_eq!(p.number("ppoa2c:X+ppoa2c:Y", "N_s / 20"), Some(19.55));
        assert_eq!(p.number("ppoa2c:X+rule-based:X", "NMAC AB"), Some(0.13));
        assert_eq!(p.get("random:X+random:Y", "T̄_A (min)"), None);
        assert_eq!(p.get("ppoa2c:X+rule-based:Z", "NMAC total"), None);
        assert_eq!(
            p.number("rule-based:X+rule-based:X", "F_t (%)"),
            Some(100.0)
        );
        // Every paper column has every paper row.
        assert_eq!(p.columns.len(), 7);
        assert_eq!(p.rows.len(), 12);
        assert!(p.rows.iter().all(|(_, v)| v.len() == 7));
    }

    #[test]
    fn the_bootstrap_interval_holds_the_mean_within_the_seeds_range_and_repeats() {
        let xs = [0.0, 0.1, 0.2, 0.05, 0.4];
        let s = bootstrap(&xs, 3);
        assert_eq!(s, bootstrap(&xs, 3), "not deterministic");
        let nums: Vec<f64> = s
            .split(['[', ']', ','])
            .filter_map(|t| t.trim().parse().ok())
            .collect();
        let [m, lo, hi] = nums[..] else { panic!("{s}") };
        assert_eq!(m, 0.15);
        assert!(0.0 <= lo && lo < m && m < hi && hi <= 0.4, "{s}");
        // One value repeated has no spread; no values, no number.
        assert_eq!(bootstrap(&[19.8; 5], 2), "19.80 [19.80, 19.80]");
        assert_eq!(bootstrap(&[], 2), "—");
    }

    #[test]
    fn a_seed_without_a_mission_time_leaves_the_bootstrap_row_empty() {
        let mut c = column("ppoa2c:X+ppoa2c:Y", [6.0, 8.0], 80.0);
        c.per_seed = vec![c.summary.clone(), c.summary.clone()];
        assert_eq!(
            per_seed(&c, |s| s.fleets[0].mission_time_min, 2),
            "6.00 [6.00, 6.00]"
        );
        c.per_seed[1].fleets[0].mission_time_min = None;
        assert_eq!(per_seed(&c, |s| s.fleets[0].mission_time_min, 2), "—");
    }

    fn column(label: &str, times: [f64; 2], fairness: f64) -> Column {
        let fleets = ["A", "B"]
            .iter()
            .zip(times)
            .map(|(n, t)| skysep_sim::metrics::FleetSummary {
                name: n.to_string(),
                mission_time_min: Some(t),
                ..Default::default()
            })
            .collect();
        let summary = Summary {
            fleets,
            fairness_pct: Some(fairness),
            ..Default::default()
        };
        Column {
            label: label.into(),
            display: label.into(),
            learnable: label.contains("ppoa2c"),
            seeds: vec![0],
            summary: summary.clone(),
            per_seed: vec![summary],
        }
    }

    #[test]
    fn only_learned_fleets_are_held_to_the_papers_mission_times() {
        let p = PaperTable::shipped();
        // The paper: PPOA2C(X)+Rule-based(Y) T̄_A 6.58, T̄_B 7.60, F_t 86.5.
        let c = column("ppoa2c:X+rule-based:Y", [6.09, 8.78], 69.4);
        assert_eq!(
            speed_and_fairness_vs_paper(&c, &p),
            Some((true, false)),
            "B's 8.78 min is the rule-based baseline's, not judged"
        );
        let c = column("ppoa2c:X+ppoa2c:Y", [6.87, 9.0], 85.3);
        assert_eq!(
            speed_and_fairness_vs_paper(&c, &p),
            Some((false, true)),
            "B learns: 9.0 min misses the paper's 8.94"
        );
        let c = column("rule-based:X+rule-based:Y", [6.0, 8.0], 75.0);
        assert_eq!(speed_and_fairness_vs_paper(&c, &p), None);
    }
}
