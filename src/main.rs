//! `skysep`: the umbrella CLI. Evaluates fleet policies in the simulated airspace and
//! benchmarks the simulator; with no subcommand it runs the default job (the rule-based
//! baseline evaluation, `skysep eval`).

mod bench;
mod bench_service;
mod embedded;
mod eval;
mod experiment;
mod plot;
mod train;

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use skysep_learner::PpoConfig;
use skysep_learner::device::DeviceChoice;
use skysep_sim::Scenario;
use skysep_sim::metrics::Summary;
use skysep_sim::model::NetSpec;
use skysep_sim::policy::{ActionMode, RuleParams};
use skysep_sim::scenario::AircraftConfig;

use skysep_sim::policy::PolicySpec;

#[derive(Parser, Debug)]
#[command(
    name = "skysep",
    version,
    about = "Train and evaluate deconfliction policies for drone fleets sharing one airspace"
)]
struct Cli {
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text, env = "SKYSEP_LOG_FORMAT")]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run evaluation episodes and print the paper's Table I column for one combination.
    Eval(EvalArgs),
    /// Train learnable fleets (ppoa2c) against each other or fixed policies, then evaluate.
    Train(TrainArgs),
    /// Run a whole study: every policy combination × seed trained (learnable ones) and
    /// evaluated, then Table I beside the paper's, figures and a report.
    Experiment(ExperimentArgs),
    /// Measure speed.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Args, Debug)]
struct ExperimentArgs {
    /// `paper` (the built-in study of SPEC §6) or an experiment TOML file.
    #[arg(value_name = "paper|FILE")]
    which: String,
    /// Output directory (default: runs/experiment/<name>, with the overrides in the name).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Override: training episodes per learnable cell.
    #[arg(long)]
    episodes: Option<u64>,
    /// Override: number of seeds (the first N of the file's).
    #[arg(long)]
    seeds: Option<u64>,
    /// Override: evaluation episodes per cell.
    #[arg(long)]
    eval_episodes: Option<u64>,
    /// Cells at a time (default: one per core); the cores are split among them. A cell alone
    /// leaves cores idle while its actor simulates, so this default ran the study 2.2× faster
    /// than one cell at a time on a 2-core machine (docs/experiments.md).
    #[arg(long)]
    jobs: Option<usize>,
    /// Learner device.
    #[arg(long, default_value = "auto")]
    device: DeviceChoice,
    /// Run nothing: rebuild the table, figures and report from the cells finished so far
    /// (e.g. while the experiment runs in another terminal).
    #[arg(long)]
    report_only: bool,
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Simulator ns per decision step (observation, mask and reward included; policy excluded).
    Sim(BenchSimArgs),
    /// Learner ms per PPO update (2,400 samples × 8 epochs) on 1 and 2 CPU threads (and CUDA).
    Learner(BenchLearnerArgs),
    /// Actor µs per pure-Rust PPOA2C forward of 20 aircraft.
    Policy(BenchPolicyArgs),
    /// Service over loopback: transitions/s into a learner, weights latency to 10 actors,
    /// episodes/s with 1 and 2 actor processes.
    Service(BenchServiceArgs),
}

#[derive(Args, Debug)]
struct BenchServiceArgs {
    /// Episodes pushed into the learner for the acceptance figure.
    #[arg(long, default_value_t = 200)]
    episodes: u64,
    /// Weight versions timed for the latency figure.
    #[arg(long, default_value_t = 30)]
    versions: u32,
    /// Episodes per actor-count setting.
    #[arg(long, default_value_t = 200)]
    actor_episodes: u64,
}

#[derive(Args, Debug)]
struct BenchLearnerArgs {
    /// Updates to time per setting (after one warm-up).
    #[arg(long, default_value_t = 10)]
    updates: usize,
    /// Samples per update.
    #[arg(long, default_value_t = 2400)]
    samples: usize,
    /// Device(s) to time: cpu, cuda or auto (auto adds CUDA when there is one).
    #[arg(long, default_value = "auto")]
    device: DeviceChoice,
}

