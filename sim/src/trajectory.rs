//! What a learning fleet's aircraft saw, did and got, as one columnar (CSR) layout from the
//! rollout to the PPO minibatch: the rollout records it, the `skysep.v1.Transitions` message
//! is the same columns (`skysep_proto::convert` maps them 1:1), and the learner trains on it
//! with two more columns, advantages and returns ([`Transitions`] inside a learner batch).
//!
//! Row `t` is one decision of one aircraft: `own[t·F..(t+1)·F]`, `action[t]`, `logp[t]`,
//! `value[t]`, `reward[t]`, and `intruder_counts[t]` real intruders stored back to back in
//! `intruders` (no padding: a row with none takes no space). Rows of one aircraft's flight
//! (spawn to removal) are contiguous, in time order, and share `flight[t]`; flights are
//! numbered from 0 in the order they ended. A flight always ends in the episode (arrival, NMAC
//! or truncation), so nothing is bootstrapped past its last row.

use std::ops::Range;

use crate::model::FEATURES;

/// Transitions of one fleet, column by column; see the module doc for the layout.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Transitions {
    /// Flight number of each row (non-decreasing: flights are contiguous).
    pub flight: Vec<u32>,
    /// Ownship features, `F` per row.
    pub own: Vec<f32>,
    /// Real intruders of each row.
    pub intruder_counts: Vec<u32>,
    /// Intruder features, `F` per intruder, rows back to back.
    pub intruders: Vec<f32>,
    /// Action index (0, 1, 2) of each row.
    pub actions: Vec<u8>,
    /// Log-probability of the action under the acting policy.
    pub logp: Vec<f32>,
    /// Value estimate of the acting policy.
    pub value: Vec<f32>,
    /// Reward received for the step.
    pub reward: Vec<f32>,
}

impl Transitions {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Empties every column, keeping their capacity.
    pub fn clear(&mut self) {
        self.flight.clear();
        self.own.clear();
        self.intruder_counts.clear();
        self.intruders.clear();
        self.actions.clear();
        self.logp.clear();
        self.value.clear();
        self.reward.clear();
    }

