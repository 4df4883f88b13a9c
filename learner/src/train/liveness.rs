//! The learner's watch on its actors: a cluster whose actors all crashed, or whose actor tasks were
//! never scheduled, would otherwise leave the learner waiting for rollouts for ever, holding its
//! node and reporting nothing. Any rollout payload or actor heartbeat counts as a sign of life
//! ([`Heard`]); after `learner.no_actor_warn_s` without one the learner says so in its log (once per
//! silence), and after `learner.no_actor_exit_s` it stops through its normal exit (final checkpoint,
//! `summary.json`) with an error, so that a scheduler sees a failed run, unless `--wait-for-actors`
//! or `no_actor_exit_s = 0` tell it to wait. `summary.json` reports the silences ([`Silence`]).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

/// When an actor was last heard from, shared by the rollout inbox and the heartbeat subscriber.
#[derive(Debug)]
pub struct Heard {
    started: Instant,
    /// Milliseconds after `started` of the last sign of life (0: none yet, the learner's start counts).
    last_ms: AtomicU64,
}

impl Default for Heard {
    fn default() -> Self {
        Heard { started: Instant::now(), last_ms: AtomicU64::new(0) }
    }
}

impl Heard {
    /// Notes a sign of life now.
    pub fn hear(&self) {
        let ms = u64::try_from(self.started.elapsed().as_millis()).unwrap_or(u64::MAX);
        self.last_ms.fetch_max(ms, Ordering::Relaxed);
    }

    /// How long no actor has been heard from (since the learner started, when none ever was).
    pub fn silent_for(&self) -> Duration {
        let last = Duration::from_millis(self.last_ms.load(Ordering::Relaxed));
        self.started.elapsed().saturating_sub(last)
    }
}

/// What `summary.json` says about the times without a live actor.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Silence {
    /// `learner.no_actor_warn_s`.
    pub warn_after_s: f64,
    /// `learner.no_actor_exit_s`, or `None` when the learner waits for ever (`--wait-for-actors`, 0).
    pub exit_after_s: Option<f64>,
    /// Silences that reached `warn_after_s` (each logged once).
    pub warnings: u64,
    /// The longest time without a live actor, seconds.
    pub longest_s: f64,
    /// The time without a live actor when the run ended, seconds.
    pub at_end_s: f64,
}

/// Judges the silences as the loop checks them.
#[derive(Debug)]
pub struct Watch {
    warn_after: Duration,
    exit_after: Option<Duration>,
    warned: bool,
    report: Silence,
}

impl Watch {
    /// Warns after `warn_after_s` without a live actor, fails after `exit_after_s` (never when 0 or
    /// `wait`).
    pub fn new(warn_after_s: u64, exit_after_s: u64, wait: bool) -> Watch {
        let exit_after = (exit_after_s > 0 && !wait).then(|| Duration::from_secs(exit_after_s));
        Watch {
            warn_after: Duration::from_secs(warn_after_s),
            exit_after,
            warned: false,
            report: Silence {
                warn_after_s: warn_after_s as f64,
                exit_after_s: exit_after.map(|d| d.as_secs_f64()),
                ..Silence::default()
            },
        }
    }

    /// Takes note that no actor has been heard from for `silent`; true when that is past the exit
    /// deadline (the run should stop with an error).
    pub fn check(&mut self, silent: Duration) -> bool {
        let s = silent.as_secs_f64();
        self.report.longest_s = self.report.longest_s.max(s);
        self.report.at_end_s = s;
        if silent >= self.warn_after && !self.warned {
            self.warned = true;
            self.report.warnings += 1;
            let exit = match self.exit_after {
                Some(d) => format!("the run stops with an error after {} s", d.as_secs()),
                None => "waiting for them (no deadline)".to_owned(),
            };
            tracing::warn!(
                "no live actor for {s:.0} s: no rollout or actor heartbeat arrived; {exit} (check the actor \
                 tasks: their logs, actor.sh's restarts, the network and certificates, docs/cluster.md)"
            );
        } else if silent < self.warn_after && self.warned {
            self.warned = false;
            tracing::info!("actors heard from again");
        }
        self.exit_after.is_some_and(|d| silent >= d)
    }

    /// What the run's end reports.
    pub fn report(&self) -> Silence {
        self.report.clone()
    }

    /// The error message of a run stopped by the exit deadline.
    pub fn failure(&self) -> String {
        format!(
            "no live actor for {:.0} s (learner.no_actor_exit_s; --wait-for-actors waits for ever)",
            self.report.at_end_s
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One warning per silence, a failure only past the exit deadline, none when told to wait.
    #[test]
    fn a_silence_warns_once_then_fails_past_the_deadline() {
        let s = Duration::from_secs;
        let mut w = Watch::new(10, 30, false);
        assert!(!w.check(s(5)));
        assert!(!w.check(s(12)) && !w.check(s(20)));
        assert_eq!(w.report().warnings, 1);
        assert!(!w.check(s(1))); // heard again
        assert!(!w.check(s(11)));
        assert!(w.check(s(30)));
        let r = w.report();
        assert_eq!((r.warnings, r.longest_s, r.at_end_s, r.exit_after_s), (2, 30.0, 30.0, Some(30.0)));
        let mut patient = Watch::new(10, 30, true);
        assert!(!patient.check(s(100_000)));
        assert_eq!(patient.report().exit_after_s, None);
        assert!(!Watch::new(10, 0, false).check(s(100_000)));
    }
}
