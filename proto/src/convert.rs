//! Conversions between the domain types of `skysep-sim` and the `skysep.v1` messages:
//! [`Transitions`] to trajectory chunks and back (with the checks a learner applies to what
//! arrives), episode records to reports and back.

use crate::v1;

use skysep_sim::NmacEvent;
use skysep_sim::geometry::Vec2;
use skysep_sim::metrics::{EpisodeRecord, FleetEpisode};
use skysep_sim::model::FEATURES;
use skysep_sim::policy::PolicyKind;
use skysep_sim::reward::RewardTerms;
use skysep_sim::trajectory::Transitions;

/// Transitions per chunk: ~40 KiB of protobuf, well under any message limit.
pub const CHUNK_TRANSITIONS: usize = 512;

/// `v` as people read it: 3e38 rather than 39 digits.
fn readable(v: f32) -> String {
    if v != 0.0 && !(1e-3..1e6).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// Why a trajectory chunk was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    /// The feature width is not this version's.
    #[error("features: got {got}, this learner expects {want}")]
    Features {
        /// Sent width.
        got: u32,
        /// Expected width.
        want: u32,
    },
    /// A column's length does not match the transition count.
    #[error("{column}: {got} values, expected {want}")]
    Length {
        /// Column name.
        column: &'static str,
        /// Values sent.
        got: usize,
        /// Values expected.
        want: usize,
    },
    /// A value is NaN or infinite.
    #[error("{column}[{index}] is not finite ({value})")]
    NotFinite {
        /// Column name.
        column: &'static str,
        /// Index in the column.
        index: usize,
        /// The value.
        value: f32,
    },
    /// An action index is out of range.
    #[error("transitions.actions[{index}] = {value}: actions are 0, 1 or 2")]
    Action {
        /// Index in the column.
        index: usize,
        /// The value.
        value: u32,
    },
    /// A transition has more intruders than the contract allows.
    #[error("{column}[{index}] = {value}: at most {max}")]
    Intruders {
        /// Column name.
        column: &'static str,
        /// Index in the column.
        index: usize,
        /// The value.
        value: u32,
        /// The limit.
        max: u32,
    },
    /// A finite value outside its column's documented range.
    #[error("{column}[{index}] = {} is outside [{min}, {max}]", readable(*.value))]
    Range {
        /// Column name.
        column: &'static str,
        /// Index in the column.
        index: usize,
        /// The value.
        value: f32,
        /// Least value allowed.
        min: f32,
        /// Largest value allowed.
        max: f32,
    },
    /// An `Act` step with no rows or more than the learner takes.
    #[error("step.intruder_counts: {got} rows; 1 to {max} (--max-act-rows) allowed")]
    Rows {
        /// Rows sent.
        got: usize,
        /// The limit.
        max: usize,
    },
    /// Flight numbers go back: a flight's rows must be contiguous, across chunks too.
    #[error(
        "transitions.flight[{index}] = {value} after flight {previous}: flights must be contiguous and in order"
    )]
    FlightOrder {
        /// Index in the chunk's column.
        index: usize,
        /// The value.
        value: u32,
        /// The flight before it.
        previous: u32,
    },
}

/// Most intruders one transition may carry (the scenario has at most 19 others plus a
/// follower slot; this leaves room for larger layouts).
pub const MAX_INTRUDERS: u32 = 256;

/// Range of every ownship and intruder feature (normalised to about [-1, 1]).
pub const FEATURE_RANGE: (f32, f32) = (-64.0, 64.0);
/// Range of `logp`: a log-probability, and not so small that exp(logp_new − logp) overflows.
pub const LOGP_RANGE: (f32, f32) = (-80.0, 0.0);
/// Range of `value`.
pub const VALUE_RANGE: (f32, f32) = (-1e4, 1e4);
/// Range of `reward` (a step's terms sum to about [-2, 0.2]).
pub const REWARD_RANGE: (f32, f32) = (-100.0, 100.0);

impl From<Transitions> for v1::Transitions {
    fn from(t: Transitions) -> Self {
        v1::Transitions {
            flight: t.flight,
            own: t.own,
            intruder_counts: t.intruder_counts,
            intruders: t.intruders,
            actions: t.actions.into_iter().map(u32::from).collect(),
            logp: t.logp,
            value: t.value,
            reward: t.reward,
        }
    }
}