#[derive(Args, Debug)]
struct BenchPolicyArgs {
    /// Forward passes to time.
    #[arg(long, default_value_t = 20000)]
    iters: usize,
}

#[derive(Args, Debug, Clone)]
struct ScenarioArgs {
    /// Scenario TOML file (default: the built-in Frisco scenario).
    #[arg(long, value_name = "FILE")]
    scenario: Option<PathBuf>,
}

impl ScenarioArgs {
    fn load(&self) -> anyhow::Result<Arc<Scenario>> {
        Ok(Arc::new(match &self.scenario {
            Some(p) => Scenario::from_path(p)?,
            None => Scenario::frisco(),
        }))
    }
}

#[derive(Args, Debug, Clone)]
struct FleetArgs {
    /// Policy of fleet A as KIND:CONFIG (random, rule-based, ppoa2c[@CHECKPOINT]; config X or Y).
    #[arg(long = "a", value_name = "SPEC")]
    a: Option<PolicySpec>,
    /// Policy of fleet B as KIND:CONFIG.
    #[arg(long = "b", value_name = "SPEC")]
    b: Option<PolicySpec>,
    /// Policy of any fleet by name, NAME=KIND:CONFIG (repeatable; for scenarios with other fleets).
    #[arg(long = "fleet", value_name = "NAME=SPEC", value_parser = parse_fleet_spec)]
    fleet: Vec<(String, PolicySpec)>,
}

fn parse_fleet_spec(s: &str) -> Result<(String, PolicySpec), String> {
    let (name, spec) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected NAME=KIND:CONFIG"))?;
    Ok((name.to_string(), spec.parse()?))
}

