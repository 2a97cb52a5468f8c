//! Parsing `KIND:CONFIG` policy specs (`rule-based:X`, `random:Y`) into fleet policies.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;

use anyhow::Context;
use skysep_sim::Scenario;
use skysep_sim::policy::{
    ActionMode, Policy, Ppoa2cPolicy, Ppoa2cWeights, RandomPolicy, RuleParams, RulePolicy,
};
use skysep_sim::scenario::AircraftConfig;

/// A kind of fleet policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyKind {
    /// Uniform random actions.
    Random,
    /// The tuned rule-based baseline.
    RuleBased,
    /// The learned attention actor–critic.
    Ppoa2c,
}

/// A fleet's policy and aircraft configuration, e.g. `rule-based:X`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PolicySpec {
    /// The policy.
    pub kind: PolicyKind,
    /// Name of the aircraft configuration (a key of the scenario's `configs`).
    pub config: String,
    /// PPOA2C weights or learner checkpoint (`ppoa2c:X@path`).
    pub checkpoint: Option<PathBuf>,
}

impl FromStr for PolicySpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, config) = s
            .split_once(':')
            .ok_or_else(|| format!("`{s}`: expected KIND:CONFIG, e.g. rule-based:X"))?;
        let kind = match kind.to_ascii_lowercase().as_str() {
            "random" => PolicyKind::Random,
            "rule-based" | "rule" | "rulebased" => PolicyKind::RuleBased,
            "ppoa2c" => PolicyKind::Ppoa2c,
            other => {
                return Err(format!(
                    "`{s}`: unknown policy kind `{other}` (random, rule-based, ppoa2c)"
                ));
            }
        };
        let (config, checkpoint) = match config.split_once('@') {
            Some((c, p)) if kind == PolicyKind::Ppoa2c && !p.is_empty() => {
                (c, Some(PathBuf::from(p)))
            }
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
        let k = match self.kind {
            PolicyKind::Random => "random",
            PolicyKind::RuleBased => "rule-based",
            PolicyKind::Ppoa2c => "ppoa2c",
        };
        write!(f, "{k}:{}", self.config)?;
        if let Some(p) = &self.checkpoint {
            write!(f, "@{}", p.display())?;
        }
        Ok(())
    }
}

impl PolicySpec {
    /// The aircraft configuration this spec names, or an error naming the flag.
    pub fn resolve_config(&self, sc: &Scenario, flag: &str) -> anyhow::Result<AircraftConfig> {
        sc.config(&self.config).ok_or_else(|| {
            let known: Vec<&str> = sc.configs.keys().map(String::as_str).collect();
            anyhow::anyhow!(
                "{flag}: unknown aircraft configuration `{}` (scenario has: {})",
                self.config,
                known.join(", ")
            )
        })
    }

    /// Short label without the checkpoint path, e.g. `ppoa2c:X`.
    pub fn label(&self) -> String {
        PolicySpec {
            checkpoint: None,
            ..self.clone()
        }
        .to_string()
    }

    /// Loads the ppoa2c weights this spec points at (None for other kinds or no path).
    pub fn load_weights(&self, flag: &str) -> anyhow::Result<Option<Arc<Ppoa2cWeights>>> {
        let Some(path) = &self.checkpoint else {
            return Ok(None);
        };
        let bytes = std::fs::read(path)
            .with_context(|| format!("{flag}: cannot read {}", path.display()))?;
        let w = Ppoa2cWeights::from_safetensors(&bytes)
            .with_context(|| format!("{flag}: {}", path.display()))?;
        Ok(Some(Arc::new(w)))
    }

    /// A fresh policy instance; ppoa2c needs `weights`.
    pub fn build(
        &self,
        rule: RuleParams,
        weights: Option<&Arc<Ppoa2cWeights>>,
        mode: ActionMode,
    ) -> anyhow::Result<Box<dyn Policy>> {
        Ok(match self.kind {
            PolicyKind::Random => Box::new(RandomPolicy::new(0)),
            PolicyKind::RuleBased => Box::new(RulePolicy::new(rule)),
            PolicyKind::Ppoa2c => {
                let w = weights.with_context(|| {
                    format!(
                        "{self}: ppoa2c needs weights, e.g. ppoa2c:{}@runs/train/.../A.safetensors",
                        self.config
                    )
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
