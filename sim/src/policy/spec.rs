//! Which policy a fleet flies: the one description the CLI (`KIND:CONFIG[@WEIGHTS]`), the
//! coordinator's campaign file, the wire (`skysep.v1.PolicyKind`) and the actor all use, and
//! the one place a policy instance is built from it.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;

use crate::Scenario;
use crate::policy::decide::Policy;
use crate::policy::ppoa2c::{ActionMode, Ppoa2cPolicy, Ppoa2cWeights};
use crate::policy::random::RandomPolicy;
use crate::policy::rule::{RuleParams, RulePolicy};
use crate::scenario::AircraftConfig;

/// A kind of fleet policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// Uniform random actions.
    Random,
    /// The tuned rule-based baseline.
    RuleBased,
    /// The learned attention actor–critic.
    Ppoa2c,
}

impl PolicyKind {
    /// Whether a learner trains it (and so it has weights, versions and a learner to reach):
    /// `ppoa2c`; the fixed baselines are not.
    pub fn is_learnable(self) -> bool {
        matches!(self, PolicyKind::Ppoa2c)
    }

    /// Its name in files, flags and logs: `random`, `rule-based`, `ppoa2c`.
    pub fn as_str(self) -> &'static str {
        match self {
            PolicyKind::Random => "random",
            PolicyKind::RuleBased => "rule-based",
            PolicyKind::Ppoa2c => "ppoa2c",
        }
    }
}

impl FromStr for PolicyKind {
    type Err = String;

    /// Case-insensitive; `rule` and `rulebased` are accepted for `rule-based`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "random" => Ok(PolicyKind::Random),
            "rule-based" | "rule" | "rulebased" => Ok(PolicyKind::RuleBased),
            "ppoa2c" => Ok(PolicyKind::Ppoa2c),
            other => Err(format!(
                "unknown policy kind `{other}` (random, rule-based, ppoa2c)"
            )),
        }
    }
}

impl fmt::Display for PolicyKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A fleet's policy and aircraft configuration, e.g. `rule-based:X` or
/// `ppoa2c:X@runs/a.safetensors`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PolicySpec {
    /// The policy.
    pub kind: PolicyKind,
    /// Name of the aircraft configuration (a key of the scenario's `configs`).
    pub config: String,
    /// PPOA2C weights or learner checkpoint (`ppoa2c:X@path`).
    pub checkpoint: Option<PathBuf>,
}

/// Why a policy could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SpecError {
    /// The configuration is not one of the scenario's.
    #[error("unknown aircraft configuration `{config}` (scenario has: {known})")]
    UnknownConfig {
        /// The name given.
        config: String,
        /// The scenario's, comma-separated.
        known: String,
    },
    /// A ppoa2c policy without weights.
    #[error("{spec}: ppoa2c needs weights, e.g. ppoa2c:{config}@runs/train/.../A.safetensors")]
    NoWeights {
        /// The spec.
        spec: String,
        /// Its configuration.
        config: String,
    },
}

impl FromStr for PolicySpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, config) = s
            .split_once(':')
            .ok_or_else(|| format!("`{s}`: expected KIND:CONFIG, e.g. rule-based:X"))?;
        let kind: PolicyKind = kind.parse().map_err(|e| format!("`{s}`: {e}"))?;
        let (config, checkpoint) = match config.split_once('@') {
            Some((c, p)) if kind.is_learnable() && !p.is_empty() => (c, Some(PathBuf::from(p))),
            Some(_) => {
                return Err(format!(
                    "`{s}`: only ppoa2c takes @CHECKPOINT, and it must not be empty"
                ));
            }
            None => (config, None),
        };
        if config.is_empty() {
            return Err(format!("`{s}`: missing configuration name after `:`"));
        }
        Ok(Self {
            kind,
            config: config.to_string(),
            checkpoint,
        })
    }
}

impl fmt::Display for PolicySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.kind, self.config)?;
        if let Some(p) = &self.checkpoint {
            write!(f, "@{}", p.display())?;
        }
        Ok(())
    }
}

impl PolicySpec {
    /// A spec without weights.
    pub fn new(kind: PolicyKind, config: impl Into<String>) -> Self {
        Self {
            kind,
            config: config.into(),
            checkpoint: None,
        }
    }

    /// The aircraft configuration this spec names.
    pub fn resolve_config(&self, sc: &Scenario) -> Result<AircraftConfig, SpecError> {
        sc.config(&self.config)
            .ok_or_else(|| SpecError::UnknownConfig {
                config: self.config.clone(),
                known: sc
                    .configs
                    .keys()
                    .map(String::as_str)
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// Short label without the checkpoint path, e.g. `ppoa2c:X`.
    pub fn label(&self) -> String {
        format!("{}:{}", self.kind, self.config)
    }

    /// A fresh policy instance; ppoa2c needs `weights`.
    pub fn build(
        &self,
        rule: RuleParams,
        weights: Option<&Arc<Ppoa2cWeights>>,
        mode: ActionMode,
    ) -> Result<Box<dyn Policy>, SpecError> {
        Ok(match self.kind {
            PolicyKind::Random => Box::new(RandomPolicy::new(0)),
            PolicyKind::RuleBased => Box::new(RulePolicy::new(rule)),
            PolicyKind::Ppoa2c => {
                let w = weights.ok_or_else(|| SpecError::NoWeights {
                    spec: self.to_string(),
                    config: self.config.clone(),
                })?;
                Box::new(Ppoa2cPolicy::new(Arc::clone(w), mode))
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints() {
        let s: PolicySpec = "rule-based:X".parse().unwrap();
        assert_eq!(
            s,
            PolicySpec {
                kind: PolicyKind::RuleBased,
                config: "X".into(),
                checkpoint: None
            }
        );
        let p: PolicySpec = "ppoa2c:Y@runs/a.safetensors".parse().unwrap();
        assert_eq!(p.checkpoint, Some(PathBuf::from("runs/a.safetensors")));
        assert_eq!(p.to_string(), "ppoa2c:Y@runs/a.safetensors");
        assert_eq!(p.label(), "ppoa2c:Y");
        assert_eq!(s.to_string(), "rule-based:X");
        assert_eq!(
            "Random:Y".parse::<PolicySpec>().unwrap().kind,
            PolicyKind::Random
        );
    }

    #[test]
    fn rejects_with_reasons() {
        assert!(
            "rule-based"
                .parse::<PolicySpec>()
                .unwrap_err()
                .contains("KIND:CONFIG")
        );
        assert!(
            "greedy:X"
                .parse::<PolicySpec>()
                .unwrap_err()
                .contains("unknown policy kind")
        );
        assert!(
            "random:"
                .parse::<PolicySpec>()
                .unwrap_err()
                .contains("missing configuration")
        );
    }
}
