//! `skysep replay` and the episode choice it shares with `skysep export bluesky`: one episode
//! re-simulated from its seed and the policies that flew it, recorded as a
//! [`Track`], and drawn as an animated GIF and a self-contained HTML player
//! (docs/observability.md#replays).
//!
//! An evaluation episode of a run is re-simulated with the run's checkpoints and checked
//! against the run's own record of it, so a replay never shows a different episode than the
//! one the table counted.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::Args;
use plotters::prelude::*;
use skysep_sim::Scenario;
use skysep_sim::metrics::EpisodeRecord;
use skysep_sim::policy::{ActionMode, PolicySpec, RuleParams};
use skysep_sim::rollout::Runner;
use skysep_sim::setup::EpisodeSetup;
use skysep_sim::track::Track;

use crate::load::{load_toml, load_weights};
use crate::plot::{COLORS, register_font};
use crate::request::{ActionArg, FleetArgs, ScenarioArgs};

/// Which episode: one of a run's evaluation episodes, or any seed with given policies.
#[derive(Args, Debug, Clone)]
pub struct EpisodeArgs {
    /// A `skysep train` or `skysep eval` run directory: its policies, checkpoints and scenario,
    /// and its evaluation records to pick from and check against.
    #[arg(long, value_name = "DIR")]
    pub run: Option<PathBuf>,
    /// Evaluation episode index within the run (default 0).
    #[arg(long, conflicts_with_all = ["first_nmac", "seed"])]
    pub episode: Option<u64>,
    /// The run's first evaluation episode that has an NMAC.
    #[arg(long, conflicts_with = "seed")]
    pub first_nmac: bool,
    /// The run's K-th listed failure (0-based), for a `skysep safety rare` run: its episode
    /// re-flown with the launch slots and winds its proposal drew, and checked.
    #[arg(long, value_name = "K", conflicts_with_all = ["episode", "first_nmac", "seed"])]
    pub failure: Option<u64>,
    /// Episode seed: the run's evaluation episode with this seed, or (without --run) a new
    /// episode with the policies given by --a/--b/--fleet.
    #[arg(long)]
    pub seed: Option<u64>,
    /// The scenario file (the built-in Frisco layout when absent).
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Each fleet's policy.
    #[command(flatten)]
    pub fleets: FleetArgs,
    /// Rule-based thresholds as a TOML file (without --run).
    #[arg(long, value_name = "FILE")]
    pub rule_params: Option<PathBuf>,
    /// How ppoa2c policies pick actions (without --run; a run says how it evaluated).
    #[arg(long, value_enum, default_value_t = ActionArg::Greedy)]
    pub ppo_actions: ActionArg,
}

/// `skysep replay`.
#[derive(Args, Debug, Clone)]
pub struct ReplayArgs {
    /// Which episode.
    #[command(flatten)]
    pub episode: EpisodeArgs,
    /// Output directory (default: RUN/replays/ep<N>, or runs/replay/s<SEED>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// GIF frames: one every this many decision steps.
    #[arg(long, default_value_t = 3)]
    pub gif_every: u32,
    /// Skip the GIF (the HTML player and track.json only).
    #[arg(long)]
    pub no_gif: bool,
}

/// A re-simulated episode and where it came from.
pub struct Replayed {
    /// The scenario it flew in.
    pub scenario: Arc<Scenario>,
    /// Policy of each fleet.
    pub policies: Vec<PolicySpec>,
    /// Its record (checked against the run's where it came from one).
    pub record: EpisodeRecord,
    /// What happened, step by step.
    pub track: Track,
    /// Run directory and evaluation index, if it came from a run.
    pub source: Option<(PathBuf, u64)>,
}

/// The part of an evaluation's `summary.json` that says what ran.
#[derive(serde::Deserialize)]
pub struct EvalSummary {
    /// Policy spec per fleet name.
    pub policies: std::collections::BTreeMap<String, String>,
    /// `greedy` or `sample`.
    pub ppoa2c_actions: String,
    /// Base seed.
    pub seed: u64,
    /// Rule-based thresholds, where recorded.
    #[serde(default)]
    pub rule_params: Option<RuleParams>,
}

