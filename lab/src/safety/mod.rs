//! `skysep safety`: how safe a policy combination is, with what confidence, and where it
//! fails (docs/safety.md). `run` is a plain Monte-Carlo campaign of any number of episodes
//! on every core in constant memory, resumable, that reports NMACs per flight-hour and per
//! episode with exact intervals per bottleneck, company pair and company, and lists every
//! NMAC episode's seed for `skysep replay`; `interval` is its interval arithmetic on its
//! own; `report` puts several campaigns in one table and figure.

pub mod campaign;
pub mod interval;
pub mod proposal;
pub mod rare;
pub mod report;
pub mod stress;
pub mod summary;
pub mod tally;

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use skysep_sim::policy::{PolicyKind, RuleParams};
use skysep_sim::setup::EpisodeSetup;

use crate::load::{load_toml, load_weights};
use crate::request::{ActionArg, DisturbanceArgs, FleetArgs, ScenarioArgs};
pub use summary::CampaignSummary;

/// What a campaign flies: the scenario, policies, traffic, disturbances, seeds and cores
/// (shared by `skysep safety run`, `rare` and `stress`).
#[derive(Args, Debug, Clone)]
pub struct FlyArgs {
    /// The scenario file (the built-in Frisco layout when absent).
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Each company's policy (default: rule-based on the company's own configuration).
    #[command(flatten)]
    pub fleets: FleetArgs,
    /// The scenario's traffic times this (docs/dense.md#the-density-study); 1 flies it as is.
    #[arg(long, default_value_t = 1)]
    pub traffic: u32,
    /// Disturbances on top of the scenario's.
    #[command(flatten)]
    pub disturbance: DisturbanceArgs,
    /// Base seed (in `run`, episode i flies the seed `skysep eval --seed` gives its episode i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Episodes each thread flies side by side, its learned fleets' aircraft of all of them
    /// decided in one forward (default: 32 where a company flies ppoa2c, else 1; 1 decides
    /// each episode alone). The counts are the same for any value.
    #[arg(long)]
    pub lanes: Option<usize>,
    /// Rule-based thresholds as a TOML file.
    #[arg(long, value_name = "FILE")]
    pub rule_params: Option<PathBuf>,
    /// How ppoa2c policies pick actions.
    #[arg(long, value_enum, default_value_t = ActionArg::Greedy)]
    pub ppo_actions: ActionArg,
    /// Confidence level of the intervals.
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
}

/// `skysep safety run`.
#[derive(Args, Debug, Clone)]
pub struct RunArgs {
    /// What the campaign flies.
    #[command(flatten)]
    pub fly: FlyArgs,
    /// Episodes in all; a campaign resumed in its directory runs the ones it lacks.
    #[arg(long, default_value_t = 100_000, allow_negative_numbers = true)]
    pub episodes: u64,
    /// Full records kept of the first this many NMAC episodes (for `skysep replay --run`);
    /// every NMAC episode's seed is listed whatever this is.
    #[arg(long, default_value_t = 10_000)]
    pub keep_failures: u64,
    /// How often the campaign's progress is saved (what a killed run resumes from), seconds.
    #[arg(long, default_value_t = 5.0, value_name = "S")]
    pub save_every_s: f64,
    /// Campaign directory (default: runs/safety/<policies>-x<traffic>-s<seed>); an existing
    /// campaign of the same settings there is resumed or extended.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// A campaign's flying, checked and built from [`FlyArgs`].
pub struct Flying {
    /// The scenario flown (traffic and disturbances applied).
    pub sc: std::sync::Arc<skysep_sim::Scenario>,
    /// Each company's policy.
    pub policies: Vec<skysep_sim::policy::PolicySpec>,
    /// How every episode is set up.
    pub setup: EpisodeSetup,
    /// Worker threads.
    pub threads: usize,
    /// Lanes per thread.
    pub lanes: usize,
    /// How ppoa2c policies pick actions.
    pub mode: skysep_sim::policy::ActionMode,
    /// Rule-based thresholds.
    pub rule: RuleParams,
}

impl Flying {
    /// `label`-safe name of the policy combination, e.g. `rule-basedX+rule-basedY`.
    pub fn combo(&self) -> String {
        let v: Vec<String> = self
            .policies
            .iter()
            .map(|p| p.label().replace(':', ""))
            .collect();
        v.join("+")
    }
}

impl FlyArgs {
    /// Checks every flag and builds the set-up (a policy that does not load is an error
    /// naming its flag).
    pub fn build(&self) -> anyhow::Result<Flying> {
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            bail!(
                "--confidence: must be strictly between 0 and 1, got {}",
                self.confidence
            );
        }
        if self.traffic == 0 {
            bail!("--traffic: must be at least 1");
        }
        let mut sc = self.scenario.load()?;
        if self.traffic > 1 {
            if !sc.traffic_multiples().is_empty() {
                bail!(
                    "--traffic: the scenario already mixes traffic multiples ([traffic] multiples); give one or the other"
                );
            }
            sc = std::sync::Arc::new(
                sc.with_traffic_times(self.traffic)
                    .map_err(|e| anyhow::anyhow!("--traffic {}: {e}", self.traffic))?,
            );
        }
        let sc = self.disturbance.apply(sc)?;
        let (policies, _) = self
            .fleets
            .resolve_with_configs(&sc, PolicyKind::RuleBased)?;
        let threads = crate::eval::threads(self.threads)?;
        let rule = load_toml::<RuleParams>(&self.rule_params, "--rule-params")?;
        let mode = self.ppo_actions.into();
        let mut setup = EpisodeSetup::new(std::sync::Arc::clone(&sc), rule);
        for p in &policies {
            setup = setup.slot(p.clone(), load_weights(p, "policy")?, mode);
        }
        setup.build()?;
        let lanes = match self.lanes {
            Some(0) => bail!("--lanes: must be at least 1"),
            Some(l) => l,
            None => skysep_sim::batch::lanes_for(&setup),
        };
        Ok(Flying {
            sc,
            policies,
            setup,
            threads,
            lanes,
            mode,
            rule,
        })
    }
}

