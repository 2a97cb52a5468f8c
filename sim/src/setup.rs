//! One episode's fleets, set up the same way by everyone who flies or re-flies it.
//!
//! An episode is fixed by its scenario, its seed and, per fleet slot, a policy spec with its
//! weights and action mode, plus the progress weights the fairness rule gave it. The actor
//! that flies it and whoever flies it again (`skysep eval`, a replay, the dashboard's latest
//! episode, the BlueSky export, the Python bindings) build it through [`EpisodeSetup`], so a
//! setting one of them forgot (as the dashboard once forgot the progress weights, and showed
//! no episode under the fairness rule) cannot make their episodes differ.

use std::sync::Arc;

use crate::Env;
use crate::Scenario;
use crate::policy::{ActionMode, Policy, PolicySpec, Ppoa2cWeights, RuleParams, SpecError};
use crate::scenario::AircraftConfig;

/// Why an episode cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// A slot's spec names an unknown configuration, or a learned policy has no weights.
    #[error("fleet slot {slot}: {source}")]
    Spec {
        /// The slot (scenario fleet order).
        slot: usize,
        /// What is wrong with its spec.
        source: SpecError,
    },
    /// Not one slot per scenario fleet.
    #[error("{got} fleet slots for the scenario's {want} fleets")]
    Slots {
        /// Slots given.
        got: usize,
        /// The scenario's fleets.
        want: usize,
    },
    /// Progress weights given, but not one per slot.
    #[error("{got} progress weights for {want} fleet slots")]
    ProgressScales {
        /// Weights given.
        got: usize,
        /// Slots.
        want: usize,
    },
}

/// One fleet slot: who flies it and how.
#[derive(Debug, Clone)]
pub struct Slot {
    /// Its policy and configuration.
    pub spec: PolicySpec,
    /// The weights a learned policy flies (None for fixed policies).
    pub weights: Option<Arc<Ppoa2cWeights>>,
    /// How a learned policy picks actions.
    pub mode: ActionMode,
}

/// An episode's set-up: the scenario, the rule-based thresholds, a slot per fleet and the
/// progress weights. Built once, it makes any number of environments and policy sets.
#[derive(Debug, Clone)]
pub struct EpisodeSetup {
    /// The airspace.
    pub scenario: Arc<Scenario>,
    /// Thresholds of rule-based slots.
    pub rule: RuleParams,
    /// One per scenario fleet, in its order.
    pub slots: Vec<Slot>,
    /// The fairness rule's progress weight per slot (empty: the scenario's reward as is).
    pub progress_scales: Vec<f64>,
}

impl EpisodeSetup {
    /// No slots yet.
    pub fn new(scenario: Arc<Scenario>, rule: RuleParams) -> Self {
        Self {
            scenario,
            rule,
            slots: Vec::new(),
            progress_scales: Vec::new(),
        }
    }

    /// One slot per spec, with its weights, all in `mode`.
    pub fn with_slots(
        mut self,
        specs: &[PolicySpec],
        weights: &[Option<Arc<Ppoa2cWeights>>],
        mode: ActionMode,
    ) -> Self {
        self.slots = specs
            .iter()
            .enumerate()
            .map(|(i, spec)| Slot {
                spec: spec.clone(),
                weights: weights.get(i).cloned().flatten(),
                mode,
            })
            .collect();
        self
    }

    /// Adds the next slot.
    pub fn slot(
        mut self,
        spec: PolicySpec,
        weights: Option<Arc<Ppoa2cWeights>>,
        mode: ActionMode,
    ) -> Self {
        self.slots.push(Slot {
            spec,
            weights,
            mode,
        });
        self
    }

    /// The fairness rule's progress weights, one per slot.
    pub fn with_progress_scales(mut self, scales: Vec<f64>) -> Self {
        self.progress_scales = scales;
        self
    }

    /// Each slot's configuration; checks every slot and the progress weights.
    pub fn configs(&self) -> Result<Vec<AircraftConfig>, SetupError> {
        let want = self.scenario.fleets.len();
        if self.slots.len() != want {
            return Err(SetupError::Slots {
                got: self.slots.len(),
                want,
            });
        }
        if !self.progress_scales.is_empty() && self.progress_scales.len() != want {
            return Err(SetupError::ProgressScales {
                got: self.progress_scales.len(),
                want,
            });
        }
        self.slots
            .iter()
            .enumerate()
            .map(|(slot, s)| {
                s.spec
                    .resolve_config(&self.scenario)
                    .map_err(|source| SetupError::Spec { slot, source })
            })
            .collect()
    }

    /// A fresh policy for `slot` (sampling policies are re-seeded by the runner per episode).
    ///
    /// # Panics
    /// If there is no such slot (a caller bug).
    pub fn policy(&self, slot: usize) -> Result<Box<dyn Policy>, SetupError> {
        let s = &self.slots[slot];
        s.spec
            .build(self.rule, s.weights.as_ref(), s.mode)
            .map_err(|source| SetupError::Spec { slot, source })
    }

    /// A fresh policy per slot.
    pub fn policies(&self) -> Result<Vec<Box<dyn Policy>>, SetupError> {
        (0..self.slots.len()).map(|f| self.policy(f)).collect()
    }

    /// The environment of the episode: its configurations and progress weights.
    pub fn env(&self) -> Result<Env, SetupError> {
        let mut env = Env::new(Arc::clone(&self.scenario), self.configs()?);
        if !self.progress_scales.is_empty() {
            env.set_progress_scales(&self.progress_scales);
        }
        Ok(env)
    }

    /// The environment and the policies, both checked.
    pub fn build(&self) -> Result<(Env, Vec<Box<dyn Policy>>), SetupError> {
        let env = self.env()?;
        Ok((env, self.policies()?))
    }
}