/// The evaluation directory of a run directory (a train run's `eval/`, or itself: an
/// evaluation, or a safety campaign, whose records are its NMAC episodes').
fn eval_dir(run: &Path) -> anyhow::Result<PathBuf> {
    for d in [run.join("eval"), run.to_path_buf()] {
        if d.join("summary.json").is_file()
            && (d.join("episodes.json").is_file() || d.join(FAILURES).is_file())
        {
            return Ok(d);
        }
    }
    bail!(
        "--run {}: no evaluation records (summary.json and episodes.json, or a safety campaign's {FAILURES}) there or in its eval/",
        run.display()
    )
}

/// A safety campaign's full records of its NMAC episodes (docs/safety.md#a-campaign).
const FAILURES: &str = "failures.jsonl";

/// A run's records: an evaluation's `episodes.json`, or a campaign's `failures.jsonl`.
fn run_records(eval: &Path) -> anyhow::Result<Vec<EpisodeRecord>> {
    let json = eval.join("episodes.json");
    if json.is_file() {
        return serde_json::from_slice(
            &std::fs::read(&json)
                .with_context(|| format!("--run: cannot read {}", json.display()))?,
        )
        .with_context(|| format!("--run: {}", json.display()));
    }
    let path = eval.join(FAILURES);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("--run: cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("--run: {} line {}", path.display(), i + 1))
        })
        .collect()
}

