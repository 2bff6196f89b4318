//! Synthetic scenes on a real map: N agents on the lanes of a SUMO network, each driving along
//! its lane and on through the junctions' internal lanes at a speed its spacing allows, so that
//! the history the daemon keeps is the one of real driving (smooth poses, speeds, yaw rates).
//!
//! The agents do not apply the daemon's controls (the benchmark times the daemon, not the
//! driving): they follow their lanes' centrelines. Signals alternate every 30 s.

use hilo_bridge::map::{LaneRaw, RoadMap};
use hilo_wire::rng::SplitMix64;
use hilo_wire::{AGENT_CONTROLLED, AgentState, NONE_U32, ROUTE_LANES, SIGNAL_GREEN, SIGNAL_RED};

/// Vehicle length and width, m.
const LENGTH: f32 = 5.0;
const WIDTH: f32 = 1.8;
/// Closest spacing between two agents' front bumpers on a lane, m.
const MIN_SPACING: f32 = 7.5;
/// Time gap the agents keep, s: the speed of a lane is (spacing − length) / this.
const TIME_GAP: f32 = 1.2;
/// Steps between two signal phases (30 s at 0.1 s).
const SIGNAL_PERIOD: u64 = 300;

/// One lane's centreline with arc lengths.
#[derive(Debug, Clone)]
struct Lane {
    points: Vec<(f32, f32)>,
    /// Arc length at each point.
    s: Vec<f32>,
    speed_limit: f32,
    internal: bool,
    /// Outgoing connections: (internal lane or NONE, approached lane).
    next: Vec<(u32, u32)>,
}

impl Lane {
    fn length(&self) -> f32 {
        *self.s.last().unwrap_or(&0.0)
    }

    /// Position and heading at arc length `s` (clamped to the lane).
    fn pose(&self, s: f32) -> (f32, f32, f32) {
        let s = s.clamp(0.0, self.length());
        let k = match self.s.iter().position(|&v| v >= s) {
            Some(0) | None => 1.min(self.points.len() - 1),
            Some(k) => k,
        };
        let (a, b) = (self.points[k - 1], self.points[k]);
        let seg = self.s[k] - self.s[k - 1];
        let t = if seg > 0.0 {
            (s - self.s[k - 1]) / seg
        } else {
            0.0
        };
        let heading = (b.1 - a.1).atan2(b.0 - a.0);
        (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1), heading)
    }
}

#[derive(Debug, Clone)]
struct Agent {
    id: u64,
    lane: u32,
    s: f32,
    speed: f32,
    /// Lanes ahead, in the protocol's order (internal lane, then the approached one).
    route: Vec<u32>,
    /// Last pose sent (for the yaw rate).
    heading: f32,
    yaw_rate: f32,
}

/// N agents driving on a map, one step at a time.
#[derive(Debug, Clone)]
pub struct SyntheticScene {
    lanes: Vec<Lane>,
    agents: Vec<Agent>,
    dt: f32,
    rng: SplitMix64,
    step: u64,
    signal_slots: u32,
}

/// A scene cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The map has too few lane metres for the agents.
    #[error(
        "{agents} agents do not fit on the map's {metres:.0} m of lanes at {MIN_SPACING} m spacing"
    )]
    TooMany {
        /// Agents asked for.
        agents: usize,
        /// Lane metres available.
        metres: f32,
    },
}

impl SyntheticScene {
    /// Places `agents` agents on the map's normal lanes (not inside junctions), spread evenly by
    /// lane length, the lanes visited in an order drawn from `seed`.
    pub fn new(
        lanes_raw: &[LaneRaw],
        map: &RoadMap,
        agents: usize,
        dt: f32,
        seed: u64,
    ) -> Result<Self, SceneError> {
        let mut lanes: Vec<Option<Lane>> = vec![None; map.names.len()];
        for l in lanes_raw {
            let Some(&i) = map.index.get(&l.id) else {
                continue;
            };
            let points: Vec<(f32, f32)> =
                l.shape.iter().map(|&(x, y)| (x as f32, y as f32)).collect();
            if points.len() < 2 {
                continue;
            }
            let mut s = vec![0.0f32];
            for w in points.windows(2) {
                let d = ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt();
                s.push(s.last().unwrap() + d);
            }
            let idx = |id: &str| map.index.get(id).copied().unwrap_or(NONE_U32);
            let next = l
                .links
                .iter()
                .filter(|k| idx(&k.to) != NONE_U32)
                .map(|k| (idx(&k.via), idx(&k.to)))
                .collect();
            lanes[i as usize] = Some(Lane {
                points,
                s,
                speed_limit: l.speed_limit as f32,
                internal: l.id.starts_with(':'),
                next,
            });
        }
        let lanes: Vec<Lane> = lanes
            .into_iter()
            .map(|l| {
                l.unwrap_or(Lane {
                    points: vec![(0.0, 0.0), (0.0, 0.0)],
                    s: vec![0.0, 0.0],
                    speed_limit: 0.0,
                    internal: true,
                    next: Vec::new(),
                })
            })
            .collect();
        let mut scene = Self {
            lanes,
            agents: Vec::with_capacity(agents),
            dt,
            rng: SplitMix64::new(seed ^ 0x9E37_79B9_7F4A_7C15),
            step: 0,
            signal_slots: map.slots.total(),
        };
        scene.place(agents)?;
        Ok(scene)
    }

