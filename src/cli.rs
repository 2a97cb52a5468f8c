//! The `skysep` command line: the clap surface (commands and their flags). The flags of
//! `train` and `eval` are request types of their own (`skysep_lab::request`), so the experiment
//! runner builds the same values and records them as command lines.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use skysep_learner::device::DeviceChoice;
use skysep_node::telemetry::LogFormat;

use skysep_lab::bench_flood::BenchFloodArgs;
use skysep_lab::bench_service::BenchServiceArgs;
use skysep_lab::chaos::ChaosArgs;
use skysep_lab::request::{EvalRequest, ScenarioArgs, TrainRequest};

/// `skysep`.
#[derive(Parser, Debug)]
#[command(
    name = "skysep",
    version,
    about = "Train and evaluate deconfliction policies for drone fleets sharing one airspace"
)]
pub struct Cli {
    /// Log format on stderr: text or json.
    #[arg(long, global = true, default_value = "text", env = "SKYSEP_LOG_FORMAT")]
    pub log_format: LogFormat,
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Run evaluation episodes and print the paper's Table I column for one combination.
    Eval(EvalRequest),
    /// Train learnable fleets (ppoa2c) against each other or fixed policies, then evaluate.
    Train(TrainRequest),
    /// Clone the rule-based policy into each ppoa2c fleet's network from demonstration
    /// episodes, and write learner checkpoints that `train` starts from
    /// (docs/learning.md#a-warm-start-from-the-rule-based-policy).
    Imitate(skysep_lab::imitate::ImitateArgs),
    /// Run a whole study: every policy combination × seed trained (learnable ones) and
    /// evaluated, then Table I beside the paper's, figures and a report.
    Experiment(ExperimentArgs),
    /// Measure speed.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Run a campaign of the real binaries through seeded kill -9s, restarts, a learner swap
    /// and an extreme episode, then check it ended with exactly its target
    /// (docs/service.md#the-chaos-test).
    Chaos(ChaosArgs),
    /// Certificates for a deployment: a CA, and each identity's TLS directory (ca.pem,
    /// cert.pem, key.pem) that the binaries read with --tls-dir (docs/security.md).
    #[command(subcommand)]
    Pki(PkiCommand),
    /// A running deployment's state as JSON: the coordinator's campaign and each learner's
    /// Info (as an operator; docs/deploy.md).
    Status(StatusArgs),
    /// Coordinator journals.
    #[command(subcommand)]
    Journal(JournalCommand),
    /// One episode re-simulated and drawn: an animated GIF and a self-contained HTML player
    /// (docs/observability.md#replays).
    Replay(skysep_lab::replay::ReplayArgs),
    /// Write an episode in another tool's format.
    #[command(subcommand)]
    Export(ExportCommand),
    /// NMACs against position noise, observation and command delay and wind, for every
    /// policy combination given (docs/scenario.md#disturbances).
    Robustness(skysep_lab::robustness::RobustnessArgs),
    /// NMACs per flight-hour, arrivals per company and fairness against traffic density (the
    /// scenario's traffic times 1, 2, 5, 10, ...), for every policy combination given
    /// (docs/dense.md#the-density-study).
    Density(skysep_lab::density::DensityArgs),
    /// Several runs' held-out evaluations side by side: a table and a trade-off figure of
    /// fairness against NMACs and mission times.
    Compare(skysep_lab::compare::CompareArgs),
    /// Scenario files.
    #[command(subcommand)]
    Scenario(ScenarioCommand),
    /// How safe a policy combination is, with what confidence: Monte-Carlo campaigns of
    /// millions of episodes with exact intervals, and their report (docs/safety.md).
    #[command(subcommand)]
    Safety(SafetyCommand),
}

