//! Responses, and record mode's capture of the batch's scenes off the response path.

use super::*;

impl Server {
    pub(super) fn respond(&mut self, k: usize) {
        let slot = &mut self.slots[k];
        let Some(Pending { req, arrival, .. }) = self.queue.take(slot.session.id) else {
            return;
        };
        let tally = ladder::tally(
            slot.controls
                .iter()
                .zip(&slot.session.agents)
                .map(|(c, a)| (c, a.controlled, a.error)),
        );
        let mut h = StepReplyHeader {
            status: Status::Ok as u32,
            session: slot.session.id,
            step: slot.session.step,
            from_model: tally.model,
            from_shifted: tally.shifted,
            from_expert: tally.expert,
            errors: tally.errors,
            times: slot.times,
            motion_model: self.motion_id,
            policy_model: self.policy_id,
            ..StepReplyHeader::default()
        };
        if let Some(r) = &slot.refusal {
            h.status = Status::Partial as u32;
            h.error = r.code as u32;
            h.error_agent = r.agent;
            write_str(&mut h.message, &r.message);
        }
        let n = slot.controls.len();
        match req.loan_slice_uninit(n) {
            Ok(mut resp) => {
                let controls = &slot.controls;
                let total = arrival.elapsed();
                h.times.total_us = total.as_micros() as u32;
                *resp.user_header_mut() = h;
                let resp = resp.write_from_fn(|i| controls[i]);
                if let Err(e) = resp.send() {
                    warn!(
                        session = slot.session.id,
                        "response not delivered (peer gone?): {e:?}"
                    );
                }
                let sent = arrival.elapsed();
                self.stats.count_step(sent, &tally, self.worker.is_some());
                if sent > self.cfg.budget {
                    self.late_log.late(sent, &slot.times, &slot.planner_split);
                }
            }
            Err(e) => warn!(session = slot.session.id, "cannot loan a response: {e:?}"),
        }
    }

    /// Record mode: featurizes the sessions of this batch whose step is recorded and keeps them.
    pub(super) fn capture_dataset(&mut self) {
        let Some(dataset) = self.dataset.as_mut() else {
            return;
        };
        let recorded: Vec<usize> = self
            .batch_order
            .iter()
            .copied()
            .filter(|&k| dataset.wants(&self.slots[k].session))
            .collect();
        if recorded.is_empty() {
            return;
        }
        // Perturbed scenes are featurized with their agents displaced, then restored.
        let perturbed: Vec<Perturbed> = recorded
            .iter()
            .map(|&k| {
                let session = &mut self.slots[k].session;
                if dataset.perturbs(session) {
                    Perturbed::apply(session)
                } else {
                    Perturbed::default()
                }
            })
            .collect();
        // Expert labels: the rollout from the state as featurized (displaced, when perturbed).
        let expert: Vec<Vec<[Option<FutureState>; T_F]>> = recorded
            .iter()
            .map(|&k| {
                let mut out = Vec::new();
                if dataset.label() == Label::Expert {
                    let slot = &self.slots[k];
                    let from = rollout::Start {
                        map: &slot.session.map,
                        agents: &slot.session.agents,
                        signals: &slot.session.signals,
                        commands: &slot.commands,
                        // The expert's own driving, wait points inside junctions included,
                        // whoever drives: labels under the stop-line rule a learned driver is
                        // served with measured worse (docs/cotraining.md).
                        wait_points: true,
                    };
                    self.rollout
                        .run(&from, &self.follow, slot.session.dt, &mut out);
                }
                out
            })
            .collect();
        let views: Vec<SessionView<'_>> = recorded.iter().map(|&k| self.slots[k].view()).collect();
        self.featurizer.build(&views, &mut self.dataset_batch);
        for (v, rows) in self.dataset_batch.session_rows() {
            let slot = &self.slots[recorded[v]];
            dataset.capture(
                &slot.session,
                &slot.tracks.paths,
                &perturbed[v].offsets,
                (dataset.label() == Label::Expert).then_some(expert[v].as_slice()),
                &self.dataset_batch,
                rows,
            );
        }
        for (p, &k) in perturbed.into_iter().zip(&recorded) {
            p.restore(&mut self.slots[k].session);
        }
    }
}
