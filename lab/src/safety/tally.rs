//! A safety campaign's counts: integers (and one sum of mission times) added episode by
//! episode in episode order, so a campaign's tally is the same on any number of threads and
//! across a resume, and its memory does not grow with the episodes.

use serde::{Deserialize, Serialize};
use skysep_sim::Scenario;
use skysep_sim::metrics::{EpisodeRecord, pair_names};

use super::interval::{self, Interval, IntervalError};

/// One company's counts.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FleetTally {
    /// Aircraft launched.
    pub aircraft: u64,
    /// Aircraft that arrived.
    pub successes: u64,
    /// Aircraft lost to NMACs.
    pub nmac_losses: u64,
    /// Aircraft still flying at the horizon.
    pub truncated: u64,
    /// Decisions taken (aircraft-steps): its flight time in steps.
    pub aircraft_steps: u64,
    /// NMAC events it took part in (an NMAC between two of its own aircraft counts once).
    pub nmac_events: u64,
    /// Sum of its arrived aircraft's mission times, seconds.
    pub mission_time_sum_s: f64,
}

/// Counts over a campaign's episodes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Tally {
    /// Episodes flown.
    pub episodes: u64,
    /// Decisions taken, all aircraft (aircraft-steps).
    pub aircraft_steps: u64,
    /// NMAC events.
    pub nmacs: u64,
    /// Episodes with at least one NMAC.
    pub episodes_with_nmac: u64,
    /// NMACs per unordered company pair, in [`pair_names`] order.
    pub pairs: Vec<u64>,
    /// NMACs per bottleneck, in scenario order.
    pub bottlenecks: Vec<u64>,
    /// NMACs attributed to no bottleneck.
    pub unattributed: u64,
    /// Per company, in scenario order.
    pub fleets: Vec<FleetTally>,
}

impl Tally {
    /// An empty tally shaped for `sc`'s companies, pairs and bottlenecks.
    pub fn for_scenario(sc: &Scenario) -> Self {
        Self {
            pairs: vec![0; pair_names(sc).len()],
            bottlenecks: vec![0; sc.bottlenecks.len()],
            fleets: vec![FleetTally::default(); sc.fleets.len()],
            ..Self::default()
        }
    }

    /// Adds one episode.
    pub fn add(&mut self, r: &EpisodeRecord) {
        self.episodes += 1;
        self.nmacs += u64::from(r.nmac_total);
        self.episodes_with_nmac += u64::from(r.nmac_total > 0);
        add_into(&mut self.pairs, &r.nmac_pairs);
        add_into(&mut self.bottlenecks, &r.nmac_bottlenecks);
        let attributed: u64 = r.nmac_bottlenecks.iter().map(|&n| u64::from(n)).sum();
        self.unattributed += u64::from(r.nmac_total).saturating_sub(attributed);
        if self.fleets.len() < r.fleets.len() {
            self.fleets.resize(r.fleets.len(), FleetTally::default());
        }
        for (t, f) in self.fleets.iter_mut().zip(&r.fleets) {
            t.aircraft += u64::from(f.aircraft);
            t.successes += u64::from(f.successes);
            t.nmac_losses += u64::from(f.nmac_losses);
            t.truncated += u64::from(f.truncated);
            t.aircraft_steps += f.aircraft_steps;
            t.mission_time_sum_s += f.mission_time_sum_s;
            self.aircraft_steps += f.aircraft_steps;
        }
        for e in &r.nmac_events {
            let (a, b) = e.fleets;
            if let Some(t) = self.fleets.get_mut(a) {
                t.nmac_events += 1;
            }
            if b != a
                && let Some(t) = self.fleets.get_mut(b)
            {
                t.nmac_events += 1;
            }
        }
    }
}

fn add_into(sum: &mut Vec<u64>, xs: &[u32]) {
    if sum.len() < xs.len() {
        sum.resize(xs.len(), 0);
    }
    for (s, &x) in sum.iter_mut().zip(xs) {
        *s += u64::from(x);
    }
}

