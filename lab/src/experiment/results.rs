//! Reading finished cells back: evaluation episodes and training curves.

use std::path::Path;

use anyhow::Context;
use skysep_sim::Scenario;
use skysep_sim::metrics::EpisodeRecord;

use super::plan::ExperimentPlan;
use super::runner::{CellRecord, cells, finished};

/// One fleet's per-episode training series.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FleetCurve {
    /// Return per aircraft.
    pub ret: Vec<f64>,
    /// Arrivals.
    pub successes: Vec<f64>,
    /// Aircraft lost to NMACs.
    pub nmacs: Vec<f64>,
}

/// A finished cell's data.
#[derive(Debug, Clone)]
pub struct CellData {
    /// Its record.
    pub record: CellRecord,
    /// Evaluation episodes.
    pub eval: Vec<EpisodeRecord>,
    /// Training series per fleet (None for a fixed combination).
    pub train: Option<Vec<FleetCurve>>,
}

/// Every finished cell of the plan, grouped by combination (plan order).
pub fn load(plan: &ExperimentPlan, out: &Path) -> anyhow::Result<Vec<Vec<CellData>>> {
    let mut by_comb: Vec<Vec<CellData>> = vec![Vec::new(); plan.combinations.len()];
    for cell in cells(plan, out) {
        let Some(record) = finished(plan, &cell) else {
            continue;
        };
        let path = record.eval_dir.join("episodes.json");
        let eval: Vec<EpisodeRecord> = serde_json::from_slice(
            &std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?,
        )
        .with_context(|| format!("parsing {}", path.display()))?;
        let train = if record.episodes > 0 {
            Some(training_curves(
                &plan.scenario,
                &cell.dir.join("episodes.csv"),
            )?)
        } else {
            None
        };
        by_comb[cell.combination].push(CellData {
            record,
            eval,
            train,
        });
    }
    for cells in &mut by_comb {
        cells.sort_by_key(|c| c.record.seed);
    }
    Ok(by_comb)
}

/// Per-fleet series of a training run's `episodes.csv`.
pub fn training_curves(sc: &Scenario, path: &Path) -> anyhow::Result<Vec<FleetCurve>> {
    let mut r =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let header = r.headers()?.clone();
    let col = |name: String| {
        header
            .iter()
            .position(|h| h == name)
            .with_context(|| format!("{}: no column {name}", path.display()))
    };
    let cols = sc
        .fleets
        .iter()
        .map(|f| {
            Ok((
                col(format!("{}_return", f.name))?,
                col(format!("{}_successes", f.name))?,
                col(format!("{}_nmacs", f.name))?,
            ))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut curves = vec![FleetCurve::default(); sc.fleets.len()];
    for (line, row) in r.records().enumerate() {
        let row = row?;
        let num = |i: usize| -> anyhow::Result<f64> {
            row.get(i).and_then(|v| v.parse().ok()).with_context(|| {
                format!(
                    "{} row {}: column {i} is not a number",
                    path.display(),
                    line + 2
                )
            })
        };
        for (c, &(ret, ok, lost)) in curves.iter_mut().zip(&cols) {
            c.ret.push(num(ret)?);
            c.successes.push(num(ok)?);
            c.nmacs.push(num(lost)?);
        }
    }
    Ok(curves)
}