/// The checks every receiver applies: column lengths, intruder counts, action range,
/// finiteness, each column's documented range, and flights in order within the message.
impl TryFrom<v1::Transitions> for Transitions {
    type Error = WireError;

    fn try_from(t: v1::Transitions) -> Result<Self, WireError> {
        let n = t.actions.len();
        check_len("transitions.flight", t.flight.len(), n)?;
        check_len("transitions.own", t.own.len(), n * FEATURES)?;
        check_len("transitions.intruder_counts", t.intruder_counts.len(), n)?;
        check_len("transitions.logp", t.logp.len(), n)?;
        check_len("transitions.value", t.value.len(), n)?;
        check_len("transitions.reward", t.reward.len(), n)?;
        check_intruders(
            ("transitions.intruder_counts", &t.intruder_counts),
            ("transitions.intruders", t.intruders.len()),
        )?;
        if let Some(index) = t.actions.iter().position(|&a| a > 2) {
            return Err(WireError::Action {
                index,
                value: t.actions[index],
            });
        }
        if let Some(index) = t.flight.windows(2).position(|w| w[1] < w[0]) {
            return Err(WireError::FlightOrder {
                index: index + 1,
                value: t.flight[index + 1],
                previous: t.flight[index],
            });
        }
        let columns = [
            ("transitions.own", &t.own, FEATURE_RANGE),
            ("transitions.intruders", &t.intruders, FEATURE_RANGE),
            ("transitions.logp", &t.logp, LOGP_RANGE),
            ("transitions.value", &t.value, VALUE_RANGE),
            ("transitions.reward", &t.reward, REWARD_RANGE),
        ];
        for (column, v, _) in columns {
            check_finite(column, v)?;
        }
        for (column, v, range) in columns {
            check_range(column, v, range)?;
        }
        Ok(Transitions {
            flight: t.flight,
            own: t.own,
            intruder_counts: t.intruder_counts,
            intruders: t.intruders,
            // Checked above: every action is 0, 1 or 2.
            actions: t.actions.into_iter().map(|a| a as u8).collect(),
            logp: t.logp,
            value: t.value,
            reward: t.reward,
        })
    }
}

/// Encodes one fleet's transitions of an episode as chunks of at most
/// [`CHUNK_TRANSITIONS`] rows; the last has `last = true` (an episode with no transitions is
/// one empty last chunk). The caller puts the ticket, if any, on the first.
pub fn chunks(
    fleet: &str,
    episode_id: &str,
    version: u64,
    t: &Transitions,
) -> Vec<v1::TrajectoryChunk> {
    let n = t.len();
    let count = n.div_ceil(CHUNK_TRANSITIONS).max(1);
    (0..count)
        .map(|seq| {
            let rows = seq * CHUNK_TRANSITIONS..((seq + 1) * CHUNK_TRANSITIONS).min(n);
            v1::TrajectoryChunk {
                fleet: fleet.to_string(),
                episode_id: episode_id.to_string(),
                policy_version: version,
                seq: seq as u32,
                last: seq + 1 == count,
                features: FEATURES as u32,
                transitions: Some(t.slice(rows).into()),
                ticket: None,
            }
        })
        .collect()
}

fn check_len(column: &'static str, got: usize, want: usize) -> Result<(), WireError> {
    if got == want {
        Ok(())
    } else {
        Err(WireError::Length { column, got, want })
    }
}

/// Each count at most [`MAX_INTRUDERS`], and the intruder column as long as they say.
fn check_intruders(
    (counts_column, counts): (&'static str, &[u32]),
    (column, len): (&'static str, usize),
) -> Result<(), WireError> {
    if let Some(index) = counts.iter().position(|&c| c > MAX_INTRUDERS) {
        return Err(WireError::Intruders {
            column: counts_column,
            index,
            value: counts[index],
            max: MAX_INTRUDERS,
        });
    }
    let total: usize = counts.iter().map(|&c| c as usize).sum();
    check_len(column, len, total * FEATURES)
}

fn check_finite(column: &'static str, v: &[f32]) -> Result<(), WireError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(index) => Err(WireError::NotFinite {
            column,
            index,
            value: v[index],
        }),
    }
}

