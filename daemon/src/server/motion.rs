//! The motion stage: one batched model run for every session of the batch within the model's
//! deadline, its rollouts taken through the safety shield, or the ladder's lower rungs.

use super::*;

impl Server {
    pub(super) fn run_motion(&mut self, deadline: Instant, respond_by: Instant, agents: usize) {
        let Some(worker) = self.worker.as_mut() else {
            return;
        };
        let t0 = Instant::now();
        let order = &self.batch_order;
        let Some(mut job) = self.spare.take() else {
            // The last run is still in flight (late): shifted plans and the expert answer.
            self.fallback_shifted();
            return;
        };
        // A run that cannot end before the deadline is not started (`ModelGate`).
        let gate = self
            .model_gate
            .decide(agents, deadline.saturating_duration_since(t0));
        if gate == Gate::Skip {
            self.stats.counters.model_skipped += 1;
            self.spare = Some(job);
            self.fallback_shifted();
            return;
        }
        let whole = {
            let views: Vec<SessionView<'_>> = order.iter().map(|&k| self.slots[k].view()).collect();
            self.featurizer
                .build_until(&views, &mut job.batch, Some(deadline))
        };
        let featurize_us = t0.elapsed().as_micros() as u32;
        for &k in order {
            self.slots[k].times.featurize_us = featurize_us;
        }
        if !whole {
            // The deadline came first (a starved CPU): no run on a part-built batch.
            self.stats.counters.featurize_cut += 1;
            self.spare = Some(job);
            self.fallback_shifted();
            return;
        }
        self.model_gate
            .featurized(featurize_us as f64, job.batch.rows);
        if job.batch.rows == 0 || Instant::now() >= deadline {
            self.spare = Some(job);
            self.fallback_shifted();
            return;
        }
        let t1 = Instant::now();
        let rows = job.batch.rows;
        if let Err(job) = worker.submit(job) {
            self.spare = Some(job);
            self.fallback_shifted();
            return;
        }
        let (step, queue) = (&self.step, &mut self.queue);
        let outcome = worker.wait_until_with(deadline, STASH_EVERY, || {
            while let Ok(Some(req)) = step.receive() {
                queue.stash(req, Instant::now());
            }
        });
        let motion_us = t1.elapsed().as_micros() as u32;
        for &k in order {
            self.slots[k].times.motion_us = motion_us;
        }
        // A late run counts as at least the time it was given.
        let end = match &outcome {
            Wait::Done(job) => Some(RunEnd::Done(job.elapsed.as_secs_f64() * 1e6)),
            Wait::Late => Some(RunEnd::Late(motion_us as f64)),
            Wait::Idle => None,
        };
        if let Some(end) = end {
            self.model_gate.ran(gate, end, featurize_us as f64, rows);
        }
        match outcome {
            Wait::Done(job) => {
                if let Err(e) = &job.result {
                    warn!("model run failed, falling back: {e}");
                    self.spare = Some(job);
                    self.fallback_shifted();
                    return;
                }
                self.apply_model(&job, respond_by);
                self.spare = Some(job);
            }
            Wait::Late => {
                self.stats.counters.model_late += 1;
                self.fallback_shifted();
            }
            Wait::Idle => self.fallback_shifted(),
        }
    }

    /// Takes the model's rollouts: U[t] is applied, the whole rollout kept for the shifted rung.
    pub(super) fn apply_model(&mut self, job: &Job, respond_by: Instant) {
        let per = T_F * 2;
        let batch = &job.batch;
        for (row, &(v, i)) in batch.owner.iter().enumerate() {
            // Past this the responses must go out: the agents not reached keep the expert's
            // control (a CPU slowed enough to get here has no time for their shields).
            if row.is_multiple_of(APPLY_DEADLINE_EVERY) && Instant::now() >= respond_by {
                self.stats.counters.apply_cut += 1;
                break;
            }
            let k = self.batch_order[v as usize];
            let slot = &mut self.slots[k];
            let agent = slot.session.agents[i as usize];
            if !agent.controlled || slot.unassessed[i as usize] {
                continue; // unassessed agents keep braking: no shield could check the model
            }
            let r = &job.out[row * per..(row + 1) * per];
            let (map, situation) = (&slot.session.map, &slot.situations[i as usize]);
            let shield = self.shield.as_ref();
            let Some((acc, steer, source, controls)) = ladder::model_rung(r, || {
                shield.and_then(|s| expert::shield(map, &agent.state, situation, s))
            }) else {
                continue; // keep the expert's answer for this agent
            };
            let c = &mut slot.controls[i as usize];
            c.accel = acc;
            c.steer = steer;
            c.source = source as u32;
            let step = slot.session.step;
            slot.session
                .set_plan(agent.slot, Some(Plan { step, controls }));
        }
        if self.cfg.dump_inputs.is_some() {
            self.dump_model_inputs(job);
        }
    }

    /// The second rung: the previous rollout shifted by the steps since it was made.
    pub(super) fn fallback_shifted(&mut self) {
        for &k in &self.batch_order {
            let slot = &mut self.slots[k];
            let step = slot.session.step;
            for (i, a) in slot.session.agents.iter().enumerate() {
                if !a.controlled || a.error != ErrorCode::None || slot.unassessed[i] {
                    continue;
                }
                if let Some([accel, steer]) = slot
                    .session
                    .plan(a.slot)
                    .and_then(|plan| ladder::shifted(plan, step))
                {
                    let c = &mut slot.controls[i];
                    c.accel = accel;
                    c.steer = steer;
                    c.source = Source::Shifted as u32;
                }
            }
        }
    }

    /// `--dump-inputs`: writes this run's inputs and outputs of the sessions whose step is
    /// flagged `STEP_DUMP` (or every `--dump-every`-th).
    pub(super) fn dump_model_inputs(&self, job: &Job) {
        let Some(dir) = &self.cfg.dump_inputs else {
            return;
        };
        for (v, rows) in job.batch.session_rows() {
            let slot = &self.slots[self.batch_order[v]];
            let every = self.cfg.dump_every;
            if slot.session.dump || (every > 0 && slot.session.step.is_multiple_of(every)) {
                let d = dir.join(format!("step_{}_{}", slot.session.id, slot.session.step));
                if let Err(e) = npy::write_session_rows(&d, &job.batch, rows, Some(&job.out)) {
                    warn!("dumping model inputs to {} failed: {e}", d.display());
                }
            }
        }
    }
}