/// A count with its rate per flight-hour and Garwood interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    /// What it counts (`all`, a pair `AB`, a bottleneck `WP3`, a company `A`).
    pub name: String,
    /// Events.
    pub events: u64,
    /// Flight-hours it is counted over.
    pub flight_hours: f64,
    /// Events per flight-hour.
    pub per_flight_hour: f64,
    /// Its exact interval (Garwood), per flight-hour.
    pub interval: Interval,
}

impl Rate {
    fn of(
        name: &str,
        events: u64,
        flight_hours: f64,
        confidence: f64,
    ) -> Result<Self, IntervalError> {
        let ci = interval::poisson(events, confidence)?;
        let fh = flight_hours.max(f64::MIN_POSITIVE);
        Ok(Self {
            name: name.to_string(),
            events,
            flight_hours,
            per_flight_hour: events as f64 / fh,
            interval: ci.per(fh),
        })
    }
}

/// One company's estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompanyEstimate {
    /// The NMACs it took part in per its own flight-hours.
    pub rate: Rate,
    /// Its aircraft lost to NMACs.
    pub aircraft_lost: u64,
    /// Aircraft launched.
    pub aircraft: u64,
    /// Share of its aircraft that arrived.
    pub arrived_fraction: f64,
    /// Mean mission time of its arrived aircraft, minutes (None if none arrived).
    pub mission_time_min: Option<f64>,
}

/// What a tally says, with `confidence` intervals: the campaign's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// Confidence level of every interval.
    pub confidence: f64,
    /// Episodes.
    pub episodes: u64,
    /// Flight-hours, all aircraft (aircraft-steps × Δt).
    pub flight_hours: f64,
    /// All NMACs per flight-hour.
    pub rate: Rate,
    /// NMACs per episode.
    pub per_episode: f64,
    /// Its exact interval (Garwood over episodes).
    pub per_episode_interval: Interval,
    /// Episodes with at least one NMAC.
    pub episodes_with_nmac: u64,
    /// Their share of the episodes.
    pub episode_nmac_fraction: f64,
    /// Its exact interval (Clopper–Pearson: episodes are independent draws).
    pub episode_nmac_fraction_interval: Interval,
    /// Per unordered company pair (over all flight-hours).
    pub pairs: Vec<Rate>,
    /// Per bottleneck (over all flight-hours), then `none` for NMACs attributed to none.
    pub bottlenecks: Vec<Rate>,
    /// Per company (over its own flight-hours).
    pub companies: Vec<CompanyEstimate>,
}

