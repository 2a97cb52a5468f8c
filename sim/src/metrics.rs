//! Episode records and their summary: the columns of the paper's Table I.

use serde::Serialize;

use crate::reward::RewardTerms;
use crate::scenario::Scenario;
use crate::{Env, Outcome, Status};

/// One fleet's share of an episode.
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct FleetEpisode {
    /// Aircraft flown.
    pub aircraft: u32,
    /// Aircraft that arrived.
    pub successes: u32,
    /// Aircraft lost to NMACs.
    pub nmac_losses: u32,
    /// Aircraft still flying at the horizon.
    pub truncated: u32,
    /// Sum of rewards over all its aircraft-steps.
    pub reward_sum: f64,
    /// The same sum split into the five reward terms.
    pub reward_terms: RewardTerms,
    /// Aircraft-steps (decisions) taken.
    pub aircraft_steps: u64,
    /// Sum of mission times (spawn to arrival) of its successful aircraft, seconds.
    pub mission_time_sum_s: f64,
}

/// What one episode produced.
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct EpisodeRecord {
    /// Episode index within its run.
    pub episode: u64,
    /// The episode's seed (spawn draws; policies derive theirs from it).
    pub seed: u64,
    /// Decision steps until every aircraft was removed.
    pub steps: u32,
    /// Per fleet, in scenario order.
    pub fleets: Vec<FleetEpisode>,
    /// NMACs per unordered fleet pair, in [`pair_names`] order.
    pub nmac_pairs: Vec<u32>,
    /// NMACs per bottleneck, in scenario order.
    pub nmac_bottlenecks: Vec<u32>,
    /// All NMACs (events; each removes two aircraft).
    pub nmac_total: u32,
    /// Each NMAC: time, pair, fleets, closest approach, bottleneck and where it happened.
    pub nmac_events: Vec<crate::NmacEvent>,
}

/// Names of the unordered fleet pairs, e.g. `AA`, `AB`, `BB`.
pub fn pair_names(sc: &Scenario) -> Vec<String> {
    let n = sc.fleets.len();
    let mut out = Vec::new();
    for i in 0..n {
        for j in i..n {
            out.push(format!("{}{}", sc.fleets[i].name, sc.fleets[j].name));
        }
    }
    out
}

/// Index of the unordered pair (i, j) in [`pair_names`] order.
pub fn pair_index(n_fleets: usize, i: usize, j: usize) -> usize {
    let (i, j) = if i <= j { (i, j) } else { (j, i) };
    // Rows 0..i hold n, n−1, ... entries.
    i * n_fleets - i * (i.saturating_sub(1)) / 2 - i + j
}

impl EpisodeRecord {
    /// The record of a finished episode; `rewards[f]` and `steps[f]` are the fleet's reward
    /// reward terms and aircraft-step count accumulated by the rollout.
    pub fn from_env(
        env: &Env,
        episode: u64,
        seed: u64,
        rewards: &[RewardTerms],
        steps: &[u64],
    ) -> Self {
        let sc = env.scenario();
        let nf = sc.fleets.len();
        let mut fleets = vec![FleetEpisode::default(); nf];
        for a in env.aircraft() {
            let f = &mut fleets[a.fleet];
            f.aircraft += 1;
            match a.status {
                Status::Done(Outcome::Success) => {
                    f.successes += 1;
                    f.mission_time_sum_s += a.end_s - a.spawn_s;
                }
                Status::Done(Outcome::Nmac) => f.nmac_losses += 1,
                _ => f.truncated += 1,
            }
        }
        for (f, fl) in fleets.iter_mut().enumerate() {
            fl.reward_sum = rewards[f].total();
            fl.reward_terms = rewards[f];
            fl.aircraft_steps = steps[f];
        }
        let mut nmac_pairs = vec![0; nf * (nf + 1) / 2];
        let mut nmac_bottlenecks = vec![0; sc.bottlenecks.len()];
        for e in env.nmacs() {
            nmac_pairs[pair_index(nf, e.fleets.0, e.fleets.1)] += 1;
            if let Some(b) = e.bottleneck {
                nmac_bottlenecks[b] += 1;
            }
        }
        Self {
            episode,
            seed,
            steps: env.steps(),
            fleets,
            nmac_pairs,
            nmac_bottlenecks,
            nmac_total: env.nmacs().len() as u32,
            nmac_events: env.nmacs().to_vec(),
        }
    }

