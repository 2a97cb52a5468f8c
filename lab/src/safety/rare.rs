//! `skysep safety rare`: the NMAC rate of a policy combination too safe for plain Monte
//! Carlo to see, by importance sampling over the episode's launch slots and winds with the
//! proposal fitted by the multilevel cross-entropy method (docs/safety.md#rare-event-estimation).
//!
//! 1. **Stages** (the search): stage 0 flies `stage_episodes` episodes of the nominal law;
//!    each episode's score is how near it came to an NMAC (0 for an NMAC). The level is the
//!    `elite` quantile of the scores; the episodes at or below it, weighted by their
//!    likelihood ratio, refit the proposal ([`Proposal::fit`]). Once at least an `elite`
//!    fraction of a stage, or `--nmac-elite` episodes of the stages so far, have an NMAC,
//!    the NMAC episodes so far themselves (weighted by ratio × NMACs, the zero-variance
//!    proposal's shape) make the fit, for [`NMAC_FITS`] stages, and the search stops.
//! 2. **The estimate**: `episodes` fresh episodes (seeds of their own stream) from the final
//!    proposal. With `w = p/q` and `N` the episode's NMACs, `mean(w·N)` is an unbiased
//!    estimate of the nominal NMACs per episode, whatever the proposal; its 95 % interval is
//!    the normal one of that mean (the weights are bounded by `1 / mix`, so its variance is
//!    finite). Per flight-hour it is the ratio to `mean(w·h)`, `h` the episode's
//!    flight-hours, with the delta method's interval.
//!
//! What the proposal does not draw (position noise, delays, the policies' sampled actions)
//! comes from each episode's seed with its nominal law: the estimate conditions on nothing.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::Args;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use skysep_sim::batch::{Flown, Planned, fly};
use skysep_sim::draws::Draws;
use skysep_sim::metrics::pair_names;

use super::proposal::Proposal;
use super::{FlyArgs, Flying};
use crate::eval::Progress;

/// The stage number of the estimate's own stream (search stages count from 0).
const FINAL_STAGE: u64 = 1 << 20;
/// Stages fitted to NMAC episodes before the search stops.
const NMAC_FITS: u64 = 3;
/// Episodes of the estimate flown and summed at a time (what memory holds).
const CHUNK: u64 = 16_384;

/// `skysep safety rare`.
#[derive(Args, Debug, Clone)]
pub struct RareArgs {
    /// What is flown.
    #[command(flatten)]
    pub fly: FlyArgs,
    /// Episodes of the estimate, from the fitted proposal.
    #[arg(long, default_value_t = 100_000)]
    pub episodes: u64,
    /// Episodes per search stage.
    #[arg(long, default_value_t = 10_000)]
    pub stage_episodes: u64,
    /// Most search stages (the estimate is unbiased however many ran; fewer give a worse
    /// proposal, so a wider interval).
    #[arg(long, default_value_t = 8)]
    pub max_stages: u64,
    /// Fraction of a stage's episodes that are its elite (ρ).
    #[arg(long, default_value_t = 0.1)]
    pub elite: f64,
    /// Weight of the nominal law in the proposal: no likelihood ratio exceeds 1 / this.
    #[arg(long, default_value_t = 0.3)]
    pub mix: f64,
    /// Smoothing λ of each refit (1: the elite's fit alone).
    #[arg(long, default_value_t = 0.3)]
    pub smoothing: f64,
    /// NMAC episodes, pooled over the stages so far, enough to fit the proposal to them
    /// directly (the last level) however few they are of a stage.
    #[arg(long, default_value_t = 20)]
    pub nmac_elite: u64,
    /// Components of the fitted mixture (1: the classic product-form cross-entropy proposal).
    #[arg(long, default_value_t = 1)]
    pub components: usize,
    /// Bins of each route's wind law.
    #[arg(long, default_value_t = 8)]
    pub wind_bins: usize,
    /// NMAC episodes of the estimate listed with their draws (`failures.jsonl`, what
    /// `skysep safety stress` and `skysep replay --draws` read).
    #[arg(long, default_value_t = 10_000)]
    pub keep_failures: u64,
    /// Output directory (default: runs/safety/rare/<policies>-x<traffic>-s<seed>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// One search stage.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stage {
    /// Stage number.
    pub stage: u64,
    /// Episodes flown.
    pub episodes: u64,
    /// Episodes with an NMAC.
    pub nmac_episodes: u64,
    /// The level: the elite quantile of how near episodes came, metres (0: NMACs).
    pub level_m: f64,
    /// Episodes in the elite.
    pub elite: u64,
    /// The least score of the stage: how near its nearest episode came, metres (0: an NMAC;
    /// absent from runs before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_m: Option<f64>,
    /// Mean likelihood ratio of its episodes (1 in expectation).
    pub mean_weight: f64,
}