impl FleetArgs {
    /// One spec per scenario fleet: given ones, else `default` on the fleet's own config.
    /// [`FleetArgs::resolve`] plus each fleet's resolved aircraft configuration.
    fn resolve_with_configs(
        &self,
        sc: &Scenario,
        default: skysep_sim::policy::PolicyKind,
    ) -> anyhow::Result<(Vec<PolicySpec>, Vec<AircraftConfig>)> {
        let policies = self.resolve(sc, default)?;
        let configs = policies
            .iter()
            .map(|p| {
                p.resolve_config(sc)
                    .map_err(|e| anyhow::anyhow!("policy: {e}"))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok((policies, configs))
    }

    fn resolve(
        &self,
        sc: &Scenario,
        default: skysep_sim::policy::PolicyKind,
    ) -> anyhow::Result<Vec<PolicySpec>> {
        let mut given: Vec<(String, PolicySpec, String)> = Vec::new();
        if let Some(a) = &self.a {
            given.push(("A".into(), a.clone(), "--a".into()));
        }
        if let Some(b) = &self.b {
            given.push(("B".into(), b.clone(), "--b".into()));
        }
        for (n, s) in &self.fleet {
            given.push((n.clone(), s.clone(), format!("--fleet {n}=")));
        }
        for (name, spec, flag) in &given {
            if sc.fleet_index(name).is_none() {
                let known: Vec<&str> = sc.fleets.iter().map(|f| f.name.as_str()).collect();
                bail!(
                    "{flag}: scenario `{}` has no fleet `{name}` (fleets: {})",
                    sc.name,
                    known.join(", ")
                );
            }
            spec.resolve_config(sc)
                .map_err(|e| anyhow::anyhow!("{flag}: {e}"))?;
        }
        Ok(sc
            .fleets
            .iter()
            .map(|f| {
                given
                    .iter()
                    .rev()
                    .find(|g| g.0 == f.name)
                    .map(|g| g.1.clone())
                    .unwrap_or(PolicySpec {
                        kind: default,
                        config: f.config.clone(),
                        checkpoint: None,
                    })
            })
            .collect())
    }
}

#[derive(Args, Debug, Clone)]
struct EvalArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    #[command(flatten)]
    fleets: FleetArgs,
    /// Number of evaluation episodes.
    #[arg(long, default_value_t = 300)]
    episodes: u64,
    /// Base seed (episode i uses a seed derived from it and i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Rule-based thresholds as a TOML file (fields of RuleParams; see docs/scenario.md).
    #[arg(long, value_name = "FILE")]
    rule_params: Option<PathBuf>,
    /// Output directory (default: runs/eval/<policies>-s<seed>).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// How ppoa2c policies pick actions when evaluated.
    #[arg(long, value_enum, default_value_t = ActionArg::Greedy)]
    ppo_actions: ActionArg,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ActionArg {
    /// The most likely action.
    Greedy,
    /// Sampled from the policy.
    Sample,
}

impl From<ActionArg> for ActionMode {
    fn from(a: ActionArg) -> Self {
        match a {
            ActionArg::Greedy => ActionMode::Greedy,
            ActionArg::Sample => ActionMode::Sample,
        }
    }
}

#[derive(Args, Debug, Clone)]
struct TrainArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    #[command(flatten)]
    fleets: FleetArgs,
    /// Training episodes.
    #[arg(long, default_value_t = 2500)]
    episodes: u64,
    /// Base seed (training and evaluation episodes use disjoint seeds derived from it).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Held-out evaluation episodes after training (0 skips).
    #[arg(long, default_value_t = 300)]
    eval_episodes: u64,
    /// Learner device.
    #[arg(long, default_value = "auto")]
    device: DeviceChoice,
    /// PPO hyperparameters as a TOML file (fields of PpoConfig; see docs/learning.md).
    #[arg(long, value_name = "FILE")]
    ppo: Option<PathBuf>,
    /// Embedding width of fresh networks.
    #[arg(long, default_value_t = 64)]
    embed: usize,
    /// Hidden width of fresh networks.
    #[arg(long, default_value_t = 128)]
    hidden: usize,
    /// Checkpoint every this many episodes.
    #[arg(long, default_value_t = 250)]
    checkpoint_every: u64,
    /// Rule-based thresholds for fixed rule-based fleets (TOML).
    #[arg(long, value_name = "FILE")]
    rule_params: Option<PathBuf>,
    /// Run directory (default: runs/train/<policies>-s<seed>).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// embedded: coordinator, learners and actors as gRPC servers in this process (the
    /// same code path as separate processes); sync: one plain loop, no services.
    #[arg(long, value_enum, default_value_t = TrainMode::Embedded)]
    mode: TrainMode,
    /// Embedded: actor workers.
    #[arg(long, default_value_t = 1)]
    actors: u32,
    /// Embedded: episode slots per actor.
    #[arg(long, default_value_t = 1)]
    slots: u32,
    /// Embedded: let actors run ahead of the learners (bounded by --max-policy-lag) instead
    /// of starting each episode on the weights of the previous one's update.
    #[arg(long)]
    no_lockstep: bool,
    /// Embedded: learners refuse episodes more than this many versions old.
    #[arg(long, default_value_t = 4)]
    max_policy_lag: u64,
    /// Cores the run may use (default: all); the learners split them. libtorch's float
    /// rounding depends on its thread count, so a run repeats bit for bit only with the same
    /// value here.
    #[arg(long)]
    threads: Option<usize>,
}

/// How `skysep train` runs.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum TrainMode {
    /// Services on loopback in one process.
    Embedded,
    /// A plain synchronous loop.
    Sync,
}