/// `skysep safety interval`.
#[derive(Args, Debug, Clone)]
pub struct IntervalArgs {
    /// Events observed (e.g. NMACs).
    #[arg(long)]
    pub events: u64,
    /// Exposure they were observed over (flight-hours, episodes); the rate is events / it.
    #[arg(long, default_value_t = 1.0)]
    pub exposure: f64,
    /// Trials, for the Clopper–Pearson interval of events / trials as well.
    #[arg(long)]
    pub trials: Option<u64>,
    /// Confidence level.
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
}

/// `skysep safety run`: the campaign, then its `summary.json` and `table.md`.
pub fn run_campaign(args: &RunArgs) -> anyhow::Result<(campaign::Outcome, String)> {
    if args.episodes == 0 {
        bail!("--episodes: must be at least 1");
    }
    if !(args.save_every_s.is_finite() && args.save_every_s >= 0.0) {
        bail!(
            "--save-every-s: must be a number ≥ 0, got {}",
            args.save_every_s
        );
    }
    let fly = &args.fly;
    let f = fly.build()?;
    let combo = f.combo();
    let identity = campaign::identity(&f.sc, &f.policies, f.mode, f.rule, fly.seed, fly.traffic)?;
    let dir = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs/safety").join(format!("{}-x{}-s{}", combo, fly.traffic, fly.seed))
    });
    let plan = campaign::Plan {
        setup: f.setup.clone(),
        policies: f.policies.clone(),
        episodes: args.episodes,
        threads: f.threads,
        lanes: f.lanes,
        keep_failures: args.keep_failures,
        confidence: fly.confidence,
        state_every: std::time::Duration::from_secs_f64(args.save_every_s),
        identity: identity.clone(),
    };
    tracing::info!(
        scenario = %f.sc.name, episodes = args.episodes, threads = f.threads, dir = %dir.display(),
        "safety campaign of {}",
        f.policies.iter().map(|p| p.to_string()).collect::<Vec<_>>().join(" + ")
    );
    let out = campaign::run(&plan, &dir, "safety")?;
    let summary = CampaignSummary {
        kind: "safety".into(),
        scenario: f.sc.name.clone(),
        policies: identity.policies.clone(),
        ppoa2c_actions: identity.ppoa2c_actions.clone(),
        seed: fly.seed,
        rule_params: f.rule,
        traffic: fly.traffic,
        disturbance: f.sc.disturbance,
        threads: f.threads,
        wall_s: out.state.wall_s,
        estimate: out.estimate.clone(),
    };
    campaign::write_atomic(
        &dir.join("summary.json"),
        &serde_json::to_vec_pretty(&summary)?,
    )?;
    // What `skysep replay --run` re-simulates in.
    std::fs::write(dir.join("scenario.toml"), f.sc.to_toml())
        .with_context(|| format!("writing {}/scenario.toml", dir.display()))?;
    let table = report::run_table(&summary);
    std::fs::write(dir.join("table.md"), &table)
        .with_context(|| format!("writing {}/table.md", dir.display()))?;
    Ok((out, table))
}