fn check_range(column: &'static str, v: &[f32], (min, max): (f32, f32)) -> Result<(), WireError> {
    match v.iter().position(|x| !(min..=max).contains(x)) {
        None => Ok(()),
        Some(index) => Err(WireError::Range {
            column,
            index,
            value: v[index],
            min,
            max,
        }),
    }
}

/// Checks one chunk (feature width, then [`Transitions::try_from`]) and appends it to the
/// episode's rows so far, refusing flight numbers that go back across chunks.
pub fn append_chunk(
    episode: &mut Transitions,
    features: u32,
    t: v1::Transitions,
) -> Result<(), WireError> {
    if features != FEATURES as u32 {
        return Err(WireError::Features {
            got: features,
            want: FEATURES as u32,
        });
    }
    let part = Transitions::try_from(t)?;
    if let (Some(&previous), Some(&value)) = (episode.flight.last(), part.flight.first())
        && value < previous
    {
        return Err(WireError::FlightOrder {
            index: 0,
            value,
            previous,
        });
    }
    episode.append(&part);
    Ok(())
}

/// One `Act` step's rows, checked: ownship features, and every row's intruders (without
/// padding) as one flat list with each row's count.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActRows {
    /// Ownship features of each row.
    pub own: Vec<[f32; FEATURES]>,
    /// Intruders of each row, concatenated.
    pub intruders: Vec<[f32; FEATURES]>,
    /// Intruders of each row.
    pub counts: Vec<u32>,
}

impl ActRows {
    /// Rows.
    pub fn len(&self) -> usize {
        self.own.len()
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.own.is_empty()
    }
}

fn rows_of(flat: &[f32]) -> Vec<[f32; FEATURES]> {
    flat.chunks_exact(FEATURES)
        .map(|c| {
            let mut r = [0.0; FEATURES];
            r.copy_from_slice(c);
            r
        })
        .collect()
}

/// Checks an `Act` step as a learner must before deciding on it: feature width, 1 to
/// `max_rows` rows, column lengths, intruder counts, and every feature finite and within
/// [`FEATURE_RANGE`]; errors name the field (`step.own[5]`).
pub fn act_rows(step: &v1::ActStep, max_rows: usize) -> Result<ActRows, WireError> {
    if step.features != FEATURES as u32 {
        return Err(WireError::Features {
            got: step.features,
            want: FEATURES as u32,
        });
    }
    let n = step.intruder_counts.len();
    if n == 0 || n > max_rows {
        return Err(WireError::Rows {
            got: n,
            max: max_rows,
        });
    }
    check_len("step.own", step.own.len(), n * FEATURES)?;
    check_intruders(
        ("step.intruder_counts", &step.intruder_counts),
        ("step.intruders", step.intruders.len()),
    )?;
    for (column, v) in [("step.own", &step.own), ("step.intruders", &step.intruders)] {
        check_finite(column, v)?;
        check_range(column, v, FEATURE_RANGE)?;
    }
    Ok(ActRows {
        own: rows_of(&step.own),
        intruders: rows_of(&step.intruders),
        counts: step.intruder_counts.clone(),
    })
}

impl From<PolicyKind> for v1::PolicyKind {
    fn from(k: PolicyKind) -> Self {
        match k {
            PolicyKind::Random => v1::PolicyKind::Random,
            PolicyKind::RuleBased => v1::PolicyKind::RuleBased,
            PolicyKind::Ppoa2c => v1::PolicyKind::Ppoa2c,
        }
    }
}

/// The policy kind a `FleetPolicy` names: its `policy_kind`, or for a sender older than that
/// field, its string `kind`.
pub fn policy_kind(p: &v1::FleetPolicy) -> Result<PolicyKind, String> {
    match v1::PolicyKind::try_from(p.policy_kind) {
        Ok(v1::PolicyKind::Random) => Ok(PolicyKind::Random),
        Ok(v1::PolicyKind::RuleBased) => Ok(PolicyKind::RuleBased),
        Ok(v1::PolicyKind::Ppoa2c) => Ok(PolicyKind::Ppoa2c),
        Ok(v1::PolicyKind::Unspecified) => p
            .kind
            .parse()
            .map_err(|e| format!("fleet policy kind: {e}")),
        Err(_) => Err(format!(
            "fleet policy kind: unknown value {}",
            p.policy_kind
        )),
    }
}

