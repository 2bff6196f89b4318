//! The planner stage of one session's step: ingest, paths, situations (cut at the planner's
//! deadline: the agents not reached are unassessed and brake), commands, and every controlled
//! agent's expert control, the last rung of the ladder, which the motion stage may replace.

use super::*;

impl Server {
    /// Plans session `k`'s pending step, the batch being `batch_sessions` sessions and
    /// `batch_agents` agents; situation assessment stops at `planner_cutoff`.
    pub(super) fn plan_session(
        &mut self,
        k: usize,
        batch_sessions: u32,
        batch_agents: u32,
        planner_cutoff: Instant,
    ) {
        let slot = &mut self.slots[k];
        let (req, arrival) = slot
            .pending
            .as_ref()
            .expect("pending checked above: this is a bug");
        let t0 = Instant::now();
        slot.times = StageTimes {
            queue_us: t0.duration_since(*arrival).as_micros() as u32,
            batch_sessions,
            batch_agents,
            ..StageTimes::default()
        };
        slot.refusal = slot.session.ingest(req.user_header(), req.payload(), t0);
        let t1 = Instant::now();
        slot.times.ingest_us = t1.duration_since(t0).as_micros() as u32;
        if let Some(d) = self.dataset.as_mut() {
            d.observe(&slot.session);
        }

        let sess = &slot.session;
        slot.grid.rebuild(sess.agents.iter().map(|a| {
            (a.error == ErrorCode::None).then(|| nalgebra::Vector2::new(a.state.x, a.state.y))
        }));
        // Under a learned driver, connections give way at their stop lines, as the driver
        // was taught.
        slot.tracks.build(
            &sess.map,
            &sess.agents,
            &sess.signals,
            self.worker.is_none(),
        );
        let t_paths = Instant::now();
        let n = sess.agents.len();
        slot.situations.clear();
        slot.situations.resize(n, Situation::none());
        slot.unassessed.clear();
        slot.unassessed.resize(n, false);
        let scene = situation::Scene {
            map: &sess.map,
            agents: &sess.agents,
            tracks: &slot.tracks,
            grid: &slot.grid,
            signals: &sess.signals,
            wait_until_left: self.worker.is_some(),
        };
        // Each step starts at another agent, so that when the budget cuts the pass short it
        // is not always the same agents that go unassessed.
        let start = if n == 0 {
            0
        } else {
            (sess.step as usize).wrapping_mul(7919) % n
        };
        let mut out_of_time = false;
        for (m, i) in (start..n).chain(0..start).enumerate() {
            if m % 32 == 0 && !out_of_time && Instant::now() >= planner_cutoff {
                out_of_time = true;
            }
            let a = &sess.agents[i];
            // Context agents need only their path (for the features); leaders, stop lines
            // and crossings are assessed for the agents hilo drives.
            slot.situations[i] = if a.error != ErrorCode::None {
                Situation::none()
            } else if a.controlled && !out_of_time {
                situation::assess(&scene, i, &mut self.scratch)
            } else {
                slot.unassessed[i] = a.controlled;
                Situation::on_path(
                    slot.tracks.paths[i],
                    sess.map.lane(a.state.lane).speed_limit,
                )
            };
        }
        let cut = slot.unassessed.iter().filter(|&&u| u).count() as u64;
        self.stats.counters.unassessed += cut;
        let t_post = Instant::now();
        let us = |a: Instant, b: Instant| b.duration_since(a).as_micros() as u32;
        slot.commands.resize(sess.agents.len(), Command::none());
        if let Err(e) = self.planner.plan(
            &sess.map,
            &sess.agents,
            &slot.situations,
            &slot.grid,
            self.policy.as_mut(),
            &mut slot.commands,
        ) {
            warn!(
                session = sess.id,
                "command policy failed, the expert plans alone: {e}"
            );
        }
        let t_commands = Instant::now();
        expert_controls(slot, &self.follow);
        slot.times.planner_us = t1.elapsed().as_micros() as u32;
        slot.planner_split = PlannerSplit {
            paths_us: us(t1, t_paths),
            assess_us: us(t_paths, t_post),
            commands_us: us(t_post, t_commands),
            controls_us: us(t_commands, Instant::now()),
        };
        self.post_cost
            .observe(t_post.elapsed().as_secs_f64() * 1e6, n);
    }
}

/// Every agent's row of the response with the expert's control for the agents hilo drives: the
/// last rung of the ladder, which the motion stage may replace.
fn expert_controls(slot: &mut Slot, follow: &CarFollowing) {
    let sess = &slot.session;
    slot.controls.clear();
    for (i, a) in sess.agents.iter().enumerate() {
        let cmd = &slot.commands[i];
        let mut c = AgentControl {
            id: a.state.id,
            maneuver: cmd.maneuver as u32,
            target_speed: cmd.target_speed,
            error: a.error as u32,
            ..AgentControl::default()
        };
        if a.error == ErrorCode::None && a.controlled {
            let (acc, steer) =
                expert::control(&sess.map, &a.state, &slot.situations[i], cmd, follow);
            // Unassessed: it steers along its path and brakes, leader or not.
            c.accel = ladder::expert_accel(acc, !slot.unassessed[i]);
            c.steer = steer;
            c.source = Source::Expert as u32;
        }
        slot.controls.push(c);
    }
}