/// An estimate with its standard error and interval.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Estimated {
    /// The estimate.
    pub mean: f64,
    /// Its standard error.
    pub se: f64,
    /// Lower end of its interval (not below 0).
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

impl Estimated {
    fn of(mean: f64, se: f64, z: f64) -> Self {
        Self {
            mean,
            se,
            lo: (mean - z * se).max(0.0),
            hi: mean + z * se,
        }
    }
}

/// The weighted sums of the estimate, added in episode order.
#[derive(Debug, Clone, Default)]
struct Sums {
    n: u64,
    nmac_episodes: u64,
    nmacs: u64,
    w: f64,
    w2: f64,
    max_w: f64,
    wn: f64,
    wn2: f64,
    wh: f64,
    wh2: f64,
    wnwh: f64,
    bottleneck_wn: Vec<f64>,
    pair_wn: Vec<f64>,
}

/// What `rare.json` records.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RareSummary {
    /// Always `rare`.
    pub kind: String,
    /// The scenario's name.
    pub scenario: String,
    /// Policy spec per company, in scenario order.
    pub policies: Vec<String>,
    /// Traffic multiple.
    pub traffic: u32,
    /// Rule-based thresholds.
    pub rule_params: skysep_sim::policy::RuleParams,
    /// `greedy` or `sample`.
    pub ppoa2c_actions: String,
    /// Disturbance levels flown.
    pub disturbance: skysep_sim::disturbance::Disturbance,
    /// Base seed.
    pub seed: u64,
    /// The settings of the search and the estimate.
    pub elite: f64,
    /// Nominal weight of the proposal.
    pub mix: f64,
    /// Smoothing of the refits.
    pub smoothing: f64,
    /// Components of the fitted mixture.
    pub components: usize,
    /// The search.
    pub stages: Vec<Stage>,
    /// Whether the search reached NMACs (else the proposal aims at the nearest misses).
    pub reached_nmac: bool,
    /// Episodes of the estimate.
    pub episodes: u64,
    /// Of them, with an NMAC (raw count, under the proposal).
    pub nmac_episodes: u64,
    /// NMACs among them (raw).
    pub nmacs: u64,
    /// Confidence level of the intervals.
    pub confidence: f64,
    /// Nominal NMACs per episode.
    pub per_episode: Estimated,
    /// Nominal NMACs per flight-hour.
    pub per_flight_hour: Estimated,
    /// Nominal flight-hours per episode (weighted mean).
    pub flight_hours_per_episode: f64,
    /// Effective sample size of the weights, `(Σw)² / Σw²`.
    pub ess: f64,
    /// Effective sample size of the NMAC terms, `(Σw·N)² / Σ(w·N)²` (how many NMAC
    /// episodes the estimate rests on).
    pub ess_nmac: f64,
    /// Mean likelihood ratio (1 in expectation: a check of the weights).
    pub mean_weight: f64,
    /// Largest likelihood ratio seen (at most 1 / mix).
    pub max_weight: f64,
    /// Nominal NMACs per episode per bottleneck (`none` last), estimates only.
    pub per_bottleneck: Vec<(String, f64)>,
    /// Nominal NMACs per episode per company pair.
    pub per_pair: Vec<(String, f64)>,
    /// Episodes per second of the whole command.
    pub episodes_per_s: f64,
    /// Wall seconds, search and estimate.
    pub wall_s: f64,
}