    fn place(&mut self, n: usize) -> Result<(), SceneError> {
        let mut order: Vec<u32> = (0..self.lanes.len() as u32)
            .filter(|&i| {
                let l = &self.lanes[i as usize];
                !l.internal && l.length() > LENGTH + 2.0
            })
            .collect();
        for i in (1..order.len()).rev() {
            let j = (self.rng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        let metres: f32 = order
            .iter()
            .map(|&i| self.lanes[i as usize].length() - LENGTH)
            .sum();
        if n == 0 {
            return Ok(());
        }
        let spacing = metres / n as f32;
        if spacing < MIN_SPACING {
            return Err(SceneError::TooMany { agents: n, metres });
        }
        let speed_of_spacing = ((spacing - LENGTH) / TIME_GAP).max(1.0);
        // Walk the lanes, dropping an agent every `spacing` metres of lane.
        let mut carry = spacing * 0.5;
        'lanes: for &lane in &order {
            let length = self.lanes[lane as usize].length();
            let mut s = LENGTH + carry;
            while s <= length {
                let limit = self.lanes[lane as usize].speed_limit;
                let speed = speed_of_spacing.min(0.9 * limit).max(1.0);
                let (_, _, heading) = self.lanes[lane as usize].pose(s);
                let id = self.agents.len() as u64 + 1;
                let mut a = Agent {
                    id,
                    lane,
                    s,
                    speed,
                    route: Vec::new(),
                    heading,
                    yaw_rate: 0.0,
                };
                self.extend_route(&mut a);
                self.agents.push(a);
                if self.agents.len() == n {
                    break 'lanes;
                }
                s += spacing;
            }
            carry = s - length;
        }
        Ok(())
    }

    /// Fills the route ahead up to [`ROUTE_LANES`] entries, drawing a connection at each lane end.
    fn extend_route(&mut self, a: &mut Agent) {
        let mut last = a.route.last().copied().unwrap_or(a.lane);
        while a.route.len() + 2 <= ROUTE_LANES {
            let choices = self.lanes[last as usize].next.len();
            if choices == 0 {
                break;
            }
            let k = (self.rng.next_u64() % choices as u64) as usize;
            let (via, to) = self.lanes[last as usize].next[k];
            if via != NONE_U32 {
                a.route.push(via);
            }
            a.route.push(to);
            last = to;
        }
    }

    /// Number of agents.
    pub fn len(&self) -> usize {
        self.agents.len()
    }

    /// Whether there are no agents.
    pub fn is_empty(&self) -> bool {
        self.agents.is_empty()
    }

    /// Signal slots of the map.
    pub fn signal_slots(&self) -> u32 {
        self.signal_slots
    }

    /// This step's signal states: even and odd slots alternate between green and red.
    pub fn signals(&self, out: &mut Vec<u8>) {
        out.clear();
        let phase = (self.step / SIGNAL_PERIOD) % 2;
        out.extend((0..self.signal_slots as u64).map(|k| {
            if k % 2 == phase {
                SIGNAL_GREEN
            } else {
                SIGNAL_RED
            }
        }));
    }

    /// Writes agent `i`'s state as the bridge would send it.
    pub fn state(&self, i: usize) -> AgentState {
        let a = &self.agents[i];
        let lane = &self.lanes[a.lane as usize];
        let (x, y, heading) = lane.pose(a.s);
        let mut route = [NONE_U32; ROUTE_LANES];
        for (r, &l) in route.iter_mut().zip(&a.route) {
            *r = l;
        }
        AgentState {
            id: a.id,
            flags: AGENT_CONTROLLED,
            lane: a.lane,
            x,
            y,
            heading,
            speed: a.speed,
            accel: 0.0,
            yaw_rate: a.yaw_rate,
            length: LENGTH,
            width: WIDTH,
            lane_pos: a.s,
            route_len: a.route.len().min(ROUTE_LANES) as u32,
            route,
        }
    }

    /// Moves every agent on by one step along its lanes.
    pub fn advance(&mut self) {
        self.step += 1;
        let mut agents = std::mem::take(&mut self.agents);
        for a in &mut agents {
            a.s += a.speed * self.dt;
            while a.s > self.lanes[a.lane as usize].length() {
                if a.route.is_empty() {
                    // A dead end: back to the start of the lane (a jump the daemon sees as one).
                    a.s = LENGTH;
                    break;
                }
                a.s -= self.lanes[a.lane as usize].length();
                a.lane = a.route.remove(0);
            }
            self.extend_route(a);
            let (_, _, heading) = self.lanes[a.lane as usize].pose(a.s);
            let mut d = heading - a.heading;
            while d > std::f32::consts::PI {
                d -= 2.0 * std::f32::consts::PI;
            }
            while d < -std::f32::consts::PI {
                d += 2.0 * std::f32::consts::PI;
            }
            a.yaw_rate = d / self.dt;
            a.heading = heading;
        }
        self.agents = agents;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hilo_bridge::map::LaneLink;

    fn lane(id: &str, from: (f64, f64), to: (f64, f64), links: &[(&str, &str)]) -> LaneRaw {
        let length = ((to.0 - from.0).powi(2) + (to.1 - from.1).powi(2)).sqrt();
        LaneRaw {
            id: id.into(),
            edge: id.trim_end_matches("_0").into(),
            speed_limit: 13.9,
            width: 3.2,
            length,
            shape: vec![from, to],
            links: links
                .iter()
                .map(|&(to, via)| LaneLink {
                    to: to.into(),
                    via: via.into(),
                    priority: true,
                    yields_to: Vec::new(),
                })
                .collect(),
            internal_foes: Vec::new(),
        }
    }

    /// A square loop of four 100 m lanes joined by short internal lanes.
    fn square() -> Vec<LaneRaw> {
        vec![
            lane("a_0", (0.0, 0.0), (100.0, 0.0), &[("b_0", ":j1_0_0")]),
            lane(":j1_0_0", (100.0, 0.0), (102.0, 2.0), &[("b_0", "")]),
            lane("b_0", (102.0, 2.0), (102.0, 102.0), &[("c_0", ":j2_0_0")]),
            lane(":j2_0_0", (102.0, 102.0), (100.0, 104.0), &[("c_0", "")]),
            lane("c_0", (100.0, 104.0), (0.0, 104.0), &[("d_0", ":j3_0_0")]),
            lane(":j3_0_0", (0.0, 104.0), (-2.0, 102.0), &[("d_0", "")]),
            lane("d_0", (-2.0, 102.0), (-2.0, 2.0), &[("a_0", ":j4_0_0")]),
            lane(":j4_0_0", (-2.0, 2.0), (0.0, 0.0), &[("a_0", "")]),
        ]
    }

    #[test]
    fn agents_are_spread_on_normal_lanes_and_drive_on_through_junctions() {
        let raw = square();
        let map = RoadMap::build(&raw, &[]).unwrap();
        let mut scene = SyntheticScene::new(&raw, &map, 20, 0.1, 7).unwrap();
        assert_eq!(scene.len(), 20);
        let first: Vec<AgentState> = (0..20).map(|i| scene.state(i)).collect();
        for a in &first {
            assert!(!map.internal[a.lane as usize], "placed inside a junction");
            assert!(a.route_len >= 2, "a route ahead");
            assert!(a.speed >= 1.0 && a.speed <= 13.9);
        }
        // 200 steps at ≥ 1 m/s: every agent has left its first lane, and moved smoothly.
        let mut prev = first.clone();
        for _ in 0..200 {
            scene.advance();
            for (i, p) in prev.iter_mut().enumerate() {
                let a = scene.state(i);
                let d = ((a.x - p.x).powi(2) + (a.y - p.y).powi(2)).sqrt();
                assert!((d - a.speed * 0.1).abs() < 0.5, "a jump of {d} m");
                *p = a;
            }
        }
        assert!(first.iter().zip(&prev).any(|(a, b)| a.lane != b.lane));
    }

    #[test]
    fn too_many_agents_for_the_map_is_a_clear_error() {
        let raw = square();
        let map = RoadMap::build(&raw, &[]).unwrap();
        let e = SyntheticScene::new(&raw, &map, 1000, 0.1, 1).unwrap_err();
        assert!(e.to_string().contains("do not fit"), "{e}");
    }

    #[test]
    fn the_same_seed_gives_the_same_scene() {
        let raw = square();
        let map = RoadMap::build(&raw, &[]).unwrap();
        let a = SyntheticScene::new(&raw, &map, 10, 0.1, 3).unwrap();
        let b = SyntheticScene::new(&raw, &map, 10, 0.1, 3).unwrap();
        for i in 0..10 {
            assert_eq!(a.state(i), b.state(i));
        }
    }
}