/// `skysep safety interval`: the exact intervals of one count, as text.
pub fn interval_text(args: &IntervalArgs) -> anyhow::Result<String> {
    if !(args.exposure.is_finite() && args.exposure > 0.0) {
        bail!("--exposure: must be a number > 0, got {}", args.exposure);
    }
    let p = interval::poisson(args.events, args.confidence)
        .map_err(|e| anyhow::anyhow!("--{e}"))?
        .per(args.exposure);
    let mut s = format!(
        "poisson {} {} {:.17e} {:.17e}\n",
        args.events, args.exposure, p.lo, p.hi
    );
    if let Some(n) = args.trials {
        let b =
            interval::clopper_pearson(args.events, n, args.confidence).map_err(|e| match e {
                interval::IntervalError::Proportion { .. } => {
                    anyhow::anyhow!("--trials: {e} (at most --trials events)")
                }
                e => anyhow::anyhow!("--{e}"),
            })?;
        s.push_str(&format!(
            "clopper-pearson {} {n} {:.17e} {:.17e}\n",
            args.events, b.lo, b.hi
        ));
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::report::{ReportArgs, load_summary, run_report};
    use super::*;
    use clap::Parser;
    use std::path::Path;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: RunArgs,
    }

    fn campaign(dir: &Path, extra: &[&str]) -> PathBuf {
        let out = dir.display().to_string();
        let mut v = vec!["t", "--episodes", "40", "--threads", "1", "--out", &out];
        v.extend_from_slice(extra);
        run_campaign(&Cli::parse_from(v).args).unwrap();
        dir.to_path_buf()
    }

    #[test]
    fn a_report_has_a_row_per_campaign_and_both_figures() {
        let root = tempfile::tempdir().unwrap();
        let runs = vec![
            campaign(&root.path().join("rule"), &[]),
            campaign(&root.path().join("rand"), &["--a", "random:X"]),
            campaign(
                &root.path().join("rand2"),
                &["--a", "random:X", "--traffic", "2"],
            ),
        ];
        let out = root.path().join("report");
        let files = run_report(&ReportArgs {
            run: runs,
            out: out.clone(),
        })
        .unwrap();
        let table = std::fs::read_to_string(&files[0]).unwrap();
        let rows: Vec<&str> = table.lines().skip(2).collect();
        assert_eq!(rows.len(), 3, "{table}");
        assert!(
            rows[0].starts_with("| A: rule-based:X + B: rule-based:Y | frisco | 1× | none | 40 |"),
            "{table}"
        );
        assert!(
            rows[2].contains("A: random:X + B: rule-based:Y | frisco | 2×"),
            "{table}"
        );
        for png in &files[1..] {
            let bytes = std::fs::read(png).unwrap();
            assert!(bytes.starts_with(b"\x89PNG"), "{}", png.display());
        }
        // A campaign's own table splits its NMACs by bottleneck, pair and company, and the
        // splits add up to the whole.
        let s = load_summary(&root.path().join("rand")).unwrap();
        let e = &s.estimate;
        assert!(e.rate.events > 0);
        assert_eq!(
            e.bottlenecks.iter().map(|b| b.events).sum::<u64>(),
            e.rate.events
        );
        assert_eq!(e.pairs.iter().map(|b| b.events).sum::<u64>(), e.rate.events);
        let own = std::fs::read_to_string(root.path().join("rand/table.md")).unwrap();
        assert!(
            own.contains("Per bottleneck") && own.contains("| IN |"),
            "{own}"
        );
        // Not a campaign: refused naming the directory.
        let e = load_summary(root.path()).err().unwrap().to_string();
        assert!(e.contains("--run"), "{e}");
    }
}
