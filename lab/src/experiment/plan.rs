//! The experiment file (TOML) and the plan resolved from it: scenario, PPO settings, policy
//! combinations, seeds and episode budgets.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use serde::Deserialize;
use skysep_learner::PpoConfig;
use skysep_sim::Scenario;
use skysep_sim::policy::RuleParams;

use skysep_sim::policy::{PolicyKind, PolicySpec};

/// The built-in `paper` experiment and the files it names, shipped in the binary.
const PAPER: &str = include_str!("../../../docs/experiments/paper.toml");
const BUILTIN_FILES: [(&str, &str); 2] = [
    (
        "frisco-steady.toml",
        include_str!("../../../docs/experiments/frisco-steady.toml"),
    ),
    (
        "ppoa2c-steady.toml",
        include_str!("../../../docs/experiments/ppoa2c-steady.toml"),
    ),
];

/// An experiment file as written.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExperimentFile {
    name: String,
    #[serde(default = "default_episodes")]
    episodes: u64,
    #[serde(default = "default_eval_episodes")]
    eval_episodes: u64,
    #[serde(default = "default_seeds")]
    seeds: u64,
    #[serde(default)]
    first_seed: u64,
    scenario: Option<String>,
    ppo: Option<String>,
    rule_params: Option<String>,
    combinations: Vec<String>,
    /// Companies whose weights stay private in every training cell (docs/privacy.md).
    #[serde(default)]
    private: Vec<String>,
    /// Fairness κ of every training cell's campaign (docs/learning.md#fairness); 0 is off.
    #[serde(default)]
    fairness: f64,
    /// Validation checks of every training cell (docs/learning.md#checkpoint-selection).
    #[serde(default = "default_validate_every")]
    validate_every: u64,
    #[serde(default = "default_validation_episodes")]
    validation_episodes: u64,
}

fn default_validate_every() -> u64 {
    crate::validation::DEFAULT_EVERY
}
fn default_validation_episodes() -> u64 {
    crate::validation::DEFAULT_EPISODES
}

fn default_episodes() -> u64 {
    2500
}
fn default_eval_episodes() -> u64 {
    300
}
fn default_seeds() -> u64 {
    5
}

/// One policy combination: a policy spec per scenario fleet.
#[derive(Debug, Clone, PartialEq)]
pub struct Combination {
    /// As written, normalised: `ppoa2c:X+rule-based:Y`.
    pub label: String,
    /// Policy of each fleet, in scenario order.
    pub policies: Vec<PolicySpec>,
}

impl Combination {
    /// Whether any fleet learns (the cell trains before it evaluates).
    pub fn learnable(&self) -> bool {
        self.policies.iter().any(|p| p.kind.is_learnable())
    }

    /// Directory name of its cells: `ppoa2cX+rule-basedY`.
    pub fn dir_name(&self) -> String {
        self.label.replace(':', "")
    }

    /// The paper's way of writing it: `PPOA2C(X)+Rule-based(Y)`.
    pub fn display(&self) -> String {
        paper_name(&self.policies)
    }
}

/// The paper's way of writing a policy combination: `PPOA2C(X)+Rule-based(Y)`.
pub fn paper_name(policies: &[PolicySpec]) -> String {
    policies
        .iter()
        .map(|p| {
            let k = match p.kind {
                PolicyKind::Random => "Random",
                PolicyKind::RuleBased => "Rule-based",
                PolicyKind::Ppoa2c => "PPOA2C",
            };
            format!("{k}({})", p.config)
        })
        .collect::<Vec<_>>()
        .join("+")
}

/// A resolved experiment.
#[derive(Debug, Clone)]
pub struct ExperimentPlan {
    /// Name (the default output directory is `runs/experiment/<name>`).
    pub name: String,
    /// Training episodes per learnable cell.
    pub episodes: u64,
    /// Evaluation episodes per cell.
    pub eval_episodes: u64,
    /// Seeds; each combination runs once per seed.
    pub seeds: Vec<u64>,
    /// The scenario.
    pub scenario: Arc<Scenario>,
    /// PPO settings of the learners, as TOML (None: the paper's defaults).
    pub ppo_toml: Option<String>,
    /// Rule-based thresholds, as TOML (None: defaults).
    pub rule_toml: Option<String>,
    /// Combinations, in the order given.
    pub combinations: Vec<Combination>,
    /// The experiment file's text, kept with the results.
    pub source: String,
    /// Companies whose weights stay with their learners in training cells.
    pub private: Vec<String>,
    /// Fairness κ of the training cells (0: off).
    pub fairness: f64,
    /// Training episodes between validation checks (0: no selection).
    pub validate_every: u64,
    /// Episodes per validation check.
    pub validation_episodes: u64,
}