/// `skysep safety ...`.
#[derive(Subcommand, Debug)]
pub enum SafetyCommand {
    /// A plain Monte-Carlo campaign: N episodes on every core, constant memory, resumable;
    /// NMACs per flight-hour and per episode with exact intervals, per bottleneck, company
    /// pair and company, and every NMAC episode's seed (docs/safety.md#a-campaign).
    Run(Box<skysep_lab::safety::RunArgs>),
    /// The NMAC rate of a policy too safe for plain Monte Carlo: importance sampling over the
    /// episodes' launch slots and winds, its proposal fitted by the cross-entropy method; an
    /// unbiased estimate with its interval and effective sample size
    /// (docs/safety.md#rare-event-estimation).
    Rare(Box<skysep_lab::safety::rare::RareArgs>),
    /// The most likely distinct failures a rare-event run found: ranked by estimated
    /// probability, each with its replay, BlueSky `.scn` and the steps where separation was
    /// lost (docs/safety.md#stress-testing).
    Stress(skysep_lab::safety::stress::StressArgs),
    /// Several campaigns side by side: a table and the rate against traffic with its
    /// intervals and the 1e-6 per flight-hour line (docs/safety.md#the-report).
    Report(skysep_lab::safety::report::ReportArgs),
    /// The exact intervals of one count: Garwood's for events over an exposure, and
    /// Clopper–Pearson's for events among trials (docs/safety.md#how-to-read-the-numbers).
    Interval(skysep_lab::safety::IntervalArgs),
}

/// `skysep scenario ...`.
#[derive(Subcommand, Debug)]
pub enum ScenarioCommand {
    /// Write a generated city layout as a scenario file (docs/dense.md#generated-layouts).
    Generate(GenerateArgs),
}

/// Layout kinds `skysep scenario generate` makes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LayoutKind {
    /// One-way east–west and north–south corridors crossing at every intersection.
    Grid,
    /// Distribution centres with outbound spokes; neighbouring hubs' spokes cross.
    Radial,
    /// Routes through random shared merge points, each in one general direction.
    Random,
}