impl Default for TrainArgs {
    fn default() -> Self {
        Self {
            scenario: ScenarioArgs { scenario: None },
            fleets: FleetArgs {
                a: Some(PolicySpec {
                    kind: skysep_sim::policy::PolicyKind::Ppoa2c,
                    config: "X".into(),
                    checkpoint: None,
                }),
                b: Some(PolicySpec {
                    kind: skysep_sim::policy::PolicyKind::Ppoa2c,
                    config: "Y".into(),
                    checkpoint: None,
                }),
                fleet: Vec::new(),
            },
            episodes: 2500,
            seed: 0,
            eval_episodes: 300,
            device: DeviceChoice::Auto,
            ppo: None,
            embed: 64,
            hidden: 128,
            checkpoint_every: 250,
            rule_params: None,
            out: None,
            mode: TrainMode::Embedded,
            actors: 1,
            slots: 1,
            no_lockstep: false,
            max_policy_lag: 4,
            threads: None,
        }
    }
}

impl Default for EvalArgs {
    fn default() -> Self {
        Self {
            scenario: ScenarioArgs { scenario: None },
            fleets: FleetArgs {
                a: None,
                b: None,
                fleet: Vec::new(),
            },
            episodes: 300,
            seed: 0,
            threads: None,
            rule_params: None,
            out: None,
            ppo_actions: ActionArg::Greedy,
        }
    }
}

#[derive(Args, Debug)]
struct BenchSimArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Episodes to run.
    #[arg(long, default_value_t = 300)]
    episodes: u64,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn init_tracing(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => b.init(),
        LogFormat::Json => b.json().init(),
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    init_tracing(cli.log_format);
    match cli.command.unwrap_or(Command::Train(TrainArgs::default())) {
        Command::Eval(args) => run_eval(args),
        Command::Train(args) => run_train(args),
        Command::Experiment(args) => run_experiment(args),
        Command::Bench(BenchCommand::Sim(args)) => run_bench_sim(args),
        Command::Bench(BenchCommand::Learner(args)) => {
            bench::learner(args.updates, args.samples, args.device)
        }
        Command::Bench(BenchCommand::Policy(args)) => bench::policy(args.iters),
        Command::Bench(BenchCommand::Service(args)) => {
            bench_service::run(args.episodes, args.versions, args.actor_episodes)
        }
    }
}

/// Reads an optional TOML file given by `flag` (defaults when absent); errors name the flag.
fn load_toml<T: serde::de::DeserializeOwned + Default>(
    path: &Option<PathBuf>,
    flag: &str,
) -> anyhow::Result<T> {
    let Some(p) = path else {
        return Ok(T::default());
    };
    let text = std::fs::read_to_string(p)
        .with_context(|| format!("{flag}: cannot read {}", p.display()))?;
    toml::from_str(&text).map_err(|e| anyhow::anyhow!("{flag} {}: {e}", p.display()))
}

fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    let done = eval_job(&args, false)?;
    println!("{}", done.table);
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
struct EvalJob {
    /// The Table I column as Markdown.
    table: String,
    /// Files written.
    files: Vec<PathBuf>,
    /// Episodes run.
    episodes: usize,
    /// Seconds.
    wall_s: f64,
    /// Worker threads used.
    threads: usize,
}

/// `skysep eval`: runs the episodes and writes the outputs, with a progress bar unless
/// `quiet` (an experiment's cell).
fn eval_job(args: &EvalArgs, quiet: bool) -> anyhow::Result<EvalJob> {
    let sc = args.scenario.load()?;
    let (policies, configs) = args
        .fleets
        .resolve_with_configs(&sc, skysep_sim::policy::PolicyKind::RuleBased)?;
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    let threads = match args.threads {
        Some(0) => bail!("--threads: must be at least 1"),
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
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
        files,
        episodes: records.len(),
        wall_s,
        threads,
    })
}