    /// Successful aircraft, all fleets.
    pub fn successes(&self) -> u32 {
        self.fleets.iter().map(|f| f.successes).sum()
    }

    /// Mean reward per aircraft-step, all fleets.
    pub fn reward_per_step(&self) -> f64 {
        let (r, n) = self.fleets.iter().fold((0.0, 0u64), |(r, n), f| {
            (r + f.reward_sum, n + f.aircraft_steps)
        });
        if n == 0 { 0.0 } else { r / n as f64 }
    }
}

/// Mean and sample standard deviation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct MeanStd {
    /// Mean.
    pub mean: f64,
    /// Standard deviation (population, as the paper's ± reads).
    pub std: f64,
}

impl MeanStd {
    /// Of these values (zeros for none).
    pub fn of(xs: impl IntoIterator<Item = f64>) -> Self {
        let v: Vec<f64> = xs.into_iter().collect();
        if v.is_empty() {
            return Self::default();
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

/// A named per-episode mean.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Named {
    /// What it counts (`AB`, `M1`, ...).
    pub name: String,
    /// Mean per episode.
    pub per_episode: f64,
}

/// One fleet's summary.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FleetSummary {
    /// Fleet name.
    pub name: String,
    /// Successes per episode.
    pub successes: MeanStd,
    /// Mean reward per aircraft-step.
    pub reward_per_step: f64,
    /// Mean of each reward term per aircraft-step.
    pub reward_terms_per_step: RewardTerms,
    /// Mean mission time of successful aircraft, minutes (None if none arrived).
    pub mission_time_min: Option<f64>,
    /// Aircraft lost to NMACs per episode.
    pub nmac_losses_per_episode: f64,
    /// Truncated aircraft per episode.
    pub truncated_per_episode: f64,
    /// Aircraft launched per episode (the mean, rounded, under a traffic mix).
    pub aircraft: u32,
    /// Hours flown per episode, all its aircraft together (aircraft-steps × Δt).
    pub flight_hours_per_episode: f64,
    /// Aircraft lost to NMACs per hour flown (NMAC losses / flight hours).
    pub nmac_losses_per_flight_hour: f64,
}

/// The summary of a set of episodes: one column of the paper's Table I.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Summary {
    /// Episodes summarised.
    pub episodes: usize,
    /// Aircraft per episode (the mean, rounded, under a traffic mix).
    pub aircraft: u32,
    /// NMACs per episode by fleet pair.
    pub nmac_by_pair: Vec<Named>,
    /// NMACs per episode by bottleneck.
    pub nmac_by_bottleneck: Vec<Named>,
    /// NMACs per episode, all.
    pub nmac_total: MeanStd,
    /// Successful aircraft per episode (N_s).
    pub successes: MeanStd,
    /// Mean reward per aircraft-step, all fleets (R̄).
    pub reward_per_step: f64,
    /// Per fleet.
    pub fleets: Vec<FleetSummary>,
    /// Time fairness F_t, percent: F(min T̄, max T̄) over fleets (None unless every fleet
    /// had an arrival).
    pub fairness_pct: Option<f64>,
    /// Jain's index of the fleets' mean mission times, percent: 100 when every company's
    /// aircraft take as long, 100/M when one company has all the delay-free time (None
    /// unless every fleet had an arrival).
    pub jain_pct: Option<f64>,
    /// NMACs per hour flown, all fleets: NMACs / (aircraft-steps × Δt), the rate a
    /// density study compares across traffic levels.
    pub nmac_per_flight_hour: f64,
}

