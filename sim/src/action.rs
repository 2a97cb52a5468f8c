//! The action a fleet's policy chooses for each of its aircraft at a decision step.

/// A speed action: the fleet's acceleration magnitude a_f applied with a sign, or none.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Action {
    /// −a_f.
    Decelerate = 0,
    /// 0.
    #[default]
    Hold = 1,
    /// +a_f.
    Accelerate = 2,
}

impl Action {
    /// All actions, in index order (the policy network's logit order).
    pub const ALL: [Action; 3] = [Action::Decelerate, Action::Hold, Action::Accelerate];

    /// The action with this index (0, 1, 2), if any.
    pub fn from_index(i: usize) -> Option<Action> {
        Self::ALL.get(i).copied()
    }

    /// Its index.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The commanded acceleration for a fleet whose magnitude is `a_f`.
    pub fn accel(self, a_f: f64) -> f64 {
        match self {
            Action::Decelerate => -a_f,
            Action::Hold => 0.0,
            Action::Accelerate => a_f,
        }
    }
}