fn run_experiment(args: ExperimentArgs) -> anyhow::Result<()> {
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

fn run_bench_sim(args: BenchSimArgs) -> anyhow::Result<()> {
    let sc = args.scenario.load()?;
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    let configs = sc
        .fleets
        .iter()
        .map(|f| sc.config(&f.config).context("fleet config"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    // A short warm-up so the first episodes do not pay for page faults and cold caches.
    bench::sim(Arc::clone(&sc), configs.clone(), 10, u64::MAX);
    let r = bench::sim(Arc::clone(&sc), configs, args.episodes, args.seed);
    println!(
        "scenario {}: {} aircraft, random policy, 1 thread",
        sc.name,
        sc.aircraft_count()
    );
    println!(
        "{} episodes, {} decision steps, {} aircraft-steps",
        r.episodes, r.steps, r.aircraft_steps
    );
    println!("{:.1} ns per aircraft-step", r.ns_per_aircraft_step());
    println!(
        "sim: {:.0} ns per {} s decision step, {:.1} episodes/s",
        r.ns_per_step(),
        sc.timing.dt_s,
        r.episodes_per_s()
    );
    Ok(())
}

fn run_train(args: TrainArgs) -> anyhow::Result<()> {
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
struct TrainJob {
    /// Run directory.
    out: PathBuf,
    /// Seconds spent training (evaluation excluded).
    train_wall_s: f64,
    /// Summary of the last 100 training episodes.
    last100: Summary,
    /// The evaluation's Table I column as Markdown (None when evaluation was skipped).
    eval_table: Option<String>,
}

/// `skysep train`: trains, draws the learning curve, evaluates. `shared` progress (an
/// experiment's) counts its training episodes instead of bars of its own (the quick
/// evaluation is not shown then); `cores` bounds the threads it uses.
fn train_job(
    args: &TrainArgs,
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
    let device = args.device.resolve().map_err(|e| anyhow::anyhow!(e))?;
    let combo: Vec<String> = policies
        .iter()
        .map(|p| p.label().replace(':', ""))
        .collect();
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs/train").join(format!("{}-s{}", combo.join("+"), args.seed))
    });
    let plan = train::TrainPlan {
        scenario: Arc::clone(&sc),
        policies: policies.clone(),
        configs: configs.clone(),
        rule: load_toml::<RuleParams>(&args.rule_params, "--rule-params")?,
        episodes: args.episodes,
        seed: args.seed,
        ppo: load_toml::<PpoConfig>(&args.ppo, "--ppo")?,
        ppo_explicit: args.ppo.is_some(),
        net: NetSpec {
            embed: args.embed,
            hidden: args.hidden,
        },
        device,
        checkpoint_every: args.checkpoint_every,
        out: out.clone(),
        cores: cores.max(1),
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
            },
            progress,
        )?,
    };
    let last100 = train::trailing_summary(&sc, &outcome.records, 100);
    let png = out.join("learning_curve.png");
    match plot::learning_curve(&sc, &outcome.records, &png) {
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
    let eval_policies: Vec<PolicySpec> = policies
        .iter()
        .zip(&outcome.checkpoints)
        .map(|(p, c)| PolicySpec {
            checkpoint: c.clone().or_else(|| p.checkpoint.clone()),
            ..p.clone()
        })
        .collect();
    let weights = eval_policies
        .iter()
        .map(|p| load_weights(p, "checkpoint"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let plan = eval::EvalPlan {
        scenario: Arc::clone(&sc),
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
    let summary = Summary::of(&sc, &records);
    eval::write_outputs(&out.join("eval"), &plan, &records, &summary)?;
    job.eval_table = Some(eval::markdown_table(&plan, &summary.table_rows()));
    Ok(job)
}

/// Loads the ppoa2c weights `spec` points at (None for other kinds or no path).
fn load_weights(
    spec: &PolicySpec,
    flag: &str,
) -> anyhow::Result<Option<std::sync::Arc<skysep_sim::policy::Ppoa2cWeights>>> {
    let Some(path) = &spec.checkpoint else {
        return Ok(None);
    };
    let bytes =
        std::fs::read(path).with_context(|| format!("{flag}: cannot read {}", path.display()))?;
    let w = skysep_sim::policy::Ppoa2cWeights::from_safetensors(&bytes)
        .with_context(|| format!("{flag}: {}", path.display()))?;
    Ok(Some(std::sync::Arc::new(w)))
}