/// F(t1, t2) = (1 − |t1 − t2| / max(t1, t2)) × 100.
pub fn fairness(t1: f64, t2: f64) -> f64 {
    (1.0 - (t1 - t2).abs() / t1.max(t2)) * 100.0
}

/// Jain's fairness index of `xs`, percent: (Σx)² / (M · Σx²) × 100, from 100/M (one value
/// non-zero) to 100 (all equal); 100 for no values or all zero.
pub fn jain(xs: &[f64]) -> f64 {
    let (s, s2) = xs.iter().fold((0.0, 0.0), |a, &x| (a.0 + x, a.1 + x * x));
    if s2 == 0.0 {
        100.0
    } else {
        s * s / (xs.len() as f64 * s2) * 100.0
    }
}

/// Bottlenecks the table lists one by one; beyond, it lists the [`TABLE_BUSIEST`] busiest.
const TABLE_BOTTLENECKS: usize = 12;
const TABLE_BUSIEST: usize = 5;

/// `x` per hour of `hours` (0 when nothing was flown).
fn per_hour(x: f64, hours: f64) -> f64 {
    if hours > 0.0 { x / hours } else { 0.0 }
}

impl Summary {
    /// Summarises `records` of scenario `sc`.
    pub fn of(sc: &Scenario, records: &[EpisodeRecord]) -> Self {
        let n = records.len().max(1) as f64;
        let hours_per_step = sc.timing.dt_s / 3600.0;
        let per_ep = |f: &dyn Fn(&EpisodeRecord) -> f64| records.iter().map(f).sum::<f64>() / n;
        let nmac_by_pair = pair_names(sc)
            .into_iter()
            .enumerate()
            .map(|(k, name)| Named {
                name,
                per_episode: per_ep(&|r| r.nmac_pairs[k] as f64),
            })
            .collect();
        let nmac_by_bottleneck = sc
            .bottlenecks
            .iter()
            .enumerate()
            .map(|(k, b)| Named {
                name: b.name.clone(),
                per_episode: per_ep(&|r| r.nmac_bottlenecks[k] as f64),
            })
            .collect();
        let fleets: Vec<FleetSummary> = sc
            .fleets
            .iter()
            .enumerate()
            .map(|(f, fl)| {
                let (r, steps, t, arrived) =
                    records.iter().fold((0.0, 0u64, 0.0, 0u32), |acc, rec| {
                        let x = &rec.fleets[f];
                        (
                            acc.0 + x.reward_sum,
                            acc.1 + x.aircraft_steps,
                            acc.2 + x.mission_time_sum_s,
                            acc.3 + x.successes,
                        )
                    });
                let terms = records.iter().fold(RewardTerms::default(), |acc, rec| {
                    acc.add(&rec.fleets[f].reward_terms)
                });
                FleetSummary {
                    name: fl.name.clone(),
                    reward_terms_per_step: terms.scale(if steps == 0 {
                        0.0
                    } else {
                        1.0 / steps as f64
                    }),
                    successes: MeanStd::of(records.iter().map(|r| r.fleets[f].successes as f64)),
                    reward_per_step: if steps == 0 { 0.0 } else { r / steps as f64 },
                    mission_time_min: (arrived > 0).then(|| t / arrived as f64 / 60.0),
                    nmac_losses_per_episode: per_ep(&|r| r.fleets[f].nmac_losses as f64),
                    truncated_per_episode: per_ep(&|r| r.fleets[f].truncated as f64),
                    aircraft: per_ep(&|r| f64::from(r.fleets[f].aircraft)).round() as u32,
                    flight_hours_per_episode: steps as f64 * hours_per_step / n,
                    nmac_losses_per_flight_hour: per_hour(
                        records
                            .iter()
                            .map(|r| f64::from(r.fleets[f].nmac_losses))
                            .sum(),
                        steps as f64 * hours_per_step,
                    ),
                }
            })
            .collect();
        let (r, steps) = records
            .iter()
            .flat_map(|r| &r.fleets)
            .fold((0.0, 0u64), |acc, f| {
                (acc.0 + f.reward_sum, acc.1 + f.aircraft_steps)
            });
        let times: Option<Vec<f64>> = fleets.iter().map(|f| f.mission_time_min).collect();
        let times = times.filter(|t| !t.is_empty());
        let fairness_pct = times.as_ref().map(|t| {
            let lo = t.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = t.iter().copied().fold(0.0, f64::max);
            fairness(lo, hi)
        });
        let jain_pct = times.as_deref().map(jain);
        let nmacs: f64 = records.iter().map(|r| f64::from(r.nmac_total)).sum();
        Self {
            episodes: records.len(),
            aircraft: per_ep(&|r| r.fleets.iter().map(|f| f64::from(f.aircraft)).sum()).round()
                as u32,
            nmac_by_pair,
            nmac_by_bottleneck,
            nmac_total: MeanStd::of(records.iter().map(|r| r.nmac_total as f64)),
            successes: MeanStd::of(records.iter().map(|r| r.successes() as f64)),
            reward_per_step: if steps == 0 { 0.0 } else { r / steps as f64 },
            fleets,
            fairness_pct,
            jain_pct,
            nmac_per_flight_hour: per_hour(nmacs, steps as f64 * hours_per_step),
        }
    }

