//! The coordinator's campaign file (`--campaign`, e.g. `deploy/campaign.toml`): which
//! companies fly, with which policy and aircraft configuration, how they are paired per
//! episode, and how many training and evaluation episodes to run. Not to be confused with
//! the umbrella CLI's experiment file (`skysep experiment`), which describes a whole study
//! of many runs; docs/service.md#the-campaign-file documents this one.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use skysep_proto::v1;
use skysep_sim::Scenario;
use skysep_sim::policy::PolicyKind;

/// How companies are put into the scenario's fleet slots each episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Pairing {
    /// Company i flies slot i every episode (needs as many companies as slots).
    #[default]
    Fixed,
    /// Each episode draws distinct companies for the slots at random (from the episode seed).
    RandomPairs,
    /// Episode e puts companies e, e+1, ... (mod count) into slots 0, 1, ...
    RoundRobin,
}

/// Who holds a learning company's weights (docs/privacy.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum WeightsMode {
    /// Its learner publishes them; the coordinator relays them; actors act locally.
    #[default]
    Shared,
    /// They never leave its learner: actors act through its `Act`, and the coordinator
    /// follows its versions only (its learner runs with `--private`).
    Private,
}

/// One company.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Company {
    /// Name, e.g. `A`; a ppoa2c company's learner registers under it.
    pub name: String,
    /// Its policy.
    pub policy: PolicyKind,
    /// Aircraft configuration name of the scenario, e.g. `X`.
    pub config: String,
    /// Who holds its weights (ppoa2c companies only; default shared).
    #[serde(default)]
    pub weights: WeightsMode,
}

impl Company {
    /// A company with shared weights.
    pub fn new(name: impl Into<String>, policy: PolicyKind, config: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            policy,
            config: config.into(),
            weights: WeightsMode::Shared,
        }
    }

    /// Its weights stay with its learner.
    pub fn is_private(&self) -> bool {
        self.weights == WeightsMode::Private
    }
}

impl Company {
    /// How the wire names its policy (both the enum and, for older peers, the string).
    pub fn wire_policy(&self) -> v1::FleetPolicy {
        v1::FleetPolicy {
            fleet: self.name.clone(),
            kind: self.policy.as_str().into(),
            config: self.config.clone(),
            policy_kind: v1::PolicyKind::from(self.policy).into(),
        }
    }
}

/// A campaign: train then evaluate.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CampaignSpec {
    /// Scenario file (default: the built-in Frisco layout).
    #[serde(default)]
    pub scenario: Option<PathBuf>,
    /// Training episodes (completed ones; lost episodes are re-run).
    #[serde(default = "default_episodes")]
    pub episodes: u64,
    /// Evaluation episodes after training, greedy, on seeds disjoint from training.
    #[serde(default)]
    pub eval_episodes: u64,
    /// Base seed.
    #[serde(default)]
    pub seed: u64,
    /// Pairing rule.
    #[serde(default)]
    pub pairing: Pairing,
    /// Lockstep: a training episode starts only after every learner has published the update
    /// of the previous one, so episode k acts with version k, exactly like the synchronous
    /// in-process loop (use with one actor slot). Off: actors run ahead, bounded by the
    /// learners' policy lag.
    #[serde(default)]
    pub lockstep: bool,
    /// Seconds an actor may hold an assigned episode before it is taken back and re-issued
    /// (a stuck or silent actor cannot freeze the campaign; its late report is ignored).
    #[serde(default = "default_lease_s")]
    pub lease_s: u64,
    /// Fairness κ (0, the default: off; at most [`MAX_FAIRNESS`]): each company's progress
    /// reward in a training episode is weighted by (its mean mission time over the last
    /// [`crate::campaign::FAIRNESS_WINDOW`] training episodes / the companies' mean)^κ, so the
    /// slower company hurries more and the faster one less (docs/learning.md#fairness). Only
    /// public outcomes enter it; it needs the scenario's `psi_progress` > 0 to act.
    #[serde(default)]
    pub fairness: f64,
    /// The companies.
    pub fleets: Vec<Company>,
}

/// Largest fairness κ accepted.
pub const MAX_FAIRNESS: f64 = 8.0;

