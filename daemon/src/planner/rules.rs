//! The rule-based command policy: manoeuvre and target speed from signals, gaps and the route, and
//! `W_ref` as points along the target lane's centreline at the spacing the target speed implies.
//! It stands behind [`CommandPolicy`] where the learned Stackelberg policy will.

use super::situation::{Side, Situation};
use super::{Command, CommandPolicy, LevelContext, PolicyError};
use crate::scene::map::MapIndex;
use crate::scene::path::Path;
use crate::schema::{W, W_DT};
use hilo_wire::types::{AgentState, Maneuver};
use nalgebra::Vector2;

/// Comfortable acceleration used to ramp waypoint spacing, m/s².
const RAMP_UP: f32 = 1.5;
/// Comfortable deceleration used to ramp waypoint spacing, m/s².
const RAMP_DOWN: f32 = 3.0;

/// How much slower than its swap partner a vehicle that lets it go first drives, m/s.
const SWAP_SLOWER: f32 = 1.5;

/// Rule-based command policy.
#[derive(Debug, Default)]
pub struct RulePolicy;

/// Distance needed to stop from `v` at a comfortable deceleration, m.
fn stopping_distance(v: f32) -> f32 {
    v * v / (2.0 * RAMP_DOWN)
}

/// Waypoints along `path` for an agent at speed `v0` heading for `target`, not beyond `stop_at`.
/// This is the one definition of `W_ref`, used at run time and when labelling training data.
pub fn waypoints(
    map: &MapIndex,
    path: &Path,
    v0: f32,
    target: f32,
    stop_at: Option<f32>,
) -> [[f32; 2]; W] {
    let mut out = [[0.0; 2]; W];
    for (wp, s) in out.iter_mut().zip(ramp(v0, target)) {
        let s_k = match stop_at {
            Some(stop) => s.min((stop - 1.0).max(0.0)),
            None => s,
        };
        let (p, _, _) = path.at(map, s_k);
        *wp = [p.x, p.y];
    }
    out
}

/// Distances along the path of the `W` waypoints for an agent at speed `v0` ramping towards
/// `target` (up at [`RAMP_UP`], down at [`RAMP_DOWN`]), one per `W_DT` seconds.
pub fn ramp(v0: f32, target: f32) -> [f32; W] {
    let mut out = [0.0; W];
    let mut v = v0;
    let mut s = 0.0;
    let sub = 4;
    let dt = W_DT / sub as f32;
    for d in out.iter_mut() {
        for _ in 0..sub {
            let dv = target - v;
            let a = if dv >= 0.0 {
                dv.min(RAMP_UP * dt)
            } else {
                dv.max(-RAMP_DOWN * dt)
            };
            let v1 = (v + a).max(0.0);
            s += 0.5 * (v + v1) * dt;
            v = v1;
        }
        *d = s;
    }
    out
}

/// The command the rules give one agent, seeing the command of its leader when the leader was
/// planned before it.
pub fn decide(
    map: &MapIndex,
    me: &AgentState,
    sit: &Situation,
    leader_cmd: Option<&Command>,
) -> Command {
    let v = me.speed;
    let limit = sit.speed_limit;
    let mut target = limit;
    let mut maneuver = Maneuver::Keep;
    let mut path = sit.path;
    let mut stop_at = None;
    if let Some(d) = sit.stop
        && d < (2.0 * stopping_distance(v) + 10.0).max(40.0)
    {
        maneuver = Maneuver::Stop;
        target = 0.0;
        stop_at = Some(d);
    } else if let Some(l) = sit.leader
        && l.gap < (2.0 * v).max(10.0)
        && l.speed < target
    {
        maneuver = if l.speed < 0.5 && l.gap < 8.0 {
            Maneuver::Stop
        } else {
            Maneuver::Yield
        };
        // Stackelberg: the follower sees its leader's command and plans for its target speed.
        let leader_target = leader_cmd
            .filter(|c| c.valid)
            .map_or(l.speed, |c| c.target_speed.min(l.speed + 1.0));
        target = leader_target.min(limit);
        if maneuver == Maneuver::Stop {
            target = 0.0;
            stop_at = Some(l.gap.max(0.0));
        }
    } else if let Some(d) = sit.yield_at
        && d < (2.0 * stopping_distance(v) + 10.0).max(25.0)
    {
        // Crossing traffic goes first: slow down and, when close, stop before the crossing.
        maneuver = if d < 8.0 {
            Maneuver::Stop
        } else {
            Maneuver::Yield
        };
        target = if maneuver == Maneuver::Stop {
            0.0
        } else {
            target.min((2.0 * RAMP_DOWN * d).sqrt())
        };
        stop_at = Some(d + 1.0);
    } else if let Some(wait) = sit.change_wait(map)
        && sit.path.end_of(map, 0) < 40.0
    {
        // The lane change the route needs has no gap yet: wait near the end of the lane, or,
        // swapping lanes with the vehicle beside, drop back behind it and let it change first.
        maneuver = Maneuver::Yield;
        let d = (wait - 2.0).max(0.0);
        target = target.min((2.0 * RAMP_DOWN * d).sqrt()).min(5.0);
        if let Some(p) = sit.swap {
            target = target.min((p.speed - SWAP_SLOWER).max(0.0));
        }
        stop_at = Some(d + 1.0);
    } else if v < 0.85 * target {
        maneuver = Maneuver::Accelerate;
    }
    // The lane change the route needs comes first whenever the target lane has a gap: made while
    // slowing for what is ahead, not after it (a driver that waits at the red light in the wrong
    // lane misses its turn). The speed plan stays.
    if let Some((side, lane)) = sit.change
        && !sit.change_blocked
    {
        maneuver = match side {
            Side::Left => Maneuver::ChangeLeft,
            Side::Right => Maneuver::ChangeRight,
        };
        let target_lane = map.lane(lane);
        let (s, _, _) = target_lane.project(Vector2::new(me.x, me.y));
        path = Path::follow(
            map,
            lane,
            s,
            &me.route[..(me.route_len as usize).min(me.route.len())],
            60.0,
        );
    }
    Command {
        maneuver,
        target_speed: target,
        path,
        waypoints: waypoints(map, &path, v, target, stop_at),
        valid: true,
    }
}