/// One NMAC episode of the estimate, as `failures.jsonl` lists it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Failure {
    /// Its index in the estimate's stream.
    pub episode: u64,
    /// Its seed (noise and the policies' draws).
    pub seed: u64,
    /// Its launch slots and winds.
    pub draws: Draws,
    /// Its likelihood ratio nominal / proposal.
    pub weight: f64,
    /// Its NMACs.
    pub nmacs: u32,
    /// Its first NMAC: time (s), the bottleneck it is attributed to (`none`), and the two
    /// aircraft (indices in the episode).
    pub first_t_s: f64,
    /// Bottleneck of the first NMAC.
    pub first_bottleneck: String,
    /// Aircraft of the first NMAC.
    pub first_aircraft: (usize, usize),
}

fn check(args: &RareArgs) -> anyhow::Result<()> {
    if args.episodes < 2 {
        bail!("--episodes: must be at least 2, got {}", args.episodes);
    }
    if args.stage_episodes < 10 {
        bail!(
            "--stage-episodes: must be at least 10, got {}",
            args.stage_episodes
        );
    }
    if !(args.elite > 0.0 && args.elite < 1.0) {
        bail!(
            "--elite: must be strictly between 0 and 1, got {}",
            args.elite
        );
    }
    if !(args.mix > 0.0 && args.mix <= 1.0) {
        bail!("--mix: must be in (0, 1], got {}", args.mix);
    }
    if !(args.smoothing > 0.0 && args.smoothing <= 1.0) {
        bail!("--smoothing: must be in (0, 1], got {}", args.smoothing);
    }
    if args.nmac_elite == 0 {
        bail!("--nmac-elite: must be at least 1");
    }
    if !(1..=64).contains(&args.components) {
        bail!("--components: must be 1 to 64, got {}", args.components);
    }
    if !(1..=1000).contains(&args.wind_bins) {
        bail!("--wind-bins: must be 1 to 1000, got {}", args.wind_bins);
    }
    Ok(())
}

/// Draws `n` planned episodes of stage `stage` from `q`, with their likelihood ratios.
fn plan(
    q: &Proposal,
    rng: &mut ChaCha8Rng,
    base: u64,
    stage: u64,
    from: u64,
    n: u64,
) -> (Vec<Planned>, Vec<f64>) {
    (from..from + n)
        .map(|i| {
            let d = q.sample(rng);
            let w = q.weight(&d);
            let p = Planned {
                index: i,
                seed: skysep_sim::seed::rare_episode(base, stage, i),
                draws: Some(Arc::new(d)),
            };
            (p, w)
        })
        .unzip()
}

/// Flies `plan` with a progress bar; `closest` measures how near each episode came (what the
/// search needs; the estimate does not pay for it).
fn fly_all(f: &Flying, plan: &[Planned], closest: bool, label: &str) -> anyhow::Result<Vec<Flown>> {
    let progress = Progress::new(label, plan.len() as u64);
    let out = fly(&f.setup, plan, f.threads, f.lanes, closest, &|| {
        progress.inc()
    })?;
    progress.finish();
    Ok(out)
}

