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
        self.ingest(k, batch_sessions, batch_agents);
        let learned = self.worker.is_some();
        let slot = &mut self.slots[k];
        let t1 = Instant::now();
        build_paths(slot, learned);
        let t_paths = Instant::now();
        self.stats.counters.unassessed +=
            assess_situations(slot, &mut self.scratch, planner_cutoff);
        let t_post = Instant::now();
        let sess = &slot.session;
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
        let us = |a: Instant, b: Instant| b.duration_since(a).as_micros() as u32;
        slot.times.planner_us = t1.elapsed().as_micros() as u32;
        slot.planner_split = PlannerSplit {
            paths_us: us(t1, t_paths),
            assess_us: us(t_paths, t_post),
            commands_us: us(t_post, t_commands),
            controls_us: us(t_commands, Instant::now()),
        };
        self.post_cost.observe(
            t_post.elapsed().as_secs_f64() * 1e6,
            slot.session.agents.len(),
        );
    }

    /// Takes session `k`'s pending step into its session (a bad agent is refused, the others
    /// kept) and starts its stage times.
    fn ingest(&mut self, k: usize, batch_sessions: u32, batch_agents: u32) {
        let slot = &mut self.slots[k];
        let pending = self
            .queue
            .get(slot.session.id)
            .expect("only sessions with a pending step are planned: this is a bug");
        let t0 = Instant::now();
        slot.times = StageTimes {
            queue_us: t0.duration_since(pending.arrival).as_micros() as u32,
            batch_sessions,
            batch_agents,
            ..StageTimes::default()
        };
        let req = &pending.req;
        slot.refusal = slot.session.ingest(req.user_header(), req.payload(), t0);
        if let Some(d) = self.dataset.as_mut() {
            d.observe(&slot.session);
        }
        slot.times.ingest_us = t0.elapsed().as_micros() as u32;
    }
}

/// The neighbour grid and every agent's path. Under a learned driver, connections give way at
/// their stop lines, as the driver was taught.
fn build_paths(slot: &mut Slot, learned: bool) {
    let sess = &slot.session;
    slot.grid.rebuild_from(&sess.agents);
    slot.tracks
        .build(&sess.map, &sess.agents, &sess.signals, !learned);
}

/// Every agent's situation until `cutoff`; returns how many controlled agents it did not reach
/// (they are marked unassessed and brake). Context agents need only their path (for the
/// features); leaders, stop lines and crossings are assessed for the agents hilo drives.
fn assess_situations(slot: &mut Slot, scratch: &mut situation::Scratch, cutoff: Instant) -> u64 {
    let sess = &slot.session;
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
    };
    let mut out_of_time = false;
    for (m, i) in assessment_order(sess.step, n).enumerate() {
        if m % 32 == 0 && !out_of_time && Instant::now() >= cutoff {
            out_of_time = true;
        }
        let a = &sess.agents[i];
        slot.situations[i] = if a.error != ErrorCode::None {
            Situation::none()
        } else if a.controlled && !out_of_time {
            situation::assess(&scene, i, scratch)
        } else {
            slot.unassessed[i] = a.controlled;
            Situation::on_path(
                slot.tracks.paths[i],
                sess.map.lane(a.state.lane).speed_limit,
            )
        };
    }
    slot.unassessed.iter().filter(|&&u| u).count() as u64
}

/// The order in which step `step` assesses `n` agents: each step starts at another agent, so
/// that when the budget cuts the pass short it is not always the same agents that go
/// unassessed.
fn assessment_order(step: u64, n: usize) -> impl Iterator<Item = usize> {
    let start = if n == 0 {
        0
    } else {
        (step as usize).wrapping_mul(7919) % n
    };
    (start..n).chain(0..start)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_step_assesses_every_agent_once_from_another_start() {
        let n = 10;
        let starts: std::collections::HashSet<usize> = (0..20u64)
            .map(|step| {
                let order: Vec<usize> = assessment_order(step, n).collect();
                let mut sorted = order.clone();
                sorted.sort_unstable();
                assert_eq!(sorted, (0..n).collect::<Vec<_>>(), "step {step}");
                order[0]
            })
            .collect();
        assert!(starts.len() > 5, "starts: {starts:?}");
        assert_eq!(assessment_order(3, 0).count(), 0);
    }
}
