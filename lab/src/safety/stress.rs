//! `skysep safety stress`: the most likely distinct failures of a policy combination, from
//! the NMAC episodes a rare-event run's fitted proposal found (docs/safety.md#stress-testing).
//!
//! This is stress testing by the cross-entropy method over the episode's draws (as Adaptive
//! Stress Testing searches a simulator's disturbances, here with the proposal of
//! [`super::rare`] as the search). A failure's **mode** is where and between whom its first
//! NMAC happened: the bottleneck, and the two aircraft's launch groups and launch slots. A
//! mode's probability per nominal episode is estimated by its episodes' likelihood ratios,
//! `Σ w / M` over the `M` episodes of the estimate, which ranks the modes.
//!
//! Every draw of a scenario has the same nominal log-likelihood (launch slots and winds are
//! uniform), so it is listed but does not rank: what makes one failure likelier than another
//! is how many draws lead to it, which the mode's probability counts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use serde::Serialize;
use skysep_sim::Scenario;
use skysep_sim::draws::groups;

use super::proposal::Proposal;
use super::rare::{Failure, RareSummary};

/// `skysep safety stress`.
#[derive(Args, Debug, Clone)]
pub struct StressArgs {
    /// A `skysep safety rare` run directory (its failures.jsonl and rare.json).
    #[arg(long, value_name = "DIR")]
    pub run: PathBuf,
    /// Distinct failures to return.
    #[arg(long, default_value_t = 5)]
    pub top: usize,
    /// Write replays (HTML, GIF) and BlueSky `.scn` files of the top failures.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub replays: bool,
    /// Draw each replay as a GIF too (3–5 MB each on Frisco), shown on the page.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub gif: bool,
    /// Output directory (default: RUN/stress).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// One side of a mode: an aircraft's launch group and slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub struct Launch {
    /// Launch group (fleets in order, each fleet's routes in its order).
    pub group: usize,
    /// Launch slot.
    pub slot: u32,
}

/// What makes two failures the same: their first NMAC's bottleneck and its two aircraft's
/// launches (the lesser first).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct ModeKey {
    bottleneck: String,
    launches: (Launch, Launch),
}

/// A mode's episodes so far: their weights' sum and sum of squares, their count, and the
/// first's index in failures.jsonl (its representative).
struct ModeSums {
    w: f64,
    w2: f64,
    episodes: u64,
    first: usize,
}

/// A distinct failure: a mode, its estimated probability and its representative episode.
#[derive(Debug, Clone, Serialize)]
pub struct Mode {
    /// Rank, 1 the likeliest.
    pub rank: usize,
    /// Bottleneck of the first NMAC (`none`).
    pub bottleneck: String,
    /// The two aircraft of the first NMAC, by launch.
    pub launches: (Launch, Launch),
    /// Their routes' names.
    pub routes: (String, String),
    /// Estimated probability per nominal episode of a first NMAC in this mode.
    pub per_episode: f64,
    /// Its standard error.
    pub se: f64,
    /// Episodes of the estimate in this mode.
    pub episodes: u64,
    /// The representative: index in failures.jsonl (`skysep replay --run RUN --failure K`).
    pub failure: u64,
    /// Its seed.
    pub seed: u64,
    /// Its draws' nominal log-likelihood.
    pub log_likelihood: f64,
    /// Decision step of its first NMAC.
    pub nmac_step: u32,
    /// First decision step at which its two aircraft were within d_LoWC (loss of well
    /// clear), if the replay was made.
    pub lowc_step: Option<u32>,
    /// Files written for it.
    pub files: Vec<PathBuf>,
}

/// The launch (group and slot) of aircraft `i` of an episode with `f`'s draws.
fn launch(sc: &Scenario, f: &Failure, i: usize) -> Option<Launch> {
    let mut start = 0;
    for (g, gr) in groups(sc).iter().enumerate() {
        let n = gr.aircraft as usize;
        if i < start + n {
            let slot = *f.draws.slots.get(g)?.get(i - start)?;
            return Some(Launch { group: g, slot });
        }
        start += n;
    }
    None
}

