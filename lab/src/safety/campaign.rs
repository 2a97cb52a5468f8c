//! The plain Monte-Carlo campaign behind `skysep safety run`: episodes `0..N` of one policy
//! combination (episode `i` flies seed `seed::eval_episode(seed, i)`, as `skysep eval`'s
//! do) on every core, counted into a [`Tally`] in episode order, so memory stays constant
//! and the counts are the same on any number of threads.
//!
//! The run directory holds the campaign's identity (`campaign.json`), its progress
//! (`state.json`, replaced atomically every few seconds after the files it points into are
//! synced), every NMAC episode's seed (`nmac-episodes.csv`) and the full records of the
//! first `keep_failures` of them (`failures.jsonl`, what `skysep replay --run DIR --seed S`
//! re-flies and checks). A run killed at any point resumes from its last state: the two
//! files are cut back to the lengths the state recorded, so no episode is counted twice.

use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, mpsc};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use skysep_sim::Scenario;
use skysep_sim::batch::Lanes;
use skysep_sim::metrics::EpisodeRecord;
use skysep_sim::policy::{ActionMode, PolicySpec, RuleParams};
use skysep_sim::setup::EpisodeSetup;

use super::tally::{Estimate, Tally};
use crate::eval::Progress;

/// Episodes a worker runs per task (at least; four batches of lanes where it batches).
const CHUNK: u64 = 64;
/// How far ahead of the merged prefix workers may run, in chunks per thread: bounds the
/// records held waiting for a slower chunk.
const AHEAD_PER_THREAD: u64 = 4;

/// Everything that fixes a campaign's episodes: a run directory holds one campaign, which
/// more episodes may extend but nothing else may change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identity {
    /// The scenario flown (traffic multiple and disturbances applied), as TOML.
    pub scenario_toml: String,
    /// Each company's policy spec, by fleet name.
    pub policies: BTreeMap<String, String>,
    /// CRC-32 and length of each learned policy's weights file, by fleet name.
    pub weights: BTreeMap<String, String>,
    /// `greedy` or `sample`.
    pub ppoa2c_actions: String,
    /// Rule-based thresholds.
    pub rule_params: RuleParams,
    /// Base seed.
    pub seed: u64,
    /// The scenario file's traffic times this.
    pub traffic: u32,
}

/// What a campaign runs.
pub struct Plan {
    /// How every episode is set up.
    pub setup: EpisodeSetup,
    /// Each company's policy, in scenario order.
    pub policies: Vec<PolicySpec>,
    /// Total episodes wanted (a resumed campaign runs the ones it lacks).
    pub episodes: u64,
    /// Worker threads.
    pub threads: usize,
    /// Episodes each thread flies side by side, its learned fleets decided in one forward
    /// (1: each episode alone); the counts do not depend on it.
    pub lanes: usize,
    /// Full records kept of the first this many NMAC episodes.
    pub keep_failures: u64,
    /// The interval level.
    pub confidence: f64,
    /// How often the state is saved while it runs.
    pub state_every: Duration,
    /// What fixes its episodes.
    pub identity: Identity,
}

/// A campaign's progress as `state.json` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Episodes `0..episodes_done` are in the tally.
    pub episodes_done: u64,
    /// Their counts.
    pub tally: Tally,
    /// Length of `nmac-episodes.csv` that belongs to them.
    pub nmac_csv_bytes: u64,
    /// Length of `failures.jsonl` that belongs to them.
    pub failures_bytes: u64,
    /// Full records kept so far.
    pub failures_kept: u64,
    /// Seconds spent running, over all sessions.
    pub wall_s: f64,
}

/// What a finished (or extended) campaign reports.
pub struct Outcome {
    /// Its directory.
    pub dir: PathBuf,
    /// The final state.
    pub state: State,
    /// Its estimate.
    pub estimate: Estimate,
    /// Episodes run by this call (0 when the directory had them all).
    pub ran: u64,
    /// Seconds this call ran.
    pub ran_s: f64,
    /// Whether it resumed an earlier call's campaign.
    pub resumed: bool,
}

/// The files a campaign appends to, and when its state was last written.
struct Files {
    csv: std::fs::File,
    failures: std::fs::File,
    last_state: Instant,
    every: Duration,
}