impl CommandPolicy for RulePolicy {
    fn id(&self) -> &str {
        "rules-v1"
    }

    fn choose(
        &mut self,
        ctx: &LevelContext<'_>,
        level: &[u32],
        commands: &mut [Command],
    ) -> Result<(), PolicyError> {
        for &i in level {
            let i = i as usize;
            let sit = &ctx.situations[i];
            let leader_cmd = sit
                .leader
                .filter(|l| ctx.rank[l.agent as usize] < ctx.rank[i])
                .map(|l| commands[l.agent as usize]);
            commands[i] = decide(ctx.map, &ctx.agents[i].state, sit, leader_cmd.as_ref());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::situation::Leader;
    use crate::scene::map::tests::two_lane_road;

    fn me(speed: f32) -> AgentState {
        AgentState {
            lane: 0,
            x: 10.0,
            speed,
            ..AgentState::default()
        }
    }

    fn sit(map: &MapIndex) -> Situation {
        Situation {
            path: Path::follow(map, 0, 10.0, &[2], 100.0),
            leader: None,
            stop: None,
            speed_limit: 13.9,
            change: None,
            change_blocked: false,
            change_leader: None,
            yield_at: None,
            swap: None,
        }
    }

    #[test]
    fn a_free_road_accelerates_to_the_limit_with_spreading_waypoints() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let c = decide(&map, &me(5.0), &sit(&map), None);
        assert_eq!(c.maneuver, Maneuver::Accelerate);
        assert_eq!(c.target_speed, 13.9);
        let d0 = c.waypoints[1][0] - c.waypoints[0][0];
        let d9 = c.waypoints[9][0] - c.waypoints[8][0];
        assert!(d9 > d0, "spacing should grow: {d0} → {d9}");
    }

    #[test]
    fn a_red_light_ahead_stops_before_the_line() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut s = sit(&map);
        s.stop = Some(20.0);
        let c = decide(&map, &me(10.0), &s, None);
        assert_eq!(c.maneuver, Maneuver::Stop);
        assert!(c.waypoints.iter().all(|w| w[0] <= 10.0 + 19.0 + 1e-3));
    }

    #[test]
    fn the_lane_change_the_route_needs_is_made_while_slowing_for_a_red_light() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut s = sit(&map);
        s.stop = Some(30.0);
        s.change = Some((Side::Left, 1));
        let c = decide(&map, &me(10.0), &s, None);
        assert_eq!(c.maneuver, Maneuver::ChangeLeft);
        assert_eq!(c.path.lanes()[0], 1, "the waypoints follow the target lane");
        assert_eq!(
            c.target_speed, 0.0,
            "the speed plan still stops for the light"
        );
        // No gap: it stays in its lane and stops.
        s.change_blocked = true;
        assert_eq!(decide(&map, &me(10.0), &s, None).maneuver, Maneuver::Stop);
    }

    #[test]
    fn of_two_vehicles_swapping_lanes_the_one_behind_drops_back_and_the_other_waits_at_the_end() {
        use crate::planner::situation::tests::{fork_road, run, swapping};
        use hilo_wire::types::SIGNAL_GREEN;
        let map = fork_road();
        let agents = swapping(73.0, 76.0);
        let commands: Vec<Command> = (0..2)
            .map(|i| {
                let s = run(&map, &agents, &[SIGNAL_GREEN], i);
                decide(&map, &agents[i].state, &s, None)
            })
            .collect();
        let (behind, ahead) = (&commands[0], &commands[1]);
        assert_eq!(behind.maneuver, Maneuver::Yield);
        assert_eq!(ahead.maneuver, Maneuver::Yield);
        assert!(
            behind.target_speed <= 5.0 - SWAP_SLOWER + 1e-3,
            "{}",
            behind.target_speed
        );
        // The one behind plans to stop short of where the other one stops.
        let furthest = |c: &Command| c.waypoints.iter().map(|w| w[0]).fold(0.0, f32::max);
        assert!(furthest(behind) < furthest(ahead) - 4.0);
    }

    #[test]
    fn a_follower_takes_its_leaders_commanded_speed() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut s = sit(&map);
        s.leader = Some(Leader {
            agent: 1,
            gap: 12.0,
            speed: 6.0,
        });
        let mut leader = Command::none();
        leader.valid = true;
        leader.target_speed = 4.0;
        let c = decide(&map, &me(10.0), &s, Some(&leader));
        assert_eq!(c.maneuver, Maneuver::Yield);
        assert_eq!(c.target_speed, 4.0);
    }
}