/// `skysep safety stress`: the top distinct failures, `stress.md` and `stress.json`.
pub fn run_stress(args: &StressArgs) -> anyhow::Result<(Vec<Mode>, PathBuf)> {
    if args.top == 0 {
        bail!("--top: must be at least 1");
    }
    let summary: RareSummary = super::rare::load(&args.run)?;
    let scp = args.run.join("scenario.toml");
    let text = std::fs::read_to_string(&scp)
        .with_context(|| format!("--run: cannot read {}", scp.display()))?;
    let sc = Scenario::from_toml_str(&text, &scp.display().to_string())?;
    let failures = super::rare::failures(&args.run)?;
    if failures.is_empty() {
        bail!(
            "--run: {} lists no NMAC episode: the estimate found no failure to rank",
            args.run.join("failures.jsonl").display()
        );
    }
    let nominal = Proposal::nominal(&sc, 1, 1.0);
    let m = summary.episodes as f64;
    let mut modes: BTreeMap<ModeKey, ModeSums> = BTreeMap::new();
    for (k, f) in failures.iter().enumerate() {
        let (a, b) = f.first_aircraft;
        let (Some(la), Some(lb)) = (launch(&sc, f, a), launch(&sc, f, b)) else {
            bail!("--run: failure {k} names aircraft the scenario's launch groups do not have");
        };
        let key = ModeKey {
            bottleneck: f.first_bottleneck.clone(),
            launches: (la.min(lb), la.max(lb)),
        };
        let e = modes.entry(key).or_insert(ModeSums {
            w: 0.0,
            w2: 0.0,
            episodes: 0,
            first: k,
        });
        e.w += f.weight;
        e.w2 += f.weight * f.weight;
        e.episodes += 1;
    }
    let mut ranked: Vec<_> = modes.into_iter().collect();
    ranked.sort_by(|x, y| y.1.w.total_cmp(&x.1.w).then(x.0.cmp(&y.0)));
    let out = args.out.clone().unwrap_or_else(|| args.run.join("stress"));
    std::fs::create_dir_all(&out).with_context(|| format!("--out: creating {}", out.display()))?;
    let gs = groups(&sc);
    let route_name = |l: &Launch| {
        gs.get(l.group)
            .and_then(|g| sc.routes.get(g.route))
            .map_or_else(|| "?".to_string(), |r| r.name.clone())
    };
    let mut top = Vec::new();
    for (rank, (key, sums)) in ranked.into_iter().take(args.top).enumerate() {
        let (la, lb) = key.launches;
        let f = &failures[sums.first];
        let p = sums.w / m;
        let se = ((sums.w2 / m - p * p).max(0.0) / m).sqrt();
        let mut mode = Mode {
            rank: rank + 1,
            bottleneck: key.bottleneck,
            routes: (route_name(&la), route_name(&lb)),
            launches: (la, lb),
            per_episode: p,
            se,
            episodes: sums.episodes,
            failure: sums.first as u64,
            seed: f.seed,
            log_likelihood: nominal.nominal_log_likelihood(&f.draws),
            nmac_step: (f.first_t_s / sc.timing.dt_s).floor() as u32,
            lowc_step: None,
            files: Vec::new(),
        };
        if args.replays {
            replay(&args.run, &sc, &out, args.gif, &mut mode)?;
        }
        top.push(mode);
    }
    std::fs::write(out.join("stress.json"), serde_json::to_vec_pretty(&top)?)
        .with_context(|| format!("writing {}/stress.json", out.display()))?;
    std::fs::write(out.join("stress.md"), table(&summary, &top))
        .with_context(|| format!("writing {}/stress.md", out.display()))?;
    Ok((top, out))
}

/// Re-flies `mode`'s representative (checked against its listing) and writes its replay (with
/// `gif`, as a GIF too) and `.scn` into `out/rank<k>/`.
fn replay(run: &Path, sc: &Scenario, out: &Path, gif: bool, mode: &mut Mode) -> anyhow::Result<()> {
    let r = crate::replay::replay_failure(run, mode.failure)?;
    let dir = out.join(format!("rank{}", mode.rank));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let html = dir.join("replay.html");
    std::fs::write(&html, crate::replay::html(&r)?)?;
    mode.files = vec![html];
    if gif {
        let path = dir.join("replay.gif");
        crate::replay::draw_gif(&r, 3, &path)?;
        mode.files.push(path);
    }
    let scn = dir.join("episode.scn");
    let opts = crate::bluesky::ExportOptions::default();
    std::fs::write(
        &scn,
        crate::bluesky::scenario_file(&r.scenario, &r.track, &opts),
    )?;
    if let Some(e) = r.track.nmacs.first() {
        let (a, b) = e.aircraft;
        let lowc2 = sc.separation.lowc_m * sc.separation.lowc_m;
        mode.lowc_step = r.track.frames.iter().find_map(|fr| {
            let pa = fr.aircraft.iter().find(|p| p.id == a)?;
            let pb = fr.aircraft.iter().find(|p| p.id == b)?;
            ((pa.x - pb.x).powi(2) + (pa.y - pb.y).powi(2) < lowc2).then_some(fr.step)
        });
    }
    mode.files.push(scn);
    Ok(())
}