impl Files {
    /// Counts one episode (the next in order) and lists it if it had an NMAC.
    fn record(
        &mut self,
        r: &EpisodeRecord,
        state: &mut State,
        sc: &Scenario,
        keep: u64,
    ) -> anyhow::Result<()> {
        state.tally.add(r);
        state.episodes_done = r.episode + 1;
        if r.nmac_total > 0 {
            let line = csv_line(r, sc);
            self.csv.write_all(line.as_bytes())?;
            state.nmac_csv_bytes += line.len() as u64;
            if state.failures_kept < keep {
                let mut line = serde_json::to_vec(r)?;
                line.push(b'\n');
                self.failures.write_all(&line)?;
                state.failures_bytes += line.len() as u64;
                state.failures_kept += 1;
            }
        }
        Ok(())
    }

    /// Writes the state (after syncing what it points into) if it is due or `last`.
    fn checkpoint(&mut self, dir: &Path, state: &State, last: bool) -> anyhow::Result<()> {
        if !last && self.last_state.elapsed() < self.every {
            return Ok(());
        }
        self.csv.sync_data()?;
        self.failures.sync_data()?;
        write_state(dir, state)?;
        self.last_state = Instant::now();
        Ok(())
    }
}

/// How often the running estimate beside the progress is refreshed.
const NOTE_EVERY: Duration = Duration::from_secs(1);

/// Header of `nmac-episodes.csv`.
const CSV_HEADER: &str = "episode,seed,nmacs,first_nmac_t_s,pairs,bottlenecks\n";

/// Runs (or resumes, or extends) the campaign `plan` in `dir`.
pub fn run(plan: &Plan, dir: &Path, progress_label: &str) -> anyhow::Result<Outcome> {
    std::fs::create_dir_all(dir).with_context(|| format!("--out: creating {}", dir.display()))?;
    let sc = Arc::clone(&plan.setup.scenario);
    let (mut state, resumed) = open(plan, dir, &sc)?;
    let mut files = Files {
        csv: reopen(&dir.join("nmac-episodes.csv"), state.nmac_csv_bytes)?,
        failures: reopen(&dir.join("failures.jsonl"), state.failures_bytes)?,
        last_state: Instant::now(),
        every: plan.state_every,
    };
    if state.nmac_csv_bytes == 0 {
        files.csv.write_all(CSV_HEADER.as_bytes())?;
        state.nmac_csv_bytes = CSV_HEADER.len() as u64;
    }
    let start_ep = state.episodes_done;
    let todo = plan.episodes.saturating_sub(start_ep);
    let started = Instant::now();
    let wall_before = state.wall_s;
    if todo > 0 {
        let progress = Progress::new(progress_label, todo);
        let mut failed: Option<anyhow::Error> = None;
        let stop = AtomicBool::new(false);
        let mut last_note = Instant::now();
        drive(plan, start_ep, &stop, &mut |r, last| {
            let res = match r {
                Some(r) => files.record(r, &mut state, &sc, plan.keep_failures),
                None => {
                    state.wall_s = wall_before + started.elapsed().as_secs_f64();
                    if last_note.elapsed() >= NOTE_EVERY
                        && let Ok(e) = Estimate::of(&state.tally, &sc, plan.confidence)
                    {
                        progress.set_message(&running_note(&e));
                        last_note = Instant::now();
                    }
                    files.checkpoint(dir, &state, last)
                }
            };
            if r.is_some() {
                progress.inc();
            }
            if let Err(e) = res {
                stop.store(true, Ordering::Relaxed);
                failed.get_or_insert(e);
            }
        })?;
        progress.finish();
        if let Some(e) = failed {
            return Err(e.context(format!("writing the campaign in {}", dir.display())));
        }
    }
    let estimate = Estimate::of(&state.tally, &sc, plan.confidence)?;
    Ok(Outcome {
        dir: dir.to_path_buf(),
        state,
        estimate,
        ran: todo,
        ran_s: started.elapsed().as_secs_f64(),
        resumed,
    })
}

/// The running estimate a progress bar shows.
fn running_note(e: &Estimate) -> String {
    format!(
        "NMACs {} · {}/fh {}",
        e.rate.events,
        super::interval::sci(e.rate.per_flight_hour),
        super::interval::interval_cell(&e.rate.interval)
    )
}

