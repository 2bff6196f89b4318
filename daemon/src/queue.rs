//! The step queue: every session's pending step, the requests that came while a batch was
//! served, and the batch window that holds the first step of a batch for the other sessions.
//!
//! Generic over the request so that its rules are tested without shared memory; the server
//! keeps iceoryx2's requests in it.

use std::time::{Duration, Instant};

/// A session's step waiting to be served, stamped when it came.
#[derive(Debug)]
pub struct Pending<R> {
    /// The session it belongs to.
    pub session: u64,
    /// The request.
    pub req: R,
    /// When it came (the budget counts from here).
    pub arrival: Instant,
}

/// At most one pending step per session, and the requests not yet taken in.
#[derive(Debug)]
pub struct StepQueue<R> {
    pending: Vec<Pending<R>>,
    stashed: Vec<(R, Instant)>,
}

impl<R> Default for StepQueue<R> {
    fn default() -> Self {
        Self {
            pending: Vec::new(),
            stashed: Vec::new(),
        }
    }
}

impl<R> StepQueue<R> {
    /// Keeps a request that came while a batch was served, stamped with its arrival; it is
    /// checked when the next batch is taken in.
    pub fn stash(&mut self, req: R, arrival: Instant) {
        self.stashed.push((req, arrival));
    }

    /// The stashed requests, oldest first.
    pub fn take_stashed(&mut self) -> Vec<(R, Instant)> {
        std::mem::take(&mut self.stashed)
    }

    /// Makes `req` the session's pending step. A client that sent a newer step before its last
    /// one was served gets the newer one served: the step it supersedes is returned, to be
    /// refused.
    pub fn admit(&mut self, session: u64, req: R, arrival: Instant) -> Option<(R, Instant)> {
        let new = Pending {
            session,
            req,
            arrival,
        };
        match self.pending.iter_mut().find(|p| p.session == session) {
            Some(p) => {
                let old = std::mem::replace(p, new);
                Some((old.req, old.arrival))
            }
            None => {
                self.pending.push(new);
                None
            }
        }
    }

    /// The session's pending step.
    pub fn get(&self, session: u64) -> Option<&Pending<R>> {
        self.pending.iter().find(|p| p.session == session)
    }

    /// Whether the session has a step waiting.
    pub fn is_waiting(&self, session: u64) -> bool {
        self.get(session).is_some()
    }

    /// Takes the session's pending step (to answer it, or because the session ended).
    pub fn take(&mut self, session: u64) -> Option<Pending<R>> {
        let i = self.pending.iter().position(|p| p.session == session)?;
        Some(self.pending.swap_remove(i))
    }

    /// Whether no session has a step waiting.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// When the oldest pending step came.
    pub fn first_arrival(&self) -> Option<Instant> {
        self.pending.iter().map(|p| p.arrival).min()
    }
}

/// How long the first step of a batch waits for the other sessions' steps.
///
/// Sessions that step together (their last step came within [`BatchWindow::stepping`]) are
/// given `window` after the first request of a step to send theirs, so that one model run serves
/// them all. The wait counts against the budget of the request that came first.
#[derive(Debug, Clone, Copy)]
pub struct BatchWindow {
    /// The longest wait after the first request.
    pub window: Duration,
    /// A session whose last step is older than this is not waited for.
    pub stepping: Duration,
}

impl BatchWindow {
    /// How recently a session must have stepped to be waited for.
    pub const STEPPING: Duration = Duration::from_millis(200);

    /// A window of `window` for sessions stepping together.
    pub fn new(window: Duration) -> Self {
        Self {
            window,
            stepping: Self::STEPPING,
        }
    }

    /// Until when to wait at `now`, or `None` to serve the batch now: the window is off, it
    /// has passed since `first_arrival`, or none of `sessions` — each `(waiting, last_seen)`:
    /// whether its step is pending, and when it last sent one — is still expected.
    pub fn wait_until(
        &self,
        first_arrival: Instant,
        now: Instant,
        sessions: impl IntoIterator<Item = (bool, Instant)>,
    ) -> Option<Instant> {
        if self.window.is_zero() {
            return None;
        }
        let until = first_arrival + self.window;
        let expected = sessions
            .into_iter()
            .any(|(waiting, last_seen)| !waiting && now.duration_since(last_seen) < self.stepping);
        (expected && now < until).then_some(until)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    #[test]
    fn a_newer_step_of_a_session_supersedes_its_pending_one() {
        let t = Instant::now();
        let mut q = StepQueue::default();
        assert!(q.admit(1, "a", t).is_none());
        assert!(q.admit(2, "b", t + ms(1)).is_none());
        let old = q.admit(1, "a2", t + ms(2));
        assert_eq!(old, Some(("a", t)));
        let p = q.get(1).unwrap();
        assert_eq!((p.req, p.arrival), ("a2", t + ms(2)));
        assert_eq!(q.get(2).unwrap().req, "b");
    }

    #[test]
    fn taking_a_step_leaves_the_other_sessions_waiting() {
        let t = Instant::now();
        let mut q = StepQueue::default();
        q.admit(1, 10, t);
        q.admit(2, 20, t);
        q.admit(3, 30, t);
        assert_eq!(q.take(2).map(|p| p.req), Some(20));
        assert!(q.take(2).is_none());
        assert!(q.is_waiting(1) && q.is_waiting(3) && !q.is_waiting(2));
        q.take(1);
        q.take(3);
        assert!(q.is_empty());
    }

    #[test]
    fn the_batch_counts_from_its_oldest_step() {
        let t = Instant::now();
        let mut q = StepQueue::default();
        assert_eq!(q.first_arrival(), None);
        q.admit(1, (), t + ms(5));
        q.admit(2, (), t + ms(2));
        q.admit(3, (), t + ms(9));
        assert_eq!(q.first_arrival(), Some(t + ms(2)));
        q.take(2);
        assert_eq!(q.first_arrival(), Some(t + ms(5)));
    }

    #[test]
    fn stashed_requests_come_back_in_order_with_their_arrival_and_only_once() {
        let t = Instant::now();
        let mut q = StepQueue::default();
        q.stash('x', t);
        q.stash('y', t + ms(1));
        assert_eq!(q.take_stashed(), vec![('x', t), ('y', t + ms(1))]);
        assert!(q.take_stashed().is_empty());
        assert!(
            q.is_empty(),
            "a stashed request is not pending until admitted"
        );
    }

    #[test]
    fn the_window_waits_only_for_sessions_that_step_together() {
        let t = Instant::now();
        let w = BatchWindow::new(ms(4));
        let now = t + ms(1);
        // Session 2 stepped 50 ms ago and has not sent this step yet: wait for it.
        let stepping = [(true, now), (false, now - ms(50))];
        assert_eq!(w.wait_until(t, now, stepping), Some(t + ms(4)));
        // Its last step is older than the stepping horizon: it is not waited for.
        let idle = [(true, now), (false, now - ms(300))];
        assert_eq!(w.wait_until(t, now, idle), None);
        // Everyone's step is in.
        assert_eq!(w.wait_until(t, now, [(true, now), (true, now)]), None);
    }

    #[test]
    fn the_window_ends_when_it_has_passed_or_is_off() {
        let t = Instant::now();
        let expected = [(true, t), (false, t)];
        let w = BatchWindow::new(ms(4));
        assert_eq!(w.wait_until(t, t + ms(4), expected), None);
        assert_eq!(w.wait_until(t, t + ms(3), expected), Some(t + ms(4)));
        let off = BatchWindow::new(Duration::ZERO);
        assert_eq!(off.wait_until(t, t, expected), None);
    }
}