/// The search: the proposal after at most `max_stages` stages, and the stages.
fn search(
    f: &Flying,
    args: &RareArgs,
    q0: Proposal,
) -> anyhow::Result<(Proposal, Vec<Stage>, bool)> {
    let mut q = q0;
    let mut stages = Vec::new();
    let mut fits = 0;
    // Every NMAC episode so far with its weight × NMACs: each stage's weights are its own
    // proposal's ratios, so the pooled elite still weighs each draw as the nominal law would.
    let mut pool: Vec<(Arc<Draws>, f64)> = Vec::new();
    let base = args.fly.seed;
    for t in 0..args.max_stages {
        let mut rng = ChaCha8Rng::seed_from_u64(skysep_sim::seed::proposal(base, t));
        let (planned, weights) = plan(&q, &mut rng, base, t, 0, args.stage_episodes);
        let flown = fly_all(f, &planned, true, &format!("search stage {t}"))?;
        let mut scores: Vec<f64> = flown.iter().map(|x| x.closest_m).collect();
        scores.sort_by(f64::total_cmp);
        let k = ((args.elite * scores.len() as f64).ceil() as usize).clamp(1, scores.len());
        let nmac_episodes = flown.iter().filter(|x| x.record.nmac_total > 0).count() as u64;
        for ((p, &w), x) in planned.iter().zip(&weights).zip(&flown) {
            if let (true, Some(d)) = (x.record.nmac_total > 0, &p.draws) {
                pool.push((Arc::clone(d), w * f64::from(x.record.nmac_total)));
            }
        }
        let reached = scores[k - 1] <= 0.0 || pool.len() as u64 >= args.nmac_elite;
        let level = if reached { 0.0 } else { scores[k - 1] };
        let elite: Vec<(&Draws, f64)> = if reached {
            pool.iter().map(|(d, w)| (d.as_ref(), *w)).collect()
        } else {
            planned
                .iter()
                .zip(&weights)
                .zip(&flown)
                .filter(|(_, x)| x.closest_m <= level)
                .filter_map(|((p, &w), _)| Some((p.draws.as_deref()?, w)))
                .collect()
        };
        let stage = Stage {
            stage: t,
            episodes: flown.len() as u64,
            nmac_episodes,
            level_m: level,
            elite: elite.len() as u64,
            min_m: Some(scores[0]),
            mean_weight: weights.iter().sum::<f64>() / weights.len() as f64,
        };
        let quant = |p: f64| scores[((p * scores.len() as f64) as usize).min(scores.len() - 1)];
        tracing::info!(
            "stage {t}: level {:.2} m (scores 1/5/10/50 %: {:.2} {:.2} {:.2} {:.2}), {} of {} episodes with an NMAC",
            stage.level_m,
            quant(0.01),
            quant(0.05),
            quant(0.1),
            quant(0.5),
            stage.nmac_episodes,
            stage.episodes
        );
        stages.push(stage);
        q = q.fit(&elite, args.smoothing, args.components);
        fits += u64::from(reached);
        if fits == NMAC_FITS {
            break;
        }
    }
    Ok((q, stages, fits > 0))
}

/// `skysep safety rare`: the search, the estimate, and its files in the output directory.
pub fn run_rare(args: &RareArgs) -> anyhow::Result<(RareSummary, PathBuf)> {
    check(args)?;
    let f = args.fly.build()?;
    if !f.sc.traffic_multiples().is_empty() {
        bail!(
            "--scenario: a traffic mix draws each episode's scenario from its seed, which importance sampling over the draws does not cover; give one multiple with --traffic"
        );
    }
    let dir = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs/safety/rare").join(format!(
            "{}-x{}-s{}",
            f.combo(),
            args.fly.traffic,
            args.fly.seed
        ))
    });
    std::fs::create_dir_all(&dir).with_context(|| format!("--out: creating {}", dir.display()))?;
    let started = std::time::Instant::now();
    let q0 = Proposal::nominal(&f.sc, args.wind_bins, args.mix);
    let (q, stages, reached) = search(&f, args, q0)?;
    super::campaign::write_atomic(&dir.join("proposal.json"), &serde_json::to_vec_pretty(&q)?)?;
    let (sums, failures) = estimate(&f, args, &q)?;
    let mut lines = Vec::new();
    for x in &failures {
        lines.extend(serde_json::to_vec(x)?);
        lines.push(b'\n');
    }
    super::campaign::write_atomic(&dir.join("failures.jsonl"), &lines)?;
    let wall_s = started.elapsed().as_secs_f64();
    let flown = stages.iter().map(|s| s.episodes).sum::<u64>() + sums.n;
    let summary = summarise(&f, args, stages, reached, &sums, wall_s, flown)?;
    super::campaign::write_atomic(
        &dir.join("rare.json"),
        &serde_json::to_vec_pretty(&summary)?,
    )?;
    std::fs::write(dir.join("scenario.toml"), f.sc.to_toml())
        .with_context(|| format!("writing {}/scenario.toml", dir.display()))?;
    std::fs::write(dir.join("table.md"), table(&summary))
        .with_context(|| format!("writing {}/table.md", dir.display()))?;
    Ok((summary, dir))
}