/// The directory's state: a fresh one, or the one a matching earlier campaign left.
fn open(plan: &Plan, dir: &Path, sc: &Scenario) -> anyhow::Result<(State, bool)> {
    let id_path = dir.join("campaign.json");
    let state_path = dir.join("state.json");
    if id_path.is_file() {
        let text = std::fs::read(&id_path)
            .with_context(|| format!("--out: cannot read {}", id_path.display()))?;
        let theirs: Identity = serde_json::from_slice(&text).with_context(|| {
            format!("--out: {} is not a campaign's identity", id_path.display())
        })?;
        if let Some(what) = differs(&theirs, &plan.identity) {
            bail!(
                "--out: {} holds a campaign whose {what} differs from this one's; use another --out (a campaign can only be extended with more episodes)",
                dir.display()
            );
        }
        if state_path.is_file() {
            let text = std::fs::read(&state_path)
                .with_context(|| format!("--out: cannot read {}", state_path.display()))?;
            let state: State = serde_json::from_slice(&text).with_context(|| {
                format!("--out: {} is not a campaign state", state_path.display())
            })?;
            return Ok((state, true));
        }
    } else {
        write_atomic(&id_path, &serde_json::to_vec_pretty(&plan.identity)?)?;
    }
    Ok((
        State {
            episodes_done: 0,
            tally: Tally::for_scenario(sc),
            nmac_csv_bytes: 0,
            failures_bytes: 0,
            failures_kept: 0,
            wall_s: 0.0,
        },
        false,
    ))
}

/// The first field in which two identities differ.
fn differs(a: &Identity, b: &Identity) -> Option<&'static str> {
    if a.scenario_toml != b.scenario_toml {
        Some("scenario (layout, traffic or disturbances)")
    } else if a.policies != b.policies {
        Some("policies")
    } else if a.weights != b.weights {
        Some("weights files' contents")
    } else if a.ppoa2c_actions != b.ppoa2c_actions {
        Some("--ppo-actions")
    } else if a.rule_params != b.rule_params {
        Some("--rule-params")
    } else if a.seed != b.seed {
        Some("--seed")
    } else if a.traffic != b.traffic {
        Some("--traffic")
    } else {
        None
    }
}

/// `path` opened for appending after its first `len` bytes (anything after them came from
/// episodes past the last state, which will be run again).
fn reopen(path: &Path, len: u64) -> anyhow::Result<std::fs::File> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let have = f.metadata()?.len();
    if have < len {
        bail!(
            "{} has {have} bytes but the campaign's state counts {len}: it was changed or cut short since; start a new --out",
            path.display()
        );
    }
    f.set_len(len)?;
    f.seek(std::io::SeekFrom::Start(len))?;
    Ok(f)
}

/// Writes `bytes` to `path` through a synced temporary file renamed over it, so a kill
/// leaves the old file or the new one, never half of either.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("replacing {}", path.display()))?;
    if let Some(parent) = path.parent()
        && let Ok(d) = std::fs::File::open(parent)
    {
        let _ = d.sync_all();
    }
    Ok(())
}

fn write_state(dir: &Path, state: &State) -> anyhow::Result<()> {
    write_atomic(&dir.join("state.json"), &serde_json::to_vec(state)?)
}

/// One row of `nmac-episodes.csv`.
fn csv_line(r: &EpisodeRecord, sc: &Scenario) -> String {
    let names = skysep_sim::metrics::pair_names(sc);
    let pairs: Vec<String> = r
        .nmac_pairs
        .iter()
        .enumerate()
        .filter(|&(_, &n)| n > 0)
        .map(|(i, n)| format!("{}:{n}", names.get(i).map_or("?", String::as_str)))
        .collect();
    let bns: Vec<String> = r
        .nmac_bottlenecks
        .iter()
        .enumerate()
        .filter(|&(_, &n)| n > 0)
        .map(|(i, n)| {
            format!(
                "{}:{n}",
                sc.bottlenecks.get(i).map_or("?", |b| b.name.as_str())
            )
        })
        .collect();
    let first = r
        .nmac_events
        .iter()
        .map(|e| e.t_s)
        .fold(f64::INFINITY, f64::min);
    format!(
        "{},{},{},{first},{},{}\n",
        r.episode,
        r.seed,
        r.nmac_total,
        pairs.join(" "),
        bns.join(" ")
    )
}