impl Estimate {
    /// The estimate of `t` for scenario `sc` (its names, its Δt).
    pub fn of(t: &Tally, sc: &Scenario, confidence: f64) -> Result<Self, IntervalError> {
        let hours_per_step = sc.timing.dt_s / 3600.0;
        let fh = t.aircraft_steps as f64 * hours_per_step;
        let n = t.episodes.max(1);
        let pair_names = pair_names(sc);
        let pairs = t
            .pairs
            .iter()
            .enumerate()
            .map(|(i, &k)| {
                let name = pair_names
                    .get(i)
                    .cloned()
                    .unwrap_or_else(|| format!("pair{i}"));
                Rate::of(&name, k, fh, confidence)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut bottlenecks = t
            .bottlenecks
            .iter()
            .enumerate()
            .map(|(i, &k)| {
                let name = sc
                    .bottlenecks
                    .get(i)
                    .map_or_else(|| format!("b{i}"), |b| b.name.clone());
                Rate::of(&name, k, fh, confidence)
            })
            .collect::<Result<Vec<_>, _>>()?;
        bottlenecks.push(Rate::of("none", t.unattributed, fh, confidence)?);
        let companies = t
            .fleets
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let name = sc
                    .fleets
                    .get(i)
                    .map_or_else(|| format!("f{i}"), |f| f.name.clone());
                Ok(CompanyEstimate {
                    rate: Rate::of(
                        &name,
                        f.nmac_events,
                        f.aircraft_steps as f64 * hours_per_step,
                        confidence,
                    )?,
                    aircraft_lost: f.nmac_losses,
                    aircraft: f.aircraft,
                    arrived_fraction: f.successes as f64 / f.aircraft.max(1) as f64,
                    mission_time_min: (f.successes > 0)
                        .then(|| f.mission_time_sum_s / f.successes as f64 / 60.0),
                })
            })
            .collect::<Result<Vec<_>, IntervalError>>()?;
        Ok(Self {
            confidence,
            episodes: t.episodes,
            flight_hours: fh,
            rate: Rate::of("all", t.nmacs, fh, confidence)?,
            per_episode: t.nmacs as f64 / n as f64,
            per_episode_interval: interval::poisson(t.nmacs, confidence)?.per(n as f64),
            episodes_with_nmac: t.episodes_with_nmac,
            episode_nmac_fraction: t.episodes_with_nmac as f64 / n as f64,
            episode_nmac_fraction_interval: interval::clopper_pearson(
                t.episodes_with_nmac,
                n,
                confidence,
            )?,
            pairs,
            bottlenecks,
            companies,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skysep_sim::metrics::FleetEpisode;

    fn record(nmacs: &[(usize, usize, Option<usize>)]) -> EpisodeRecord {
        let sc = Scenario::frisco();
        let mut r = EpisodeRecord {
            fleets: vec![
                FleetEpisode {
                    aircraft: 10,
                    successes: 9,
                    aircraft_steps: 1200,
                    mission_time_sum_s: 9.0 * 400.0,
                    ..Default::default()
                };
                2
            ],
            nmac_pairs: vec![0; 3],
            nmac_bottlenecks: vec![0; sc.bottlenecks.len()],
            ..Default::default()
        };
        for &(a, b, bn) in nmacs {
            r.nmac_total += 1;
            r.nmac_pairs[skysep_sim::metrics::pair_index(2, a, b)] += 1;
            if let Some(k) = bn {
                r.nmac_bottlenecks[k] += 1;
            }
            r.nmac_events.push(skysep_sim::NmacEvent {
                t_s: 0.0,
                aircraft: (0, 1),
                fleets: (a, b),
                d_min_m: 1.0,
                bottleneck: bn,
                midpoint: Default::default(),
            });
        }
        r
    }

    #[test]
    fn a_tally_counts_nmacs_per_pair_bottleneck_and_company_and_rates_them_per_flight_hour() {
        let sc = Scenario::frisco();
        let mut t = Tally::for_scenario(&sc);
        t.add(&record(&[]));
        t.add(&record(&[(0, 1, Some(0)), (1, 1, None)]));
        assert_eq!((t.episodes, t.nmacs, t.episodes_with_nmac), (2, 2, 1));
        assert_eq!(t.pairs, vec![0, 1, 1]);
        assert_eq!(t.bottlenecks[0], 1);
        assert_eq!(t.unattributed, 1);
        assert_eq!(t.fleets[0].nmac_events, 1);
        assert_eq!(t.fleets[1].nmac_events, 2);
        assert_eq!(t.aircraft_steps, 4800);
        let e = Estimate::of(&t, &sc, 0.95).unwrap();
        // 4,800 aircraft-steps of 3 s are 4 flight-hours.
        assert!((e.flight_hours - 4.0).abs() < 1e-12);
        assert!((e.rate.per_flight_hour - 0.5).abs() < 1e-12);
        assert!(e.rate.interval.lo < 0.5 && 0.5 < e.rate.interval.hi);
        assert_eq!(e.per_episode, 1.0);
        assert_eq!(
            e.bottlenecks.last().map(|b| (b.name.as_str(), b.events)),
            Some(("none", 1))
        );
        assert_eq!(e.companies[1].rate.events, 2);
        assert!((e.companies[1].rate.flight_hours - 2.0).abs() < 1e-12);
        assert_eq!(e.companies[0].mission_time_min, Some(400.0 / 60.0));
    }
}