/// The estimate's episodes, flown and summed chunk by chunk in episode order.
fn estimate(f: &Flying, args: &RareArgs, q: &Proposal) -> anyhow::Result<(Sums, Vec<Failure>)> {
    let base = args.fly.seed;
    let mut rng = ChaCha8Rng::seed_from_u64(skysep_sim::seed::proposal(base, FINAL_STAGE));
    let hours_per_step = f.sc.timing.dt_s / 3600.0;
    let nb = f.sc.bottlenecks.len();
    let mut s = Sums {
        bottleneck_wn: vec![0.0; nb + 1],
        pair_wn: vec![0.0; pair_names(&f.sc).len()],
        ..Sums::default()
    };
    let mut failures = Vec::new();
    let mut from = 0;
    while from < args.episodes {
        let n = CHUNK.min(args.episodes - from);
        let (planned, weights) = plan(q, &mut rng, base, FINAL_STAGE, from, n);
        let label = format!("estimate {}–{} of {}", from, from + n, args.episodes);
        let flown = fly_all(f, &planned, false, &label)?;
        for ((p, &w), x) in planned.iter().zip(&weights).zip(&flown) {
            let r = &x.record;
            let nm = f64::from(r.nmac_total);
            let steps: u64 = r.fleets.iter().map(|fl| fl.aircraft_steps).sum();
            let h = steps as f64 * hours_per_step;
            s.n += 1;
            s.w += w;
            s.w2 += w * w;
            s.max_w = s.max_w.max(w);
            s.wn += w * nm;
            s.wn2 += (w * nm).powi(2);
            s.wh += w * h;
            s.wh2 += (w * h).powi(2);
            s.wnwh += w * nm * w * h;
            if r.nmac_total == 0 {
                continue;
            }
            s.nmac_episodes += 1;
            s.nmacs += u64::from(r.nmac_total);
            let attributed: u32 = r.nmac_bottlenecks.iter().sum();
            for (b, &k) in r.nmac_bottlenecks.iter().enumerate() {
                s.bottleneck_wn[b.min(nb)] += w * f64::from(k);
            }
            s.bottleneck_wn[nb] += w * f64::from(r.nmac_total.saturating_sub(attributed));
            for (k, &c) in r.nmac_pairs.iter().enumerate() {
                if let Some(x) = s.pair_wn.get_mut(k) {
                    *x += w * f64::from(c);
                }
            }
            if (failures.len() as u64) < args.keep_failures
                && let (Some(d), Some(e)) = (p.draws.as_deref(), r.nmac_events.first())
            {
                failures.push(Failure {
                    episode: p.index,
                    seed: p.seed,
                    draws: d.clone(),
                    weight: w,
                    nmacs: r.nmac_total,
                    first_t_s: e.t_s,
                    first_bottleneck: e
                        .bottleneck
                        .and_then(|b| f.sc.bottlenecks.get(b))
                        .map_or_else(|| "none".to_string(), |b| b.name.clone()),
                    first_aircraft: e.aircraft,
                });
            }
        }
        from += n;
    }
    Ok((s, failures))
}

fn summarise(
    f: &Flying,
    args: &RareArgs,
    stages: Vec<Stage>,
    reached: bool,
    s: &Sums,
    wall_s: f64,
    flown: u64,
) -> anyhow::Result<RareSummary> {
    let n = s.n as f64;
    let z = std::f64::consts::SQRT_2 * statrs::function::erf::erf_inv(args.fly.confidence);
    let mu = s.wn / n;
    let var = |sum: f64, sum2: f64| ((sum2 - sum * sum / n) / (n - 1.0)).max(0.0);
    let var_n = var(s.wn, s.wn2);
    let var_h = var(s.wh, s.wh2);
    let cov = (s.wnwh - s.wn * s.wh / n) / (n - 1.0);
    let h = s.wh / n;
    let r = mu / h;
    let var_r = ((var_n - 2.0 * r * cov + r * r * var_h) / (h * h)).max(0.0);
    let mut bottlenecks: Vec<(String, f64)> =
        f.sc.bottlenecks
            .iter()
            .map(|b| b.name.clone())
            .chain(std::iter::once("none".to_string()))
            .zip(&s.bottleneck_wn)
            .map(|(name, &x)| (name, x / n))
            .collect();
    bottlenecks.retain(|(name, x)| name != "none" || *x > 0.0);
    Ok(RareSummary {
        kind: "rare".into(),
        scenario: f.sc.name.clone(),
        policies: f.policies.iter().map(|p| p.to_string()).collect(),
        traffic: args.fly.traffic,
        rule_params: f.rule,
        ppoa2c_actions: format!("{:?}", f.mode).to_lowercase(),
        disturbance: f.sc.disturbance,
        seed: args.fly.seed,
        elite: args.elite,
        mix: args.mix,
        smoothing: args.smoothing,
        components: args.components,
        stages,
        reached_nmac: reached,
        episodes: s.n,
        nmac_episodes: s.nmac_episodes,
        nmacs: s.nmacs,
        confidence: args.fly.confidence,
        per_episode: Estimated::of(mu, (var_n / n).sqrt(), z),
        per_flight_hour: Estimated::of(r, (var_r / n).sqrt(), z),
        flight_hours_per_episode: h,
        ess: s.w * s.w / s.w2,
        ess_nmac: if s.wn2 > 0.0 {
            s.wn * s.wn / s.wn2
        } else {
            0.0
        },
        mean_weight: s.w / n,
        max_weight: s.max_w,
        per_bottleneck: bottlenecks,
        per_pair: pair_names(&f.sc)
            .into_iter()
            .zip(&s.pair_wn)
            .map(|(name, &x)| (name, x / n))
            .collect(),
        episodes_per_s: flown as f64 / wall_s.max(1e-9),
        wall_s,
    })
}

