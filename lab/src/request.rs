//! What `skysep train` and `skysep eval` are asked to do, as values: parsed from the command
//! line by clap, built directly by the experiment runner, and written back out as the command
//! line that repeats them ([`TrainRequest::to_command_line`], [`EvalRequest::to_command_line`]).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use skysep_learner::device::DeviceChoice;
use skysep_sim::Scenario;
use skysep_sim::disturbance::Disturbance;
use skysep_sim::policy::{ActionMode, PolicySpec};
use skysep_sim::scenario::AircraftConfig;

/// `--scenario`.
#[derive(Args, Debug, Clone, PartialEq)]
pub struct ScenarioArgs {
    /// Scenario TOML file (default: the built-in Frisco scenario).
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
}

impl ScenarioArgs {
    /// The scenario: the file given, else the built-in Frisco layout.
    pub fn load(&self) -> anyhow::Result<Arc<Scenario>> {
        Ok(Arc::new(match &self.scenario {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("--scenario: cannot read {}", p.display()))?;
                Scenario::from_toml_str(&text, &p.display().to_string())?
            }
            None => Scenario::frisco(),
        }))
    }
}

/// Disturbance levels for an evaluation (docs/scenario.md#disturbances); each overrides the
/// scenario's `[disturbance]` value.
#[derive(Args, Debug, Clone, PartialEq, Default)]
pub struct DisturbanceArgs {
    /// σ of every broadcast position's error per axis, metres.
    #[arg(long, allow_negative_numbers = true, value_name = "M")]
    pub position_noise_m: Option<f64>,
    /// Age of what aircraft observe of each other, decision steps.
    #[arg(long, value_name = "STEPS")]
    pub observation_delay_steps: Option<u32>,
    /// Decision steps between a speed command and its effect.
    #[arg(long, value_name = "STEPS")]
    pub command_delay_steps: Option<u32>,
    /// Half-width of the per-route along-track wind drawn per episode, m/s.
    #[arg(long, allow_negative_numbers = true, value_name = "MPS")]
    pub wind_mps: Option<f64>,
    /// Aircraft extrapolate delayed reports along the route by speed × age (dead reckoning).
    #[arg(long)]
    pub dead_reckoning: bool,
    /// Detect NMACs only at episode times that are multiples of this many seconds (as a
    /// simulator that samples positions does); default: exactly, at any moment.
    #[arg(long, allow_negative_numbers = true, value_name = "S")]
    pub detection_sample_s: Option<f64>,
    /// Which bottleneck an NMAC counts for: the nearest to where it happened, or the first
    /// the pair's routes share (docs/scenario.md#separation-and-nmacs); default: the scenario's.
    #[arg(long, value_enum)]
    pub attribution: Option<AttributionArg>,
}

/// `--attribution`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AttributionArg {
    /// The bottleneck nearest to the pair's midpoint at the closest approach.
    Nearest,
    /// The first bottleneck both aircraft's routes pass through.
    Routes,
}

impl From<AttributionArg> for skysep_sim::scenario::Attribution {
    fn from(a: AttributionArg) -> Self {
        match a {
            AttributionArg::Nearest => Self::Nearest,
            AttributionArg::Routes => Self::Routes,
        }
    }
}

impl DisturbanceArgs {
    /// The levels of `base` with these overrides.
    pub fn levels(&self, base: Disturbance) -> Disturbance {
        Disturbance {
            position_noise_m: self.position_noise_m.unwrap_or(base.position_noise_m),
            observation_delay_steps: self
                .observation_delay_steps
                .unwrap_or(base.observation_delay_steps),
            command_delay_steps: self.command_delay_steps.unwrap_or(base.command_delay_steps),
            wind_mps: self.wind_mps.unwrap_or(base.wind_mps),
            extrapolate: self.dead_reckoning || base.extrapolate,
        }
    }

    /// `sc` under these overrides; an out-of-range level is refused naming its flag.
    pub fn apply(&self, sc: Arc<Scenario>) -> anyhow::Result<Arc<Scenario>> {
        if *self == Self::default() {
            return Ok(sc);
        }
        let d = self.levels(sc.disturbance);
        d.validate()
            .map_err(|e| anyhow::anyhow!("--{}: {}", e.field.replace('_', "-"), e.message))?;
        if let Some(h) = self.detection_sample_s
            && !(h.is_finite() && h > 0.0)
        {
            bail!("--detection-sample-s: must be a number > 0, got {h}");
        }
        let mut out = sc.with_disturbance(d)?;
        if self.detection_sample_s.is_some() {
            out = out.with_detection_sample(self.detection_sample_s)?;
        }
        if let Some(a) = self.attribution {
            out = out.with_attribution(a.into())?;
        }
        Ok(Arc::new(out))
    }
}

