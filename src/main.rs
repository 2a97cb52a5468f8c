//! `skysep`: the umbrella CLI. Trains and evaluates fleet policies in the simulated
//! airspace, runs whole studies, and benchmarks every part; with no subcommand it runs the
//! default job (`skysep train` with its defaults: PPOA2C(X) + PPOA2C(Y) through the embedded
//! services, then a held-out evaluation).
//!
//! `cli` is the clap surface, `request` the train/eval requests, `jobs` what each command does.

mod bench;
mod bench_flood;
mod bench_service;
mod bluesky;
mod chaos;
mod cli;
mod compare;
mod density;
mod embedded;
mod eval;
mod experiment;
mod jobs;
mod ops;
mod pki;
mod plot;
mod replay;
mod request;
mod robustness;
mod train;
mod validation;

use clap::Parser;

use crate::cli::{BenchCommand, Cli, Command};
use crate::request::TrainRequest;

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    skysep_node::telemetry::init_logs(cli.log_format);
    match cli
        .command
        .unwrap_or(Command::Train(TrainRequest::default()))
    {
        Command::Eval(args) => jobs::run_eval(args),
        Command::Train(args) => jobs::run_train(args),
        Command::Experiment(args) => jobs::run_experiment(args),
        Command::Bench(BenchCommand::Sim(args)) => jobs::run_bench_sim(args),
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
        Command::Export(cli::ExportCommand::Bluesky(args)) => jobs::run_export_bluesky(args),
        Command::Robustness(args) => robustness::run_robustness(args),
        Command::Density(args) => density::run_density(args),
        Command::Compare(args) => compare::run_compare(args),
        Command::Scenario(cli::ScenarioCommand::Generate(args)) => {
            jobs::run_scenario_generate(args)
        }
    }
}