    /// One row per company: aircraft, arrivals, NMAC losses (per episode and per hour
    /// flown), truncations, mean mission time and hours flown; the header first.
    pub fn company_rows(&self) -> Vec<[String; 8]> {
        let mut rows = vec![[
            "company".to_string(),
            "aircraft".into(),
            "N_s".into(),
            "NMAC losses".into(),
            "per flight-hour".into(),
            "truncated".into(),
            "T̄ (min)".into(),
            "flight-hours".into(),
        ]];
        for f in &self.fleets {
            rows.push([
                f.name.clone(),
                f.aircraft.to_string(),
                format!("{:.2} ± {:.2}", f.successes.mean, f.successes.std),
                format!("{:.3}", f.nmac_losses_per_episode),
                format!("{:.2}", f.nmac_losses_per_flight_hour),
                format!("{:.3}", f.truncated_per_episode),
                f.mission_time_min.map_or("—".into(), |t| format!("{t:.2}")),
                format!("{:.2}", f.flight_hours_per_episode),
            ]);
        }
        rows
    }

    /// The summary as rows `(metric, value)` in the paper's Table I order.
    pub fn table_rows(&self) -> Vec<(String, String)> {
        let mut rows = Vec::new();
        for x in &self.nmac_by_pair {
            rows.push((format!("NMAC {}", x.name), format!("{:.3}", x.per_episode)));
        }
        if self.nmac_by_bottleneck.len() <= TABLE_BOTTLENECKS {
            for x in &self.nmac_by_bottleneck {
                rows.push((format!("NMAC {}", x.name), format!("{:.3}", x.per_episode)));
            }
        } else {
            // A generated city has hundreds: the busiest, then the rest together
            // (summary.json keeps every one).
            let mut busiest: Vec<&Named> = self.nmac_by_bottleneck.iter().collect();
            busiest.sort_by(|a, b| b.per_episode.total_cmp(&a.per_episode));
            let (top, rest) = busiest.split_at(TABLE_BUSIEST);
            for x in top {
                rows.push((format!("NMAC {}", x.name), format!("{:.3}", x.per_episode)));
            }
            rows.push((
                format!("NMAC at the other {} bottlenecks", rest.len()),
                format!("{:.3}", rest.iter().map(|x| x.per_episode).sum::<f64>()),
            ));
        }
        rows.push(("NMAC total".into(), format!("{:.3}", self.nmac_total.mean)));
        rows.push((
            format!("N_s / {}", self.aircraft),
            format!("{:.2} ± {:.2}", self.successes.mean, self.successes.std),
        ));
        rows.push((
            "R̄ (×10³)".into(),
            format!("{:.2}", self.reward_per_step * 1e3),
        ));
        for f in &self.fleets {
            rows.push((
                format!("T̄_{} (min)", f.name),
                f.mission_time_min.map_or("—".into(), |t| format!("{t:.2}")),
            ));
        }
        rows.push((
            "F_t (%)".into(),
            self.fairness_pct.map_or("—".into(), |f| format!("{f:.1}")),
        ));
        if self.fleets.len() > 2 {
            // For M companies F_t compares the fastest with the slowest; Jain's index
            // weighs them all. (Two companies keep the paper's table as it was.)
            rows.push((
                "J_t (%)".into(),
                self.jain_pct.map_or("—".into(), |j| format!("{j:.1}")),
            ));
            rows.push((
                "NMAC per flight-hour".into(),
                format!("{:.2}", self.nmac_per_flight_hour),
            ));
        }
        rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_indices_cover_all_unordered_pairs() {
        for n in 1..6 {
            let mut seen = vec![false; n * (n + 1) / 2];
            for i in 0..n {
                for j in i..n {
                    let k = pair_index(n, i, j);
                    assert!(!seen[k], "n={n} ({i},{j}) collides");
                    seen[k] = true;
                    assert_eq!(k, pair_index(n, j, i));
                }
            }
            assert!(seen.iter().all(|s| *s));
        }
        assert_eq!(pair_names(&Scenario::frisco()), vec!["AA", "AB", "BB"]);
    }

    #[test]
    fn jains_index_is_100_for_equal_times_and_falls_to_100_over_m_for_one_company_alone() {
        assert_eq!(jain(&[6.0, 6.0, 6.0, 6.0]), 100.0);
        assert!((jain(&[1.0, 0.0, 0.0, 0.0]) - 25.0).abs() < 1e-12);
        // (5.88 + 7.13)² / (2 · (5.88² + 7.13²)) = 0.99085...
        assert!((jain(&[5.88, 7.13]) - 99.085).abs() < 0.01);
        assert_eq!(jain(&[]), 100.0);
    }

    #[test]
    fn the_table_adds_jain_and_the_flight_hour_rate_only_beyond_two_companies() {
        let fleet = |t| FleetSummary {
            mission_time_min: Some(t),
            ..Default::default()
        };
        let rows = |fleets: Vec<FleetSummary>| {
            Summary {
                fleets,
                jain_pct: Some(90.0),
                ..Default::default()
            }
            .table_rows()
            .into_iter()
            .map(|r| r.0)
            .collect::<Vec<_>>()
        };
        let two = rows(vec![fleet(6.0), fleet(7.0)]);
        assert!(
            !two.iter().any(|r| r.starts_with("J_t")),
            "the paper's table: {two:?}"
        );
        let three = rows(vec![fleet(6.0), fleet(7.0), fleet(8.0)]);
        let many = Summary {
            nmac_by_bottleneck: (0..20)
                .map(|k| Named {
                    name: format!("X{k}"),
                    per_episode: f64::from(k % 7),
                })
                .collect(),
            ..Default::default()
        }
        .table_rows();
        // 20 bottlenecks: the five busiest (6, 6, 5, 5, 5), then the other 15 (sum 30).
        assert_eq!(many[0], ("NMAC X6".into(), "6.000".into()));
        assert_eq!(
            many[5],
            ("NMAC at the other 15 bottlenecks".into(), "30.000".into())
        );
        assert_eq!(
            &three[three.len() - 3..],
            ["F_t (%)", "J_t (%)", "NMAC per flight-hour"]
        );
    }

    #[test]
    fn fairness_metric() {
        assert_eq!(fairness(5.0, 5.0), 100.0);
        assert!((fairness(5.88, 7.13) - 82.47).abs() < 0.01);
    }

    #[test]
    fn mean_std_population() {
        let m = MeanStd::of([1.0, 3.0]);
        assert_eq!((m.mean, m.std), (2.0, 1.0));
        assert_eq!(MeanStd::of([]), MeanStd::default());
    }
}
