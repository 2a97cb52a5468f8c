//! One training or evaluation job, from its request to its files: what `skysep train` and
//! `skysep eval` run, and what an experiment runs for each of its cells.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use skysep_learner::PpoConfig;
use skysep_sim::metrics::Summary;
use skysep_sim::model::NetSpec;
use skysep_sim::policy::{ActionMode, PolicySpec, RuleParams};

use crate::load::{load_toml, load_weights};
use crate::request::{EvalRequest, TrainMode, TrainRequest};
use crate::{embedded, eval, plot, train};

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