impl ExperimentPlan {
    /// `paper` (built in) or the path of an experiment file.
    pub fn load(which: &str) -> anyhow::Result<Self> {
        if which == "paper" && !Path::new(which).exists() {
            return Self::parse(PAPER, "built-in experiment `paper`", &|name| {
                BUILTIN_FILES
                    .iter()
                    .find(|(n, _)| *n == name)
                    .map(|(_, t)| t.to_string())
                    .with_context(|| format!("built-in experiment `paper`: no file `{name}`"))
            });
        }
        let path = PathBuf::from(which);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!("experiment: cannot read `{which}` (give `paper` or a TOML file)")
        })?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::parse(&text, which, &|name| {
            let p = dir.join(name);
            std::fs::read_to_string(&p)
                .with_context(|| format!("{which}: cannot read {}", p.display()))
        })
    }

    /// Parses an experiment file; `read` fetches the files it names (relative to it).
    pub fn parse(
        text: &str,
        origin: &str,
        read: &dyn Fn(&str) -> anyhow::Result<String>,
    ) -> anyhow::Result<Self> {
        let f: ExperimentFile =
            toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        if f.name.is_empty() || f.name.contains(['/', '\\']) || f.name.starts_with('.') {
            bail!(
                "{origin}: name: must be a plain directory name, got `{}`",
                f.name
            );
        }
        if f.seeds == 0 {
            bail!("{origin}: seeds: must be at least 1");
        }
        if f.eval_episodes == 0 {
            bail!("{origin}: eval_episodes: must be at least 1");
        }
        let scenario = match &f.scenario {
            Some(name) => {
                let t = read(name)?;
                Scenario::from_toml_str(&t, name)
                    .map_err(|e| anyhow::anyhow!("{origin}: scenario: {e}"))?
            }
            None => Scenario::frisco(),
        };
        let ppo_toml = f.ppo.as_deref().map(read).transpose()?;
        if let Some(t) = &ppo_toml {
            toml::from_str::<PpoConfig>(t).map_err(|e| anyhow::anyhow!("{origin}: ppo: {e}"))?;
        }
        let rule_toml = f.rule_params.as_deref().map(read).transpose()?;
        if let Some(t) = &rule_toml {
            toml::from_str::<RuleParams>(t)
                .map_err(|e| anyhow::anyhow!("{origin}: rule_params: {e}"))?;
        }
        if f.combinations.is_empty() {
            bail!("{origin}: combinations: give at least one, e.g. \"ppoa2c:X+rule-based:Y\"");
        }
        let fleet_names = scenario
            .fleets
            .iter()
            .map(|f| f.name.as_str())
            .collect::<Vec<_>>()
            .join(", ");
        let mut combinations: Vec<Combination> = Vec::new();
        for (i, c) in f.combinations.iter().enumerate() {
            let field = format!("{origin}: combinations[{i}]");
            let policies = c
                .split('+')
                .map(|p| p.trim().parse::<PolicySpec>())
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| anyhow::anyhow!("{field}: {e}"))?;
            if policies.len() != scenario.fleets.len() {
                bail!(
                    "{field}: `{c}` names {} policies, the scenario has {} fleets ({fleet_names})",
                    policies.len(),
                    scenario.fleets.len(),
                );
            }
            for p in &policies {
                p.resolve_config(&scenario)
                    .map_err(|e| anyhow::anyhow!("{field}: {e}"))?;
            }
            let label = policies
                .iter()
                .map(PolicySpec::to_string)
                .collect::<Vec<_>>()
                .join("+");
            if combinations.iter().any(|k| k.label == label) {
                bail!("{field}: `{label}` is listed twice");
            }
            combinations.push(Combination { label, policies });
        }
        for (i, name) in f.private.iter().enumerate() {
            if !scenario.fleets.iter().any(|fl| fl.name == *name) {
                bail!(
                    "{origin}: private[{i}]: `{name}` is not a fleet of the scenario ({fleet_names})"
                );
            }
        }
        if let Err(m) = skysep_coordinator::spec::check_fairness(f.fairness) {
            bail!("{origin}: fairness: {m}");
        }
        if f.validate_every > 0 && f.validation_episodes == 0 {
            bail!(
                "{origin}: validation_episodes: must be at least 1 while validate_every is {} (0 turns selection off)",
                f.validate_every
            );
        }
        Ok(Self {
            private: f.private,
            fairness: f.fairness,
            validate_every: f.validate_every,
            validation_episodes: f.validation_episodes,
            name: f.name,
            episodes: f.episodes,
            eval_episodes: f.eval_episodes,
            seeds: (f.first_seed..f.first_seed + f.seeds).collect(),
            scenario: Arc::new(scenario),
            ppo_toml,
            rule_toml,
            combinations,
            source: text.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_experiment_has_the_seven_combinations() {
        let p = ExperimentPlan::load("paper").unwrap();
        // Seeds 10-14, out of sample for settings chosen on seeds 0-9.
        assert_eq!(p.seeds, vec![10, 11, 12, 13, 14]);
        assert_eq!((p.episodes, p.eval_episodes), (2500, 300));
        // The final weights are evaluated, as ./run.sh does.
        assert_eq!(p.validate_every, 0);
        let labels: Vec<String> = p.combinations.iter().map(Combination::display).collect();
        assert_eq!(
            labels,
            [
                "Random(X)+Random(Y)",
                "Rule-based(X)+Rule-based(Y)",
                "PPOA2C(X)+PPOA2C(Y)",
                "PPOA2C(X)+Rule-based(Y)",
                "Rule-based(X)+Rule-based(X)",
                "PPOA2C(X)+PPOA2C(X)",
                "PPOA2C(X)+Rule-based(X)",
            ]
        );
        assert_eq!(p.combinations.iter().filter(|c| c.learnable()).count(), 4);
        assert!(p.scenario.observation.include_follower);
        assert_eq!(p.scenario.observation.pending_follower_s, 10.0);
        // The shipped settings (docs/learning.md#a-safe-policy-on-every-seed).
        let ppo = p.ppo_toml.as_deref().unwrap();
        assert!(ppo.contains("lr_anneal_updates") && ppo.contains("batch_episodes = 4"));
        assert_eq!(p.scenario.reward.psi_progress, 1.0);
        assert_eq!(p.fairness, 8.0);
    }

    fn parse(text: &str) -> anyhow::Result<ExperimentPlan> {
        ExperimentPlan::parse(text, "t.toml", &|n| anyhow::bail!("no file {n}"))
    }

    #[test]
    fn bad_files_name_the_field() {
        let cases = [
            ("name = \"x\"\ncombinations = []", "combinations"),
            (
                "name = \"x\"\ncombinations = [\"ppoa2c:X\"]",
                "combinations[0]",
            ),
            (
                "name = \"x\"\ncombinations = [\"ppoa2c:Z+random:Y\"]",
                "unknown aircraft configuration",
            ),
            (
                "name = \"x\"\ncombinations = [\"magic:X+random:Y\"]",
                "unknown policy kind",
            ),
            (
                "name = \"x\"\nseeds = 0\ncombinations = [\"random:X+random:Y\"]",
                "seeds",
            ),
            (
                "name = \"../x\"\ncombinations = [\"random:X+random:Y\"]",
                "name",
            ),
            (
                "name = \"x\"\nepisodez = 3\ncombinations = [\"random:X+random:Y\"]",
                "episodez",
            ),
            (
                "name = \"x\"\nppo = \"p.toml\"\ncombinations = [\"random:X+random:Y\"]",
                "no file p.toml",
            ),
            (
                "name = \"x\"\ncombinations = [\"random:X+random:Y\", \"random:X + random:Y\"]",
                "twice",
            ),
            (
                "name = \"x\"\nprivate = [\"A\", \"Q\"]\ncombinations = [\"random:X+random:Y\"]",
                "private[1]: `Q` is not a fleet of the scenario (A, B)",
            ),
            (
                "name = \"x\"\nfairness = 9\ncombinations = [\"random:X+random:Y\"]",
                "fairness: must be in [0, 8], got 9",
            ),
            (
                "name = \"x\"\nfairness = -1\ncombinations = [\"random:X+random:Y\"]",
                "fairness: must be in [0, 8], got -1",
            ),
            (
                "name = \"x\"\nvalidation_episodes = 0\ncombinations = [\"random:X+random:Y\"]",
                "validation_episodes: must be at least 1",
            ),
        ];
        for (text, needle) in cases {
            let e = format!("{:#}", parse(text).unwrap_err());
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        let ok = parse(
            "name = \"x\"\nseeds = 2\nfirst_seed = 7\ncombinations = [\"random:X + rule-based:Y\"]",
        )
        .unwrap();
        assert_eq!(ok.seeds, vec![7, 8]);
        assert_eq!(ok.combinations[0].label, "random:X+rule-based:Y");
        assert_eq!(ok.combinations[0].dir_name(), "randomX+rule-basedY");
        assert!(!ok.combinations[0].learnable());
        assert!(ok.private.is_empty());
        let private =
            parse("name = \"x\"\nprivate = [\"A\"]\ncombinations = [\"ppoa2c:X+random:Y\"]")
                .unwrap();
        assert_eq!(private.private, vec!["A".to_string()]);
    }
}