/// `--a`, `--b`, `--fleet`: which policy each fleet flies.
#[derive(Args, Debug, Clone, PartialEq, Default)]
pub struct FleetArgs {
    /// Policy of fleet A as KIND:CONFIG (random, rule-based, ppoa2c[@CHECKPOINT]; config X or Y).
    #[arg(long = "a", value_name = "SPEC")]
    pub a: Option<PolicySpec>,
    /// Policy of fleet B as KIND:CONFIG.
    #[arg(long = "b", value_name = "SPEC")]
    pub b: Option<PolicySpec>,
    /// Policy of any fleet by name, NAME=KIND:CONFIG (repeatable; for scenarios with other fleets).
    #[arg(long = "fleet", value_name = "NAME=SPEC", value_parser = parse_fleet_spec)]
    pub fleet: Vec<(String, PolicySpec)>,
}

/// Parses `--fleet NAME=KIND:CONFIG[@WEIGHTS]`.
pub fn parse_fleet_spec(s: &str) -> Result<(String, PolicySpec), String> {
    let (name, spec) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected NAME=KIND:CONFIG"))?;
    Ok((name.to_string(), spec.parse()?))
}

impl FleetArgs {
    /// One spec per scenario fleet: given ones, else `default` on the fleet's own config.
    /// [`FleetArgs::resolve`] plus each fleet's resolved aircraft configuration.
    pub fn resolve_with_configs(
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

/// `skysep eval`: evaluation episodes of one policy combination.
#[derive(Args, Debug, Clone, PartialEq)]
pub struct EvalRequest {
    /// The scenario file (the built-in Frisco layout when absent).
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Each fleet's policy.
    #[command(flatten)]
    pub fleets: FleetArgs,
    /// Number of evaluation episodes.
    #[arg(long, default_value_t = 300)]
    pub episodes: u64,
    /// Base seed (episode i uses a seed derived from it and i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Rule-based thresholds as a TOML file (fields of RuleParams; see docs/scenario.md).
    #[arg(long, value_name = "FILE")]
    pub rule_params: Option<PathBuf>,
    /// Output directory (default: runs/eval/<policies>-s<seed>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// How ppoa2c policies pick actions when evaluated.
    #[arg(long, value_enum, default_value_t = ActionArg::Greedy)]
    pub ppo_actions: ActionArg,
    /// Disturbances on top of the scenario's.
    #[command(flatten)]
    pub disturbance: DisturbanceArgs,
}

/// How ppoa2c policies pick actions in an evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ActionArg {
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

/// `skysep train`: train the learnable fleets, then evaluate.
#[derive(Args, Debug, Clone, PartialEq)]
pub struct TrainRequest {
    /// The scenario file (the built-in Frisco layout when absent).
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Each fleet's policy.
    #[command(flatten)]
    pub fleets: FleetArgs,
    /// Training episodes.
    #[arg(long, default_value_t = 2500)]
    pub episodes: u64,
    /// Base seed (training and evaluation episodes use disjoint seeds derived from it).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Held-out evaluation episodes after training (0 skips).
    #[arg(long, default_value_t = 300)]
    pub eval_episodes: u64,
    /// Learner device.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// PPO hyperparameters as a TOML file (fields of PpoConfig; see docs/learning.md).
    #[arg(long, value_name = "FILE")]
    pub ppo: Option<PathBuf>,
    /// Embedding width of fresh networks.
    #[arg(long, default_value_t = 64)]
    pub embed: usize,
    /// Hidden width of fresh networks.
    #[arg(long, default_value_t = 128)]
    pub hidden: usize,
    /// Checkpoint every this many episodes.
    #[arg(long, default_value_t = 250)]
    pub checkpoint_every: u64,
    /// Check the current weights on validation episodes every this many training episodes
    /// and evaluate the best (docs/learning.md#checkpoint-selection); 0 evaluates the final
    /// weights only.
    #[arg(long, default_value_t = crate::validation::DEFAULT_EVERY)]
    pub validate_every: u64,
    /// Validation episodes per check.
    #[arg(long, default_value_t = crate::validation::DEFAULT_EPISODES)]
    pub validation_episodes: u64,
    /// Embedded: fairness κ — each company's progress reward is weighted by (its recent mean
    /// mission time / the companies' mean)^κ (docs/learning.md#fairness; needs the scenario's
    /// psi_progress > 0). 0: off.
    #[arg(long, default_value_t = 0.0)]
    pub fairness: f64,
    /// Rule-based thresholds for fixed rule-based fleets (TOML).
    #[arg(long, value_name = "FILE")]
    pub rule_params: Option<PathBuf>,
    /// Run directory (default: runs/train/<policies>-s<seed>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// embedded: coordinator, learners and actors as gRPC servers in this process (the
    /// same code path as separate processes); sync: one plain loop, no services.
    #[arg(long, value_enum, default_value_t = TrainMode::Embedded)]
    pub mode: TrainMode,
    /// Embedded: actor workers.
    #[arg(long, default_value_t = 1)]
    pub actors: u32,
    /// Embedded: episode slots per actor.
    #[arg(long, default_value_t = 1)]
    pub slots: u32,
    /// Embedded: let actors run ahead of the learners (bounded by --max-policy-lag) instead
    /// of starting each episode on the weights of the previous one's update.
    #[arg(long)]
    pub no_lockstep: bool,
    /// Embedded: learners refuse episodes more than this many versions old.
    #[arg(long, default_value_t = 4)]
    pub max_policy_lag: u64,
    /// Cores the run may use (default: all); the learners split them. libtorch's float
    /// rounding depends on its thread count, so a run repeats bit for bit only with the same
    /// value here.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Embedded: keep these companies' weights private (docs/privacy.md): their learners run
    /// with --private and actors act through their Act (repeat or comma-separate, e.g. A).
    #[arg(long, value_name = "FLEET", value_delimiter = ',')]
    pub private: Vec<String>,
    /// Embedded: serve the live dashboard and metrics on this address (port 0 picks a free
    /// one; the URL is printed; docs/observability.md#the-dashboard).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:0")]
    pub dashboard: std::net::SocketAddr,
    /// Embedded: no dashboard (and no metrics endpoint).
    #[arg(long)]
    pub no_dashboard: bool,
}

/// How `skysep train` runs.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainMode {
    /// Services on loopback in one process.
    Embedded,
    /// A plain synchronous loop.
    Sync,
}

impl Default for TrainRequest {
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
            validate_every: crate::validation::DEFAULT_EVERY,
            validation_episodes: crate::validation::DEFAULT_EPISODES,
            fairness: 0.0,
            rule_params: None,
            out: None,
            mode: TrainMode::Embedded,
            actors: 1,
            slots: 1,
            no_lockstep: false,
            max_policy_lag: 4,
            threads: None,
            private: Vec::new(),
            dashboard: std::net::SocketAddr::from(([127, 0, 0, 1], 0)),
            no_dashboard: false,
        }
    }
}