/// The scenario a run evaluated in: the first `scenario.toml` of the eval directory, the run
/// directory or its parent; the built-in Frisco layout where a run named it and saved none.
fn run_scenario(run: &Path, eval: &Path) -> anyhow::Result<Arc<Scenario>> {
    for d in [eval, run, run.parent().unwrap_or(run)] {
        let p = d.join("scenario.toml");
        if p.is_file() {
            let text = std::fs::read_to_string(&p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            return Ok(Arc::new(Scenario::from_toml_str(
                &text,
                &p.display().to_string(),
            )?));
        }
    }
    Ok(Arc::new(Scenario::frisco()))
}

/// A run's policy for `fleet`: its spec, with the checkpoint found where the run left it
/// (the recorded path, else `RUN/checkpoints/<fleet>.safetensors`).
fn run_policy(run: &Path, fleet: &str, spec: &str) -> anyhow::Result<PolicySpec> {
    let mut p: PolicySpec = spec
        .parse()
        .map_err(|e| anyhow::anyhow!("--run: policy of fleet {fleet} `{spec}`: {e}"))?;
    if let Some(c) = &p.checkpoint
        && !c.is_file()
    {
        let local = crate::train::checkpoint_path(run, fleet);
        if local.is_file() {
            p.checkpoint = Some(local);
        } else {
            bail!(
                "--run: fleet {fleet}'s checkpoint {} is gone (and {} does not exist)",
                c.display(),
                local.display()
            );
        }
    }
    Ok(p)
}

fn build_and_run(
    sc: &Arc<Scenario>,
    policies: &[PolicySpec],
    rule: RuleParams,
    mode: ActionMode,
    episode: u64,
    seed: u64,
    draws: Option<&skysep_sim::draws::Draws>,
) -> anyhow::Result<(EpisodeRecord, Track)> {
    let mut setup = EpisodeSetup::new(Arc::clone(sc), rule);
    for p in policies {
        setup = setup.slot(p.clone(), load_weights(p, "checkpoint")?, mode);
    }
    let (mut env, mut built) = setup.build()?;
    Ok(Runner::default().run_tracked_drawn(&mut env, &mut built, episode, seed, draws))
}

/// How a run's `ppoa2c_actions` (`greedy` or `sample`) picks actions.
fn action_mode(recorded: &str) -> ActionMode {
    match recorded {
        "sample" => ActionMode::Sample,
        _ => ActionMode::Greedy,
    }
}

/// What a run directory evaluated: its records, scenario and policies (checkpoints found).
pub struct RunPolicies {
    /// Its `summary.json`.
    pub summary: EvalSummary,
    /// Its evaluation episodes.
    pub records: Vec<EpisodeRecord>,
    /// The scenario it evaluated in.
    pub scenario: Arc<Scenario>,
    /// Each fleet's policy, in scenario order.
    pub policies: Vec<PolicySpec>,
}

/// Loads what the run directory `run` evaluated.
pub fn run_policies(run: &Path) -> anyhow::Result<RunPolicies> {
    let eval = eval_dir(run)?;
    let summary: EvalSummary = serde_json::from_slice(
        &std::fs::read(eval.join("summary.json"))
            .with_context(|| format!("--run: cannot read {}", eval.display()))?,
    )
    .with_context(|| format!("--run: {}/summary.json", eval.display()))?;
    let records = run_records(&eval)?;
    let sc = run_scenario(run, &eval)?;
    let policies = sc
        .fleets
        .iter()
        .map(|f| {
            let spec = summary.policies.get(&f.name).with_context(|| {
                format!("--run: no policy for fleet {} in summary.json", f.name)
            })?;
            run_policy(run, &f.name, spec)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(RunPolicies {
        summary,
        records,
        scenario: sc,
        policies,
    })
}

/// Re-flies failure `k` of the rare-event run in `run` with its draws, checked against its
/// listing.
pub fn replay_failure(run: &Path, k: u64) -> anyhow::Result<Replayed> {
    let summary = crate::safety::rare::load(run)?;
    let sc = run_scenario(run, run)?;
    if summary.policies.len() != sc.fleets.len() {
        bail!(
            "--run: rare.json names {} policies for {} fleets",
            summary.policies.len(),
            sc.fleets.len()
        );
    }
    let policies = sc
        .fleets
        .iter()
        .zip(&summary.policies)
        .map(|(f, spec)| run_policy(run, &f.name, spec))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let f = crate::safety::rare::failure(run, k)?;
    f.draws
        .validate(&sc)
        .map_err(|e| anyhow::anyhow!("--failure {k}: {e}"))?;
    let (record, track) = build_and_run(
        &sc,
        &policies,
        summary.rule_params,
        action_mode(&summary.ppoa2c_actions),
        f.episode,
        f.seed,
        Some(&f.draws),
    )?;
    let first = record.nmac_events.first().map(|e| e.t_s);
    if record.nmac_total != f.nmacs || first != Some(f.first_t_s) {
        bail!(
            "--failure {k}: re-flown, the episode has {} NMACs (first at {first:?} s), the run listed {} (first at {} s): its checkpoints or the simulator changed since",
            record.nmac_total,
            f.nmacs,
            f.first_t_s
        );
    }
    Ok(Replayed {
        scenario: sc,
        policies,
        record,
        track,
        source: Some((run.to_path_buf(), f.episode)),
    })
}

/// Re-simulates the episode `args` names.
pub fn replay_episode(args: &EpisodeArgs) -> anyhow::Result<Replayed> {
    if let Some(k) = args.failure {
        let Some(run) = &args.run else {
            bail!("--failure: picks from a rare-event run's failures.jsonl, so it needs --run");
        };
        return replay_failure(run, k);
    }
    let Some(run) = &args.run else {
        let Some(seed) = args.seed else {
            bail!("--seed: needed without --run (which episode to simulate)");
        };
        if args.episode.is_some() || args.first_nmac {
            bail!("--episode/--first-nmac: pick from a run's records, so they need --run");
        }
        let sc = args.scenario.load()?;
        let (policies, _) = args
            .fleets
            .resolve_with_configs(&sc, skysep_sim::policy::PolicyKind::RuleBased)?;
        let rule = load_toml::<RuleParams>(&args.rule_params, "--rule-params")?;
        let (record, track) =
            build_and_run(&sc, &policies, rule, args.ppo_actions.into(), 0, seed, None)?;
        return Ok(Replayed {
            scenario: sc,
            policies,
            record,
            track,
            source: None,
        });
    };
    if args.scenario.scenario.is_some() || args.fleets != FleetArgs::default() {
        bail!("--run: the run names its scenario and policies; drop --scenario/--a/--b/--fleet");
    }
    let RunPolicies {
        summary,
        records,
        scenario: sc,
        policies,
    } = run_policies(run)?;
    let wanted = if args.first_nmac {
        records.iter().find(|r| r.nmac_total > 0).with_context(|| {
            format!(
                "--first-nmac: none of the run's {} evaluation episodes has an NMAC",
                records.len()
            )
        })?
    } else if let Some(seed) = args.seed {
        records.iter().find(|r| r.seed == seed).with_context(|| {
            format!("--seed {seed}: no evaluation episode of the run has that seed")
        })?
    } else {
        let i = args.episode.unwrap_or(0);
        records.iter().find(|r| r.episode == i).with_context(|| {
            format!(
                "--episode {i}: the run has evaluation episodes 0..{}",
                records.len()
            )
        })?
    };
    let mode = action_mode(&summary.ppoa2c_actions);
    let (record, track) = build_and_run(
        &sc,
        &policies,
        summary.rule_params.unwrap_or_default(),
        mode,
        wanted.episode,
        wanted.seed,
        None,
    )?;
    // The seed is the run's base seed's derivation: check it is the one the run used.
    if skysep_sim::seed::eval_episode(summary.seed, wanted.episode) != wanted.seed {
        bail!(
            "--run: episode {} does not carry the seed its run derives",
            wanted.episode
        );
    }
    if &record != wanted {
        bail!(
            "--run: re-simulated episode {} differs from the run's record of it ({} NMACs and {} arrivals recorded, {} and {} now): its checkpoints or the simulator changed since",
            wanted.episode,
            wanted.nmac_total,
            wanted.successes(),
            record.nmac_total,
            record.successes()
        );
    }
    Ok(Replayed {
        scenario: sc,
        policies,
        record,
        track,
        source: Some((run.clone(), wanted.episode)),
    })
}

/// Default output directory of a replay.
pub fn default_out(r: &Replayed) -> PathBuf {
    match &r.source {
        Some((run, ep)) => run.join("replays").join(format!("ep{ep}")),
        None => PathBuf::from("runs/replay").join(format!("s{}", r.record.seed)),
    }
}

/// `skysep replay`: writes `track.json`, `replay.html` and `replay.gif`.
pub fn run_replay(args: ReplayArgs) -> anyhow::Result<()> {
    if args.gif_every == 0 {
        bail!("--gif-every: must be at least 1");
    }
    let r = replay_episode(&args.episode)?;
    let out = args.out.clone().unwrap_or_else(|| default_out(&r));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let track_path = out.join("track.json");
    std::fs::write(&track_path, serde_json::to_vec(&r.track)?)?;
    let html_path = out.join("replay.html");
    std::fs::write(&html_path, html(&r)?)?;
    let mut wrote = vec![track_path, html_path];
    if !args.no_gif {
        let gif = out.join("replay.gif");
        draw_gif(&r, args.gif_every, &gif)?;
        wrote.push(gif);
    }
    println!(
        "episode {} (seed {}): {} aircraft, {} arrived, {} NMACs, {} steps",
        r.record.episode,
        r.record.seed,
        r.track.aircraft.len(),
        r.record.successes(),
        r.record.nmac_total,
        r.record.steps
    );
    for n in &r.track.nmacs {
        println!(
            "  NMAC at {:.1} s: aircraft {} and {}, closest {:.1} m",
            n.t_s, n.aircraft.0, n.aircraft.1, n.d_min_m
        );
    }
    for p in wrote {
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// What the HTML player reads: the scenario's geometry, the policies, the record and the track.
fn player_data(r: &Replayed) -> serde_json::Value {
    let sc = &r.scenario;
    serde_json::json!({
        "scenario": sc.name,
        "geo": {"lat": sc.geo.lat, "lon": sc.geo.lon},
        "nmac_m": sc.separation.nmac_m,
        "waypoints": sc.waypoints.iter().map(|w| serde_json::json!({"name": w.name, "x": w.pos.x, "y": w.pos.y})).collect::<Vec<_>>(),
        "bottlenecks": sc.bottlenecks.iter().map(|b| serde_json::json!({"name": b.name, "waypoint": b.waypoint})).collect::<Vec<_>>(),
        "routes": sc.routes.iter().enumerate().map(|(k, ro)| serde_json::json!({
            "name": ro.name,
            "fleet": sc.fleets.iter().position(|f| f.routes.contains(&k)),
            "points": ro.geom.points.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "policies": r.policies.iter().map(|p| format!("{}:{}", p.kind, p.config)).collect::<Vec<_>>(),
        "episode": r.record.episode,
        // A string: a u64 seed does not fit a JavaScript number.
        "seed": r.record.seed.to_string(),
        "track": r.track,
    })
}

/// The self-contained HTML player (no network: the data and the script are inline).
pub fn html(r: &Replayed) -> anyhow::Result<String> {
    // `</` cannot appear inside the inline script's JSON.
    let data = serde_json::to_string(&player_data(r))?.replace("</", "<\\/");
    Ok(PLAYER
        .replace(
            "__TITLE__",
            &format!(
                "skysep replay: episode {} (seed {})",
                r.record.episode, r.record.seed
            ),
        )
        .replace("/*__DATA__*/null", &data))
}

const PLAYER: &str = include_str!("replay_player.html");

fn fleet_color(f: usize) -> RGBColor {
    COLORS[f % COLORS.len()]
}

/// The animated GIF: the map with every flying aircraft, its observation links and the NMACs
/// so far on the left; every aircraft's speed up to now on the right.
pub fn draw_gif(r: &Replayed, every: u32, path: &Path) -> anyhow::Result<()> {
    register_font();
    let sc = &r.scenario;
    let track = &r.track;
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for w in &sc.waypoints {
        (x0, x1, y0, y1) = (
            x0.min(w.pos.x),
            x1.max(w.pos.x),
            y0.min(w.pos.y),
            y1.max(w.pos.y),
        );
    }
    if !x0.is_finite() {
        bail!("scenario has no waypoints");
    }
    let span = (x1 - x0).max(y1 - y0) * 1.08 + 1.0;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let t_end = track.frames.last().map_or(1.0, |f| f.t_s).max(1.0);
    let v_max = sc
        .configs
        .values()
        .map(|c| c.speed_max_mps)
        .fold(sc.spawn.initial_speed_mps, f64::max)
        * 1.05;
    let profiles: Vec<Vec<(f64, f64)>> = (0..track.aircraft.len())
        .map(|i| track.speed_profile(i))
        .collect();
    let nmac_aircraft: Vec<usize> = track
        .nmacs
        .iter()
        .flat_map(|n| [n.aircraft.0, n.aircraft.1])
        .collect();
    let root = BitMapBackend::gif(path, (960, 480), 150)?.into_drawing_area();
    let frames: Vec<usize> = (0..track.frames.len())
        .filter(|&k| k.is_multiple_of(every as usize) || k + 1 == track.frames.len())
        .collect();
    for &k in &frames {
        let frame = &track.frames[k];
        let t = frame.t_s;
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(480);
        let mut map = ChartBuilder::on(&left)
            .caption(
                format!(
                    "{} ep {} · t = {:>4.0} s · {} flying",
                    sc.name,
                    r.record.episode,
                    t,
                    frame.aircraft.len()
                ),
                ("sans-serif", 17),
            )
            .margin(8)
            .build_cartesian_2d(
                cx - span / 2.0..cx + span / 2.0,
                cy - span / 2.0..cy + span / 2.0,
            )?;
        for (f, fleet) in sc.fleets.iter().enumerate() {
            let c = fleet_color(f).mix(0.35);
            for &ro in &fleet.routes {
                map.draw_series(LineSeries::new(
                    sc.routes[ro].geom.points.iter().map(|p| (p.x, p.y)),
                    c.stroke_width(3),
                ))?;
            }
        }
        for b in &sc.bottlenecks {
            let w = &sc.waypoints[b.waypoint];
            map.draw_series(std::iter::once(Circle::new(
                (w.pos.x, w.pos.y),
                12,
                BLACK.mix(0.4),
            )))?;
            map.draw_series(std::iter::once(Text::new(
                b.name.clone(),
                (w.pos.x + span * 0.015, w.pos.y + span * 0.04),
                ("sans-serif", 13),
            )))?;
        }
        let pos = |id: usize| {
            frame
                .aircraft
                .iter()
                .find(|p| p.id == id)
                .map(|p| (p.x, p.y))
        };
        for p in &frame.aircraft {
            for &j in &p.observed {
                if let Some(q) = pos(j) {
                    map.draw_series(std::iter::once(PathElement::new(
                        vec![(p.x, p.y), q],
                        BLACK.mix(0.25).stroke_width(1),
                    )))?;
                }
            }
        }
        for p in &frame.aircraft {
            let c = fleet_color(track.aircraft[p.id].fleet);
            map.draw_series(std::iter::once(Circle::new((p.x, p.y), 4, c.filled())))?;
        }
        for n in track.nmacs.iter().filter(|n| n.t_s <= t) {
            let (x, y) = (n.midpoint.x, n.midpoint.y);
            map.draw_series(std::iter::once(Cross::new((x, y), 8, RED.stroke_width(3))))?;
            map.draw_series(std::iter::once(Text::new(
                format!("NMAC {:.0} s, {:.0} m", n.t_s, n.d_min_m),
                (x + span * 0.015, y - span * 0.015),
                ("sans-serif", 13).into_font().color(&RED),
            )))?;
        }
        let mut spd = ChartBuilder::on(&right)
            .caption(
                if nmac_aircraft.is_empty() {
                    "speed of every aircraft (m/s)".to_string()
                } else {
                    format!("speed (m/s); bold: NMAC aircraft {:?}", nmac_aircraft)
                },
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(34)
            .y_label_area_size(44)
            .build_cartesian_2d(0.0..t_end, 0.0..v_max)?;
        spd.configure_mesh()
            .max_light_lines(0)
            .x_desc("episode time (s)")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .label_style(("sans-serif", 12))
            .draw()?;
        for (id, prof) in profiles.iter().enumerate() {
            let c = fleet_color(track.aircraft[id].fleet);
            // The aircraft of an NMAC stand out; the rest are context.
            let met = nmac_aircraft.contains(&id);
            spd.draw_series(LineSeries::new(
                prof.iter().copied().take_while(|&(ts, _)| ts <= t),
                if met {
                    c.stroke_width(3)
                } else {
                    c.mix(0.3).stroke_width(1)
                },
            ))?;
        }
        spd.draw_series(std::iter::once(PathElement::new(
            vec![(t, 0.0), (t, v_max)],
            BLACK.mix(0.5).stroke_width(1),
        )))?;
        for (f, fleet) in sc.fleets.iter().enumerate() {
            spd.draw_series(std::iter::once(Text::new(
                format!(
                    "company {} ({})",
                    fleet.name,
                    r.policies
                        .get(f)
                        .map_or(String::new(), |p| format!("{}:{}", p.kind, p.config))
                ),
                (t_end * 0.04, v_max * (0.14 - 0.07 * f as f64)),
                ("sans-serif", 14).into_font().color(&fleet_color(f)),
            )))?;
        }
        root.present()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(seed: u64) -> EpisodeArgs {
        EpisodeArgs {
            run: None,
            episode: None,
            first_nmac: false,
            failure: None,
            seed: Some(seed),
            scenario: ScenarioArgs { scenario: None },
            fleets: FleetArgs {
                a: Some("random:X".parse().expect("spec")),
                b: Some("rule-based:Y".parse().expect("spec")),
                fleet: Vec::new(),
            },
            rule_params: None,
            ppo_actions: ActionArg::Greedy,
        }
    }

    #[test]
    fn the_same_seed_and_policies_give_the_same_replay() {
        let a = replay_episode(&args(11)).expect("replays");
        let b = replay_episode(&args(11)).expect("replays");
        assert_eq!(a.track, b.track);
        assert_eq!(html(&a).expect("html"), html(&b).expect("html"));
        let c = replay_episode(&args(12)).expect("replays");
        assert_ne!(a.track, c.track);
    }

    #[test]
    fn the_player_carries_the_track_and_no_external_resource() {
        let r = replay_episode(&args(3)).expect("replays");
        let page = html(&r).expect("html");
        assert!(!page.contains("/*__DATA__*/"));
        assert!(
            !page.contains("http://") && !page.contains("https://"),
            "the player is offline"
        );
        let start = page.find("const DATA = ").expect("data") + "const DATA = ".len();
        let end = start + page[start..].find(";\n").expect("end of data");
        let data: serde_json::Value =
            serde_json::from_str(&page[start..end].replace("<\\/", "</")).expect("valid JSON");
        let track: Track = serde_json::from_value(data["track"].clone()).expect("a track");
        assert_eq!(track, r.track);
    }

    #[test]
    fn a_gif_has_one_frame_per_chosen_step() {
        let r = replay_episode(&args(5)).expect("replays");
        let dir = std::env::temp_dir().join(format!("skysep-replay-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("r.gif");
        draw_gif(&r, 20, &path).expect("draws");
        let file = std::fs::File::open(&path).expect("gif written");
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::Indexed);
        let mut dec = opts.read_info(file).expect("a GIF");
        let mut n = 0;
        while dec.read_next_frame().expect("frame").is_some() {
            n += 1;
        }
        let steps = r.track.frames.len();
        assert_eq!(
            n,
            steps.div_ceil(20) + usize::from(!(steps - 1).is_multiple_of(20))
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