/// `skysep scenario generate`.
#[derive(Args, Debug)]
pub struct GenerateArgs {
    /// The layout.
    #[arg(long, value_enum, default_value_t = LayoutKind::Grid)]
    pub layout: LayoutKind,
    /// Grid: east–west corridors [default: 4].
    #[arg(long)]
    pub rows: Option<u32>,
    /// Grid: north–south corridors [default: 4].
    #[arg(long)]
    pub cols: Option<u32>,
    /// Grid: distance between neighbouring corridors, metres [default: 2000].
    #[arg(long)]
    pub spacing_m: Option<f64>,
    /// Radial: distribution centres, on a square grid [default: 4].
    #[arg(long)]
    pub hubs: Option<u32>,
    /// Radial: distance between neighbouring hubs, metres [default: 6000].
    #[arg(long)]
    pub hub_spacing_m: Option<f64>,
    /// Radial: outbound spokes per hub [default: 14].
    #[arg(long)]
    pub spokes: Option<u32>,
    /// Radial: length of each spoke, metres [default: 5000].
    #[arg(long)]
    pub spoke_length_m: Option<f64>,
    /// Random: the generator's seed [default: 1].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Random: merge points scattered over the square, at least 1 km apart [default: 60].
    #[arg(long)]
    pub points: Option<u32>,
    /// Random: routes [default: 120].
    #[arg(long)]
    pub routes: Option<u32>,
    /// Random: merge points each route flies through [default: 4].
    #[arg(long)]
    pub hops: Option<u32>,
    /// Random: side of the square the merge points lie in, metres [default: 16000].
    #[arg(long)]
    pub area_m: Option<f64>,
    /// Companies (fleets A, B, ...); corridors, spokes or routes go to them in turn.
    #[arg(long, default_value_t = 4)]
    pub companies: u32,
    /// Aircraft each company launches per corridor and episode.
    #[arg(long, default_value_t = 5)]
    pub aircraft_per_route: u32,
    /// Launch slots per corridor (default: the aircraft per route plus a fifth).
    #[arg(long)]
    pub slots: Option<u32>,
    /// Time between launch slots, seconds.
    #[arg(long, default_value_t = 5.0)]
    pub interval_s: f64,
    /// Cap on intruder slots per observation (`observation.max_intruders`).
    #[arg(long)]
    pub max_intruders: Option<u32>,
    /// The scenario's name (default: from the parameters).
    #[arg(long)]
    pub name: Option<String>,
    /// Where to write it (default: stdout).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

/// `skysep export ...`.
#[derive(Subcommand, Debug)]
pub enum ExportCommand {
    /// The scenario and an episode's spawn schedule and speeds as a BlueSky `.scn` file
    /// (docs/observability.md#bluesky-export).
    Bluesky(ExportBlueskyArgs),
}

/// `skysep export bluesky`.
#[derive(Args, Debug)]
pub struct ExportBlueskyArgs {
    #[command(flatten)]
    pub episode: skysep_lab::replay::EpisodeArgs,
    /// The `.scn` file to write (default: RUN/replays/ep<N>/episode.scn, or runs/replay/s<SEED>/episode.scn).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// BlueSky aircraft type of every aircraft.
    #[arg(long, default_value = "M600")]
    pub aircraft_type: String,
    /// Flight altitude, feet (the simulator is two-dimensional).
    #[arg(long, default_value_t = 200.0)]
    pub altitude_ft: f64,
    /// Leave out the speeds the policies chose (no SPD commands).
    #[arg(long)]
    pub no_speeds: bool,
}

/// `skysep status`.
#[derive(Args, Debug)]
pub struct StatusArgs {
    /// The coordinator's address (http:// or https://).
    #[arg(long)]
    pub coordinator: Option<String>,
    /// A learner to ask for Info, as FLEET=URL (repeatable).
    #[arg(long)]
    pub learner: Vec<String>,
    /// An operator's TLS directory (a platform operator may ask every server).
    #[arg(long, env = "SKYSEP_TLS_DIR")]
    pub tls_dir: Option<PathBuf>,
    /// Plaintext gRPC.
    #[arg(long, env = "SKYSEP_INSECURE", conflicts_with = "tls_dir")]
    pub insecure: bool,
    /// Deadline of each call in seconds.
    #[arg(long, default_value_t = 5.0)]
    pub timeout_s: f64,
}

/// `skysep journal ...`.
#[derive(Subcommand, Debug)]
pub enum JournalCommand {
    /// Check that a journal (episodes.jsonl, or - for stdin) holds exactly its campaign's
    /// episodes: each index once, with the campaign's seed for it, both phases complete.
    Check(JournalCheckArgs),
}

/// `skysep journal check`.
#[derive(Args, Debug)]
pub struct JournalCheckArgs {
    /// The journal file, or - for stdin.
    pub journal: PathBuf,
    /// The campaign's seed.
    #[arg(long)]
    pub seed: u64,
    /// The campaign's training episodes.
    #[arg(long)]
    pub episodes: u64,
    /// The campaign's evaluation episodes.
    #[arg(long)]
    pub eval_episodes: u64,
}

/// `skysep pki ...`.
#[derive(Subcommand, Debug)]
pub enum PkiCommand {
    /// Make a CA (ca.pem, ca.key) in DIR.
    Init {
        /// Where the CA goes.
        #[arg(long, default_value = "pki/ca")]
        out: PathBuf,
        /// Validity in days.
        #[arg(long, default_value_t = 3650)]
        days: u32,
        /// Replace an existing CA (every certificate it issued stops being trusted).
        #[arg(long)]
        force: bool,
    },
    /// Issue one identity's certificate and key, signed by the CA.
    Issue(PkiIssueArgs),
    /// Everything a local deployment needs under DIR, keeping what exists: the CA, the
    /// coordinator, each company's learner and operator, the actors and an operator `ops`.
    Dev {
        /// The PKI folder.
        #[arg(long, default_value = "pki")]
        out: PathBuf,
        /// Companies (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "A,B")]
        companies: Vec<String>,
        /// Actor ids (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "actor-1,actor-2")]
        actors: Vec<String>,
        /// Validity of the certificates in days (the CA's is ten times this).
        #[arg(long, default_value_t = 365)]
        days: u32,
    },
}

/// `skysep pki issue`.
#[derive(Args, Debug)]
pub struct PkiIssueArgs {
    /// The role: coordinator, learner, actor or operator.
    pub role: PkiRole,
    /// The company (learner; operator of one company).
    #[arg(long)]
    pub company: Option<String>,
    /// The id (actor) or name (operator).
    #[arg(long)]
    pub id: Option<String>,
    /// The CA's directory.
    #[arg(long, default_value = "pki/ca")]
    pub ca: PathBuf,
    /// Output directory (default pki/<role-name>, e.g. pki/learner-a).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// More DNS names for a server certificate (clients check the role's own name, e.g.
    /// learner.a.skysep; extra names serve other tools).
    #[arg(long)]
    pub dns: Vec<String>,
    /// Validity in days.
    #[arg(long, default_value_t = 365)]
    pub days: u32,
}

/// A role `skysep pki issue` makes a certificate for.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum PkiRole {
    /// The coordinator.
    Coordinator,
    /// A company's learner (--company).
    Learner,
    /// A rollout worker (--id).
    Actor,
    /// An operator (--id NAME; --company for one company's).
    Operator,
}