impl Default for EvalRequest {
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
            disturbance: DisturbanceArgs::default(),
        }
    }
}

/// A policy combination, one spec per fleet of `sc` joined by `+` (`rule-based:X+random:Y`).
pub fn parse_combo(combo: &str, sc: &Scenario) -> anyhow::Result<Vec<PolicySpec>> {
    let specs = combo
        .split('+')
        .map(|s| s.parse::<PolicySpec>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    if specs.len() != sc.fleets.len() {
        anyhow::bail!(
            "{} policies for the scenario's {} fleets",
            specs.len(),
            sc.fleets.len()
        );
    }
    Ok(specs)
}

/// Appends `flag value`.
fn arg(cmd: &mut Vec<String>, flag: &str, value: impl ToString) {
    cmd.push(flag.to_string());
    cmd.push(value.to_string());
}

/// Appends `flag value` when `value` differs from the flag's default.
fn arg_unless<T: PartialEq + ToString>(cmd: &mut Vec<String>, flag: &str, value: T, default: T) {
    if value != default {
        arg(cmd, flag, value);
    }
}

fn path_arg(cmd: &mut Vec<String>, flag: &str, p: &Option<PathBuf>) {
    if let Some(p) = p {
        arg(cmd, flag, p.display());
    }
}

impl ScenarioArgs {
    fn write(&self, cmd: &mut Vec<String>) {
        path_arg(cmd, "--scenario", &self.scenario);
    }
}

impl FleetArgs {
    fn write(&self, cmd: &mut Vec<String>) {
        if let Some(a) = &self.a {
            arg(cmd, "--a", a);
        }
        if let Some(b) = &self.b {
            arg(cmd, "--b", b);
        }
        for (name, spec) in &self.fleet {
            arg(cmd, "--fleet", format!("{name}={spec}"));
        }
    }
}

fn value_name<T: ValueEnum>(v: T) -> String {
    v.to_possible_value()
        .map_or_else(String::new, |p| p.get_name().to_string())
}

impl TrainRequest {
    /// The `skysep train ...` command line that makes this request (flags at their defaults
    /// left out, but for the ones a reader wants to see: episodes, seed, device).
    pub fn to_command_line(&self) -> Vec<String> {
        let d = TrainRequest::default();
        let mut cmd = vec!["skysep".to_string(), "train".to_string()];
        self.scenario.write(&mut cmd);
        self.fleets.write(&mut cmd);
        arg(&mut cmd, "--episodes", self.episodes);
        arg(&mut cmd, "--seed", self.seed);
        arg_unless(
            &mut cmd,
            "--eval-episodes",
            self.eval_episodes,
            d.eval_episodes,
        );
        arg(&mut cmd, "--device", self.device);
        path_arg(&mut cmd, "--ppo", &self.ppo);
        arg_unless(&mut cmd, "--embed", self.embed, d.embed);
        arg_unless(&mut cmd, "--hidden", self.hidden, d.hidden);
        arg_unless(
            &mut cmd,
            "--checkpoint-every",
            self.checkpoint_every,
            d.checkpoint_every,
        );
        arg_unless(
            &mut cmd,
            "--validate-every",
            self.validate_every,
            d.validate_every,
        );
        arg_unless(
            &mut cmd,
            "--validation-episodes",
            self.validation_episodes,
            d.validation_episodes,
        );
        if self.fairness != d.fairness {
            arg(&mut cmd, "--fairness", self.fairness);
        }
        path_arg(&mut cmd, "--rule-params", &self.rule_params);
        path_arg(&mut cmd, "--out", &self.out);
        if self.mode != d.mode {
            arg(&mut cmd, "--mode", value_name(self.mode));
        }
        arg_unless(&mut cmd, "--actors", self.actors, d.actors);
        arg_unless(&mut cmd, "--slots", self.slots, d.slots);
        if self.no_lockstep {
            cmd.push("--no-lockstep".into());
        }
        arg_unless(
            &mut cmd,
            "--max-policy-lag",
            self.max_policy_lag,
            d.max_policy_lag,
        );
        if let Some(t) = self.threads {
            arg(&mut cmd, "--threads", t);
        }
        if !self.private.is_empty() {
            arg(&mut cmd, "--private", self.private.join(","));
        }
        cmd
    }
}

impl EvalRequest {
    /// The `skysep eval ...` command line that makes this request.
    pub fn to_command_line(&self) -> Vec<String> {
        let d = EvalRequest::default();
        let mut cmd = vec!["skysep".to_string(), "eval".to_string()];
        self.scenario.write(&mut cmd);
        self.fleets.write(&mut cmd);
        arg(&mut cmd, "--episodes", self.episodes);
        arg(&mut cmd, "--seed", self.seed);
        if let Some(t) = self.threads {
            arg(&mut cmd, "--threads", t);
        }
        path_arg(&mut cmd, "--rule-params", &self.rule_params);
        path_arg(&mut cmd, "--out", &self.out);
        if self.ppo_actions != d.ppo_actions {
            arg(&mut cmd, "--ppo-actions", value_name(self.ppo_actions));
        }
        let dist = &self.disturbance;
        let text = |v: Option<f64>| v.map(|x| x.to_string());
        let steps = |v: Option<u32>| v.map(|x| x.to_string());
        for (flag, v) in [
            ("--position-noise-m", text(dist.position_noise_m)),
            (
                "--observation-delay-steps",
                steps(dist.observation_delay_steps),
            ),
            ("--command-delay-steps", steps(dist.command_delay_steps)),
            ("--wind-mps", text(dist.wind_mps)),
            ("--detection-sample-s", text(dist.detection_sample_s)),
            ("--attribution", dist.attribution.map(value_name)),
        ] {
            if let Some(v) = v {
                arg(&mut cmd, flag, v);
            }
        }
        if dist.dead_reckoning {
            cmd.push("--dead-reckoning".into());
        }
        cmd
    }
}
