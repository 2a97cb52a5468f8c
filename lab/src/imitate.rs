//! `skysep imitate`: PPO's warm start. Flies demonstration episodes with every learning
//! fleet under the rule-based policy of its configuration, clones those decisions into a
//! fresh PPOA2C network per fleet (`skysep_learner::imitate`) and writes each as a learner
//! checkpoint that `skysep train --fleet NAME=ppoa2c:CONFIG@FILE` (or a `skysep-learner`)
//! starts from (docs/learning.md#a-warm-start-from-the-rule-based-policy).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use skysep_learner::PpoConfig;
use skysep_learner::imitate::{ImitationConfig, ImitationStats, agreement, imitate};
use skysep_sim::model::NetSpec;
use skysep_sim::policy::{ActionMode, Policy, PolicyKind, PolicySpec, RuleParams};
use skysep_sim::rollout::Runner;
use skysep_sim::setup::EpisodeSetup;
use skysep_sim::trajectory::Transitions;
use skysep_sim::{Action, Env};

use crate::eval::Progress;
use crate::load::load_toml;
use crate::request::{FleetArgs, ScenarioArgs};

/// `skysep imitate`.
#[derive(Args, Debug, Clone)]
pub struct ImitateArgs {
    /// The scenario file (the built-in Frisco layout when absent).
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Each fleet's policy: every `ppoa2c` fleet (without weights) is cloned from the
    /// rule-based policy of its configuration; the others fly as given.
    #[command(flatten)]
    pub fleets: FleetArgs,
    /// Demonstration episodes to clone from.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub demos: u64,
    /// Further demonstration episodes, not trained on, on which the clone's agreement is
    /// measured.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(0..=10_000))]
    pub held_out: u64,
    /// Base seed (of the demonstration episodes and the networks' initialisation, as
    /// `skysep train --seed` seeds fresh networks).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// PPO hyperparameters the checkpoints carry (and whose γ discounts the critic's
    /// returns), as `skysep train --ppo`.
    #[arg(long, value_name = "FILE")]
    pub ppo: Option<PathBuf>,
    /// Passes over the demonstrations.
    #[arg(long, default_value_t = ImitationConfig::default().epochs)]
    pub epochs: usize,
    /// Minibatch size.
    #[arg(long, default_value_t = ImitationConfig::default().minibatch)]
    pub minibatch: usize,
    /// Adam learning rate of the cloning.
    #[arg(long, default_value_t = ImitationConfig::default().lr)]
    pub lr: f64,
    /// Embedding width of the networks.
    #[arg(long, default_value_t = 64)]
    pub embed: usize,
    /// Hidden width of the networks.
    #[arg(long, default_value_t = 128)]
    pub hidden: usize,
    /// The demonstrator's thresholds (and those of fixed rule-based fleets), TOML.
    #[arg(long, value_name = "FILE")]
    pub rule_params: Option<PathBuf>,
    /// Output directory: `checkpoints/<fleet>.safetensors` and `imitation.json`.
    #[arg(long, value_name = "DIR", default_value = "runs/imitate")]
    pub out: PathBuf,
}

/// A fleet's policy that flies the demonstrator and reports zero log π and V, so the runner
/// records its decisions as transitions.
struct Demonstrator {
    inner: Box<dyn Policy>,
    zeros: Vec<f32>,
}

impl Policy for Demonstrator {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn reset(&mut self, seed: u64) {
        self.inner.reset(seed);
    }

    fn act(&mut self, env: &Env, ids: &[usize], out: &mut [Action]) {
        self.inner.act(env, ids, out);
        self.zeros.clear();
        self.zeros.resize(ids.len(), 0.0);
    }

    fn learning_outputs(&self) -> Option<(&[f32], &[f32])> {
        Some((&self.zeros, &self.zeros))
    }
}

/// Each recorded fleet's demonstrations over demonstration episodes `episodes`.
fn demonstrations(
    setup: &EpisodeSetup,
    record: &[bool],
    seed: u64,
    episodes: std::ops::Range<u64>,
    progress: &Progress,
) -> anyhow::Result<Vec<Transitions>> {
    let (mut env, policies) = setup.build()?;
    let mut policies: Vec<Box<dyn Policy>> = policies
        .into_iter()
        .zip(record)
        .map(|(p, &r)| -> Box<dyn Policy> {
            if r {
                Box::new(Demonstrator {
                    inner: p,
                    zeros: Vec::new(),
                })
            } else {
                p
            }
        })
        .collect();
    let mut out = vec![Transitions::default(); record.len()];
    let mut runner = Runner::default();
    for ep in episodes {
        let s = skysep_sim::seed::demo_episode(seed, ep);
        let (_, flights) = runner.run_recording(&mut env, &mut policies, record, ep, s);
        for (o, fl) in out.iter_mut().zip(flights) {
            o.append_episode(&fl);
        }
        progress.inc();
    }
    Ok(out)
}

