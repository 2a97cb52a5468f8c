//! The bodies of `skysep`'s subcommands: each takes its request, runs, writes its outputs and
//! returns what it left behind.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use skysep_learner::PpoConfig;
use skysep_sim::metrics::Summary;
use skysep_sim::model::NetSpec;
use skysep_sim::policy::RuleParams;

use crate::cli::{BenchSimArgs, ExperimentArgs};
use crate::request::{EvalRequest, TrainMode, TrainRequest, load_toml, load_weights};
use crate::{bench, embedded, eval, experiment, plot, train};
use skysep_sim::policy::{ActionMode, PolicySpec};

pub fn run_eval(args: EvalRequest) -> anyhow::Result<()> {
    let done = eval_job(&args, false)?;
    println!("{}", done.table);
    if let Some(c) = &done.companies {
        println!("{c}");
    }
    println!(
        "{} episodes in {:.2} s ({:.1} episodes/s, {} threads)",
        done.episodes,
        done.wall_s,
        done.episodes as f64 / done.wall_s,
        done.threads
    );
    println!(
        "wrote {}",
        done.files
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

/// What an evaluation left behind.
pub struct EvalJob {
    /// The Table I column as Markdown.
    pub table: String,
    /// The per-company table, where there are more than two companies.
    pub companies: Option<String>,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Episodes run.
    pub episodes: usize,
    /// Seconds.
    pub wall_s: f64,
    /// Worker threads used.
    pub threads: usize,
}

/// `skysep eval`: runs the episodes and writes the outputs, with a progress bar unless
/// `quiet` (an experiment's cell).
pub fn eval_job(args: &EvalRequest, quiet: bool) -> anyhow::Result<EvalJob> {
    let sc = args.disturbance.apply(args.scenario.load()?)?;
    let (policies, configs) = args
        .fleets
        .resolve_with_configs(&sc, skysep_sim::policy::PolicyKind::RuleBased)?;
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    let threads = eval::threads(args.threads)?;
    let weights = policies
        .iter()
        .map(|p| load_weights(p, "policy"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let plan = eval::EvalPlan {
        scenario: Arc::clone(&sc),
        policies: policies.clone(),
        configs,
        rule: load_toml::<RuleParams>(&args.rule_params, "--rule-params")?,
        weights,
        mode: args.ppo_actions.into(),
        episodes: args.episodes,
        seed: args.seed,
        threads,
    };
    plan.check()?;
    let combo: Vec<String> = policies
        .iter()
        .map(|p| p.label().replace(':', ""))
        .collect();
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs/eval").join(format!("{}-s{}", combo.join("+"), args.seed))
    });
    tracing::info!(scenario = %sc.name, episodes = args.episodes, threads, "evaluating {}", policies.iter().map(|p| p.to_string()).collect::<Vec<_>>().join(" + "));
    let start = std::time::Instant::now();
    let progress = if quiet {
        eval::Progress::quiet()
    } else {
        eval::Progress::new("eval", args.episodes)
    };
    let records = eval::run(&plan, &progress);
    let wall_s = start.elapsed().as_secs_f64();
    let summary = Summary::of(&sc, &records);
    let files = eval::write_outputs(&out, &plan, &records, &summary)?;
    Ok(EvalJob {
        table: eval::markdown_table(&plan, &summary.table_rows()),
        companies: (sc.fleets.len() > 2).then(|| eval::companies_table(&summary)),
        files,
        episodes: records.len(),
        wall_s,
        threads,
    })
}

pub fn run_experiment(args: ExperimentArgs) -> anyhow::Result<()> {
    let mut plan = experiment::ExperimentPlan::load(&args.which)?;
    let mut suffix = String::new();
    if let Some(e) = args.episodes {
        if e == 0 {
            bail!("--episodes: must be at least 1");
        }
        plan.episodes = e;
        suffix.push_str(&format!("-e{e}"));
    }
    if let Some(n) = args.seeds {
        if n == 0 || n as usize > plan.seeds.len() {
            bail!(
                "--seeds: must be 1 to {} (the experiment's seeds)",
                plan.seeds.len()
            );
        }
        plan.seeds.truncate(n as usize);
        suffix.push_str(&format!("-s{n}"));
    }
    if let Some(v) = args.eval_episodes {
        if v == 0 {
            bail!("--eval-episodes: must be at least 1");
        }
        plan.eval_episodes = v;
        suffix.push_str(&format!("-v{v}"));
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let jobs = match args.jobs {
        Some(0) => bail!("--jobs: must be at least 1"),
        Some(j) => j,
        None => cores.max(1),
    };
    args.device.resolve().map_err(|e| anyhow::anyhow!(e))?;
    let out = args
        .out
        .unwrap_or_else(|| PathBuf::from("runs/experiment").join(format!("{}{suffix}", plan.name)));
    let report = if args.report_only {
        if !out.is_dir() {
            bail!("--report-only: no experiment directory {}", out.display());
        }
        experiment::runner::RunReport {
            ran: 0,
            kept: experiment::runner::cells(&plan, &out)
                .iter()
                .filter(|c| experiment::runner::finished(&plan, c).is_some())
                .count(),
            wall_s: 0.0,
        }
    } else {
        experiment::runner::run(
            &plan,
            &out,
            &experiment::runner::RunOptions {
                jobs,
                cores,
                device: args.device,
            },
        )?
    };
    let files = experiment::report::write_all(&plan, &out, report.wall_s)?;
    println!(
        "{} cells run, {} kept from before, in {:.1} s",
        report.ran, report.kept, report.wall_s
    );
    if let Ok(t) = std::fs::read_to_string(out.join("table.md")) {
        println!("{t}");
    }
    println!(
        "wrote {}",
        files
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

/// `skysep scenario generate`: the layout's scenario text, to a file or stdout.
pub fn run_scenario_generate(args: crate::cli::GenerateArgs) -> anyhow::Result<()> {
    use crate::cli::LayoutKind;
    let slots = args
        .slots
        .unwrap_or(args.aircraft_per_route + args.aircraft_per_route.div_ceil(5));
    // A flag of the other layout would be silently ignored: refuse it by name.
    let (grid_flags, radial_flags) = (
        [
            ("--rows", args.rows.is_some()),
            ("--cols", args.cols.is_some()),
            ("--spacing-m", args.spacing_m.is_some()),
        ],
        [
            ("--hubs", args.hubs.is_some()),
            ("--hub-spacing-m", args.hub_spacing_m.is_some()),
            ("--spokes", args.spokes.is_some()),
            ("--spoke-length-m", args.spoke_length_m.is_some()),
        ],
    );
    let foreign = match args.layout {
        LayoutKind::Grid => radial_flags.iter().find(|f| f.1),
        LayoutKind::Radial => grid_flags.iter().find(|f| f.1),
    };
    if let Some((flag, _)) = foreign {
        let kind = match args.layout {
            LayoutKind::Grid => "grid",
            LayoutKind::Radial => "radial",
        };
        bail!("{flag}: not a parameter of --layout {kind}");
    }
    let traffic = skysep_sim::layout::Traffic {
        companies: args.companies,
        aircraft_per_route: args.aircraft_per_route,
        slots,
        interval_s: args.interval_s,
        max_intruders: args.max_intruders,
    };
    // The default name: the layout's shape, then the companies and aircraft per route.
    let named = |shape: String| {
        args.name
            .clone()
            .unwrap_or_else(|| format!("{shape}-{}co-{}", args.companies, args.aircraft_per_route))
    };
    let (name, made) = match args.layout {
        LayoutKind::Grid => {
            let (rows, cols) = (args.rows.unwrap_or(4), args.cols.unwrap_or(4));
            let l = skysep_sim::layout::GridLayout {
                name: named(format!("grid-{rows}x{cols}")),
                rows,
                cols,
                spacing_m: args.spacing_m.unwrap_or(2000.0),
                traffic,
            };
            (l.name.clone(), l.to_toml())
        }
        LayoutKind::Radial => {
            let (hubs, spokes) = (args.hubs.unwrap_or(4), args.spokes.unwrap_or(14));
            let l = skysep_sim::layout::RadialLayout {
                name: named(format!("radial-{hubs}x{spokes}")),
                hubs,
                hub_spacing_m: args.hub_spacing_m.unwrap_or(6000.0),
                spokes,
                spoke_length_m: args.spoke_length_m.unwrap_or(5000.0),
                traffic,
            };
            (l.name.clone(), l.to_toml())
        }
    };
    // The layout's parameter names are the flags' (with dashes).
    let text = made.map_err(|e| match e {
        skysep_sim::layout::LayoutError::Invalid { field, message } => {
            anyhow::anyhow!(
                "--{}: {message}",
                field.replace('_', "-").replace(", ", ", --")
            )
        }
        other => other.into(),
    })?;
    let sc = skysep_sim::Scenario::from_toml_str(&text, &name)?;
    match &args.out {
        Some(p) => {
            std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
            eprintln!(
                "wrote {}: {} routes, {} crossings, {} companies, {} aircraft per episode",
                p.display(),
                sc.routes.len(),
                sc.bottlenecks.len(),
                sc.fleets.len(),
                sc.aircraft_count()
            );
        }
        None => print!("{text}"),
    }
    Ok(())
}

pub fn run_bench_sim(args: BenchSimArgs) -> anyhow::Result<()> {
    let mut sc = args.scenario.load()?;
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    if let Some(n) = args.aircraft_per_route {
        let d = Arc::make_mut(&mut sc);
        for f in &mut d.fleets {
            f.aircraft_per_route = n;
        }
        d.spawn.slots = d.spawn.slots.max(n);
    }
    let neighbours = args.neighbours.into();
    let configs = sc
        .fleets
        .iter()
        .map(|f| sc.config(&f.config).context("fleet config"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    // A short warm-up so the first episodes do not pay for page faults and cold caches.
    bench::sim(Arc::clone(&sc), configs.clone(), 10, u64::MAX, neighbours);
    let r = bench::sim(
        Arc::clone(&sc),
        configs,
        args.episodes,
        args.seed,
        neighbours,
    );
    println!(
        "scenario {}: {} aircraft, random policy, 1 thread, neighbours {:?}",
        sc.name,
        sc.aircraft_count(),
        args.neighbours
    );
    println!(
        "{} episodes, {} decision steps, {} aircraft-steps ({:.1} alive on average)",
        r.episodes,
        r.steps,
        r.aircraft_steps,
        r.aircraft_steps as f64 / r.steps.max(1) as f64
    );
    println!("{:.1} ns per aircraft-step", r.ns_per_aircraft_step());
    if !args.alive_at.is_empty() {
        println!("peak: {} aircraft deciding at one step", r.peak_alive());
    }
    for &n in &args.alive_at {
        match r.near_alive(n as usize) {
            Some((steps, mean, ns)) => println!(
                "at ~{n} alive: {ns:.1} ns per aircraft-step ({steps} steps, {mean:.0} alive on average)"
            ),
            None => println!("at ~{n} alive: no step had {n} +/- a quarter aircraft deciding"),
        }
    }
    println!(
        "sim: {:.0} ns per {} s decision step, {:.1} episodes/s",
        r.ns_per_step(),
        sc.timing.dt_s,
        r.episodes_per_s()
    );
    Ok(())
}

pub fn run_train(args: TrainRequest) -> anyhow::Result<()> {
    let cores = match args.threads {
        Some(0) => bail!("--threads: must be at least 1"),
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let done = train_job(&args, None, cores)?;
    println!(
        "trained {} episodes in {:.1} s; last 100 episodes: NMAC {:.3}, N_s {:.2}",
        args.episodes, done.train_wall_s, done.last100.nmac_total.mean, done.last100.successes.mean
    );
    if let Some(t) = &done.eval_table {
        println!("{t}");
    }
    println!("run directory: {}", done.out.display());
    Ok(())
}

/// What a training run left behind.
pub struct TrainJob {
    /// Run directory.
    pub out: PathBuf,
    /// Seconds spent training (evaluation excluded).
    pub train_wall_s: f64,
    /// Summary of the last 100 training episodes.
    pub last100: Summary,
    /// The evaluation's Table I column as Markdown (None when evaluation was skipped).
    pub eval_table: Option<String>,
}

/// `skysep train`: trains, draws the learning curve, evaluates. `shared` progress (an
/// experiment's) counts its training episodes instead of bars of its own (the quick
/// evaluation is not shown then); `cores` bounds the threads it uses.
pub fn train_job(
    args: &TrainRequest,
    shared: Option<&eval::Progress>,
    cores: usize,
) -> anyhow::Result<TrainJob> {
    let sc = args.scenario.load()?;
    let (policies, configs) = args
        .fleets
        .resolve_with_configs(&sc, skysep_sim::policy::PolicyKind::Ppoa2c)?;
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    if args.embed == 0 || args.hidden == 0 {
        bail!("--embed/--hidden: must be at least 1");
    }
    if args.fairness != 0.0 && args.mode != TrainMode::Embedded {
        bail!("--fairness: needs --mode embedded (the coordinator applies it)");
    }
    if args.validate_every > 0 && args.validation_episodes == 0 {
        bail!(
            "--validation-episodes: must be at least 1 (or turn checks off with --validate-every 0)"
        );
    }
    let device = args.device.resolve().map_err(|e| anyhow::anyhow!(e))?;
    for name in &args.private {
        let learns = sc
            .fleets
            .iter()
            .zip(&policies)
            .any(|(f, p)| f.name == *name && p.kind.is_learnable());
        if !learns {
            let known: Vec<&str> = sc
                .fleets
                .iter()
                .zip(&policies)
                .filter(|(_, p)| p.kind.is_learnable())
                .map(|(f, _)| f.name.as_str())
                .collect();
            bail!(
                "--private {name}: not a learning fleet of this run (learning: {})",
                if known.is_empty() {
                    "none".to_string()
                } else {
                    known.join(", ")
                }
            );
        }
        if args.mode != TrainMode::Embedded {
            bail!("--private {name}: private weights need --mode embedded (the services)");
        }
    }
    let combo: Vec<String> = policies
        .iter()
        .map(|p| p.label().replace(':', ""))
        .collect();
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs/train").join(format!("{}-s{}", combo.join("+"), args.seed))
    });
    let ppo = load_toml::<PpoConfig>(&args.ppo, "--ppo")?;
    ppo.validate().map_err(|e| anyhow::anyhow!("--ppo: {e}"))?;
    let k = ppo.batch_episodes.max(1) as u64;
    if !args.episodes.is_multiple_of(k) {
        bail!(
            "--episodes: {} is not a multiple of the PPO settings' batch_episodes ({k}); the last {} episodes would not be trained on",
            args.episodes,
            args.episodes % k
        );
    }
    let plan = train::TrainPlan {
        scenario: Arc::clone(&sc),
        policies: policies.clone(),
        configs: configs.clone(),
        rule: load_toml::<RuleParams>(&args.rule_params, "--rule-params")?,
        episodes: args.episodes,
        seed: args.seed,
        ppo,
        ppo_explicit: args.ppo.is_some(),
        net: NetSpec {
            embed: args.embed,
            hidden: args.hidden,
        },
        device,
        checkpoint_every: args.checkpoint_every,
        validate_every: args.validate_every,
        validation_episodes: args.validation_episodes,
        fairness: args.fairness,
        out: out.clone(),
        cores: cores.max(1),
        private: args.private.clone(),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let config = serde_json::json!({
        "scenario": sc.name,
        "policies": sc.fleets.iter().zip(&policies).map(|(f, p)| (f.name.clone(), p.to_string())).collect::<std::collections::BTreeMap<_, _>>(),
        "episodes": args.episodes, "seed": args.seed, "eval_episodes": args.eval_episodes,
        "device": format!("{device:?}"), "ppo": plan.ppo, "net": plan.net, "rule_params": plan.rule,
        "skysep_version": env!("CARGO_PKG_VERSION"),
        "mode": format!("{:?}", args.mode).to_lowercase(), "actors": args.actors, "slots": args.slots,
        "lockstep": !args.no_lockstep, "max_policy_lag": args.max_policy_lag, "threads": cores,
        "private": args.private,
        "validate_every": args.validate_every, "validation_episodes": args.validation_episodes,
        "fairness": args.fairness,
    });
    std::fs::write(out.join("config.json"), serde_json::to_vec_pretty(&config)?)?;
    std::fs::write(out.join("scenario.toml"), sc.to_toml())?;
    tracing::info!(device = ?device, "{}", skysep_learner::device::describe());
    tracing::info!(episodes = args.episodes, out = %out.display(), "training {}", policies.iter().map(|p| p.to_string()).collect::<Vec<_>>().join(" + "));
    let own;
    let progress = match shared {
        Some(p) => p,
        None => {
            own = eval::Progress::new("train", args.episodes);
            &own
        }
    };
    let outcome = match args.mode {
        TrainMode::Sync => train::run(&plan, progress)?,
        TrainMode::Embedded => embedded::run(
            &plan,
            embedded::Layout {
                actors: args.actors,
                slots: args.slots,
                lockstep: !args.no_lockstep,
                max_policy_lag: args.max_policy_lag,
                cores,
                dashboard: (!args.no_dashboard).then_some(args.dashboard),
            },
            progress,
        )?,
    };
    let last100 = train::trailing_summary(&sc, &outcome.records, 100);
    let png = out.join("learning_curve.png");
    match plot::learning_curve(&sc, &outcome.records, &outcome.validation, &png) {
        Ok(()) => tracing::info!("learning curve: {}", png.display()),
        Err(e) => tracing::warn!("learning curve not drawn: {e}"),
    }
    let mut job = TrainJob {
        out: out.clone(),
        train_wall_s: outcome.wall_s,
        last100,
        eval_table: None,
    };
    if args.eval_episodes == 0 {
        return Ok(job);
    }
    // The held-out evaluation flies the weights validation selected; the final ones also get
    // an evaluation of their own (eval-final/) when they differ.
    let with = |cks: &[Option<PathBuf>]| -> Vec<PolicySpec> {
        policies
            .iter()
            .zip(cks)
            .map(|(p, c)| PolicySpec {
                checkpoint: c.clone().or_else(|| p.checkpoint.clone()),
                ..p.clone()
            })
            .collect()
    };
    let final_policies = with(&outcome.checkpoints);
    // The last check is of the final weights; "best so far" there means selected.
    let final_is_selected = outcome.validation.last().is_some_and(|p| p.best);
    let eval_policies = match &outcome.selected {
        Some(sel) => with(sel),
        None => final_policies.clone(),
    };
    if let Some(best) = outcome.validation.iter().rev().find(|p| p.best) {
        tracing::info!(
            episode = best.episode,
            versions = ?best.versions,
            nmac = best.nmac_total,
            arrivals = best.successes,
            "evaluating the weights validation selected"
        );
    }
    let weights = eval_policies
        .iter()
        .map(|p| load_weights(p, "checkpoint"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    // The held-out evaluation flies the exact airspace even when training was disturbed (a
    // margin option): `skysep eval` with disturbance flags measures the rest.
    let eval_sc = if sc.disturbance.is_none() {
        Arc::clone(&sc)
    } else {
        Arc::new(sc.with_disturbance(Default::default())?)
    };
    let plan = eval::EvalPlan {
        scenario: Arc::clone(&eval_sc),
        policies: eval_policies,
        configs,
        rule: plan.rule,
        weights,
        mode: ActionMode::Greedy,
        episodes: args.eval_episodes,
        seed: args.seed,
        threads: cores.max(1),
    };
    plan.check()?;
    let progress = match shared {
        Some(_) => eval::Progress::quiet(),
        None => eval::Progress::new("eval", args.eval_episodes),
    };
    let records = eval::run(&plan, &progress);
    let summary = Summary::of(&eval_sc, &records);
    eval::write_outputs(&out.join("eval"), &plan, &records, &summary)?;
    job.eval_table = Some(eval::markdown_table(&plan, &summary.table_rows()));
    if outcome.selected.is_some() && !final_is_selected {
        let weights = final_policies
            .iter()
            .map(|p| load_weights(p, "checkpoint"))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let plan = eval::EvalPlan {
            policies: final_policies,
            weights,
            ..plan
        };
        let records = eval::run(&plan, &eval::Progress::quiet());
        let summary = Summary::of(&eval_sc, &records);
        eval::write_outputs(&out.join("eval-final"), &plan, &records, &summary)?;
    }
    Ok(job)
}

/// `skysep export bluesky`: re-simulates the episode and writes its `.scn` file.
pub fn run_export_bluesky(args: crate::cli::ExportBlueskyArgs) -> anyhow::Result<()> {
    if !(args.altitude_ft.is_finite() && args.altitude_ft >= 0.0) {
        bail!("--altitude-ft: must be a finite number of feet, at least 0");
    }
    if args.aircraft_type.is_empty() || args.aircraft_type.contains([' ', ',', '>']) {
        bail!("--aircraft-type: one word without spaces, commas or `>`");
    }
    let r = crate::replay::replay_episode(&args.episode)?;
    let path = args
        .out
        .clone()
        .unwrap_or_else(|| crate::replay::default_out(&r).join("episode.scn"));
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let opts = crate::bluesky::ExportOptions {
        aircraft_type: args.aircraft_type,
        altitude_ft: args.altitude_ft,
        speeds: !args.no_speeds,
    };
    let text = crate::bluesky::scenario_file(&r.scenario, &r.track, &opts);
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    println!(
        "episode {} (seed {}): {} aircraft, {} NMACs; wrote {} (open it in BlueSky with IC {})",
        r.record.episode,
        r.record.seed,
        r.track.aircraft.len(),
        r.record.nmac_total,
        path.display(),
        path.display()
    );
    Ok(())
}
