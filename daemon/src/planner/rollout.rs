//! The expert's rollout of a scene: from the state of one step, every agent is driven by the
//! expert for the next `T_F` steps through the bicycle model, each realising the command it had
//! at the start (its situation assessed anew at every step, the others moving with it). This is
//! the recovery expert's answer to "what should happen from here" for a state the learned driver
//! visited: the target of hybrid co-training.

use super::Command;
use super::situation::{self, Scene, Scratch, Situation, Tracks};
use crate::expert::{self, CarFollowing};
use crate::planner::hindsight::FutureState;
use crate::scene::map::MapIndex;
use crate::scene::neighbors::AgentGrid;
use crate::scene::session::Agent;
use hilo_wire::kinematics::{self, Pose, wrap_angle};
use hilo_wire::types::{ErrorCode, NONE_U32};
use nalgebra::Vector2;

/// How far from its lane's centreline an agent may be before it is matched to another lane, as a
/// share of the lane's width.
const ON_LANE: f32 = 0.5;
/// Radius within which an agent that left its lane is matched to a lane going its way, m.
const MATCH_RADIUS: f32 = 4.0;

/// The state a rollout starts from: one session's step.
pub struct Start<'a> {
    /// The map.
    pub map: &'a MapIndex,
    /// The agents as they are now.
    pub agents: &'a [Agent],
    /// Signal states (held through the rollout).
    pub signals: &'a [u8],
    /// Each agent's command of this step (indexed like `agents`).
    pub commands: &'a [Command],
    /// Whether a connection with a wait point inside its junction gives way there (the expert's
    /// own driving) rather than at its stop line (as a learned driver is served, and so taught).
    pub wait_points: bool,
}

/// Buffers of the rollout, kept across scenes.
#[derive(Debug, Default)]
pub struct Rollout {
    agents: Vec<Agent>,
    tracks: Tracks,
    grid: AgentGrid,
    scratch: Scratch,
    situations: Vec<Situation>,
    next: Vec<Pose>,
}

impl Rollout {
    /// Rolls the agents of `from` forward `H` steps of `dt` seconds under its signals (held as
    /// they are), each agent realising its command (or the expert's own plan where that is not
    /// valid). Writes each agent's state after every step into `out[i][k]`; agents refused at the
    /// start stay `None`.
    pub fn run<const H: usize>(
        &mut self,
        from: &Start<'_>,
        follow: &CarFollowing,
        dt: f32,
        out: &mut Vec<[Option<FutureState>; H]>,
    ) {
        self.agents.clear();
        self.agents.extend_from_slice(from.agents);
        out.clear();
        out.resize(from.agents.len(), [None; H]);
        for k in 0..H {
            self.step(from, follow, dt);
            self.store(k, out);
        }
    }

    /// One step of every agent: each situation assessed from the same view of the others, then
    /// everyone moved at once.
    fn step(&mut self, from: &Start<'_>, follow: &CarFollowing, dt: f32) {
        let (map, signals, commands) = (from.map, from.signals, from.commands);
        self.grid.rebuild_from(&self.agents);
        self.tracks
            .build(map, &self.agents, signals, from.wait_points);
        let scene = Scene {
            map,
            agents: &self.agents,
            tracks: &self.tracks,
            grid: &self.grid,
            signals,
        };
        self.situations.clear();
        self.next.clear();
        let none = Command::none();
        for (i, a) in self.agents.iter().enumerate() {
            let s = &a.state;
            let pose = Pose {
                x: s.x,
                y: s.y,
                heading: s.heading,
                speed: s.speed,
            };
            if a.error != ErrorCode::None {
                self.situations.push(Situation::none());
                self.next.push(pose);
                continue;
            }
            let sit = situation::assess(&scene, i, &mut self.scratch);
            let cmd = commands.get(i).filter(|c| c.valid).unwrap_or(&none);
            let (accel, steer) = expert::control(map, s, &sit, cmd, follow);
            let wb = kinematics::wheelbase(s.length);
            self.next.push(kinematics::step(pose, accel, steer, wb, dt));
            self.situations.push(sit);
        }
        for (i, a) in self.agents.iter_mut().enumerate() {
            if a.error != ErrorCode::None {
                continue;
            }
            let to = self.next[i];
            let s = &mut a.state;
            s.accel = (to.speed - s.speed) / dt;
            s.yaw_rate = wrap_angle(to.heading - s.heading) / dt;
            (s.x, s.y, s.heading, s.speed) = (to.x, to.y, to.heading, to.speed);
            follow_lanes(map, a, &self.situations[i]);
        }
    }

    /// Writes every agent's state as step `k` of its future.
    fn store<const H: usize>(&self, k: usize, out: &mut [[Option<FutureState>; H]]) {
        for (a, f) in self.agents.iter().zip(out.iter_mut()) {
            if a.error == ErrorCode::None {
                f[k] = Some(FutureState::of(&a.state));
            }
        }
    }
}