/// One cloned fleet, as `imitation.json` has it.
#[derive(Debug, serde::Serialize)]
struct FleetReport {
    fleet: String,
    config: String,
    checkpoint: PathBuf,
    #[serde(flatten)]
    stats: ImitationStats,
    /// Agreement on the held-out demonstrations.
    held_out_agreement: Option<f64>,
    held_out_samples: usize,
    seconds: f64,
}

/// Runs `skysep imitate`.
pub fn run_imitate(args: ImitateArgs) -> anyhow::Result<()> {
    let sc = args.scenario.load()?;
    let (policies, _) = args.fleets.resolve_with_configs(&sc, PolicyKind::Ppoa2c)?;
    let record: Vec<bool> = policies.iter().map(|p| p.kind.is_learnable()).collect();
    if !record.iter().any(|&r| r) {
        bail!("--fleet: no ppoa2c fleet to clone (every fleet flies a fixed policy)");
    }
    if let Some((f, p)) = sc
        .fleets
        .iter()
        .zip(&policies)
        .find(|(_, p)| p.kind.is_learnable() && p.checkpoint.is_some())
    {
        bail!(
            "--fleet {}: a ppoa2c fleet is cloned into a fresh network, so it takes no @{} (give it as ppoa2c:{})",
            f.name,
            p.checkpoint
                .as_ref()
                .map_or(String::new(), |c| c.display().to_string()),
            p.config
        );
    }
    if args.embed == 0 || args.hidden == 0 {
        bail!("--embed/--hidden: must be at least 1");
    }
    let cfg = ImitationConfig {
        epochs: args.epochs,
        minibatch: args.minibatch,
        lr: args.lr,
        ..ImitationConfig::default()
    };
    cfg.validate()
        .map_err(|e| anyhow::anyhow!("--epochs/--minibatch/--lr: {e}"))?;
    let ppo = load_toml::<PpoConfig>(&args.ppo, "--ppo")?;
    ppo.validate().map_err(|e| anyhow::anyhow!("--ppo: {e}"))?;
    let rule = load_toml::<RuleParams>(&args.rule_params, "--rule-params")?;
    let net = NetSpec {
        embed: args.embed,
        hidden: args.hidden,
    };
    // Every learning fleet flies the rule-based policy of its configuration.
    let mut setup = EpisodeSetup::new(Arc::clone(&sc), rule);
    for p in &policies {
        let spec = if p.kind.is_learnable() {
            PolicySpec {
                kind: PolicyKind::RuleBased,
                config: p.config.clone(),
                checkpoint: None,
            }
        } else {
            p.clone()
        };
        setup = setup.slot(spec, None, ActionMode::Greedy);
    }
    let progress = Progress::new("demonstrations", args.demos + args.held_out);
    let demos = demonstrations(&setup, &record, args.seed, 0..args.demos, &progress)?;
    let held = demonstrations(
        &setup,
        &record,
        args.seed,
        args.demos..args.demos + args.held_out,
        &progress,
    )?;
    progress.finish();

    let dir = args.out.join("checkpoints");
    std::fs::create_dir_all(&dir).with_context(|| format!("--out: {}", dir.display()))?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let learnable = record.iter().filter(|&&r| r).count();
    let threads = (cores / learnable).max(1) as i32;
    let jobs: Vec<(usize, Transitions)> = demos
        .into_iter()
        .enumerate()
        .filter(|(f, _)| record[*f])
        .collect();
    tracing::info!(
        fleets = learnable,
        epochs = cfg.epochs,
        "cloning the rule-based decisions"
    );
    let results: Vec<anyhow::Result<FleetReport>> = std::thread::scope(|scope| {
        let handles: Vec<_> = jobs
            .into_iter()
            .map(|(f, d)| {
                let (sc, held, dir) = (&sc, &held, &dir);
                let p = &policies[f];
                scope.spawn(move || -> anyhow::Result<FleetReport> {
                    tch::set_num_threads(threads);
                    let start = Instant::now();
                    let name = &sc.fleets[f].name;
                    let mut t = skysep_learner::Trainer::new(
                        net,
                        ppo,
                        skysep_sim::seed::trainer(args.seed, f),
                        tch::Device::Cpu,
                    );
                    let stats = imitate(&mut t, d, &cfg).with_context(|| {
                        format!("fleet {name}: the clone is not finite (lower --lr)")
                    })?;
                    let path = dir.join(format!("{name}.safetensors"));
                    let labels = std::collections::HashMap::from([
                        ("fleet".to_string(), name.clone()),
                        ("config".to_string(), p.config.clone()),
                        ("scenario".to_string(), sc.name.clone()),
                        ("imitated".to_string(), "rule-based".to_string()),
                    ]);
                    skysep_learner::save_checkpoint(&t, &labels, &path)?;
                    let h = &held[f];
                    tracing::info!(
                        fleet = %name, samples = stats.samples, agreement = stats.agreement,
                        cross_entropy = stats.cross_entropy, "cloned"
                    );
                    Ok(FleetReport {
                        fleet: name.clone(),
                        config: p.config.clone(),
                        checkpoint: path,
                        stats,
                        held_out_agreement: (!h.is_empty()).then(|| agreement(&t, h)),
                        held_out_samples: h.len(),
                        seconds: start.elapsed().as_secs_f64(),
                    })
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a cloning thread panicked")))
            })
            .collect()
    });
    let reports = results.into_iter().collect::<anyhow::Result<Vec<_>>>()?;
    for r in &reports {
        println!(
            "{} ({}): {} decisions, agreement {:.3} (held out {}), cross-entropy {:.3}, {:.1} s → {}",
            r.fleet,
            r.config,
            r.stats.samples,
            r.stats.agreement,
            r.held_out_agreement
                .map_or("-".to_string(), |a| format!("{a:.3}")),
            r.stats.cross_entropy,
            r.seconds,
            r.checkpoint.display()
        );
    }
    let json = serde_json::json!({
        "scenario": sc.name, "demos": args.demos, "held_out": args.held_out, "seed": args.seed,
        "imitation": cfg, "ppo": ppo, "net": net, "rule_params": rule, "fleets": reports,
    });
    let path = args.out.join("imitation.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json)? + "\n")
        .with_context(|| format!("--out: {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> EpisodeSetup {
        let sc = Arc::new(skysep_sim::Scenario::frisco());
        let spec = |c: &str| PolicySpec {
            kind: PolicyKind::RuleBased,
            config: c.into(),
            checkpoint: None,
        };
        EpisodeSetup::new(sc, RuleParams::default())
            .slot(spec("X"), None, ActionMode::Greedy)
            .slot(spec("Y"), None, ActionMode::Greedy)
    }

    #[test]
    fn demonstrations_fly_exactly_the_episodes_the_rule_based_policy_flies_and_record_each_decision()
     {
        let s = setup();
        let progress = Progress::new("test", 3);
        let demos = demonstrations(&s, &[true, false], 5, 0..3, &progress).unwrap();
        assert!(demos[1].is_empty(), "an unrecorded fleet gives no rows");
        let (mut env, mut policies) = s.build().unwrap();
        let mut runner = Runner::default();
        let (mut decisions, mut reward) = (0u64, 0.0f64);
        for ep in 0..3 {
            let seed = skysep_sim::seed::demo_episode(5, ep);
            let rec = runner.run(&mut env, &mut policies, ep, seed);
            decisions += rec.fleets[0].aircraft_steps;
            reward += rec.fleets[0].reward_sum;
        }
        assert_eq!(
            demos[0].len() as u64,
            decisions,
            "one row per decision of A"
        );
        let recorded: f64 = demos[0].reward.iter().map(|&r| f64::from(r)).sum();
        assert!(
            (recorded - reward).abs() < 1e-3 * reward.abs().max(1.0),
            "the same flights: rewards {recorded} recorded, {reward} flown"
        );
        assert!(
            demos[0]
                .logp
                .iter()
                .chain(&demos[0].value)
                .all(|&v| v == 0.0)
        );
        assert!(demos[0].actions.iter().any(|&a| a != demos[0].actions[0]));
    }
}
