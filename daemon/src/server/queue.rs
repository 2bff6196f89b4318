//! Taking in step requests: each is checked against its session and stamped on arrival; one
//! per session waits for the batch, and the batch window holds the first for the others.

use super::*;

impl Server {
    /// Cross-session batching: sessions that step together (their last step came within the
    /// last 200 ms) are given `--batch-window-ms` after the first request of a step to send
    /// theirs, so that one model run serves them all. The wait counts against the budget of the
    /// request that came first.
    pub(super) fn wait_for_the_rest_of_the_batch(&mut self) {
        if self.cfg.batch_window.is_zero() || self.slots.len() < 2 {
            return;
        }
        let Some(first) = self
            .slots
            .iter()
            .filter_map(|s| s.pending.as_ref().map(|p| p.1))
            .min()
        else {
            return;
        };
        let until = first + self.cfg.batch_window;
        loop {
            let expected = self.slots.iter().any(|s| {
                s.pending.is_none() && s.session.last_seen.elapsed() < Duration::from_millis(200)
            });
            let now = Instant::now();
            if !expected || now >= until {
                return;
            }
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
        let mut stashed = std::mem::take(&mut self.incoming);
        for (req, arrival) in stashed.drain(..) {
            self.accept_step(req, arrival);
        }
        self.incoming = stashed;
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
        if let Some((old, old_arrival)) = self.slots[k].pending.take() {
            // A client sent a new step before this one was served: the newer one wins.
            self.refuse_step(
                old,
                ErrorCode::OutOfOrderStep,
                "superseded by a newer step of the session",
                old_arrival,
            );
        }
        self.slots[k].pending = Some((req, arrival));
    }
}
