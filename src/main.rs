//! `skysep`: the umbrella CLI. Evaluates fleet policies in the simulated airspace and
//! benchmarks the simulator; with no subcommand it runs the default job (the rule-based
//! baseline evaluation, `skysep eval`).

mod bench;
mod eval;
mod policy_spec;

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use skysep_actor::Scenario;
use skysep_actor::metrics::Summary;
use skysep_actor::policy::RuleParams;

use crate::policy_spec::PolicySpec;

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
    /// Measure speed.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Simulator ns per decision step (observation, mask and reward included; policy excluded).
    Sim(BenchSimArgs),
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
    /// Policy of fleet A as KIND:CONFIG (random, rule-based; config X or Y).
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
    /// One spec per scenario fleet: given ones, else rule-based on the fleet's own config.
    fn resolve(&self, sc: &Scenario) -> anyhow::Result<Vec<PolicySpec>> {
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
            spec.resolve_config(sc, flag)?;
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
                        kind: policy_spec::PolicyKind::RuleBased,
                        config: f.config.clone(),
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
    match cli.command.unwrap_or(Command::Eval(EvalArgs::default())) {
        Command::Eval(args) => run_eval(args),
        Command::Bench(BenchCommand::Sim(args)) => run_bench_sim(args),
    }
}

fn load_rule_params(path: &Option<PathBuf>) -> anyhow::Result<RuleParams> {
    let Some(p) = path else {
        return Ok(RuleParams::default());
    };
    let text = std::fs::read_to_string(p)
        .with_context(|| format!("--rule-params: cannot read {}", p.display()))?;
    toml::from_str(&text).map_err(|e| anyhow::anyhow!("--rule-params {}: {e}", p.display()))
}

fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    let sc = args.scenario.load()?;
    let policies = args.fleets.resolve(&sc)?;
    let configs = policies
        .iter()
        .map(|p| p.resolve_config(&sc, "policy"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    let threads = match args.threads {
        Some(0) => bail!("--threads: must be at least 1"),
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let plan = eval::EvalPlan {
        scenario: Arc::clone(&sc),
        policies: policies.clone(),
        configs,
        rule: load_rule_params(&args.rule_params)?,
        episodes: args.episodes,
        seed: args.seed,
        threads,
    };
    let combo: Vec<String> = policies
        .iter()
        .map(|p| p.to_string().replace(':', ""))
        .collect();
    let out = args.out.unwrap_or_else(|| {
        PathBuf::from("runs/eval").join(format!("{}-s{}", combo.join("+"), args.seed))
    });
    tracing::info!(scenario = %sc.name, episodes = args.episodes, threads, "evaluating {}", policies.iter().map(|p| p.to_string()).collect::<Vec<_>>().join(" + "));
    let start = std::time::Instant::now();
    let progress = eval::Progress::new("eval", args.episodes);
    let records = eval::run(&plan, &progress);
    let wall = start.elapsed().as_secs_f64();
    let summary = Summary::of(&sc, &records);
    let files = eval::write_outputs(&out, &plan, &records, &summary)?;
    println!("{}", eval::markdown_table(&plan, &summary.table_rows()));
    println!(
        "{} episodes in {wall:.2} s ({:.1} episodes/s, {threads} threads)",
        records.len(),
        records.len() as f64 / wall
    );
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