/// The estimate as Markdown.
pub fn table(s: &RareSummary) -> String {
    use super::interval::sci;
    let pct = (s.confidence * 100.0).round();
    let mut t = format!(
        "# Rare-event estimate: {} on {} at {}×\n\n",
        s.policies.join(" + "),
        s.scenario,
        s.traffic
    );
    t.push_str(&format!(
        "| | estimate | {pct:.0} % interval | std. error |\n|---|---:|---:|---:|\n"
    ));
    for (name, e) in [
        ("NMACs per episode", &s.per_episode),
        ("NMACs per flight-hour", &s.per_flight_hour),
    ] {
        t.push_str(&format!(
            "| {name} | {} | [{}, {}] | {} |\n",
            sci(e.mean),
            sci(e.lo),
            sci(e.hi),
            sci(e.se)
        ));
    }
    t.push_str(&format!(
        "\n{} episodes from the fitted proposal ({} with an NMAC, {} NMACs), {:.2} nominal flight-hours per episode; effective sample size {:.0} (weights), {:.1} (NMAC terms); mean weight {:.4}, largest {:.2}.\n",
        s.episodes,
        s.nmac_episodes,
        s.nmacs,
        s.flight_hours_per_episode,
        s.ess,
        s.ess_nmac,
        s.mean_weight,
        s.max_weight
    ));
    t.push_str(&format!(
        "\nSearch ({}):\n\n| stage | level (m) | nearest (m) | NMAC episodes | of |\n|---|---:|---:|---:|---:|\n",
        if s.reached_nmac {
            "reached NMACs"
        } else {
            "did not reach NMACs: the proposal aims at the nearest misses"
        }
    ));
    for st in &s.stages {
        t.push_str(&format!(
            "| {} | {:.1} | {} | {} | {} |\n",
            st.stage,
            st.level_m,
            st.min_m.map_or_else(|| "–".into(), |m| format!("{m:.1}")),
            st.nmac_episodes,
            st.episodes
        ));
    }
    t.push_str("\nPer bottleneck, NMACs per episode: ");
    let b: Vec<String> = s
        .per_bottleneck
        .iter()
        .map(|(n, x)| format!("{n} {}", sci(*x)))
        .collect();
    t.push_str(&b.join(", "));
    t.push('\n');
    t
}

/// Reads `rare.json` of `dir`.
pub fn load(dir: &Path) -> anyhow::Result<RareSummary> {
    let p = dir.join("rare.json");
    let text = std::fs::read(&p).with_context(|| {
        format!(
            "--run: {} is not a rare-event run's directory",
            dir.display()
        )
    })?;
    serde_json::from_slice(&text).with_context(|| format!("--run: reading {}", p.display()))
}

/// The failures `failures.jsonl` in `dir` lists, in order.
pub fn failures(dir: &Path) -> anyhow::Result<Vec<Failure>> {
    let p = dir.join("failures.jsonl");
    let text = std::fs::read_to_string(&p)
        .with_context(|| format!("--run: cannot read {}", p.display()))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("--run: {} line {}", p.display(), i + 1))
        })
        .collect()
}

