//! The compute gate: how engine threads of a session ask for permission before each unit of
//! work, so that a host (the server's scheduler) can order them against everything else it runs.
//!
//! The mapping thread calls [`ComputeGate::request`] before each unit (a few mapping iterations,
//! one pose-update deformation) and does the unit while it holds the [`Permit`] it was granted;
//! dropping the permit tells the host the unit is done. A grant is delivered through a [`Grant`]
//! callback rather than by blocking in `request`, so the waiting thread can keep serving other
//! requests (renders) while it waits for its turn. [`InlineGate`] grants at once on the calling
//! thread: the default for the CLI, offline runs and tests, which behave as if there were no
//! gate.

use std::fmt;
use std::sync::Arc;

use thiserror::Error;

/// The host no longer runs work (it is shutting down); the unit is not run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("the compute gate is closed (the host is shutting down)")]
pub struct GateClosed;

/// Permission to run one unit of work; dropping it ends the unit for the host.
pub struct Permit {
    /// Whatever the host drops to learn that the unit ended (e.g. a channel sender).
    _release: Option<Box<dyn Send>>,
}

impl Permit {
    /// A permit whose drop does nothing (the inline gate's).
    pub fn unconditional() -> Self {
        Self { _release: None }
    }

    /// A permit that drops `release` when the unit ends.
    pub fn releasing(release: impl Send + 'static) -> Self {
        Self { _release: Some(Box::new(release)) }
    }
}

impl fmt::Debug for Permit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Permit").finish_non_exhaustive()
    }
}

type Deliver = Box<dyn FnOnce(Result<Permit, GateClosed>) + Send>;

/// The callback of one [`ComputeGate::request`]: called exactly once, with the permit or with
/// [`GateClosed`]. A grant dropped without being given (a host that discarded the request at
/// shutdown) reports [`GateClosed`], so the requester never waits forever.
pub struct Grant {
    deliver: Option<Deliver>,
}

impl Grant {
    /// A grant that calls `deliver` with the outcome.
    pub fn new(deliver: impl FnOnce(Result<Permit, GateClosed>) + Send + 'static) -> Self {
        Self { deliver: Some(Box::new(deliver)) }
    }

    /// Hands the outcome to the requester.
    pub fn give(mut self, outcome: Result<Permit, GateClosed>) {
        if let Some(deliver) = self.deliver.take() {
            deliver(outcome);
        }
    }
}

impl Drop for Grant {
    fn drop(&mut self) {
        if let Some(deliver) = self.deliver.take() {
            deliver(Err(GateClosed));
        }
    }
}

impl fmt::Debug for Grant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Grant").field("given", &self.deliver.is_none()).finish()
    }
}

/// Admits units of a session's background work (mapping) one at a time.
pub trait ComputeGate: Send + Sync {
    /// Asks to run one unit; `grant` is given the permit when it is this unit's turn (possibly
    /// at once, on the calling thread) or [`GateClosed`].
    fn request(&self, grant: Grant);
}

/// A shared gate, as engine threads hold it.
pub type SharedGate = Arc<dyn ComputeGate>;

/// Grants every request at once on the calling thread.
#[derive(Debug, Clone, Copy, Default)]
pub struct InlineGate;

impl ComputeGate for InlineGate {
    fn request(&self, grant: Grant) {
        grant.give(Ok(Permit::unconditional()));
    }
}

/// The [`InlineGate`] as a [`SharedGate`].
pub fn inline_gate() -> SharedGate {
    Arc::new(InlineGate)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::sync::mpsc::sync_channel;

    #[test]
    fn inline_grants_at_once_and_a_dropped_grant_reports_closed() {
        let (tx, rx) = sync_channel(2);
        let tx2 = tx.clone();
        InlineGate.request(Grant::new(move |outcome| tx.send(outcome.is_ok()).unwrap()));
        assert!(rx.try_recv().unwrap());
        drop(Grant::new(move |outcome| tx2.send(outcome.is_ok()).unwrap()));
        assert!(!rx.try_recv().unwrap());
    }

    #[test]
    fn a_permit_releases_on_drop() {
        let (done, ended) = sync_channel::<()>(1);
        let permit = Permit::releasing(done);
        assert!(ended.try_recv().is_err(), "still held");
        drop(permit);
        assert!(ended.recv().is_err(), "the sender was dropped: the host sees the unit end");
    }
}
