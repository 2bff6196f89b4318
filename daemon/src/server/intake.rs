//! Taking in step requests from shared memory: each is checked against its session and
//! stamped on arrival, then waits in the [`StepQueue`] for the batch; a bad one is refused with
//! its reason.

use super::*;

impl Server {
    /// Holds the batch for the other sessions that step together (see [`BatchWindow`]).
    pub(super) fn wait_for_the_rest_of_the_batch(&mut self) {
        if self.slots.len() < 2 {
            return;
        }
        let Some(first) = self.queue.first_arrival() else {
            return;
        };
        loop {
            let sessions = self
                .slots
                .iter()
                .map(|s| (self.queue.is_waiting(s.session.id), s.session.last_seen));
            let now = Instant::now();
            let Some(until) = self.window.wait_until(first, now, sessions) else {
                return;
            };
            let _ = self.listener.timed_wait(|_| {}, until - now);
            self.receive_steps();
        }
    }

    pub(super) fn refuse_step(
        &self,
        req: StepRequest,
        code: ErrorCode,
        message: &str,
        arrival: Instant,
    ) {
        let h = req.user_header();
        let n = req.payload().len();
        let mut r = StepReplyHeader {
            status: Status::Error as u32,
            session: h.session,
            step: h.step,
            error: code as u32,
            errors: n as u32,
            motion_model: self.motion_id,
            policy_model: self.policy_id,
            ..StepReplyHeader::default()
        };
        write_str(&mut r.message, message);
        debug!(
            session = h.session,
            step = h.step,
            "step refused: {message}"
        );
        // A reply too large for the response pool carries no agents; the header says why.
        let n = if n <= self.cfg.max_agents as usize {
            n
        } else {
            0
        };
        match req.loan_slice_uninit(n) {
            Ok(mut resp) => {
                r.times.total_us = arrival.elapsed().as_micros() as u32;
                *resp.user_header_mut() = r;
                let ids: Vec<u64> = req.payload().iter().take(n).map(|a| a.id).collect();
                let resp = resp.write_from_fn(|i| AgentControl {
                    id: ids[i],
                    error: code as u32,
                    ..AgentControl::default()
                });
                if let Err(e) = resp.send() {
                    warn!("error reply not delivered: {e:?}");
                }
            }
            Err(e) => warn!("cannot loan an error reply: {e:?}"),
        }
    }

    pub(super) fn receive_steps(&mut self) {
        // Requests that came while a batch was being served, stamped when they came.
        for (req, arrival) in self.queue.take_stashed() {
            self.accept_step(req, arrival);
        }
        loop {
            match self.step.receive() {
                Ok(Some(req)) => self.accept_step(req, Instant::now()),
                Ok(None) => return,
                Err(e) => {
                    warn!("step receive failed: {e:?}");
                    return;
                }
            }
        }
    }

    /// Checks a step request's header and makes it its session's pending step.
    pub(super) fn accept_step(&mut self, req: StepRequest, arrival: Instant) {
        let h = *req.user_header();
        if h.layout_version != LAYOUT_VERSION {
            let msg = format!(
                "header field `layout_version` = {} does not match the daemon's {LAYOUT_VERSION}",
                h.layout_version
            );
            self.refuse_step(req, ErrorCode::WrongVersion, &msg, arrival);
            self.stats.counters.refused += 1;
            return;
        }
        let Some(k) = self.slots.iter().position(|s| s.session.id == h.session) else {
            let msg = format!(
                "header field `session` = {} is not an open session",
                h.session
            );
            self.refuse_step(req, ErrorCode::UnknownSession, &msg, arrival);
            self.stats.counters.refused += 1;
            return;
        };
        if let Err(r) = self.slots[k].session.check_header(&h, req.payload().len()) {
            self.refuse_step(req, r.code, &r.message, arrival);
            self.stats.counters.refused += 1;
            return;
        }
        if let Some((old, old_arrival)) = self.queue.admit(h.session, req, arrival) {
            self.refuse_step(
                old,
                ErrorCode::OutOfOrderStep,
                "superseded by a newer step of the session",
                old_arrival,
            );
        }
    }
}