/// The report of an episode; `fleets[f]`/`versions[f]` name who flew slot `f` with which
/// policy version, `committed[f]` the transitions its learner took.
pub fn report(
    rec: &EpisodeRecord,
    episode_id: &str,
    fleets: &[String],
    versions: &[u64],
    committed: &[u64],
) -> v1::EpisodeReport {
    v1::EpisodeReport {
        episode_id: episode_id.to_string(),
        seed: rec.seed,
        episode: rec.episode,
        steps: rec.steps,
        fleets: rec
            .fleets
            .iter()
            .enumerate()
            .map(|(f, fl)| v1::FleetReport {
                fleet: fleets.get(f).cloned().unwrap_or_default(),
                policy_version: versions.get(f).copied().unwrap_or(0),
                aircraft: fl.aircraft,
                successes: fl.successes,
                nmac_losses: fl.nmac_losses,
                truncated: fl.truncated,
                reward_sum: fl.reward_sum,
                aircraft_steps: fl.aircraft_steps,
                mission_time_sum_s: fl.mission_time_sum_s,
                reward_terms: vec![
                    fl.reward_terms.los,
                    fl.reward_terms.speed,
                    fl.reward_terms.action,
                    fl.reward_terms.mission,
                    fl.reward_terms.time,
                ],
            })
            .collect(),
        nmac_pairs: rec.nmac_pairs.clone(),
        nmac_bottlenecks: rec.nmac_bottlenecks.clone(),
        nmac_total: rec.nmac_total,
        nmac_events: rec
            .nmac_events
            .iter()
            .map(|e| v1::NmacEvent {
                t_s: e.t_s,
                fleet_a: e.fleets.0 as u32,
                fleet_b: e.fleets.1 as u32,
                distance_m: e.d_min_m,
                bottleneck: e.bottleneck.map_or(-1, |b| b as i32),
                x: e.midpoint.x,
                y: e.midpoint.y,
                aircraft_a: e.aircraft.0 as u32,
                aircraft_b: e.aircraft.1 as u32,
            })
            .collect(),
        committed: committed.to_vec(),
    }
}

/// Why a report does not fit the scenario.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("episode report: {0}")]
pub struct ReportError(pub String);