#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// `paper` (the built-in study, docs/study.md#6-the-experiments-and-the-table) or an experiment TOML file.
    #[arg(value_name = "paper|FILE")]
    pub which: String,
    /// Output directory (default: runs/experiment/<name>, with the overrides in the name).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Override: training episodes per learnable cell.
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Override: number of seeds (the first N of the file's).
    #[arg(long)]
    pub seeds: Option<u64>,
    /// Override: evaluation episodes per cell.
    #[arg(long)]
    pub eval_episodes: Option<u64>,
    /// Cells at a time (default: one per core); the cores are split among them. A cell alone
    /// leaves cores idle while its actor simulates, so this default ran the study 2.2× faster
    /// than one cell at a time on a 2-core machine (docs/experiments.md).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Learner device.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// Run nothing: rebuild the table, figures and report from the cells finished so far
    /// (e.g. while the experiment runs in another terminal).
    #[arg(long)]
    pub report_only: bool,
}

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Simulator ns per decision step (observation, mask and reward included; policy excluded).
    Sim(BenchSimArgs),
    /// Learner ms per PPO update (2,400 samples × 8 epochs) on 1 and 2 CPU threads (and CUDA).
    Learner(BenchLearnerArgs),
    /// Actor µs per pure-Rust PPOA2C forward of 20 aircraft.
    Policy(BenchPolicyArgs),
    /// Service over loopback: transitions/s into a learner, weights latency to 10 actors,
    /// episodes/s with 1 and 2 actor processes.
    Service(BenchServiceArgs),
    /// What an open dashboard page costs the coordinator: episodes/s and its process CPU with
    /// no page and with pages open, 1 and 2 actor processes (docs/observability.md).
    Dashboard(BenchDashboardArgs),
    /// A learner process under a flood of never-finishing pushes: its RSS before, at the
    /// peak and after, what the flood was answered, and whether a real push still lands.
    Flood(BenchFloodArgs),
}

#[derive(Args, Debug)]
pub struct BenchDashboardArgs {
    /// Pages open at once (each polls as the dashboard does).
    #[arg(long, default_value_t = 1)]
    pub pages: u32,
    /// Episodes per leg.
    #[arg(long, default_value_t = 400)]
    pub episodes: u64,
}

#[derive(Args, Debug)]
pub struct BenchLearnerArgs {
    /// Updates to time per setting (after one warm-up).
    #[arg(long, default_value_t = 10)]
    pub updates: usize,
    /// Samples per update.
    #[arg(long, default_value_t = 2400)]
    pub samples: usize,
    /// Device(s) to time: cpu, cuda or auto (auto adds CUDA when there is one).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

#[derive(Args, Debug)]
pub struct BenchPolicyArgs {
    /// Forward passes to time.
    #[arg(long, default_value_t = 20000)]
    pub iters: usize,
}

/// `skysep bench sim --neighbours`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum NeighboursArg {
    /// The grid above 64 aircraft, all pairs below.
    Auto,
    /// Always the grid.
    Grid,
    /// Every pair.
    AllPairs,
}