    /// Appends one row.
    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        flight: u32,
        own: &[f32; FEATURES],
        intruders: &[[f32; FEATURES]],
        action: u8,
        logp: f32,
        value: f32,
        reward: f32,
    ) {
        self.flight.push(flight);
        self.own.extend_from_slice(own);
        self.intruder_counts.push(intruders.len() as u32);
        self.intruders.extend(intruders.iter().flatten());
        self.actions.push(action);
        self.logp.push(logp);
        self.value.push(value);
        self.reward.push(reward);
    }

    /// Removes the last row, if any.
    pub fn pop(&mut self) {
        let Some(k) = self.intruder_counts.pop() else {
            return;
        };
        self.flight.pop();
        self.own.truncate(self.own.len() - FEATURES);
        self.intruders
            .truncate(self.intruders.len() - k as usize * FEATURES);
        self.actions.pop();
        self.logp.pop();
        self.value.pop();
        self.reward.pop();
    }

    /// Appends every row of `other`, numbering them as flight `flight`.
    pub fn append_as_flight(&mut self, flight: u32, other: &Transitions) {
        self.flight.extend(std::iter::repeat_n(flight, other.len()));
        self.extend_columns(other);
    }

    /// Appends every row of another episode, its flights numbered after this one's (so a
    /// flight never runs on into the next episode's first one).
    pub fn append_episode(&mut self, other: &Transitions) {
        let base = self.flight.last().map_or(0, |f| f + 1);
        self.flight.extend(other.flight.iter().map(|f| f + base));
        self.extend_columns(other);
    }

    /// Appends every row of `other` with its own flight numbers.
    pub fn append(&mut self, other: &Transitions) {
        self.flight.extend_from_slice(&other.flight);
        self.extend_columns(other);
    }

    fn extend_columns(&mut self, other: &Transitions) {
        self.own.extend_from_slice(&other.own);
        self.intruder_counts
            .extend_from_slice(&other.intruder_counts);
        self.intruders.extend_from_slice(&other.intruders);
        self.actions.extend_from_slice(&other.actions);
        self.logp.extend_from_slice(&other.logp);
        self.value.extend_from_slice(&other.value);
        self.reward.extend_from_slice(&other.reward);
    }

    /// Rows `rows` as transitions of their own (flight numbers kept).
    pub fn slice(&self, rows: Range<usize>) -> Transitions {
        let starts = self.intruder_starts();
        let intr = starts[rows.start] * FEATURES..starts[rows.end] * FEATURES;
        Transitions {
            flight: self.flight[rows.clone()].to_vec(),
            own: self.own[rows.start * FEATURES..rows.end * FEATURES].to_vec(),
            intruder_counts: self.intruder_counts[rows.clone()].to_vec(),
            intruders: self.intruders[intr].to_vec(),
            actions: self.actions[rows.clone()].to_vec(),
            logp: self.logp[rows.clone()].to_vec(),
            value: self.value[rows.clone()].to_vec(),
            reward: self.reward[rows].to_vec(),
        }
    }

    /// `len() + 1` prefix sums of `intruder_counts`: row `t`'s intruders are
    /// `starts[t]..starts[t + 1]` (in intruders, not floats).
    pub fn intruder_starts(&self) -> Vec<usize> {
        let mut starts = Vec::with_capacity(self.len() + 1);
        let mut at = 0;
        starts.push(0);
        for &c in &self.intruder_counts {
            at += c as usize;
            starts.push(at);
        }
        starts
    }

    /// The row ranges of each flight, in order.
    pub fn flights(&self) -> impl Iterator<Item = Range<usize>> + '_ {
        let mut lo = 0;
        std::iter::from_fn(move || {
            if lo >= self.flight.len() {
                return None;
            }
            let f = self.flight[lo];
            let len = self.flight[lo..].iter().take_while(|&&x| x == f).count();
            let r = lo..lo + len;
            lo += len;
            Some(r)
        })
    }

    /// Number of flights.
    pub fn flight_count(&self) -> usize {
        self.flights().count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Transitions {
        let mut t = Transitions::default();
        for (f, k) in [(0, 0), (0, 2), (1, 1), (2, 3), (2, 0)] {
            let x = [k as f32; FEATURES];
            t.push(f, &x, &vec![x; k], (k % 3) as u8, -1.0, 0.5, 0.1 * k as f32);
        }
        t
    }

    #[test]
    fn slices_concatenate_back_to_the_whole() {
        let t = sample();
        let mut back = t.slice(0..2);
        back.append(&t.slice(2..5));
        assert_eq!(back, t);
        assert_eq!(t.slice(3..3).len(), 0);
    }

    #[test]
    fn episodes_appended_keep_their_flights_apart() {
        let (a, b) = (sample(), sample());
        let mut both = a.clone();
        both.append_episode(&b);
        assert_eq!(both.len(), a.len() + b.len());
        // b's flights 0, 1, 2 follow a's last flight 2 as 3, 4, 5: six flights, not five.
        assert_eq!(both.flight_count(), 6);
        assert_eq!(&both.flight[a.len()..], &[3, 3, 4, 5, 5]);
        assert_eq!(both.slice(a.len()..both.len()).intruders, b.intruders);
    }

    #[test]
    fn flights_are_the_runs_of_equal_flight_numbers() {
        let t = sample();
        assert_eq!(t.flights().collect::<Vec<_>>(), vec![0..2, 2..3, 3..5]);
        assert_eq!(t.flight_count(), 3);
        assert_eq!(t.intruder_starts(), vec![0, 0, 2, 3, 6, 6]);
    }

    #[test]
    fn pop_undoes_push_and_append_as_flight_renumbers() {
        let mut t = sample();
        let before = t.clone();
        t.push(9, &[1.0; FEATURES], &[[2.0; FEATURES]; 4], 2, 0.0, 0.0, 0.0);
        t.pop();
        assert_eq!(t, before);
        let mut u = Transitions::default();
        u.append_as_flight(7, &t);
        assert!(u.flight.iter().all(|&f| f == 7));
        assert_eq!(u.intruders, t.intruders);
    }
}
