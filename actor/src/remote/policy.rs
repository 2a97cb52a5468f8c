//! A private fleet's policy inside one episode: it acts on the decision its group fetched
//! for the step, after checking that the decision answers that step for every aircraft.

use std::sync::{Arc, Mutex};

use skysep_proto::convert::{LOGP_RANGE, VALUE_RANGE};
use skysep_proto::v1::{self};
use skysep_sim::model::FEATURES;
use skysep_sim::policy::Policy;
use skysep_sim::{Action, Env};

/// What a group and one episode's [`RemotePolicy`] share: the decision fetched for the
/// episode's next step, or why there is none.
#[derive(Debug, Default)]
pub struct DecisionSlot {
    /// The decision for step `step`, when the group has fetched it.
    pub(super) decision: Option<v1::ActDecision>,
    /// Why the learner gave none (a refusal, a broken stream).
    pub(super) failure: Option<String>,
    /// The episode's next step number.
    pub(super) step: u32,
}

/// A private fleet's policy inside one episode: it acts on the decision its group fetched.
pub struct RemotePolicy {
    pub(super) slot: Arc<Mutex<DecisionSlot>>,
    /// The sampling seed the episode is opened with (the runner must reset to it).
    pub(super) seed: u64,
    pub(super) logp: Vec<f32>,
    pub(super) values: Vec<f32>,
    pub(super) failure: Option<String>,
}

impl RemotePolicy {
    /// The policy of an episode opened with sampling seed `seed`, and the slot its group fills.
    pub fn new(seed: u64) -> (Self, Arc<Mutex<DecisionSlot>>) {
        let slot = Arc::new(Mutex::new(DecisionSlot::default()));
        let p = Self {
            slot: Arc::clone(&slot),
            seed,
            logp: Vec::new(),
            values: Vec::new(),
            failure: None,
        };
        (p, slot)
    }

    /// The decision for this step, checked.
    fn take(&mut self, rows: usize) -> Result<v1::ActDecision, String> {
        let mut s = self.slot.lock().map_err(|_| "decision slot poisoned")?;
        if let Some(e) = s.failure.take() {
            return Err(format!("Act step {}: {e}", s.step));
        }
        let d = s
            .decision
            .take()
            .ok_or_else(|| format!("Act step {}: the learner sent no decision", s.step))?;
        check_decision(&d, s.step, rows).map_err(|e| format!("Act step {}: {e}", s.step))?;
        s.step += 1;
        Ok(d)
    }
}

/// What the actor requires of a decision before acting on it (the learner is another
/// company's process: its answer is input like any other).
pub(super) fn check_decision(d: &v1::ActDecision, step: u32, rows: usize) -> Result<(), String> {
    if d.step != step {
        return Err(format!("decision for step {}, expected {step}", d.step));
    }
    if d.actions.len() != rows || d.logp.len() != rows || d.value.len() != rows {
        return Err(format!(
            "decision has {}/{}/{} actions/logp/value for {rows} aircraft",
            d.actions.len(),
            d.logp.len(),
            d.value.len()
        ));
    }
    if let Some(i) = d.actions.iter().position(|&a| a > 2) {
        return Err(format!("decision.actions[{i}] = {}", d.actions[i]));
    }
    for (name, v, (lo, hi)) in [
        ("logp", &d.logp, LOGP_RANGE),
        ("value", &d.value, VALUE_RANGE),
    ] {
        if let Some(i) = v.iter().position(|x| !(lo..=hi).contains(x)) {
            return Err(format!(
                "decision.{name}[{i}] = {} is outside [{lo}, {hi}]",
                v[i]
            ));
        }
    }
    Ok(())
}

impl Policy for RemotePolicy {
    fn name(&self) -> &str {
        "ppoa2c"
    }

    fn reset(&mut self, seed: u64) {
        // The learner samples with the seed of the open; the runner's must be the same.
        if seed != self.seed && self.failure.is_none() {
            self.failure = Some(format!(
                "policy seed {seed} differs from the Act stream's {}",
                self.seed
            ));
        }
    }

