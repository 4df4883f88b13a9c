//! The agent's nine actions, in the index order of the reference code (`agent/environment/ai2thor.py`;
//! `docs/paper.md`, "Task").
//!
//! The index is what the policy head emits and what travels on the wire, so the order is a format.

use serde::{Deserialize, Serialize};

/// One of the nine discrete actions; `as usize` is the policy-head index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum Action {
    MoveAhead = 0,
    RotateRight = 1,
    RotateLeft = 2,
    MoveBack = 3,
    LookUp = 4,
    LookDown = 5,
    MoveRight = 6,
    MoveLeft = 7,
    Done = 8,
}

/// Number of actions (the policy head's width).
pub const NUM_ACTIONS: usize = 9;

impl Action {
    /// All actions in index order.
    pub const ALL: [Action; NUM_ACTIONS] = [
        Action::MoveAhead,
        Action::RotateRight,
        Action::RotateLeft,
        Action::MoveBack,
        Action::LookUp,
        Action::LookDown,
        Action::MoveRight,
        Action::MoveLeft,
        Action::Done,
    ];

    /// The action with policy index `index`, or `None` when `index >= 9`.
    pub fn from_index(index: usize) -> Option<Action> {
        Action::ALL.get(index).copied()
    }

    /// The reference code's name of the action.
    pub fn name(self) -> &'static str {
        match self {
            Action::MoveAhead => "MoveAhead",
            Action::RotateRight => "RotateRight",
            Action::RotateLeft => "RotateLeft",
            Action::MoveBack => "MoveBack",
            Action::LookUp => "LookUp",
            Action::LookDown => "LookDown",
            Action::MoveRight => "MoveRight",
            Action::MoveLeft => "MoveLeft",
            Action::Done => "Done",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn index_order_matches_reference() {
        for (i, a) in Action::ALL.iter().enumerate() {
            assert_eq!(*a as usize, i);
            assert_eq!(Action::from_index(i), Some(*a));
        }
        assert_eq!(Action::from_index(9), None);
        assert_eq!(Action::Done.name(), "Done");
    }
}