/// The episode record a report describes, checked against a scenario with `fleets` fleets,
/// `pairs` fleet pairs and `bottlenecks` bottlenecks.
pub fn record(
    r: &v1::EpisodeReport,
    fleets: usize,
    pairs: usize,
    bottlenecks: usize,
) -> Result<EpisodeRecord, ReportError> {
    let bad = |m: String| Err(ReportError(m));
    if r.fleets.len() != fleets {
        return bad(format!("{} fleets, scenario has {fleets}", r.fleets.len()));
    }
    if r.nmac_pairs.len() != pairs || r.nmac_bottlenecks.len() != bottlenecks {
        return bad(format!(
            "nmac_pairs/nmac_bottlenecks have {}/{} entries, expected {pairs}/{bottlenecks}",
            r.nmac_pairs.len(),
            r.nmac_bottlenecks.len()
        ));
    }
    let mut fl = Vec::with_capacity(fleets);
    for f in &r.fleets {
        if f.reward_terms.len() != 5 {
            return bad(format!("fleet {}: reward_terms needs 5 values", f.fleet));
        }
        let t = &f.reward_terms;
        if !t
            .iter()
            .chain([&f.reward_sum, &f.mission_time_sum_s])
            .all(|x| x.is_finite())
        {
            return bad(format!("fleet {}: non-finite reward or time", f.fleet));
        }
        fl.push(FleetEpisode {
            aircraft: f.aircraft,
            successes: f.successes,
            nmac_losses: f.nmac_losses,
            truncated: f.truncated,
            reward_sum: f.reward_sum,
            reward_terms: RewardTerms {
                los: t[0],
                speed: t[1],
                action: t[2],
                mission: t[3],
                time: t[4],
            },
            aircraft_steps: f.aircraft_steps,
            mission_time_sum_s: f.mission_time_sum_s,
        });
    }
    let mut events = Vec::with_capacity(r.nmac_events.len());
    for e in &r.nmac_events {
        if ![e.t_s, e.distance_m, e.x, e.y]
            .iter()
            .all(|v| v.is_finite())
            || e.distance_m < 0.0
        {
            return bad(format!(
                "NMAC event at t = {} s: time, distance and position must be finite, distance >= 0",
                e.t_s
            ));
        }
        if e.fleet_a as usize >= fleets || e.fleet_b as usize >= fleets {
            return bad(format!(
                "NMAC event names fleet {}/{}",
                e.fleet_a, e.fleet_b
            ));
        }
        events.push(NmacEvent {
            t_s: e.t_s,
            aircraft: (e.aircraft_a as usize, e.aircraft_b as usize),
            fleets: (e.fleet_a as usize, e.fleet_b as usize),
            d_min_m: e.distance_m,
            bottleneck: usize::try_from(e.bottleneck)
                .ok()
                .filter(|&b| b < bottlenecks),
            midpoint: Vec2 { x: e.x, y: e.y },
        });
    }
    Ok(EpisodeRecord {
        episode: r.episode,
        seed: r.seed,
        steps: r.steps,
        fleets: fl,
        nmac_pairs: r.nmac_pairs.clone(),
        nmac_bottlenecks: r.nmac_bottlenecks.clone(),
        nmac_total: r.nmac_total,
        nmac_events: events,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode() -> Transitions {
        let mut t = Transitions::default();
        for f in 0..3u32 {
            for k in 0..400usize {
                let x = [k as f32 / 400.0; FEATURES];
                t.push(
                    f,
                    &[f as f32, k as f32 / 400.0, 0.5, -0.5],
                    &vec![x; k % 3],
                    (k % 3) as u8,
                    -1.0,
                    0.25,
                    -0.01 * k as f32,
                );
            }
        }
        t
    }

    fn decode_all(cs: Vec<v1::TrajectoryChunk>) -> Result<Transitions, WireError> {
        let mut t = Transitions::default();
        for c in cs {
            append_chunk(&mut t, c.features, c.transitions.unwrap_or_default())?;
        }
        Ok(t)
    }

    #[test]
    fn chunks_round_trip_to_the_same_transitions() {
        let t = episode();
        let cs = chunks("A", "e1", 7, &t);
        assert_eq!(cs.len(), 3); // 1,200 transitions in chunks of 512
        assert!(cs.iter().rev().skip(1).all(|c| !c.last) && cs[2].last);
        assert_eq!(cs.iter().map(|c| c.seq).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(decode_all(cs).unwrap(), t);
        let empty = chunks("A", "e2", 0, &Transitions::default());
        assert!(empty.len() == 1 && empty[0].last);
    }

    #[test]
    fn each_kind_of_bad_column_is_refused() {
        let base: v1::Transitions = episode().slice(0..400).into();
        let dec =
            |f: u32, t: &v1::Transitions| append_chunk(&mut Transitions::default(), f, t.clone());
        assert!(matches!(
            dec(5, &base),
            Err(WireError::Features { got: 5, want: 4 })
        ));
        let mut t = base.clone();
        t.own.pop();
        assert!(matches!(
            dec(4, &t),
            Err(WireError::Length {
                column: "transitions.own",
                ..
            })
        ));
        let mut t = base.clone();
        t.reward[3] = f32::NAN;
        assert!(matches!(
            dec(4, &t),
            Err(WireError::NotFinite {
                column: "transitions.reward",
                index: 3,
                ..
            })
        ));
        let mut t = base.clone();
        t.intruders[0] = f32::INFINITY;
        assert!(matches!(
            dec(4, &t),
            Err(WireError::NotFinite {
                column: "transitions.intruders",
                ..
            })
        ));
        let mut t = base.clone();
        t.actions[1] = 3;
        assert!(matches!(
            dec(4, &t),
            Err(WireError::Action { index: 1, value: 3 })
        ));
        let mut t = base.clone();
        t.intruder_counts[2] += 1;
        assert!(matches!(
            dec(4, &t),
            Err(WireError::Length {
                column: "transitions.intruders",
                ..
            })
        ));
        let mut t = base.clone();
        t.flight[5] = 1;
        t.flight[6] = 0;
        assert!(matches!(
            dec(4, &t),
            Err(WireError::FlightOrder {
                index: 6,
                value: 0,
                previous: 1
            })
        ));
        let mut t = base.clone();
        t.intruder_counts[0] = 1_000_000;
        assert!(matches!(dec(4, &t), Err(WireError::Intruders { .. })));
        // Finite but out of range: the episode that once made a policy NaN.
        for (column, index, value) in [
            ("transitions.reward", 7, 3e38),
            ("transitions.own", 1, -1e9),
            ("transitions.intruders", 2, 65.0),
            ("transitions.logp", 4, 0.5),
            ("transitions.logp", 5, -81.0),
            ("transitions.value", 6, 2e4),
        ] {
            let mut t = base.clone();
            match column {
                "transitions.reward" => t.reward[index] = value,
                "transitions.own" => t.own[index] = value,
                "transitions.intruders" => t.intruders[index] = value,
                "transitions.logp" => t.logp[index] = value,
                _ => t.value[index] = value,
            }
            match dec(4, &t) {
                Err(WireError::Range {
                    column: c,
                    index: i,
                    ..
                }) => {
                    assert_eq!((c, i), (column, index))
                }
                other => panic!("{column}[{index}] = {value}: {other:?}"),
            }
        }
        // The message names the column, the index and the value as written.
        let mut t = base.clone();
        t.reward[7] = 3e38;
        let msg = dec(4, &t).unwrap_err().to_string();
        assert_eq!(msg, "transitions.reward[7] = 3e38 is outside [-100, 100]");
        // The bounds themselves are inside.
        let mut t = base;
        t.reward[0] = REWARD_RANGE.0;
        t.logp[0] = LOGP_RANGE.0;
        t.logp[1] = 0.0;
        t.own[0] = FEATURE_RANGE.1;
        assert!(dec(4, &t).is_ok());
    }

    #[test]
    fn an_act_step_is_checked_like_transitions_and_errors_name_the_step_field() {
        let step = v1::ActStep {
            handle: 0,
            step: 0,
            features: 4,
            own: vec![0.1; 8],
            intruder_counts: vec![1, 0],
            intruders: vec![0.2; 4],
            aircraft: vec![0, 1],
        };
        let rows = act_rows(&step, 16).unwrap();
        assert_eq!(
            (rows.len(), rows.intruders.len(), rows.counts.clone()),
            (2, 1, vec![1, 0])
        );
        let bad = |f: &dyn Fn(&mut v1::ActStep)| {
            let mut s = step.clone();
            f(&mut s);
            act_rows(&s, 16).unwrap_err().to_string()
        };
        assert_eq!(
            bad(&|s| s.own[5] = 65.0),
            "step.own[5] = 65 is outside [-64, 64]"
        );
        assert_eq!(
            bad(&|s| s.intruders[1] = f32::NAN),
            "step.intruders[1] is not finite (NaN)"
        );
        assert_eq!(
            bad(&|s| s.own.pop().map(drop).unwrap_or(())),
            "step.own: 7 values, expected 8"
        );
        assert_eq!(
            bad(&|s| s.intruder_counts[1] = 1),
            "step.intruders: 4 values, expected 8"
        );
        assert!(bad(&|s| s.intruder_counts[0] = 300).starts_with("step.intruder_counts[0] = 300"));
        assert!(bad(&|s| s.features = 5).starts_with("features: got 5"));
        assert!(
            bad(&|s| {
                s.intruder_counts.clear();
                s.own.clear();
                s.intruders.clear();
            })
            .contains("0 rows")
        );
        let mut s = step.clone();
        s.intruder_counts = vec![0; 17];
        s.own = vec![0.0; 17 * 4];
        s.intruders.clear();
        assert!(
            act_rows(&s, 16)
                .unwrap_err()
                .to_string()
                .contains("17 rows; 1 to 16")
        );
    }

    #[test]
    fn real_rollouts_pass_every_wire_check() {
        use skysep_sim::model::{NetSpec, random_weights, to_safetensors};
        use skysep_sim::policy::{ActionMode, Policy, Ppoa2cPolicy, Ppoa2cWeights};
        use std::sync::Arc;
        // The built-in layout, and the one ./run.sh trains on (follower and pending-follower
        // slots, whose distances reach farther than the front intruders').
        let pending = include_str!("../../docs/experiments/frisco-follower-pending.toml");
        for sc in [
            skysep_sim::Scenario::frisco(),
            skysep_sim::Scenario::from_toml_str(pending, "pending").unwrap(),
        ] {
            let sc = Arc::new(sc);
            let cfgs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
            let mut env = skysep_sim::Env::new(Arc::clone(&sc), cfgs);
            let mut runner = skysep_sim::rollout::Runner::default();
            for e in 0..12u64 {
                let bytes = to_safetensors(&random_weights(NetSpec::default(), e), 0).unwrap();
                let w = Arc::new(Ppoa2cWeights::from_safetensors(&bytes).unwrap());
                let mode = if e % 2 == 0 {
                    ActionMode::Sample
                } else {
                    ActionMode::Greedy
                };
                let mut ps: Vec<Box<dyn Policy>> = (0..2)
                    .map(|_| Box::new(Ppoa2cPolicy::new(Arc::clone(&w), mode)) as Box<dyn Policy>)
                    .collect();
                let seed = skysep_sim::seed::train_episode(0, e);
                let (_, out) = runner.run_recording(&mut env, &mut ps, &[true, true], e, seed);
                for t in &out {
                    assert!(!t.is_empty());
                    let back = decode_all(chunks("A", "e", 0, t))
                        .unwrap_or_else(|err| panic!("{}: episode {e}: {err}", sc.name));
                    assert_eq!(&back, t);
                }
            }
        }
    }

    #[test]
    fn a_chunk_whose_flights_go_back_is_refused() {
        let t = episode();
        let mut acc = Transitions::default();
        append_chunk(&mut acc, 4, t.slice(800..900).into()).unwrap();
        let before = acc.clone();
        let e = append_chunk(&mut acc, 4, t.slice(0..10).into()).unwrap_err();
        assert!(matches!(
            e,
            WireError::FlightOrder {
                index: 0,
                value: 0,
                previous: 2
            }
        ));
        assert_eq!(acc, before, "a refused chunk changes nothing");
    }

    #[test]
    fn policy_kinds_round_trip_and_older_peers_string_still_reads() {
        for k in [
            PolicyKind::Random,
            PolicyKind::RuleBased,
            PolicyKind::Ppoa2c,
        ] {
            let p = v1::FleetPolicy {
                policy_kind: v1::PolicyKind::from(k).into(),
                ..Default::default()
            };
            assert_eq!(policy_kind(&p), Ok(k));
            let old = v1::FleetPolicy {
                kind: k.as_str().into(),
                ..Default::default()
            };
            assert_eq!(policy_kind(&old), Ok(k));
        }
        let bad = v1::FleetPolicy {
            policy_kind: 99,
            ..Default::default()
        };
        assert!(policy_kind(&bad).unwrap_err().contains("99"));
        assert!(policy_kind(&v1::FleetPolicy::default()).is_err());
    }

    #[test]
    fn reports_round_trip_to_the_same_record() {
        use skysep_sim::policy::{Policy, RandomPolicy};
        let sc = std::sync::Arc::new(skysep_sim::Scenario::frisco());
        let cfgs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        let mut env = skysep_sim::Env::new(std::sync::Arc::clone(&sc), cfgs);
        let mut ps: Vec<Box<dyn Policy>> = vec![
            Box::new(RandomPolicy::new(0)),
            Box::new(RandomPolicy::new(1)),
        ];
        let rec = skysep_sim::rollout::Runner::default().run(&mut env, &mut ps, 3, 42);
        assert!(rec.nmac_total > 0);
        let names = vec!["A".to_string(), "B".to_string()];
        let r = report(&rec, "e", &names, &[1, 2], &[0, 0]);
        let back = record(&r, 2, 3, 3).unwrap();
        assert_eq!(back, rec);
        assert!(record(&r, 3, 6, 3).is_err());
        // A value the journal could not write back exactly is refused at the door.
        for bad in [f64::NAN, f64::INFINITY, -1.0] {
            let mut r = r.clone();
            r.nmac_events[0].distance_m = bad;
            assert!(record(&r, 2, 3, 3).unwrap_err().0.contains("NMAC event"));
        }
        let mut r = r;
        r.nmac_events[0].x = f64::NAN;
        assert!(record(&r, 2, 3, 3).is_err());
    }
}
