//! What each agent faces this step, derived once and shared by the command policy and the expert:
//! its path, the leader on it, the nearest stop line with a red light, and whether the route needs
//! a lane change.

use crate::scene::map::MapIndex;
use crate::scene::neighbors::AgentGrid;
use crate::scene::path::Path;
use crate::scene::session::Agent;
use hilo_wire::types::{AgentState, ErrorCode, NONE_U32, SIGNAL_RED, SIGNAL_YELLOW};
use nalgebra::Vector2;

/// Side of a lane change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// To the left lane.
    Left,
    /// To the right lane.
    Right,
}

/// The vehicle ahead on an agent's path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leader {
    /// Index of the leader in the session's agents.
    pub agent: u32,
    /// Bumper-to-bumper gap along the path, m (≥ 0).
    pub gap: f32,
    /// Leader's speed along the path, m/s.
    pub speed: f32,
}

/// One agent's situation.
#[derive(Debug, Clone, Copy)]
pub struct Situation {
    /// The path along the agent's lane and route.
    pub path: Path,
    /// The vehicle ahead, if any within the look-ahead.
    pub leader: Option<Leader>,
    /// Distance to the nearest stop line whose signal says stop, m.
    pub stop: Option<f32>,
    /// Speed limit of the agent's lane, m/s.
    pub speed_limit: f32,
    /// A lane change the route needs: side and the target lane.
    pub change: Option<(Side, u32)>,
}

/// Look-ahead along the path for leaders and signals, m.
pub fn horizon(speed: f32) -> f32 {
    (speed * 4.0 + 25.0).clamp(30.0, 80.0)
}

/// Scratch space reused across agents and steps.
#[derive(Debug, Default)]
pub struct Scratch {
    near: Vec<(f32, u32)>,
}

/// The situation of agent `i`. `agents` are the session's agents of this step, `grid` their spatial
/// hash, `signals` the step's signal states.
pub fn assess(
    map: &MapIndex,
    agents: &[Agent],
    grid: &AgentGrid,
    signals: &[u8],
    i: usize,
    scratch: &mut Scratch,
) -> Situation {
    let me = &agents[i].state;
    let h = horizon(me.speed);
    let route = &me.route[..(me.route_len as usize).min(me.route.len())];
    let path = Path::of_agent(map, me, h + 10.0);
    let lane = map.lane(me.lane);

    // A lane change is needed when the route continues from a neighbour lane, not from this one.
    let mut change = None;
    if let Some(&next) = route.first()
        && next != NONE_U32
        && lane.link_to(next).is_none()
    {
        for (side, mut cur) in [(Side::Left, lane.left), (Side::Right, lane.right)] {
            for _ in 0..3 {
                let Some(c) = cur else { break };
                if map.lane(c).link_to(next).is_some() {
                    let first = match side {
                        Side::Left => lane.left,
                        Side::Right => lane.right,
                    };
                    change = first.map(|f| (side, f));
                    break;
                }
                cur = match side {
                    Side::Left => map.lane(c).left,
                    Side::Right => map.lane(c).right,
                };
            }
            if change.is_some() {
                break;
            }
        }
    }

    // Stop lines: the end of each path lane whose connection to the next path lane is red or amber
    // (amber only when there is room to stop comfortably).
    let mut stop = None;
    let lanes = path.lanes();
    for k in 0..lanes.len() {
        let end = path.end_of(map, k);
        if end > h {
            break;
        }
        let here = map.lane(lanes[k]);
        let link = match lanes.get(k + 1) {
            Some(&n) => here.link_to(n).copied(),
            None => here.succ.first().copied(),
        };
        if let Some(link) = link
            && link.slot != NONE_U32
        {
            let s = signals.get(link.slot as usize).copied().unwrap_or(0);
            let comfortable = me.speed * me.speed / (2.0 * 3.0) < end;
            if s == SIGNAL_RED || (s == SIGNAL_YELLOW && comfortable) {
                stop = Some(end.max(0.0));
                break;
            }
        }
    }

    // Leader: the nearest agent ahead whose footprint overlaps the path's corridor.
    scratch.near.clear();
    let p = Vector2::new(me.x, me.y);
    grid.near(p, h, i as u32, &mut scratch.near);
    let mut leader: Option<Leader> = None;
    for &(_, j) in &scratch.near {
        let other = &agents[j as usize];
        if other.error != ErrorCode::None {
            continue;
        }
        let o: &AgentState = &other.state;
        let Some((s, lat)) = path.locate(map, Vector2::new(o.x, o.y), h, 2.0) else {
            continue;
        };
        if lat.abs() > 0.5 * (me.width + o.width) + 0.2 || s < 0.5 {
            continue;
        }
        let gap = (s - o.length).max(0.0);
        if leader.is_none_or(|l| gap < l.gap) {
            let (_, dir, _) = path.at(map, s);
            let v = o.speed * (dir.x * o.heading.cos() + dir.y * o.heading.sin());
            leader = Some(Leader {
                agent: j,
                gap,
                speed: v.max(0.0),
            });
        }
    }

    Situation {
        path,
        leader,
        stop,
        speed_limit: lane.speed_limit.max(1.0),
        change,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::map::tests::two_lane_road;
    use hilo_wire::types::{AGENT_CONTROLLED, SIGNAL_GREEN};

    fn agent(x: f32, lane: u32, y: f32, speed: f32) -> Agent {
        Agent {
            state: AgentState {
                id: x as u64,
                flags: AGENT_CONTROLLED,
                lane,
                x,
                y,
                speed,
                route_len: 1,
                route: [2, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32],
                ..AgentState::default()
            },
            slot: 0,
            controlled: true,
            error: ErrorCode::None,
        }
    }

    fn grid(agents: &[Agent]) -> AgentGrid {
        let mut g = AgentGrid::default();
        g.rebuild(
            agents
                .iter()
                .map(|a| Some(Vector2::new(a.state.x, a.state.y))),
        );
        g
    }

    #[test]
    fn finds_the_leader_on_the_same_lane_not_the_one_beside() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let agents = [
            agent(10.0, 0, 0.0, 10.0),
            agent(30.0, 0, 0.0, 5.0),
            agent(20.0, 1, 3.2, 5.0),
        ];
        let s = assess(
            &map,
            &agents,
            &grid(&agents),
            &[SIGNAL_GREEN],
            0,
            &mut Scratch::default(),
        );
        let l = s.leader.unwrap();
        assert_eq!(l.agent, 1);
        assert!((l.gap - 15.5).abs() < 0.1, "gap {}", l.gap); // 30 − 10 − 4.5 m length
        assert!(s.stop.is_none());
    }

    #[test]
    fn a_red_signal_puts_a_stop_line_at_the_lane_end() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let agents = [agent(80.0, 0, 0.0, 10.0)];
        let s = assess(
            &map,
            &agents,
            &grid(&agents),
            &[SIGNAL_RED],
            0,
            &mut Scratch::default(),
        );
        assert!((s.stop.unwrap() - 20.0).abs() < 1e-3);
    }

    #[test]
    fn a_route_from_the_neighbour_lane_asks_for_a_change() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        // On lane 1 (left), but the route continues on lane 2, reachable only from lane 0.
        let agents = [agent(10.0, 1, 3.2, 10.0)];
        let s = assess(
            &map,
            &agents,
            &grid(&agents),
            &[SIGNAL_GREEN],
            0,
            &mut Scratch::default(),
        );
        assert_eq!(s.change, Some((Side::Right, 0)));
    }
}
