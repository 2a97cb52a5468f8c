//! What a learner remembers of the episodes it has taken (each committed once, each opened on
//! `Act` once) and what a ticket grants an episode.

use std::collections::{HashSet, VecDeque};

/// Episode ids already committed, remembered up to `cap` (oldest forgotten first) and, for
/// ticketed episodes, until their ticket expires: after that a replay fails the ticket check.
#[derive(Debug)]
pub(super) struct SeenIds {
    set: HashSet<String>,
    /// Insertion order with each id's expiry (Unix ms; `u64::MAX` without a ticket).
    order: VecDeque<(String, u64)>,
    cap: usize,
}

impl SeenIds {
    pub(super) fn new(cap: usize) -> Self {
        Self {
            set: HashSet::new(),
            order: VecDeque::new(),
            cap: cap.max(1),
        }
    }

    pub(super) fn contains(&self, id: &str) -> bool {
        self.set.contains(id)
    }

    pub(super) fn insert(&mut self, id: &str, expires_ms: u64, now_ms: u64) -> bool {
        // Tickets are issued with expiries in the order they are committed, give or take a
        // lease, so expired ids gather at the front.
        while let Some((old, exp)) = self.order.front()
            && (*exp < now_ms || self.order.len() >= self.cap)
        {
            self.set.remove(old);
            self.order.pop_front();
        }
        if !self.set.insert(id.to_string()) {
            return false;
        }
        self.order.push_back((id.to_string(), expires_ms));
        true
    }

    pub(super) fn len(&self) -> usize {
        self.set.len()
    }

    /// Forgets `id` (its push was cancelled before the episode reached the queue), so a retry
    /// of the same push is taken, not refused as already committed.
    pub(super) fn forget(&mut self, id: &str) {
        self.set.remove(id);
    }
}

/// What a ticket grants an episode (docs/privacy.md#what-a-ticket-lets-an-actor-ask).
#[derive(Debug, Clone, Copy)]
pub(super) struct Grant {
    /// Unix ms.
    pub(super) expires_unix_ms: u64,
    /// `Act` steps; 0: only the learner's `--max-act-steps`.
    pub(super) max_steps: u32,
    /// `Act` rows per step; 0: only the learner's `--max-act-rows`.
    pub(super) max_rows: u32,
    /// The ownship check's bounds, when the ticket gives them.
    pub(super) ownship: Option<crate::ownship::OwnshipBounds>,
}

impl Grant {
    /// Plaintext: no tickets, so only the learner's flags bound an episode.
    pub(super) const UNTICKETED: Self = Self {
        expires_unix_ms: u64::MAX,
        max_steps: 0,
        max_rows: 0,
        ownship: None,
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_id_is_taken_once_until_it_expires_or_the_oldest_make_room() {
        let mut s = SeenIds::new(3);
        assert!(s.insert("a", 100, 0));
        assert!(!s.insert("a", 100, 0), "twice");
        assert!(s.contains("a"));
        assert!(s.insert("b", u64::MAX, 0) && s.insert("c", u64::MAX, 0));
        // At the cap the oldest goes first.
        assert!(s.insert("d", u64::MAX, 0));
        assert!(!s.contains("a") && s.len() == 3);
        // An expired id at the front goes when the next one comes.
        let mut s = SeenIds::new(10);
        assert!(s.insert("x", 50, 0) && s.insert("y", u64::MAX, 0));
        assert!(s.insert("z", u64::MAX, 60));
        assert!(!s.contains("x") && s.contains("y"));
        // A forgotten id (a cancelled push) is taken again.
        s.forget("y");
        assert!(s.insert("y", u64::MAX, 60));
    }
}
