//! Who sent a rollout, as far as the learner can tell: access control binds a certificate to the keys
//! `omt/<run>/rollout/<id>` of its actors, not to the ids inside the payload, so the learner checks
//! that the body's `actor` is the key's (else [`Reason::WrongActor`]). Without that check one
//! certificate could claim a thousand actor ids in its bodies, and the weight traffic budget, which
//! counts the actors active in the last 5 s, would space the weight versions a thousand times wider
//! for everyone. Each actor process numbers its rollouts (`Rollout::process`, drawn at its start, and
//! `Rollout::seq`); [`Replays`] rejects a number a process already used, or a lower one
//! ([`Reason::Replayed`]), so a recorded rollout sent again is counted, not trained on twice. The
//! memory is bounded: [`MAX_PROCESSES_PER_ACTOR`] incarnations per actor id and [`MAX_ACTORS`] ids,
//! the least recently heard dropped first (a replay of a forgotten incarnation is accepted again).

use std::collections::HashMap;

use omt_common::wire::{Reason, Rollout};

/// Incarnations (process ids) remembered per actor id: far more than an actor restarts between two
/// of its rollouts being replayed.
pub const MAX_PROCESSES_PER_ACTOR: usize = 16;

/// Actor ids remembered.
pub const MAX_ACTORS: usize = 10_000;

/// Where a payload came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    /// The key it arrived on, `omt/<run>/rollout/<id>`: the id, or `None` when the key ends otherwise.
    Key(Option<u32>),
    /// The one actor of serial mode, in this process (nothing to check).
    InProcess,
}

/// The highest sequence number of each recent process of each actor id.
#[derive(Debug, Default)]
pub struct Replays {
    /// Per actor id: `(process, highest seq, last heard)`, at most [`MAX_PROCESSES_PER_ACTOR`].
    actors: HashMap<u32, Vec<(u64, u64, u64)>>,
    /// A logical clock of admissions, for "least recently heard".
    clock: u64,
}

impl Replays {
    /// Checks `rollout`, which arrived on the key of actor `key_actor`: the body must name that actor
    /// and carry a sequence number its process has not used. Records the number when it passes.
    pub fn check(&mut self, key_actor: u32, rollout: &Rollout) -> Result<(), Reason> {
        if rollout.actor != key_actor {
            tracing::debug!("rejected rollout: actor {} on the key of actor {key_actor}", rollout.actor);
            return Err(Reason::WrongActor);
        }
        self.clock += 1;
        let now = self.clock;
        if !self.actors.contains_key(&key_actor) && self.actors.len() >= MAX_ACTORS {
            self.forget_the_least_recent_actor();
        }
        let seen = self.actors.entry(key_actor).or_default();
        match seen.iter_mut().find(|(p, _, _)| *p == rollout.process) {
            Some((_, highest, _)) if rollout.seq <= *highest => return Err(Reason::Replayed),
            Some((_, highest, heard)) => (*highest, *heard) = (rollout.seq, now),
            None => {
                if seen.len() >= MAX_PROCESSES_PER_ACTOR {
                    if let Some(i) = (0..seen.len()).min_by_key(|&i| seen[i].2) {
                        seen.swap_remove(i);
                    }
                }
                seen.push((rollout.process, rollout.seq, now));
            }
        }
        Ok(())
    }

    fn forget_the_least_recent_actor(&mut self) {
        let oldest = self
            .actors
            .iter()
            .map(|(id, seen)| (seen.iter().map(|s| s.2).max().unwrap_or(0), *id))
            .min()
            .map(|(_, id)| id);
        if let Some(id) = oldest {
            self.actors.remove(&id);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::batcher::tests::rollout;

    fn numbered(actor: u32, process: u64, seq: u64) -> Rollout {
        Rollout { actor, process, seq, ..rollout(1, 0, true, false, 0.0) }
    }

    #[test]
    fn the_body_must_name_the_key_actor_and_each_number_counts_once() {
        let mut r = Replays::default();
        assert_eq!(r.check(4, &numbered(5, 1, 0)), Err(Reason::WrongActor));
        assert_eq!(r.check(5, &numbered(5, 1, 0)), Ok(()));
        assert_eq!(r.check(5, &numbered(5, 1, 0)), Err(Reason::Replayed));
        assert_eq!(r.check(5, &numbered(5, 1, 2)), Ok(())); // a gap: seq 1 was lost at the actor
        assert_eq!(r.check(5, &numbered(5, 1, 1)), Err(Reason::Replayed));
        // A restart of actor 5 (a new process id) numbers from 0 again; the old one stays remembered.
        assert_eq!(r.check(5, &numbered(5, 2, 0)), Ok(()));
        assert_eq!(r.check(5, &numbered(5, 1, 2)), Err(Reason::Replayed));
        assert_eq!(r.check(6, &numbered(6, 1, 0)), Ok(()), "another actor's numbers are its own");
    }

    #[test]
    fn memory_is_bounded_per_actor_and_in_actors() {
        let mut r = Replays::default();
        for p in 0..MAX_PROCESSES_PER_ACTOR as u64 + 4 {
            r.check(1, &numbered(1, p, 0)).unwrap();
        }
        assert_eq!(r.actors[&1].len(), MAX_PROCESSES_PER_ACTOR);
        // The most recent processes are the ones remembered.
        assert_eq!(r.check(1, &numbered(1, MAX_PROCESSES_PER_ACTOR as u64 + 3, 0)), Err(Reason::Replayed));
        for a in 0..MAX_ACTORS as u32 + 10 {
            r.check(a + 100, &numbered(a + 100, 9, 0)).unwrap();
        }
        assert_eq!(r.actors.len(), MAX_ACTORS);
    }
}
