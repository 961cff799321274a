//! The mapping thread's inbox: two bounded lanes and a grant slot behind one lock, so the
//! thread can wait for "a request or my compute grant" at once (std channels cannot select).
//!
//! - The **ordered** lane carries keyframes, pose updates, the final refinement and stop, which
//!   must apply in order.
//! - The **urgent** lane carries requests someone is waiting for (renders, exports); the thread
//!   serves them between units of work and while it waits for a grant, never behind a whole
//!   keyframe.
//! - The **grant** slot receives the outcome of the thread's one outstanding
//!   [`crate::compute::ComputeGate::request`]. It never blocks, so a gate may deliver on the
//!   mapping thread itself (the inline gate).
//!
//! Both lanes are bounded: a sender blocks (or, with `try_send`, fails) while its lane is full.
//! [`Mailbox::close`] (the thread ending) drops everything queued, so waiting requesters see
//! their reply channel close instead of hanging.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard, PoisonError};

use crate::compute::{GateClosed, Permit};

/// Which lane an item goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Lane {
    Ordered,
    Urgent,
}

/// Why `try_send` did not queue the item.
#[derive(Debug)]
pub(super) enum TrySendError<T> {
    Full(T),
    Closed(T),
}

/// What the thread waits for between units of work.
#[derive(Debug)]
pub(super) enum Wake<T> {
    Urgent(T),
    Grant(Result<Permit, GateClosed>),
}

struct State<T> {
    ordered: VecDeque<T>,
    urgent: VecDeque<T>,
    grant: Option<Result<Permit, GateClosed>>,
    closed: bool,
}

/// See the module documentation.
pub(super) struct Mailbox<T> {
    state: Mutex<State<T>>,
    /// Signalled when an item or a grant arrives.
    arrived: Condvar,
    /// Signalled when an item leaves a lane, or on close.
    space: Condvar,
    ordered_capacity: usize,
    urgent_capacity: usize,
}

