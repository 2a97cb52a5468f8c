//! What each of `skysep`'s subcommands prints around the lab's jobs: flags checked, the job
//! run, its figures and files listed.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use skysep_lab::request::{EvalRequest, TrainRequest};
use skysep_lab::{bench, experiment, job};

use crate::cli::{BenchSimArgs, ExperimentArgs};

/// The files a command wrote, on one line.
fn print_wrote(files: &[PathBuf]) {
    let names: Vec<String> = files.iter().map(|p| p.display().to_string()).collect();
    println!("wrote {}", names.join(", "));
}

/// `skysep eval`.
pub fn run_eval(args: EvalRequest) -> anyhow::Result<()> {
    let done = job::eval_job(&args, false)?;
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
    print_wrote(&done.files);
    Ok(())
}

/// `skysep experiment`.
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
    print_wrote(&files);
    Ok(())
}

/// `skysep scenario generate`: the layout's scenario text, to a file or stdout.
pub fn run_scenario_generate(args: crate::cli::GenerateArgs) -> anyhow::Result<()> {
    use crate::cli::LayoutKind;
    let slots = args
        .slots
        .unwrap_or(args.aircraft_per_route + args.aircraft_per_route.div_ceil(5));
    // A flag of another layout would be silently ignored: refuse it by name.
    let flags = [
        (LayoutKind::Grid, "--rows", args.rows.is_some()),
        (LayoutKind::Grid, "--cols", args.cols.is_some()),
        (LayoutKind::Grid, "--spacing-m", args.spacing_m.is_some()),
        (LayoutKind::Radial, "--hubs", args.hubs.is_some()),
        (
            LayoutKind::Radial,
            "--hub-spacing-m",
            args.hub_spacing_m.is_some(),
        ),
        (LayoutKind::Radial, "--spokes", args.spokes.is_some()),
        (
            LayoutKind::Radial,
            "--spoke-length-m",
            args.spoke_length_m.is_some(),
        ),
        (LayoutKind::Random, "--seed", args.seed.is_some()),
        (LayoutKind::Random, "--points", args.points.is_some()),
        (LayoutKind::Random, "--routes", args.routes.is_some()),
        (LayoutKind::Random, "--hops", args.hops.is_some()),
        (LayoutKind::Random, "--area-m", args.area_m.is_some()),
    ];
    if let Some((_, flag, _)) = flags.iter().find(|f| f.2 && f.0 != args.layout) {
        let kind = match args.layout {
            LayoutKind::Grid => "grid",
            LayoutKind::Radial => "radial",
            LayoutKind::Random => "random",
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
        LayoutKind::Random => {
            let (points, routes) = (args.points.unwrap_or(60), args.routes.unwrap_or(120));
            let l = skysep_sim::layout::RandomLayout {
                name: named(format!("random-{points}p{routes}r")),
                seed: args.seed.unwrap_or(1),
                points,
                routes,
                hops: args.hops.unwrap_or(4),
                area_m: args.area_m.unwrap_or(16_000.0),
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

/// `skysep bench sim`.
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

/// `skysep train`.
pub fn run_train(args: TrainRequest) -> anyhow::Result<()> {
    let cores = match args.threads {
        Some(0) => bail!("--threads: must be at least 1"),
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let done = job::train_job(&args, None, cores)?;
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

/// `skysep export bluesky`: re-simulates the episode and writes its `.scn` file.
pub fn run_export_bluesky(args: crate::cli::ExportBlueskyArgs) -> anyhow::Result<()> {
    if !(args.altitude_ft.is_finite() && args.altitude_ft >= 0.0) {
        bail!("--altitude-ft: must be a finite number of feet, at least 0");
    }
    if args.aircraft_type.is_empty() || args.aircraft_type.contains([' ', ',', '>']) {
        bail!("--aircraft-type: one word without spaces, commas or `>`");
    }
    let r = skysep_lab::replay::replay_episode(&args.episode)?;
    let path = args
        .out
        .clone()
        .unwrap_or_else(|| skysep_lab::replay::default_out(&r).join("episode.scn"));
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let opts = skysep_lab::bluesky::ExportOptions {
        aircraft_type: args.aircraft_type,
        altitude_ft: args.altitude_ft,
        speeds: !args.no_speeds,
    };
    let text = skysep_lab::bluesky::scenario_file(&r.scenario, &r.track, &opts);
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

/// `skysep safety ...`.
pub fn run_safety(cmd: crate::cli::SafetyCommand) -> anyhow::Result<()> {
    use crate::cli::SafetyCommand;
    use skysep_lab::safety;
    match cmd {
        SafetyCommand::Run(args) => {
            let (out, table) = safety::run_campaign(&args)?;
            println!("{table}");
            let s = &out.state;
            if out.ran == 0 {
                println!(
                    "{} already holds {} episodes (≥ --episodes {}): nothing to run",
                    out.dir.display(),
                    s.episodes_done,
                    args.episodes
                );
            } else {
                println!(
                    "{} episodes in {:.1} s ({:.0} episodes/s){}; {} in all over {:.0} s",
                    out.ran,
                    out.ran_s,
                    out.ran as f64 / out.ran_s.max(1e-9),
                    if out.resumed { ", resumed" } else { "" },
                    s.episodes_done,
                    s.wall_s
                );
            }
            println!(
                "wrote {}/{{summary.json, table.md, nmac-episodes.csv, failures.jsonl, scenario.toml, state.json}}",
                out.dir.display()
            );
            if s.tally.episodes_with_nmac > 0 {
                println!(
                    "replay a failure: skysep replay --run {} --seed SEED (seeds in nmac-episodes.csv)",
                    out.dir.display()
                );
            }
            Ok(())
        }
        SafetyCommand::Rare(args) => {
            let (s, dir) = safety::rare::run_rare(&args)?;
            println!("{}", safety::rare::table(&s));
            println!(
                "{} episodes in {:.1} s ({:.0} episodes/s)",
                s.stages.iter().map(|x| x.episodes).sum::<u64>() + s.episodes,
                s.wall_s,
                s.episodes_per_s
            );
            println!(
                "wrote {}/{{rare.json, table.md, proposal.json, failures.jsonl, scenario.toml}}",
                dir.display()
            );
            Ok(())
        }
        SafetyCommand::Stress(args) => {
            let (top, dir) = safety::stress::run_stress(&args)?;
            let s = safety::rare::load(&args.run)?;
            println!("{}", safety::stress::table(&s, &top));
            println!("wrote {}/{{stress.md, stress.json, rank*/}}", dir.display());
            Ok(())
        }
        SafetyCommand::Report(args) => {
            let files = safety::report::run_report(&args)?;
            let table = std::fs::read_to_string(&files[0])?;
            println!("{table}");
            print_wrote(&files);
            Ok(())
        }
        SafetyCommand::Interval(args) => {
            print!("{}", safety::interval_text(&args)?);
            Ok(())
        }
    }
}