    fn act(&mut self, _env: &Env, ids: &[usize], out: &mut [Action]) {
        self.logp.clear();
        self.values.clear();
        out.iter_mut().for_each(|o| *o = Action::Hold);
        if self.failure.is_some() || ids.is_empty() {
            // No aircraft: no decision was asked for (local inference draws nothing either).
            self.logp.resize(ids.len(), 0.0);
            self.values.resize(ids.len(), 0.0);
            return;
        }
        match self.take(ids.len()) {
            Ok(d) => {
                for (o, &a) in out.iter_mut().zip(&d.actions) {
                    *o = Action::ALL[a as usize];
                }
                self.logp = d.logp;
                self.values = d.value;
            }
            Err(e) => {
                self.failure = Some(e);
                self.logp.resize(ids.len(), 0.0);
                self.values.resize(ids.len(), 0.0);
            }
        }
    }

    fn learning_outputs(&self) -> Option<(&[f32], &[f32])> {
        Some((&self.logp, &self.values))
    }

    fn failure(&self) -> Option<String> {
        self.failure.clone()
    }
}

/// The observations of `ids` (one fleet's aircraft alive now) as one `Act` step.
pub(super) fn observe(env: &Env, ids: &[usize], handle: u32, step: u32) -> v1::ActStep {
    let mut own = Vec::with_capacity(ids.len() * FEATURES);
    let mut counts = Vec::with_capacity(ids.len());
    let mut intruders = Vec::new();
    for &i in ids {
        own.extend_from_slice(env.ownship_features(i));
        let n = env.intruder_count(i);
        counts.push(n as u32);
        intruders.extend(env.intruder_features(i)[..n].iter().flatten());
    }
    v1::ActStep {
        handle,
        step,
        features: FEATURES as u32,
        own,
        intruder_counts: counts,
        intruders,
        aircraft: ids.iter().map(|&i| i as u32).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decision() -> v1::ActDecision {
        v1::ActDecision {
            handle: 0,
            step: 3,
            actions: vec![0, 2],
            logp: vec![-0.5, -1.0],
            value: vec![0.1, -3.0],
            batch_rows: 2,
        }
    }

    #[test]
    fn a_decision_must_answer_this_step_for_every_aircraft_within_range() {
        assert!(check_decision(&decision(), 3, 2).is_ok());
        assert!(
            check_decision(&decision(), 4, 2)
                .unwrap_err()
                .contains("step 3")
        );
        assert!(
            check_decision(&decision(), 3, 3)
                .unwrap_err()
                .contains("3 aircraft")
        );
        let mut d = decision();
        d.actions[1] = 3;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("actions[1]"));
        let mut d = decision();
        d.logp[0] = 0.5;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("logp[0]"));
        let mut d = decision();
        d.value[1] = f32::NAN;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("value[1]"));
    }

    #[test]
    fn the_policy_acts_on_its_slots_decision_and_fails_without_one() {
        let sc = Arc::new(skysep_sim::Scenario::frisco());
        let configs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        let env = Env::new(sc, configs);
        let (mut p, slot) = RemotePolicy::new(9);
        p.reset(9);
        let mut d = decision();
        d.step = 0;
        slot.lock().unwrap().decision = Some(d);
        let mut out = [Action::Hold; 2];
        p.act(&env, &[0, 1], &mut out);
        assert_eq!(out, [Action::ALL[0], Action::ALL[2]]);
        assert_eq!(p.learning_outputs().unwrap().0, &[-0.5, -1.0]);
        assert_eq!(slot.lock().unwrap().step, 1);
        // No aircraft: nothing is taken, nothing fails.
        p.act(&env, &[], &mut []);
        assert!(p.failure().is_none());
        // Aircraft but no decision fetched: the episode stops.
        p.act(&env, &[0], &mut out[..1]);
        assert!(
            p.failure().unwrap().contains("no decision"),
            "{:?}",
            p.failure()
        );
    }

    #[test]
    fn a_policy_reset_to_another_seed_than_its_opens_fails() {
        let (mut p, _) = RemotePolicy::new(1);
        p.reset(2);
        assert!(p.failure().unwrap().contains("differs"));
    }
}