impl From<NeighboursArg> for skysep_sim::neighbours::Neighbours {
    fn from(n: NeighboursArg) -> Self {
        match n {
            NeighboursArg::Auto => Self::Auto,
            NeighboursArg::Grid => Self::Grid,
            NeighboursArg::AllPairs => Self::AllPairs,
        }
    }
}

#[derive(Args, Debug)]
pub struct BenchSimArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Episodes to run.
    #[arg(long, default_value_t = 300)]
    pub episodes: u64,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Every fleet flies this many aircraft per route (spawn slots raised to fit): denser
    /// traffic on the same layout.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub aircraft_per_route: Option<u32>,
    /// How to find neighbours: `auto` (the grid above 64 aircraft), `grid`, or `all-pairs`
    /// (the reference); all give the same episodes.
    #[arg(long, value_enum, default_value_t = NeighboursArg::Auto)]
    pub neighbours: NeighboursArg,
    /// Also the cost per aircraft-step of the steps with about these numbers of aircraft
    /// deciding (within a quarter), e.g. `20,100,500,2000`: one layout's cost against its
    /// traffic as an episode fills and empties (docs/dense.md#linear-cost).
    #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub alive_at: Vec<u32>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use skysep_lab::request::{
        ActionArg, AttributionArg, DisturbanceArgs, EvalRequest, FleetArgs, ScenarioArgs,
        TrainMode, TrainRequest,
    };
    use skysep_learner::device::DeviceChoice;

    fn parse(cmd: &[String]) -> Command {
        Cli::try_parse_from(cmd)
            .unwrap_or_else(|e| panic!("{}: {e}", cmd.join(" ")))
            .command
            .expect("a subcommand")
    }

    #[test]
    fn a_train_request_parses_back_from_its_command_line() {
        let r = TrainRequest {
            scenario: ScenarioArgs {
                scenario: Some("runs/x/scenario.toml".into()),
            },
            fleets: FleetArgs {
                a: None,
                b: Some("rule-based:Y".parse().unwrap()),
                fleet: vec![("A".into(), "ppoa2c:X@runs/a.safetensors".parse().unwrap())],
            },
            episodes: 50,
            seed: 3,
            eval_episodes: 20,
            device: DeviceChoice::Cpu,
            ppo: Some("ppo.toml".into()),
            embed: 32,
            checkpoint_every: 10,
            validate_every: 5,
            validation_episodes: 7,
            fairness: 1.5,
            out: Some("runs/cell".into()),
            mode: TrainMode::Sync,
            actors: 2,
            slots: 3,
            no_lockstep: true,
            max_policy_lag: 7,
            threads: Some(1),
            ..TrainRequest::default()
        };
        match parse(&r.to_command_line()) {
            Command::Train(back) => assert_eq!(back, r),
            other => panic!("{other:?}"),
        }
        match parse(&TrainRequest::default().to_command_line()) {
            Command::Train(back) => assert_eq!(back, TrainRequest::default()),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn an_eval_request_parses_back_from_its_command_line() {
        let r = EvalRequest {
            fleets: FleetArgs {
                a: Some("random:X".parse().unwrap()),
                b: None,
                fleet: Vec::new(),
            },
            episodes: 9,
            seed: 2,
            threads: Some(2),
            rule_params: Some("rule.toml".into()),
            out: Some("runs/e".into()),
            ppo_actions: ActionArg::Sample,
            disturbance: DisturbanceArgs {
                position_noise_m: Some(10.0),
                observation_delay_steps: Some(1),
                command_delay_steps: None,
                wind_mps: Some(2.5),
                detection_sample_s: Some(3.0),
                attribution: Some(AttributionArg::Routes),
                dead_reckoning: true,
            },
            ..EvalRequest::default()
        };
        match parse(&r.to_command_line()) {
            Command::Eval(back) => assert_eq!(back, r),
            other => panic!("{other:?}"),
        }
    }
}