/// The top failures as Markdown.
pub fn table(s: &RareSummary, top: &[Mode]) -> String {
    use super::interval::sci;
    let mut t = format!(
        "# Most likely failures: {} on {} at {}×\n\nFrom {} NMAC episodes among {} of the fitted proposal; a mode is the first NMAC's bottleneck and its two aircraft's launch (group/slot). Every draw's nominal log-likelihood is the same here, so modes rank by their estimated probability.\n\n",
        s.policies.join(" + "),
        s.scenario,
        s.traffic,
        s.nmac_episodes,
        s.episodes
    );
    t.push_str("| rank | bottleneck | aircraft (route, slot) | P per episode | ± s.e. | episodes | log-likelihood | LoWC step | NMAC step | files | re-fly |\n|---:|---|---|---:|---:|---:|---:|---:|---:|---|---|\n");
    for m in top {
        let (a, b) = &m.launches;
        t.push_str(&format!(
            "| {} | {} | {} {} / {} {} | {} | {} | {} | {:.2} | {} | {} | {} | `skysep replay --run RUN --failure {}` |\n",
            m.rank,
            m.bottleneck,
            m.routes.0,
            a.slot,
            m.routes.1,
            b.slot,
            sci(m.per_episode),
            sci(m.se),
            m.episodes,
            m.log_likelihood,
            m.lowc_step.map_or_else(|| "–".into(), |x| x.to_string()),
            m.nmac_step,
            links(m),
            m.failure
        ));
    }
    for m in top {
        let gif = m.files.iter().any(|f| f.ends_with("replay.gif"));
        if gif {
            t.push_str(&format!(
                "\n## {}. {} between {} slot {} and {} slot {}\n\n![rank {}](rank{}/replay.gif)\n",
                m.rank,
                m.bottleneck,
                m.routes.0,
                m.launches.0.slot,
                m.routes.1,
                m.launches.1.slot,
                m.rank,
                m.rank
            ));
        }
    }
    t
}

/// Links to a mode's files, relative to the page.
fn links(m: &Mode) -> String {
    let v: Vec<String> = m
        .files
        .iter()
        .filter_map(|f| f.file_name()?.to_str())
        .map(|name| format!("[{name}](rank{}/{name})", m.rank))
        .collect();
    if v.is_empty() {
        "–".into()
    } else {
        v.join(" · ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: super::super::rare::RareArgs,
    }

    #[test]
    fn the_top_failures_are_distinct_ranked_and_replay_from_their_draws() {
        let root = tempfile::tempdir().unwrap();
        let run = root.path().join("rare");
        let out = run.display().to_string();
        let a = Cli::parse_from([
            "t",
            "--a",
            "random:X",
            "--stage-episodes",
            "200",
            "--max-stages",
            "2",
            "--episodes",
            "400",
            "--threads",
            "2",
            "--out",
            &out,
        ])
        .args;
        super::super::rare::run_rare(&a).unwrap();
        let (top, dir) = run_stress(&StressArgs {
            run: run.clone(),
            top: 3,
            replays: true,
            gif: true,
            out: None,
        })
        .unwrap();
        assert_eq!(top.len(), 3);
        assert!(top.windows(2).all(|w| w[0].per_episode >= w[1].per_episode));
        let keys: std::collections::BTreeSet<_> = top
            .iter()
            .map(|m| (m.bottleneck.clone(), m.launches))
            .collect();
        assert_eq!(keys.len(), 3, "modes repeat");
        for m in &top {
            assert!(m.log_likelihood.is_finite() && m.log_likelihood < 0.0);
            if let Some(l) = m.lowc_step {
                assert!(l <= m.nmac_step, "{l} > {}", m.nmac_step);
            }
            assert_eq!(m.files.len(), 3);
            let gif = std::fs::read(&m.files[1]).unwrap();
            assert!(gif.starts_with(b"GIF89a"));
            let scn = std::fs::read_to_string(&m.files[2]).unwrap();
            assert!(scn.contains("CRE"), "{scn}");
        }
        let page = std::fs::read_to_string(dir.join("stress.md")).unwrap();
        for m in &top {
            let gif = format!("](rank{}/replay.gif)", m.rank);
            assert!(
                page.contains(&gif),
                "rank {} is not on the page: {page}",
                m.rank
            );
        }
        // A listing that does not match what its draws fly is refused.
        let path = run.join("failures.jsonl");
        let text = std::fs::read_to_string(&path).unwrap();
        let mut f: Failure = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        f.nmacs += 1;
        let rest: Vec<&str> = text.lines().skip(1).collect();
        std::fs::write(
            &path,
            format!(
                "{}\n{}\n",
                serde_json::to_string(&f).unwrap(),
                rest.join("\n")
            ),
        )
        .unwrap();
        let e = crate::replay::replay_failure(&run, 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("--failure 0") && e.contains("changed"), "{e}");
    }
}