/// Runs episodes `start..plan.episodes` on `plan.threads` workers and hands each record to
/// `sink(Some(record), _)` in episode order, then `sink(None, last)` after each merged
/// chunk (`last` after the final one). Workers stop early once `stop` is set.
fn drive(
    plan: &Plan,
    start: u64,
    stop: &AtomicBool,
    sink: &mut dyn FnMut(Option<&EpisodeRecord>, bool),
) -> anyhow::Result<()> {
    let end = plan.episodes;
    if start >= end {
        return Ok(());
    }
    // Whole batches of lanes per chunk, so lanes rarely idle at a chunk's end.
    let chunk = CHUNK.max(4 * plan.lanes as u64);
    let chunks = (end - start).div_ceil(chunk);
    let threads = plan.threads.max(1);
    plan.setup.build()?;
    let next = AtomicU64::new(0);
    // Chunks merged so far, and a wake-up for workers that ran too far ahead.
    let merged = (Mutex::new(0u64), Condvar::new());
    let ahead = AHEAD_PER_THREAD * threads as u64;
    let seed = plan.identity.seed;
    let lanes = plan.lanes.max(1);
    let (tx, rx) = mpsc::channel::<(u64, Vec<EpisodeRecord>)>();
    std::thread::scope(|s| {
        for _ in 0..threads {
            let tx = tx.clone();
            let (next, merged) = (&next, &merged);
            s.spawn(move || {
                let mut batch = Lanes::new(plan.setup.clone(), lanes);
                loop {
                    let c = next.fetch_add(1, Ordering::Relaxed);
                    if c >= chunks || stop.load(Ordering::Relaxed) {
                        break;
                    }
                    {
                        let (lock, cv) = merged;
                        let Ok(mut m) = lock.lock() else { break };
                        while c >= *m + ahead && !stop.load(Ordering::Relaxed) {
                            let Ok((g, _)) = cv.wait_timeout(m, Duration::from_millis(200)) else {
                                return;
                            };
                            m = g;
                        }
                    }
                    let lo = start + c * chunk;
                    let hi = (lo + chunk).min(end);
                    let mut recs = Vec::with_capacity((hi - lo) as usize);
                    let mut todo = (lo..hi).map(|i| (i, skysep_sim::seed::eval_episode(seed, i)));
                    // The set-up built above, so it builds here too.
                    if batch.run(&mut todo, &mut |r| recs.push(r)).is_err() {
                        break;
                    }
                    recs.sort_by_key(|r| r.episode);
                    if tx.send((c, recs)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut waiting: BTreeMap<u64, Vec<EpisodeRecord>> = BTreeMap::new();
        let mut want = 0u64;
        for (c, recs) in rx {
            waiting.insert(c, recs);
            while let Some(recs) = waiting.remove(&want) {
                if !stop.load(Ordering::Relaxed) {
                    for r in &recs {
                        sink(Some(r), false);
                    }
                    want += 1;
                    sink(None, want == chunks);
                } else {
                    want += 1;
                }
                let (lock, cv) = &merged;
                if let Ok(mut m) = lock.lock() {
                    *m = want;
                }
                cv.notify_all();
            }
        }
    });
    Ok(())
}

/// The identity of a campaign of `policies` (weights files digested) on `sc`.
pub fn identity(
    sc: &Scenario,
    policies: &[PolicySpec],
    mode: ActionMode,
    rule: RuleParams,
    seed: u64,
    traffic: u32,
) -> anyhow::Result<Identity> {
    let mut pol = BTreeMap::new();
    let mut weights = BTreeMap::new();
    for (f, p) in sc.fleets.iter().zip(policies) {
        pol.insert(f.name.clone(), p.to_string());
        if let Some(path) = &p.checkpoint {
            let bytes = std::fs::read(path)
                .with_context(|| format!("policy of {}: cannot read {}", f.name, path.display()))?;
            weights.insert(
                f.name.clone(),
                format!(
                    "crc32 {:08x}, {} bytes",
                    crc32fast::hash(&bytes),
                    bytes.len()
                ),
            );
        }
    }
    Ok(Identity {
        scenario_toml: sc.to_toml(),
        policies: pol,
        weights,
        ppoa2c_actions: format!("{mode:?}").to_lowercase(),
        rule_params: rule,
        seed,
        traffic,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use skysep_sim::policy::PolicySpec;

    fn plan(episodes: u64, threads: usize, seed: u64) -> Plan {
        let sc = Arc::new(Scenario::frisco());
        let policies: Vec<PolicySpec> =
            vec!["random:X".parse().unwrap(), "rule-based:Y".parse().unwrap()];
        let setup = EpisodeSetup::new(Arc::clone(&sc), RuleParams::default()).with_slots(
            &policies,
            &[None, None],
            ActionMode::Greedy,
        );
        let identity = identity(
            &sc,
            &policies,
            ActionMode::Greedy,
            RuleParams::default(),
            seed,
            1,
        )
        .unwrap();
        Plan {
            setup,
            policies,
            episodes,
            threads,
            lanes: 1 + seed as usize % 5,
            keep_failures: 5,
            confidence: 0.95,
            state_every: Duration::ZERO,
            identity,
        }
    }

    fn files(dir: &Path) -> (State, String, String) {
        let state: State =
            serde_json::from_slice(&std::fs::read(dir.join("state.json")).unwrap()).unwrap();
        let csv = std::fs::read_to_string(dir.join("nmac-episodes.csv")).unwrap();
        let fail = std::fs::read_to_string(dir.join("failures.jsonl")).unwrap();
        (state, csv, fail)
    }

    #[test]
    fn counts_are_the_same_on_one_thread_or_three_and_when_extended_in_two_calls() {
        let root = tempfile::tempdir().unwrap();
        let (one, three) = (root.path().join("one"), root.path().join("three"));
        let a = run(&plan(300, 1, 4), &one, "t").unwrap();
        assert_eq!((a.ran, a.resumed), (300, false));
        let b = run(&plan(130, 3, 4), &three, "t").unwrap();
        assert_eq!(b.state.episodes_done, 130);
        let b = run(&plan(300, 3, 4), &three, "t").unwrap();
        assert_eq!((b.ran, b.resumed), (170, true));
        let (sa, ca, fa) = files(&one);
        let (sb, cb, fb) = files(&three);
        assert_eq!(sa.tally, sb.tally);
        assert_eq!((ca, fa), (cb, fb));
        // A random company next to the rule: many NMACs, each listed with its seed.
        assert!(sa.tally.nmacs > 50, "{:?}", sa.tally);
        let csv = files(&one).1;
        let listed: Vec<&str> = csv.lines().skip(1).collect();
        assert_eq!(listed.len() as u64, sa.tally.episodes_with_nmac);
        for line in &listed {
            let mut f = line.split(',');
            let ep: u64 = f.next().unwrap().parse().unwrap();
            let seed: u64 = f.next().unwrap().parse().unwrap();
            assert_eq!(seed, skysep_sim::seed::eval_episode(4, ep));
        }
        assert_eq!(sa.failures_kept, 5);
        assert_eq!(fa_lines(&one), 5);
        // Asking for no more than it has runs nothing and changes nothing.
        let c = run(&plan(200, 2, 4), &one, "t").unwrap();
        assert_eq!((c.ran, c.state.tally.clone()), (0, sa.tally));
    }

    fn fa_lines(dir: &Path) -> usize {
        files(dir).2.lines().count()
    }

    #[test]
    fn a_campaign_resumes_from_its_last_state_whatever_was_written_after_it() {
        let root = tempfile::tempdir().unwrap();
        let (whole, cut) = (root.path().join("whole"), root.path().join("cut"));
        run(&plan(200, 2, 9), &whole, "t").unwrap();
        run(&plan(100, 2, 9), &cut, "t").unwrap();
        // What a kill -9 leaves: lines appended past the state, which the resume drops.
        for f in ["nmac-episodes.csv", "failures.jsonl"] {
            let mut h = std::fs::OpenOptions::new()
                .append(true)
                .open(cut.join(f))
                .unwrap();
            h.write_all(b"half a line").unwrap();
        }
        run(&plan(200, 1, 9), &cut, "t").unwrap();
        let (sw, cw, fw) = files(&whole);
        let (sc, cc, fc) = files(&cut);
        assert_eq!(sw.tally, sc.tally);
        assert_eq!((cw, fw), (cc, fc));
        // A file cut shorter than the state says is refused, not silently recounted.
        std::fs::write(cut.join("nmac-episodes.csv"), "episode\n").unwrap();
        let e = run(&plan(300, 1, 9), &cut, "t").err().unwrap().to_string();
        assert!(e.contains("cut short"), "{e}");
    }

    #[test]
    fn a_directory_holding_a_campaign_of_other_settings_is_refused_naming_what_differs() {
        let root = tempfile::tempdir().unwrap();
        run(&plan(10, 1, 1), root.path(), "t").unwrap();
        let e = run(&plan(10, 1, 2), root.path(), "t")
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("--seed differs"), "{e}");
        let mut p = plan(10, 1, 1);
        p.identity.policies.insert("B".into(), "random:Y".into());
        let e = run(&p, root.path(), "t").err().unwrap().to_string();
        assert!(e.contains("policies differs"), "{e}");
    }
}