impl<T> Mailbox<T> {
    /// A mailbox holding at most `ordered` and `urgent` items in its lanes (each at least 1).
    pub(super) fn new(ordered: usize, urgent: usize) -> Self {
        Self {
            state: Mutex::new(State { ordered: VecDeque::new(), urgent: VecDeque::new(), grant: None, closed: false }),
            arrived: Condvar::new(),
            space: Condvar::new(),
            ordered_capacity: ordered.max(1),
            urgent_capacity: urgent.max(1),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State<T>> {
        // Every critical section is a queue operation that cannot panic halfway.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn full(&self, state: &State<T>, lane: Lane) -> bool {
        match lane {
            Lane::Ordered => state.ordered.len() >= self.ordered_capacity,
            Lane::Urgent => state.urgent.len() >= self.urgent_capacity,
        }
    }

    fn push(&self, mut state: MutexGuard<'_, State<T>>, item: T, lane: Lane) {
        match lane {
            Lane::Ordered => state.ordered.push_back(item),
            Lane::Urgent => state.urgent.push_back(item),
        }
        drop(state);
        self.arrived.notify_one();
    }

    /// Queues `item`, waiting while its lane is full; gives it back when the mailbox is closed.
    pub(super) fn send(&self, item: T, lane: Lane) -> Result<(), T> {
        let mut state = self.lock();
        while !state.closed && self.full(&state, lane) {
            state = self.space.wait(state).unwrap_or_else(PoisonError::into_inner);
        }
        if state.closed {
            return Err(item);
        }
        self.push(state, item, lane);
        Ok(())
    }

    /// Queues `item` if its lane has room.
    pub(super) fn try_send(&self, item: T, lane: Lane) -> Result<(), TrySendError<T>> {
        let state = self.lock();
        if state.closed {
            return Err(TrySendError::Closed(item));
        }
        if self.full(&state, lane) {
            return Err(TrySendError::Full(item));
        }
        self.push(state, item, lane);
        Ok(())
    }

    /// Delivers the outcome of the thread's compute request (never blocks).
    pub(super) fn grant(&self, outcome: Result<Permit, GateClosed>) {
        let mut state = self.lock();
        if state.closed {
            return;
        }
        state.grant = Some(outcome);
        drop(state);
        self.arrived.notify_one();
    }

    /// The next item, urgent ones first, waiting while both lanes are empty.
    pub(super) fn recv(&self) -> T {
        let mut state = self.lock();
        loop {
            if let Some(item) = state.urgent.pop_front().or_else(|| state.ordered.pop_front()) {
                drop(state);
                self.space.notify_all();
                return item;
            }
            state = self.arrived.wait(state).unwrap_or_else(PoisonError::into_inner);
        }
    }

    /// An urgent item or the grant, whichever is there (urgent first: someone waits for it),
    /// waiting while neither is.
    pub(super) fn recv_urgent_or_grant(&self) -> Wake<T> {
        let mut state = self.lock();
        loop {
            if let Some(item) = state.urgent.pop_front() {
                drop(state);
                self.space.notify_all();
                return Wake::Urgent(item);
            }
            if let Some(grant) = state.grant.take() {
                return Wake::Grant(grant);
            }
            state = self.arrived.wait(state).unwrap_or_else(PoisonError::into_inner);
        }
    }

    /// An urgent item, if one is waiting.
    pub(super) fn try_recv_urgent(&self) -> Option<T> {
        let item = self.lock().urgent.pop_front();
        if item.is_some() {
            self.space.notify_all();
        }
        item
    }

    /// Refuses further items and drops the queued ones (their requesters see a closed reply).
    pub(super) fn close(&self) {
        let (ordered, urgent, grant) = {
            let mut state = self.lock();
            state.closed = true;
            (std::mem::take(&mut state.ordered), std::mem::take(&mut state.urgent), state.grant.take())
        };
        // Dropped outside the lock: an item's drop may run arbitrary code (reply channels).
        drop((ordered, urgent, grant));
        self.space.notify_all();
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn urgent_items_overtake_ordered_ones_and_lanes_are_bounded() {
        let mailbox = Mailbox::new(2, 1);
        mailbox.send(1, Lane::Ordered).unwrap();
        mailbox.send(2, Lane::Ordered).unwrap();
        assert!(matches!(mailbox.try_send(3, Lane::Ordered), Err(TrySendError::Full(3))));
        mailbox.send(10, Lane::Urgent).unwrap();
        assert!(matches!(mailbox.try_send(11, Lane::Urgent), Err(TrySendError::Full(11))));
        assert_eq!(mailbox.recv(), 10);
        assert_eq!(mailbox.try_recv_urgent(), None);
        assert_eq!(mailbox.recv(), 1);
        assert_eq!(mailbox.recv(), 2);
    }

    #[test]
    fn the_grant_wakes_a_waiting_thread_and_urgent_items_come_first() {
        let mailbox = Arc::new(Mailbox::<u32>::new(1, 2));
        mailbox.send(7, Lane::Urgent).unwrap();
        mailbox.grant(Ok(Permit::unconditional()));
        assert!(matches!(mailbox.recv_urgent_or_grant(), Wake::Urgent(7)));
        assert!(matches!(mailbox.recv_urgent_or_grant(), Wake::Grant(Ok(_))));
        let from = Arc::clone(&mailbox);
        let granter = std::thread::spawn(move || from.grant(Err(GateClosed)));
        assert!(matches!(mailbox.recv_urgent_or_grant(), Wake::Grant(Err(GateClosed))));
        granter.join().unwrap();
    }

    #[test]
    fn close_refuses_senders_and_releases_a_blocked_one() {
        let mailbox = Arc::new(Mailbox::new(1, 1));
        mailbox.send(1, Lane::Ordered).unwrap();
        let sender = Arc::clone(&mailbox);
        let blocked = std::thread::spawn(move || sender.send(2, Lane::Ordered));
        // The blocked sender either is still waiting or has not started; close releases both.
        mailbox.close();
        assert_eq!(blocked.join().unwrap(), Err(2));
        assert!(matches!(mailbox.try_send(3, Lane::Urgent), Err(TrySendError::Closed(3))));
    }
}