/// Failure `k` (0-based) of `failures.jsonl` in `dir`.
pub fn failure(dir: &Path, k: u64) -> anyhow::Result<Failure> {
    let all = failures(dir)?;
    let n = all.len();
    all.into_iter().nth(k as usize).with_context(|| {
        format!(
            "--failure {k}: {} lists failures 0..{n}",
            dir.join("failures.jsonl").display()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: RareArgs,
    }

    /// A rare-event run of random:X + rule-based:Y (NMACs in most episodes, so plain Monte
    /// Carlo resolves it cheaply) in `dir`.
    fn args(dir: &Path, extra: &[&str]) -> RareArgs {
        let out = dir.display().to_string();
        let mut v = vec![
            "t",
            "--a",
            "random:X",
            "--stage-episodes",
            "300",
            "--max-stages",
            "3",
            "--episodes",
            "3000",
            "--threads",
            "2",
            "--out",
            &out,
        ];
        v.extend_from_slice(extra);
        Cli::parse_from(v).args
    }

    #[test]
    fn an_importance_sampled_rate_agrees_with_plain_monte_carlo_and_does_not_depend_on_threads() {
        let root = tempfile::tempdir().unwrap();
        let a = args(&root.path().join("is"), &[]);
        let (s, dir) = run_rare(&a).unwrap();
        let f = a.fly.build().unwrap();
        let n = 3000;
        let recs = skysep_sim::batch::evaluate(&f.setup, n, 77, 2, &mut |_| {}).unwrap();
        let xs: Vec<f64> = recs.iter().map(|r| f64::from(r.nmac_total)).collect();
        let mc = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mc).powi(2)).sum::<f64>() / (n as f64 - 1.0);
        let se = (var / n as f64 + s.per_episode.se.powi(2)).sqrt();
        assert!(mc > 0.1, "the check needs NMACs: {mc}");
        assert!(
            (s.per_episode.mean - mc).abs() < 4.0 * se,
            "IS {} vs MC {mc} (± {se})",
            s.per_episode.mean
        );
        assert!((s.mean_weight - 1.0).abs() < 0.1, "{}", s.mean_weight);
        assert!(s.max_weight <= 1.0 / s.mix + 1e-9);
        assert!(s.ess > 0.0 && s.ess <= s.episodes as f64 + 1e-6);
        assert!(s.per_episode.lo <= s.per_episode.mean && s.per_episode.mean <= s.per_episode.hi);
        // Every NMAC episode is listed (fewer than --keep-failures here).
        let listed = std::fs::read_to_string(dir.join("failures.jsonl")).unwrap();
        assert_eq!(listed.lines().count() as u64, s.nmac_episodes);
        let mut b = args(&root.path().join("one"), &[]);
        b.fly.threads = Some(1);
        let (t, _) = run_rare(&b).unwrap();
        assert_eq!(t.per_episode.mean.to_bits(), s.per_episode.mean.to_bits());
        assert_eq!(t.nmacs, s.nmacs);
        assert_eq!(t.ess.to_bits(), s.ess.to_bits());
    }

    #[test]
    fn bad_settings_are_refused_naming_the_flag() {
        let root = tempfile::tempdir().unwrap();
        type Set = fn(&mut RareArgs);
        let cases: [(&str, Set); 11] = [
            ("--elite", |a| a.elite = 0.0),
            ("--elite", |a| a.elite = 1.0),
            ("--mix", |a| a.mix = 0.0),
            ("--mix", |a| a.mix = 1.5),
            ("--smoothing", |a| a.smoothing = f64::NAN),
            ("--episodes", |a| a.episodes = 1),
            ("--stage-episodes", |a| a.stage_episodes = 3),
            ("--components", |a| a.components = 0),
            ("--nmac-elite", |a| a.nmac_elite = 0),
            ("--wind-bins", |a| a.wind_bins = 0),
            ("--confidence", |a| a.fly.confidence = 1.0),
        ];
        for (flag, set) in cases {
            let mut a = args(root.path(), &[]);
            set(&mut a);
            let e = run_rare(&a).err().unwrap().to_string();
            assert!(e.starts_with(flag), "{flag}: {e}");
        }
        assert!(!root.path().join("rare.json").exists());
    }
}
