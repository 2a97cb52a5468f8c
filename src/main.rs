//! `skysep`: the umbrella CLI. Trains and evaluates fleet policies in the simulated
//! airspace, runs whole studies, and benchmarks every part; with no subcommand it runs the
//! default job (`skysep train` with its defaults: PPOA2C(X) + PPOA2C(Y) through the embedded
//! services, then a held-out evaluation).
//!
//! `cli` is the clap surface, `commands` what each command prints around its job, `ops` the
//! operator commands and `pki` the certificates; the jobs themselves are `skysep-lab`'s.

mod cli;
mod commands;
mod ops;
mod pki;

use clap::Parser;

use crate::cli::{BenchCommand, Cli, Command};
use skysep_lab::request::TrainRequest;
use skysep_lab::{bench, bench_flood, bench_service, chaos, compare, density, replay, robustness};

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    skysep_node::telemetry::init_logs(cli.log_format);
    match cli
        .command
        .unwrap_or(Command::Train(TrainRequest::default()))
    {
        Command::Eval(args) => commands::run_eval(args),
        Command::Train(args) => commands::run_train(args),
        Command::Experiment(args) => commands::run_experiment(args),
        Command::Imitate(args) => skysep_lab::imitate::run_imitate(args),
        Command::Bench(BenchCommand::Sim(args)) => commands::run_bench_sim(args),
        Command::Bench(BenchCommand::Learner(args)) => {
            bench::learner(args.updates, args.samples, args.device)
        }
        Command::Bench(BenchCommand::Policy(args)) => bench::policy(args.iters),
        Command::Bench(BenchCommand::Service(args)) => bench_service::run(&args),
        Command::Bench(BenchCommand::Flood(args)) => bench_flood::run(args),
        Command::Bench(BenchCommand::Dashboard(args)) => {
            bench_service::dashboard(args.pages, args.episodes)
        }
        Command::Chaos(args) => chaos::run(args),
        Command::Pki(cmd) => pki::run(cmd),
        Command::Status(args) => ops::run_status(args),
        Command::Journal(cli::JournalCommand::Check(args)) => ops::run_journal_check(args),
        Command::Replay(args) => replay::run_replay(args),
        Command::Export(cli::ExportCommand::Bluesky(args)) => commands::run_export_bluesky(args),
        Command::Robustness(args) => robustness::run_robustness(args),
        Command::Density(args) => density::run_density(args),
        Command::Compare(args) => compare::run_compare(args),
        Command::Scenario(cli::ScenarioCommand::Generate(args)) => {
            commands::run_scenario_generate(args)
        }
        Command::Safety(cmd) => commands::run_safety(cmd),
    }
}
