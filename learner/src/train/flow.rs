//! Flow control between the learner and its actors: the learner asks the actors to pause while its queue of
//! accepted rollouts is long, because rollouts made faster than the learner trains on them only age past
//! the policy-lag limit and are dropped, on CPU that the learner (on a small machine, the same cores) needs.
//!
//! The state has hysteresis: the pause starts when the backlog reaches the limit and ends when it has fallen
//! to half of it, so one rollout more or less does not toggle the actors on every heartbeat. The flag
//! travels in the learner's `Stats` heartbeat (`docs/protocol.md`).

use std::sync::atomic::{AtomicBool, Ordering};

/// The pause flag and the backlog thresholds that set and clear it.
#[derive(Debug)]
pub struct FlowControl {
    limit: usize,
    paused: AtomicBool,
}

impl FlowControl {
    /// Pauses at `limit` queued rollouts and resumes at `limit / 2`; a limit of 0 never pauses.
    pub fn new(limit: usize) -> FlowControl {
        FlowControl { limit, paused: AtomicBool::new(false) }
    }

    /// Whether the actors are asked to pause now.
    pub fn paused(&self) -> bool {
        self.paused.load(Ordering::SeqCst)
    }

    /// Updates the flag for a queue of `backlog` rollouts; returns the new flag when it changed (the caller
    /// then publishes a heartbeat at once).
    pub fn observe(&self, backlog: usize) -> Option<bool> {
        if self.limit == 0 {
            return None;
        }
        let was = self.paused();
        let now = if was { backlog > self.limit / 2 } else { backlog >= self.limit };
        (now != was && self.paused.compare_exchange(was, now, Ordering::SeqCst, Ordering::SeqCst).is_ok())
            .then_some(now)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pauses_at_the_limit_and_resumes_at_half_of_it() {
        let f = FlowControl::new(8);
        assert_eq!(f.observe(7), None);
        assert!(!f.paused());
        assert_eq!(f.observe(8), Some(true));
        assert!(f.paused());
        // Still above half: stays paused, and a repeated observation reports no change.
        assert_eq!(f.observe(9), None);
        assert_eq!(f.observe(5), None);
        assert!(f.paused());
        assert_eq!(f.observe(4), Some(false));
        assert!(!f.paused());
        assert_eq!(f.observe(6), None);
        assert_eq!(f.observe(100), Some(true));
    }

    #[test]
    fn a_zero_limit_never_pauses() {
        let f = FlowControl::new(0);
        for backlog in [0, 1, 1000, usize::MAX] {
            assert_eq!(f.observe(backlog), None);
            assert!(!f.paused());
        }
    }
}