/// A fairness κ's range, [0, [`MAX_FAIRNESS`]]; the message names the bounds and the value.
pub fn check_fairness(k: f64) -> Result<(), String> {
    if k.is_finite() && (0.0..=MAX_FAIRNESS).contains(&k) {
        Ok(())
    } else {
        Err(format!("must be in [0, {MAX_FAIRNESS}], got {k}"))
    }
}

fn default_episodes() -> u64 {
    2500
}

/// Default seconds of an assignment's lease: an episode takes about a second to roll out
/// here, so this only fires for an actor that is stuck.
pub const DEFAULT_LEASE_S: u64 = 300;

fn default_lease_s() -> u64 {
    DEFAULT_LEASE_S
}

/// A problem with a campaign file, naming the field.
#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// TOML syntax or types.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// What the parser said (names the field).
        message: String,
    },
    /// A value that parses but cannot work.
    #[error("{path}: {field}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// The field.
        field: String,
        /// Why.
        message: String,
    },
    /// The scenario file is bad.
    #[error("{path}: scenario: {message}")]
    Scenario {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
}

impl CampaignSpec {
    /// Reads and checks a campaign file; returns it with its scenario.
    pub fn from_path(path: &Path) -> Result<(Self, Scenario), CampaignError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| CampaignError::Io {
            path: p.clone(),
            source,
        })?;
        let mut e = Self::from_toml_str(&text, &p)?;
        if let Some(s) = &e.scenario
            && s.is_relative()
            && let Some(dir) = path.parent()
        {
            e.scenario = Some(dir.join(s));
        }
        let sc = e.load_scenario(&p)?;
        e.check(&sc, &p)?;
        Ok((e, sc))
    }

    /// Parses a campaign (no scenario checks).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, CampaignError> {
        toml::from_str(text).map_err(|e| CampaignError::Parse {
            path: origin.to_string(),
            message: e.to_string(),
        })
    }

    /// Loads the campaign's scenario.
    pub fn load_scenario(&self, origin: &str) -> Result<Scenario, CampaignError> {
        match &self.scenario {
            None => Ok(Scenario::frisco()),
            Some(s) => {
                let bad = |message: String| CampaignError::Scenario {
                    path: origin.to_string(),
                    message,
                };
                let text = std::fs::read_to_string(s)
                    .map_err(|e| bad(format!("cannot read {}: {e}", s.display())))?;
                Scenario::from_toml_str(&text, &s.display().to_string())
                    .map_err(|e| bad(e.to_string()))
            }
        }
    }

    /// Checks the campaign against its scenario.
    pub fn check(&self, sc: &Scenario, origin: &str) -> Result<(), CampaignError> {
        let bad = |field: String, message: String| {
            Err(CampaignError::Invalid {
                path: origin.to_string(),
                field,
                message,
            })
        };
        let slots = sc.fleets.len();
        if self.lease_s == 0 {
            return bad("lease_s".into(), "must be at least 1 second".into());
        }
        if let Err(m) = check_fairness(self.fairness) {
            return bad("fairness".into(), m);
        }
        if self.fleets.is_empty() {
            return bad("fleets".into(), "at least one company is needed".into());
        }
        for (i, c) in self.fleets.iter().enumerate() {
            if c.name.is_empty()
                || !c
                    .name
                    .chars()
                    .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_')
            {
                return bad(
                    format!("fleets[{i}].name"),
                    format!("`{}`: use letters, digits, - and _", c.name),
                );
            }
            if self.fleets[..i].iter().any(|o| o.name == c.name) {
                return bad(
                    format!("fleets[{i}].name"),
                    format!("`{}` appears twice", c.name),
                );
            }
            if c.is_private() && !c.policy.is_learnable() {
                return bad(
                    format!("fleets[{i}].weights"),
                    format!(
                        "\"private\" is for learning (ppoa2c) companies; `{}` flies the fixed {} policy",
                        c.name,
                        c.policy.as_str()
                    ),
                );
            }
            if sc.config(&c.config).is_none() {
                let known: Vec<&str> = sc.configs.keys().map(String::as_str).collect();
                return bad(
                    format!("fleets[{i}].config"),
                    format!(
                        "unknown configuration `{}` (scenario has: {})",
                        c.config,
                        known.join(", ")
                    ),
                );
            }
        }
        match self.pairing {
            Pairing::Fixed if self.fleets.len() != slots => bad(
                "pairing".into(),
                format!(
                    "fixed pairing needs one company per scenario fleet slot ({slots}), got {}",
                    self.fleets.len()
                ),
            ),
            Pairing::RandomPairs | Pairing::RoundRobin if self.fleets.len() < slots => bad(
                "fleets".into(),
                format!("{} companies cannot fill {slots} slots", self.fleets.len()),
            ),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO: &str = r#"
episodes = 10
eval_episodes = 4
seed = 3
[[fleets]]
name = "A"
policy = "ppoa2c"
config = "X"
[[fleets]]
name = "B"
policy = "rule-based"
config = "Y"
"#;

    #[test]
    fn parses_and_checks_a_two_company_campaign() {
        let e = CampaignSpec::from_toml_str(TWO, "t").unwrap();
        assert_eq!(e.episodes, 10);
        assert_eq!(e.pairing, Pairing::Fixed);
        assert_eq!(e.fleets[1].policy, PolicyKind::RuleBased);
        e.check(&Scenario::frisco(), "t").unwrap();
    }

    #[test]
    fn a_fairness_outside_its_range_is_refused_by_name() {
        for bad in ["9.0", "-0.5", "nan"] {
            let text = TWO.replace("seed = 3", &format!("seed = 3\nfairness = {bad}"));
            let e = CampaignSpec::from_toml_str(&text, "t").unwrap();
            let msg = e.check(&Scenario::frisco(), "t").unwrap_err().to_string();
            assert!(
                msg.contains("fairness") && msg.contains("must be in [0, 8]"),
                "{bad}: {msg}"
            );
        }
        let ok = TWO.replace("seed = 3", "seed = 3\nfairness = 4.0");
        let e = CampaignSpec::from_toml_str(&ok, "t").unwrap();
        e.check(&Scenario::frisco(), "t").unwrap();
        assert_eq!(e.fairness, 4.0);
    }

    #[test]
    fn bad_fields_are_named() {
        let e = CampaignSpec::from_toml_str(&TWO.replace("\"Y\"", "\"Z\""), "t").unwrap();
        let msg = e.check(&Scenario::frisco(), "t").unwrap_err().to_string();
        assert!(
            msg.contains("fleets[1].config") && msg.contains("`Z`"),
            "{msg}"
        );
        let msg = CampaignSpec::from_toml_str(&TWO.replace("rule-based", "greedy"), "t")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("policy") || msg.contains("greedy"), "{msg}");
        let msg = CampaignSpec::from_toml_str(&format!("{TWO}\nbogus = 1\n"), "t")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("bogus"), "{msg}");
        let msg = CampaignSpec::from_toml_str(
            &TWO.replace("config = \"Y\"", "config = \"Y\"\nweights = \"hidden\""),
            "t",
        )
        .unwrap_err()
        .to_string();
        assert!(msg.contains("hidden") && msg.contains("weights"), "{msg}");
        let e = CampaignSpec::from_toml_str(
            &TWO.replace("config = \"Y\"", "config = \"Y\"\nweights = \"private\""),
            "t",
        )
        .unwrap();
        let msg = e.check(&Scenario::frisco(), "t").unwrap_err().to_string();
        assert!(msg.contains("fleets[1].weights"), "{msg}");
        let e = CampaignSpec::from_toml_str(
            &TWO.replace("config = \"X\"", "config = \"X\"\nweights = \"private\""),
            "t",
        )
        .unwrap();
        assert!(e.fleets[0].is_private() && !e.fleets[1].is_private());
        e.check(&Scenario::frisco(), "t").unwrap();
        let three =
            format!("{TWO}\n[[fleets]]\nname = \"C\"\npolicy = \"random\"\nconfig = \"X\"\n");
        let e = CampaignSpec::from_toml_str(&three, "t").unwrap();
        let msg = e.check(&Scenario::frisco(), "t").unwrap_err().to_string();
        assert!(msg.contains("pairing"), "{msg}");
    }
}