/// Moves `agent` on to the lane it is on now: the next lane of its path once it has passed the end
/// of its own (its route shortened accordingly), or the lane beside once it has changed over.
fn follow_lanes(map: &MapIndex, agent: &mut Agent, sit: &Situation) {
    let s = &mut agent.state;
    let p = Vector2::new(s.x, s.y);
    let own = map.lane(s.lane);
    let (along, lat, _) = own.project(p);
    if along < own.length() && lat.abs() <= ON_LANE * own.width {
        s.lane_pos = along;
        return;
    }
    // Along the path first: the lane it has driven on to.
    let on_path = sit.path.lanes()[1..].iter().copied().find(|&l| {
        let lane = map.lane(l);
        let (a, lat, _) = lane.project(p);
        (0.0..lane.length()).contains(&a) && lat.abs() <= ON_LANE * lane.width
    });
    let Some(lane) = on_path.or_else(|| map.match_lane(p, s.heading, MATCH_RADIUS)) else {
        return; // off the map: stays on its last lane, the path drawn from there
    };
    let route_len = (s.route_len as usize).min(s.route.len());
    if let Some(k) = s.route[..route_len].iter().position(|&r| r == lane) {
        let rest = route_len - k - 1;
        s.route.copy_within(k + 1..route_len, 0);
        s.route[rest..].fill(NONE_U32);
        s.route_len = rest as u32;
    }
    s.lane = lane;
    s.lane_pos = map.lane(lane).project(p).0;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::situation::tests::{agent, north_and_east};
    use crate::scene::map::tests::two_lane_road;
    use hilo_wire::types::{SIGNAL_GREEN, SIGNAL_RED};

    const H: usize = 20;

    fn roll(map: &MapIndex, agents: &[Agent], signal: u8) -> Vec<[Option<FutureState>; H]> {
        roll_with(map, agents, signal, true)
    }

    fn roll_with(
        map: &MapIndex,
        agents: &[Agent],
        signal: u8,
        wait_points: bool,
    ) -> Vec<[Option<FutureState>; H]> {
        let mut out = Vec::new();
        let commands = vec![Command::none(); agents.len()];
        let from = Start {
            map,
            agents,
            signals: &[signal],
            commands: &commands,
            wait_points,
        };
        Rollout::default().run(&from, &CarFollowing::default(), 0.1, &mut out);
        out
    }

    #[test]
    fn a_free_car_speeds_up_along_its_lane_onto_the_next_one() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let out = roll(&map, &[agent(90.0, 0, 0.0, 10.0)], SIGNAL_GREEN);
        let f = &out[0];
        assert!(f.iter().all(|s| s.is_some()));
        let last = f[H - 1].unwrap();
        // 2 s at 10 m/s and more: past the end of lane 0 (at 100 m) onto lane 2.
        assert!(last.x > 110.0 && last.speed > 10.0, "{last:?}");
        assert_eq!(last.lane, 2);
        assert!(last.y.abs() < 0.05 && last.heading.abs() < 0.01);
        // Monotone progress.
        assert!(f.windows(2).all(|w| w[1].unwrap().x > w[0].unwrap().x));
    }

    #[test]
    fn a_car_stops_for_red_and_its_follower_stops_behind_it() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let agents = [agent(88.0, 0, 0.0, 6.0), agent(78.0, 0, 0.0, 6.0)];
        let out = roll(&map, &agents, SIGNAL_RED);
        let lead = out[0][H - 1].unwrap();
        let follow = out[1][H - 1].unwrap();
        // The leader brakes and never passes the stop line at 100 m.
        assert!(out[0].iter().all(|s| s.unwrap().x < 100.0));
        assert!(lead.speed < 3.0, "the leader slows for the line: {lead:?}");
        // The follower keeps a gap behind it all along (4.5 m cars), and slows down too.
        for (l, f) in out[0].iter().zip(&out[1]) {
            let gap = l.unwrap().x - 4.5 - f.unwrap().x;
            assert!(gap > 2.0, "gap {gap}: {f:?} behind {l:?}");
        }
        assert!(follow.speed < 5.0, "{follow:?}");
    }

    #[test]
    fn without_wait_points_the_rollout_gives_way_at_the_stop_line() {
        // The northbound connection waits inside, past its stop line at y = -10; an eastbound car
        // comes along y = 0.
        let map = crate::planner::junction::tests::crossroads_with_wait_point(NONE_U32);
        let agents = north_and_east(-16.0, 4.0);
        let furthest = |wait_points| {
            roll_with(&map, &agents, SIGNAL_GREEN, wait_points)[0]
                .iter()
                .map(|s| s.unwrap().y)
                .fold(f32::MIN, f32::max)
        };
        assert!(furthest(true) > -9.0, "{}", furthest(true));
        assert!(furthest(false) < -10.0, "{}", furthest(false));
    }

    #[test]
    fn a_refused_agent_has_no_future_and_does_not_move_the_others() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut refused = agent(95.0, 0, 0.0, 0.0);
        refused.error = ErrorCode::NotFinite;
        let alone = roll(&map, &[agent(50.0, 0, 0.0, 8.0)], SIGNAL_GREEN);
        let with = roll(&map, &[agent(50.0, 0, 0.0, 8.0), refused], SIGNAL_GREEN);
        assert!(with[1].iter().all(|s| s.is_none()));
        assert_eq!(alone[0], with[0]);
    }

    #[test]
    fn the_route_is_shortened_as_its_lanes_are_reached() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut a = agent(99.9, 0, 0.0, 10.0);
        a.state.x = 100.5;
        let sit = Situation::on_path(
            crate::scene::path::Path::follow(&map, 0, 99.9, &[2], 20.0),
            13.9,
        );
        follow_lanes(&map, &mut a, &sit);
        assert_eq!(a.state.lane, 2);
        assert_eq!(a.state.route_len, 0);
        assert!((a.state.lane_pos - 0.5).abs() < 1e-3);
    }
}
