//! Parsing `KIND:CONFIG` policy specs (`rule-based:X`, `random:Y`) into fleet policies.

use std::fmt;
use std::str::FromStr;

use skysep_actor::Scenario;
use skysep_actor::policy::{Policy, RandomPolicy, RuleParams, RulePolicy};
use skysep_actor::scenario::AircraftConfig;

/// A kind of fleet policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyKind {
    /// Uniform random actions.
    Random,
    /// The tuned rule-based baseline.
    RuleBased,
}

/// A fleet's policy and aircraft configuration, e.g. `rule-based:X`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PolicySpec {
    /// The policy.
    pub kind: PolicyKind,
    /// Name of the aircraft configuration (a key of the scenario's `configs`).
    pub config: String,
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
            "ppoa2c" => {
                return Err(format!(
                    "`{s}`: ppoa2c policies need a trained checkpoint and the learner, which this build does not include yet"
                ));
            }
            other => {
                return Err(format!(
                    "`{s}`: unknown policy kind `{other}` (random, rule-based)"
                ));
            }
        };
        if config.is_empty() {
            return Err(format!("`{s}`: missing configuration name after `:`"));
        }
        Ok(Self {
            kind,
            config: config.to_string(),
        })
    }
}

impl fmt::Display for PolicySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let k = match self.kind {
            PolicyKind::Random => "random",
            PolicyKind::RuleBased => "rule-based",
        };
        write!(f, "{k}:{}", self.config)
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

    /// A fresh policy instance.
    pub fn build(&self, rule: RuleParams) -> Box<dyn Policy> {
        match self.kind {
            PolicyKind::Random => Box::new(RandomPolicy::new(0)),
            PolicyKind::RuleBased => Box::new(RulePolicy::new(rule)),
        }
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
                config: "X".into()
            }
        );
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
