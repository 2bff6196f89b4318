//! What each agent faces this step, derived once and shared by the command policy and the expert:
//! its path, the leader on it, the nearest stop line with a red light, and whether the route needs
//! a lane change.

use super::junction::{self, Approach, Party, Verdict, Ways};
use crate::scene::map::{Lane, MapIndex};
use crate::scene::neighbors::AgentGrid;
use crate::scene::path::{Path, Samples};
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
    /// Speed limit of the agent's lane, lowered for the curves ahead, m/s.
    pub speed_limit: f32,
    /// A lane change the route needs: side and the target lane.
    pub change: Option<(Side, u32)>,
    /// The needed lane change has no gap in the target lane now.
    pub change_blocked: bool,
    /// The vehicle ahead on the target lane of the needed lane change.
    pub change_leader: Option<Leader>,
    /// Distance to a point where the agent must wait to give way to crossing traffic, m.
    pub yield_at: Option<f32>,
    /// A vehicle beside that blocks the needed lane change, needs this agent's lane in turn, and
    /// goes first: the agent drops back behind it (see [`Situation::change_wait`]).
    pub swap: Option<SwapPartner>,
}

/// The vehicle an agent swaps lanes with and lets go first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SwapPartner {
    /// Index of the partner in the session's agents.
    pub agent: u32,
    /// Its speed, m/s.
    pub speed: f32,
    /// Its length, m.
    pub length: f32,
}

/// Room left in front of a vehicle that lets its swap partner go first, beyond the partner's
/// length: more than the standstill gap a lane change needs, m.
pub const SWAP_ROOM: f32 = 4.0;
/// Fronts closer than this along the lane are side by side: the higher id lets the other go, m.
const SWAP_TIE: f32 = 1.0;

impl Situation {
    /// The situation of a context agent: its path and nothing assessed along it.
    pub fn on_path(path: Path, speed_limit: f32) -> Self {
        Self {
            path,
            speed_limit: speed_limit.max(1.0),
            ..Self::none()
        }
    }

    /// The situation of a refused agent.
    pub fn none() -> Self {
        Self {
            path: Path::on(0, 0.0),
            leader: None,
            stop: None,
            speed_limit: 1.0,
            change: None,
            change_blocked: false,
            change_leader: None,
            yield_at: None,
            swap: None,
        }
    }

    /// Where along the path the agent waits for the needed lane change while it has no gap, m:
    /// the end of its lane; behind a swap partner, that partner's length and [`SWAP_ROOM`] short
    /// of it, so that the partner has a gap to change into in front of it.
    pub fn change_wait(&self, map: &MapIndex) -> Option<f32> {
        if self.change.is_none() || !self.change_blocked {
            return None;
        }
        let end = self.path.end_of(map, 0);
        Some(match self.swap {
            Some(p) => (end - p.length - SWAP_ROOM).max(0.0),
            None => end,
        })
    }
}

/// Least look-ahead for stop lines, whatever the speed (a stop line that comes and goes with the
/// speed makes a driver brake and accelerate by turns), m.
pub const STOP_HORIZON: f32 = 50.0;

/// Look-ahead along the path for leaders and signals, m.
pub fn horizon(speed: f32) -> f32 {
    (speed * 4.0 + 25.0).clamp(30.0, 80.0)
}

/// Scratch space reused across agents and steps.
#[derive(Debug, Default)]
pub struct Scratch {
    near: Vec<(f32, u32)>,
}

/// Every agent's path and its samples: the first pass, so that the second can look at where the
/// others are going. Refused agents get a placeholder.
#[derive(Debug, Default)]
pub struct Tracks {
    /// Path per agent.
    pub paths: Vec<Path>,
    /// Samples of each path over the agent's look-ahead.
    pub samples: Vec<Samples>,
    /// Each path's ways through its next two junctions, under this step's signals (maps with
    /// junction logic only).
    pub ways: Vec<Ways>,
    /// Agents refused for a lane the map does not have near them: where they are is known (the
    /// simulator drives them), so they stand in the way of others like any vehicle.
    pub unplaced: Vec<u32>,
}

impl Tracks {
    /// Recomputes the tracks of `agents` under this step's `signals`; `wait_points`: whether
    /// connections that wait inside a junction give way there (the expert's judgement) or at
    /// their stop line (the caution kept under a learned driver).
    pub fn build(&mut self, map: &MapIndex, agents: &[Agent], signals: &[u8], wait_points: bool) {
        self.paths.clear();
        self.samples.clear();
        self.ways.clear();
        self.unplaced.clear();
        for (i, a) in agents.iter().enumerate() {
            if a.error == ErrorCode::UnknownLane {
                self.unplaced.push(i as u32);
            }
            let (path, h) = if a.error == ErrorCode::None {
                let h = (horizon(a.state.speed) + 10.0).max(STOP_HORIZON + 10.0);
                (Path::of_agent(map, &a.state, h), h)
            } else {
                (Path::on(0, 0.0), 0.0)
            };
            self.ways
                .push(if a.error == ErrorCode::None && map.has_junction_logic() {
                    Ways::of(map, &path, signals, wait_points)
                } else {
                    Ways::default()
                });
            self.paths.push(path);
            self.samples.push(Samples::of(map, &path, h));
        }
    }
}

/// What [`assess`] looks at: one session's step.
pub struct Scene<'a> {
    /// The map.
    pub map: &'a MapIndex,
    /// Agents of the step.
    pub agents: &'a [Agent],
    /// Their tracks.
    pub tracks: &'a Tracks,
    /// Their spatial hash.
    pub grid: &'a AgentGrid,
    /// Signal states.
    pub signals: &'a [u8],
}

/// Whether the agent is inside a junction, and whether its way into (or through) the next
/// junction has priority: a green `G`, or an unsignalled priority link.
fn junction_priority(map: &MapIndex, path: &Path, signals: &[u8]) -> (bool, bool) {
    let lanes = path.lanes();
    let inside = map.lane(lanes[0]).internal;
    for k in 0..lanes.len().saturating_sub(1) {
        let here = map.lane(lanes[k]);
        if here.internal || !map.lane(lanes[k + 1]).internal {
            continue;
        }
        let Some(link) = here.link_to(lanes[k + 1]) else {
            break;
        };
        let priority = if link.slot != NONE_U32 {
            signals.get(link.slot as usize).copied() == Some(hilo_wire::types::SIGNAL_GREEN)
        } else {
            link.priority
        };
        return (inside, priority);
    }
    (inside, true)
}

/// Lateral acceleration allowed in curves, m/s².
const CURVE_LATERAL_ACCEL: f32 = 3.0;
/// Deceleration assumed to slow down for a curve ahead, m/s².
const CURVE_DECEL: f32 = 2.0;

/// Radius within which vehicles approaching a conflicting connection are looked for, m.
const JUNCTION_RADIUS: f32 = 70.0;

/// Sine of the angle to our heading beyond which another vehicle may stand across our path.
const ACROSS_SIN: f32 = 0.2;

/// Look-ahead for crossing conflicts, m.
const CONFLICT_HORIZON: f32 = 40.0;

/// The situation of agent `i` of `scene`.
pub fn assess(scene: &Scene<'_>, i: usize, scratch: &mut Scratch) -> Situation {
    let me = Me::of(scene, i);
    let route = &me.state.route[..(me.state.route_len as usize).min(me.state.route.len())];
    let change = lane_change_for(scene.map, me.lane, route);
    let stop = red_stop_line(scene, &me);

    // Leader: the nearest agent ahead whose footprint overlaps the path's corridor. Crossing
    // traffic: the first point where another path crosses ours, and who goes first there.
    scratch.near.clear();
    // Vehicles arriving at a conflicting connection are looked for further out than leaders.
    let radius = if me.ways.first.is_some_and(|a| !a.inside())
        || me.ways.then.is_some_and(|a| a.entry < JUNCTION_RADIUS)
    {
        me.horizon.max(JUNCTION_RADIUS)
    } else {
        me.horizon
    };
    scene
        .grid
        .near(me.position, radius, i as u32, &mut scratch.near);
    let mut leader: Option<Leader> = None;
    let mut yield_at: Option<f32> = None;
    for &(dist, j) in &scratch.near {
        if scene.agents[j as usize].error != ErrorCode::None {
            continue;
        }
        match me.meets(scene, j as usize, dist) {
            Meeting::Ahead(gap) => {
                if leader.is_none_or(|l| gap < l.gap) {
                    leader = Some(me.leader(scene, j, gap));
                }
            }
            Meeting::GiveWayAt(at) => {
                if yield_at.is_none_or(|y| at < y) {
                    yield_at = Some(at);
                }
            }
            Meeting::Nothing => {}
        }
    }
    // Vehicles the map could not place are not in the grid, but they are there: one in our
    // corridor is a leader.
    for &j in &scene.tracks.unplaced {
        let o = &scene.agents[j as usize].state;
        if (Vector2::new(o.x, o.y) - me.position).norm() > radius {
            continue;
        }
        if let Some(gap) = me.gap_to(o, me.corridor(o))
            && leader.is_none_or(|l| gap < l.gap)
        {
            leader = Some(me.leader(scene, j, gap));
        }
    }
    // A U-turn is driven wide, off the path it is drawn as, across the lane beside its way out:
    // it is not begun, nor driven on, while a vehicle is within a car's length past its way out,
    // standing or moving off.
    if let (Some(a), Some(l)) = (me.ways.first, leader)
        && a.turnaround
        && l.gap < a.exit + me.state.length
    {
        let at = a.entry.max(0.0);
        yield_at = Some(yield_at.map_or(at, |y| y.min(at)));
    }
    let (change_blocked, change_leader, swap) = match change {
        Some((_, target)) => gap_beside(scene, &me, target, &scratch.near),
        None => (false, None, None),
    };
    Situation {
        path: me.path,
        leader,
        stop,
        speed_limit: me
            .lane
            .speed_limit
            .min(me.samples.curve_speed(CURVE_LATERAL_ACCEL, CURVE_DECEL))
            .max(1.0),
        change,
        change_blocked,
        change_leader,
        yield_at,
        swap,
    }
}

/// The agent being assessed, with what every look at another agent needs.
struct Me<'a> {
    state: &'a AgentState,
    id: u64,
    position: Vector2<f32>,
    /// Look-ahead along the path for leaders and signals, m.
    horizon: f32,
    path: Path,
    samples: &'a Samples,
    lane: &'a Lane,
    ways: Ways,
    /// Inside a junction now.
    inside: bool,
    /// Its way into (or through) the next junction has priority.
    priority: bool,
    /// Inside a junction, or its path goes through one.
    near_junction: bool,
    /// Its own offset from its path (+ = left), m: off its lane's centre, changing lanes or
    /// swinging wide.
    offset: f32,
}

/// How far ahead the line a vehicle drives on beside its path, at its own offset, is searched
/// for leaders as well as its path, m.
const OFFSET_AHEAD: f32 = 20.0;

/// What another agent is to the one assessed.
enum Meeting {
    /// On its path, this far ahead (bumper to bumper), m.
    Ahead(f32),
    /// It must give way to the other, waiting this far along its path, m.
    GiveWayAt(f32),
    /// Neither: beside, behind, or a conflict it goes first at.
    Nothing,
}

impl<'a> Me<'a> {
    fn of(scene: &Scene<'a>, i: usize) -> Self {
        let state = &scene.agents[i].state;
        let path = scene.tracks.paths[i];
        let (inside, priority) = junction_priority(scene.map, &path, scene.signals);
        Self {
            state,
            id: state.id,
            position: Vector2::new(state.x, state.y),
            horizon: horizon(state.speed),
            path,
            samples: &scene.tracks.samples[i],
            lane: scene.map.lane(state.lane),
            ways: scene.tracks.ways[i],
            inside,
            priority,
            near_junction: inside || path.lanes().iter().any(|&l| scene.map.lane(l).internal),
            offset: scene.tracks.samples[i]
                .offset_of(Vector2::new(state.x, state.y))
                .1,
        }
    }

    /// Where `p` lies along our path when it is within `corridor` of the path, or, up to
    /// [`OFFSET_AHEAD`], of the line we drive on beside it at our own offset: a vehicle off its
    /// lane's centre drives into what is ahead of it there.
    fn in_corridor(&self, p: Vector2<f32>, corridor: f32) -> Option<f32> {
        let (s, lat) = self
            .samples
            .locate_within(p, corridor + self.offset.abs())?;
        let on_path = lat.abs() <= corridor;
        let beside = s <= OFFSET_AHEAD && (lat - self.offset).abs() <= corridor;
        (on_path || beside).then_some(s)
    }

    /// Agent `j`, `gap` ahead on our path, as a leader: its speed along the path there.
    fn leader(&self, scene: &Scene<'_>, j: u32, gap: f32) -> Leader {
        let o = &scene.agents[j as usize].state;
        let (_, dir, _) = self.path.at(scene.map, gap);
        let v = o.speed * (dir.x * o.heading.cos() + dir.y * o.heading.sin());
        Leader {
            agent: j,
            gap,
            speed: v.max(0.0),
        }
    }

    /// The half-width around our path within which `o` is in the way.
    fn corridor(&self, o: &AgentState) -> f32 {
        0.5 * (self.state.width + o.width) + 0.2
    }

    /// What agent `j`, `dist` away, is to this one.
    fn meets(&self, scene: &Scene<'_>, j: usize, dist: f32) -> Meeting {
        let me = self.state;
        let o = &scene.agents[j].state;
        let front = Vector2::new(o.x, o.y);
        let corridor = self.corridor(o);
        // Two paths closer than this cross.
        let clearance = 0.5 * (me.width + o.width) + 0.3;
        if let Some(gap) = self.gap_to(o, corridor) {
            return Meeting::Ahead(gap);
        }
        if self.samples.locate_within(front, corridor).is_some() {
            return Meeting::Nothing; // behind us on our path: a follower
        }
        let theirs = &scene.tracks.ways[j];
        let at = match (self.ways.first, theirs.first) {
            (Some(_), Some(_)) => Ways::conflict(scene.map, &self.ways, theirs)
                .and_then(|(ma, oa)| self.junction_wait(scene, j, ma, oa, clearance)),
            // No way through a junction: no conflict there.
            (Some(_), None) => None,
            _ if !self.near_junction || dist > CONFLICT_HORIZON => None,
            _ => self.crossing_wait(scene, j, clearance),
        };
        at.map_or(Meeting::Nothing, Meeting::GiveWayAt)
    }

    /// The gap along our path to `o` when its footprint is in our corridor: either end of it,
    /// or, across the path at a junction, its middle or a corner.
    fn gap_to(&self, o: &AgentState, corridor: f32) -> Option<f32> {
        let me = self.state;
        let mine = self.samples;
        // Its footprint's front and rear: either inside our corridor makes it a leader.
        let front = Vector2::new(o.x, o.y);
        let rear = front - Vector2::new(o.heading.cos(), o.heading.sin()) * o.length;
        let on_front = self.in_corridor(front, corridor).filter(|&s| s >= 0.5);
        let on_rear = self.in_corridor(rear, corridor).filter(|&s| s >= 0.0);
        let gap = match (on_front, on_rear) {
            // Whichever end is nearer: the rear of a vehicle going our way, the front of one
            // coming towards us.
            (Some(sf), Some(sr)) => Some(sf.min(sr)),
            (None, Some(sr)) => Some(sr),
            (Some(sf), None) => Some((sf - o.length).max(0.0)),
            (None, None) => None,
        };
        // Across the path (at a junction), its middle or a corner may stand in the way while its
        // front and rear are beside it: the nearest such point in the corridor is where it starts.
        // Only a vehicle at an angle to us can stand so (not one beside us in a lane of its own).
        gap.or_else(|| {
            if (o.heading - me.heading).sin().abs() <= ACROSS_SIN {
                return None;
            }
            let side = Vector2::new(-o.heading.sin(), o.heading.cos()) * (0.5 * o.width);
            let corners = [front + side, front - side, rear + side, rear - side]
                .into_iter()
                .filter_map(|c| mine.locate_within(c, 0.5 * me.width + 0.2));
            mine.locate_within(0.5 * (front + rear), corridor)
                .into_iter()
                .chain(corners)
                .map(|(s, _)| s)
                .filter(|&s| s >= 0.5)
                .min_by(f32::total_cmp)
        })
    }

    /// Where to wait for agent `j` by the network's junction logic, both having a way through a
    /// junction (`ma`, ours; `oa`, its).
    fn junction_wait(
        &self,
        scene: &Scene<'_>,
        j: usize,
        ma: Approach,
        oa: Approach,
        clearance: f32,
    ) -> Option<f32> {
        let me = self.state;
        let o = &scene.agents[j].state;
        let theirs = &scene.tracks.samples[j];
        // A U-turn sweeps the lane beside its way out: a way that runs beside it there comes
        // near it.
        let clearance = if ma.turnaround || oa.turnaround {
            clearance + junction::TURNAROUND_SWEEP
        } else {
            clearance
        };
        let me_party = Party {
            approach: ma,
            speed: me.speed,
            length: me.length,
            id: me.id,
        };
        let other = Party {
            approach: oa,
            speed: o.speed,
            length: o.length,
            id: o.id,
        };
        // A vehicle driving inside the junction on a conflicting way whose way ahead no
        // longer comes near ours has passed the point where they cross: it holds nobody up.
        if oa.inside()
            && !ma.inside()
            && o.speed >= junction::STANDING
            && scene.map.lane(ma.lane).foe(oa.lane).is_some()
            && self.samples.crossing(theirs, clearance).is_none()
        {
            return None;
        }
        // Where to wait short of the point where the other's way crosses ours, if it is ahead.
        let short_of_crossing = || {
            self.samples
                .crossing(theirs, clearance)
                .filter(|&(s_me, _)| s_me >= 0.0)
                .map(|(s_me, _)| (s_me - 0.5 * o.width - 1.0).max(0.0))
        };
        match junction::judge(scene.map, &me_party, &other, self.lane.speed_limit) {
            // At a wait point inside the junction: before the other's way, which the end of the
            // first internal lane may already touch.
            Verdict::GiveWay if ma.waits_inside => {
                Some(short_of_crossing().map_or(ma.entry, |c| c.min(ma.entry)))
            }
            Verdict::GiveWay => Some(ma.entry),
            // Wait before the crossing point; ways that only merge are sorted out by following
            // whoever gets ahead.
            Verdict::GiveWayInside => short_of_crossing(),
            Verdict::Go | Verdict::NoConflict => None,
        }
    }

    /// Where to wait for agent `j` whose path crosses ours near a junction the map has no
    /// junction logic for: who is committed, inside, on the priority way, or first there goes
    /// first.
    fn crossing_wait(&self, scene: &Scene<'_>, j: usize, clearance: f32) -> Option<f32> {
        let me = self.state;
        let o = &scene.agents[j].state;
        let theirs = &scene.tracks.samples[j];
        // Followers on our own path are not conflicts.
        let beside = 0.5 * (me.width + o.width);
        if theirs
            .locate_within(self.position, beside)
            .is_some_and(|(_, lat)| lat.abs() < beside)
        {
            return None;
        }
        let hb = (o.speed * 4.0 + 10.0).clamp(10.0, CONFLICT_HORIZON);
        let (s_me, s_o) = self.samples.crossing(theirs, clearance)?;
        if !(1.0..=CONFLICT_HORIZON).contains(&s_me) || s_o > hb {
            return None; // already side by side at the crossing: too late to yield, braking does not help
        }
        let t_me = s_me / me.speed.max(1.0);
        let t_o = s_o / o.speed.max(1.0);
        if t_me > 6.0 {
            return None;
        }
        let (o_inside, o_priority) =
            junction_priority(scene.map, &scene.tracks.paths[j], scene.signals);
        let o_committed = s_o < o.length + 1.0 || (o_inside && !self.inside);
        let give_way = if o_committed {
            true
        } else if self.inside && !o_inside {
            false
        } else if o_priority != self.priority {
            o_priority
        } else if (t_me - t_o).abs() > 0.5 {
            t_o < t_me
        } else {
            o.id < self.id
        };
        give_way.then(|| (s_me - 0.5 * o.width - 2.0).max(0.0))
    }
}

/// A lane change the route needs: when it continues from a neighbour lane (up to three over),
/// not from this one, the side and the first lane over.
fn lane_change_for(map: &MapIndex, lane: &Lane, route: &[u32]) -> Option<(Side, u32)> {
    let &next = route.first()?;
    if next == NONE_U32 || lane.link_to(next).is_some() {
        return None;
    }
    for side in [Side::Left, Side::Right] {
        let over = |l: &Lane| match side {
            Side::Left => l.left,
            Side::Right => l.right,
        };
        let mut cur = over(lane);
        for _ in 0..3 {
            let Some(c) = cur else { break };
            if map.lane(c).link_to(next).is_some() {
                return over(lane).map(|f| (side, f));
            }
            cur = over(map.lane(c));
        }
    }
    None
}

/// The nearest stop line ahead whose signal says stop: the end of a path lane whose connection
/// to the next path lane is red, or amber with room to stop comfortably.
fn red_stop_line(scene: &Scene<'_>, me: &Me<'_>) -> Option<f32> {
    let map = scene.map;
    let lanes = me.path.lanes();
    for k in 0..lanes.len() {
        let end = me.path.end_of(map, k);
        if end > me.horizon.max(STOP_HORIZON) {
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
            let s = scene.signals.get(link.slot as usize).copied().unwrap_or(0);
            if s == SIGNAL_RED
                || (s == SIGNAL_YELLOW && junction::stops_for_amber(me.state.speed, end))
            {
                return Some(end.max(0.0));
            }
        }
    }
    None
}

/// Whether a needed lane change to `target` waits for a gap beside — room ahead and behind on
/// the target lane for the two speeds (a closing speed needs the distance to brake it away) —
/// and the nearest vehicle ahead there, a leader too while the change is made.
fn gap_beside(
    scene: &Scene<'_>,
    me: &Me<'_>,
    target: u32,
    near: &[(f32, u32)],
) -> (bool, Option<Leader>, Option<SwapPartner>) {
    let t = scene.map.lane(target);
    let (s_me, _, _) = t.project(me.position);
    let mut blocked = false;
    let mut leader: Option<Leader> = None;
    let mut swap: Option<SwapPartner> = None;
    for &(_, j) in near {
        let o = &scene.agents[j as usize].state;
        if scene.agents[j as usize].error != ErrorCode::None {
            continue;
        }
        let (s_o, lat, _) = t.project(Vector2::new(o.x, o.y));
        // Beside the lane, a vehicle may still be about to drive onto it from behind its start
        // (out of a junction): it comes up from that far back.
        let s_o = if lat.abs() <= 0.5 * t.width + 0.5 * o.width {
            s_o
        } else if let Some(d) = to_start_of(scene, j as usize, target) {
            -d
        } else {
            continue;
        };
        let blocks = if s_o >= s_me {
            let ahead = (s_o - o.length - s_me).max(0.0);
            if leader.is_none_or(|l| ahead < l.gap) {
                leader = Some(Leader {
                    agent: j,
                    gap: ahead,
                    speed: o.speed,
                });
            }
            ahead < change_gap(me.state.speed, o.speed)
        } else {
            let behind = s_me - me.state.length - s_o;
            behind < change_gap(o.speed, me.state.speed)
        };
        blocked |= blocks;
        // Two vehicles that each need the other's lane block each other for good unless one
        // lets the other go first: the one further back, or, side by side, the higher id.
        let goes_first = s_o > s_me + SWAP_TIE || ((s_o - s_me).abs() <= SWAP_TIE && o.id < me.id);
        if blocks && goes_first && needs_lane(scene, o, me.state.lane) {
            swap = Some(SwapPartner {
                agent: j,
                speed: o.speed,
                length: o.length,
            });
        }
    }
    (blocked, leader, swap)
}

/// Whether the route of `o` needs a lane change onto `lane`.
fn needs_lane(scene: &Scene<'_>, o: &AgentState, lane: u32) -> bool {
    let route = &o.route[..(o.route_len as usize).min(o.route.len())];
    lane_change_for(scene.map, scene.map.lane(o.lane), route).is_some_and(|(_, l)| l == lane)
}

/// How far agent `j` has to go along its path to the start of `lane`, if its path leads onto it
/// from another lane, m.
fn to_start_of(scene: &Scene<'_>, j: usize, lane: u32) -> Option<f32> {
    let path = &scene.tracks.paths[j];
    let k = path.lanes().iter().position(|&l| l == lane)?;
    (k > 0).then(|| path.end_of(scene.map, k - 1))
}

/// Gap a lane change needs between a follower at `v_back` and a leader at `v_front`, m: a
/// standstill gap, half a second of the follower's travel, and the distance to brake away a
/// closing speed comfortably.
pub fn change_gap(v_back: f32, v_front: f32) -> f32 {
    let closing = (v_back * v_back - v_front * v_front).max(0.0) / (2.0 * CHANGE_DECEL);
    CHANGE_STANDSTILL + 0.5 * v_back + closing
}

/// Standstill gap of a lane change, m.
const CHANGE_STANDSTILL: f32 = 2.5;
/// Deceleration a lane change may ask of either vehicle, m/s².
const CHANGE_DECEL: f32 = 3.0;

/// Test helpers shared with the planner's other tests.
#[cfg(test)]
pub mod tests {
    use super::*;
    use crate::scene::map::tests::two_lane_road;
    use hilo_wire::types::{
        AGENT_CONTROLLED, LANE_INTERNAL, LINK_PRIORITY, MapElement, SIGNAL_GREEN,
    };

    /// On [`super::junction::tests::crossroads_with_wait_point`]: a car northbound on `s_0` at
    /// `y` (its connection waits inside the junction, past the stop line at y = -10) and one
    /// eastbound on `w_0` at x = 60, 12 m/s, whose way along y = 0 the northbound one gives way to.
    pub fn north_and_east(y: f32, speed: f32) -> [Agent; 2] {
        let mut north = agent(100.0, 1, y, speed);
        north.state.heading = core::f32::consts::FRAC_PI_2;
        north.state.route = [3, 6, 5, NONE_U32, NONE_U32, NONE_U32];
        north.state.route_len = 3;
        let mut east = agent(60.0, 0, 0.0, 12.0);
        east.state.id = 7;
        east.state.route = [2, 4, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        east.state.route_len = 2;
        [north, east]
    }

    /// A controlled car with id `x`, at (`x`, `y`) on `lane`, its route going on to lane 2.
    pub fn agent(x: f32, lane: u32, y: f32, speed: f32) -> Agent {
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

    /// The situation of agent `i` among `agents` under `signals`, with the expert's wait points.
    pub fn run(map: &MapIndex, agents: &[Agent], signals: &[u8], i: usize) -> Situation {
        let mut tracks = Tracks::default();
        tracks.build(map, agents, signals, true);
        let g = grid(agents);
        let scene = Scene {
            map,
            agents,
            tracks: &tracks,
            grid: &g,
            signals,
        };
        assess(&scene, i, &mut Scratch::default())
    }

    /// The neighbour grid as the server builds it: refused agents left out.
    fn grid(agents: &[Agent]) -> AgentGrid {
        let mut g = AgentGrid::default();
        g.rebuild_from(agents);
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
        let s = run(&map, &agents, &[SIGNAL_GREEN], 0);
        let l = s.leader.unwrap();
        assert_eq!(l.agent, 1);
        assert!((l.gap - 15.5).abs() < 0.1, "gap {}", l.gap); // 30 − 10 − 4.5 m length
        assert!(s.stop.is_none());
    }

    #[test]
    fn a_vehicle_off_its_lane_s_centre_follows_what_is_ahead_where_it_drives() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let ahead_beside = agent(20.0, 1, 3.2, 2.0);
        // Centred on lane 0: the car on lane 1 is beside its path, not on it.
        let centred = agent(10.0, 0, 0.0, 10.0);
        assert_eq!(
            run(&map, &[centred, ahead_beside], &[SIGNAL_GREEN], 0).leader,
            None
        );
        // 1.8 m to the left of lane 0's centre, it drives into that car's rear.
        let drifted = agent(10.0, 0, 1.8, 10.0);
        let l = run(&map, &[drifted, ahead_beside], &[SIGNAL_GREEN], 0)
            .leader
            .expect("the car ahead where it drives");
        assert_eq!(l.agent, 1);
        assert!((l.gap - 5.5).abs() < 0.1, "gap {}", l.gap);
        // Far ahead, the line beside the path is not searched.
        let far = agent(60.0, 1, 3.2, 2.0);
        assert_eq!(run(&map, &[drifted, far], &[SIGNAL_GREEN], 0).leader, None);
    }

    #[test]
    fn a_vehicle_the_map_could_not_place_is_still_a_leader() {
        // The car ahead was refused (no lane of the map near it: the simulator drives it), so
        // the server's grid leaves it out; where it is, it is still in the way. A car refused for
        // a non-finite field is not: where it is is not known.
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut agents = [agent(10.0, 0, 0.0, 10.0), agent(30.0, 0, 0.0, 5.0)];
        for (error, leads) in [
            (ErrorCode::UnknownLane, true),
            (ErrorCode::NotFinite, false),
        ] {
            agents[1].error = error;
            let s = run(&map, &agents, &[SIGNAL_GREEN], 0);
            assert_eq!(s.leader.is_some(), leads, "{error:?}");
            if let Some(l) = s.leader {
                assert_eq!(l.agent, 1);
                assert!((l.gap - 15.5).abs() < 0.1, "gap {}", l.gap);
                assert!((l.speed - 5.0).abs() < 0.1, "speed {}", l.speed);
            }
        }
    }

    #[test]
    fn an_oncoming_vehicle_is_a_leader_from_its_front() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut oncoming = agent(30.0, 0, 0.0, 0.0);
        oncoming.state.heading = core::f32::consts::PI;
        let s = run(
            &map,
            &[agent(10.0, 0, 0.0, 5.0), oncoming],
            &[SIGNAL_GREEN],
            0,
        );
        let l = s.leader.expect("the oncoming car is in the way");
        assert!((l.gap - 20.0).abs() < 0.1, "gap {}", l.gap); // its front, not its rear at 34.5
    }

    #[test]
    fn a_vehicle_standing_across_the_path_is_a_leader() {
        // Its front and rear are 2.25 m to either side of the path, beyond the corridor; its
        // middle stands on it.
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut across = agent(30.0, 0, -2.25, 0.0);
        across.state.heading = -core::f32::consts::FRAC_PI_2; // southbound: its rear at y = 2.25
        let s = run(
            &map,
            &[agent(10.0, 0, 0.0, 5.0), across],
            &[SIGNAL_GREEN],
            0,
        );
        let l = s.leader.expect("the car across the lane is in the way");
        assert!((l.gap - 20.0).abs() < 0.1, "gap {}", l.gap);
    }

    #[test]
    fn a_red_signal_puts_a_stop_line_at_the_lane_end() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let agents = [agent(80.0, 0, 0.0, 10.0)];
        let s = run(&map, &agents, &[SIGNAL_RED], 0);
        assert!((s.stop.unwrap() - 20.0).abs() < 1e-3);
    }

    #[test]
    fn crossing_traffic_already_in_the_junction_goes_first() {
        // A junction: lane 0 runs east into internal lane 2; lane 1 runs north into internal
        // lane 3; the two internal lanes cross at (100, 0).
        let map = MapIndex::build(
            &[
                MapElement::lane(0, "w_0", 13.9, 3.2, 90.0, 0),
                MapElement::point(0.0, 0.0),
                MapElement::point(90.0, 0.0),
                MapElement::successor(2, NONE_U32, 0),
                MapElement::lane(1, "s_0", 13.9, 3.2, 90.0, 0),
                MapElement::point(100.0, -100.0),
                MapElement::point(100.0, -10.0),
                MapElement::successor(3, NONE_U32, LINK_PRIORITY),
                MapElement::lane(2, ":j_0", 13.9, 3.2, 20.0, LANE_INTERNAL),
                MapElement::point(90.0, 0.0),
                MapElement::point(110.0, 0.0),
                MapElement::lane(3, ":j_1", 13.9, 3.2, 20.0, LANE_INTERNAL),
                MapElement::point(100.0, -10.0),
                MapElement::point(100.0, 10.0),
            ],
            0,
        )
        .unwrap();
        let mut east = agent(75.0, 0, 0.0, 8.0);
        east.state.route = [2, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        let mut north = agent(0.0, 3, 0.0, 8.0);
        north.state.id = 500;
        north.state.x = 100.0;
        north.state.y = -8.0;
        north.state.heading = core::f32::consts::FRAC_PI_2;
        north.state.route_len = 0;
        let agents = [east, north];
        let s = run(&map, &agents, &[], 0);
        let y = s
            .yield_at
            .expect("the car not yet in the junction gives way");
        assert!(y < 25.0 - 1.6, "stops before the crossing, got {y}");
        assert!(s.leader.is_none());
        // The car already in the junction does not wait for the one approaching.
        assert!(run(&map, &agents, &[], 1).yield_at.is_none());
    }

    #[test]
    fn a_vehicle_still_inside_the_junction_before_is_given_way_to_at_the_next() {
        // The eastbound car drives through junction `i`, 15 m short of the crossroads `j`, where
        // the northbound car, 5 m before its stop line, gives way to it.
        let map = super::junction::tests::two_junctions();
        let mut east = agent(75.0, 1, 0.0, 10.0);
        east.state.route = [2, 3, 5, NONE_U32, NONE_U32, NONE_U32];
        east.state.route_len = 3;
        let mut north = agent(100.0, 7, -15.0, 5.0);
        north.state.heading = core::f32::consts::FRAC_PI_2;
        north.state.route = [4, 6, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        north.state.route_len = 2;
        let s = run(&map, &[north, east], &[], 0);
        let y = s
            .yield_at
            .expect("gives way to the car coming out of junction i");
        assert!(y <= 5.0 + 1e-3, "waits at its stop line, got {y}");
        // The eastbound car has priority at j: it goes on.
        assert_eq!(run(&map, &[north, east], &[], 1).yield_at, None);
    }

    #[test]
    fn a_vehicle_inside_the_junction_past_the_crossing_point_holds_nobody_up() {
        // The junction logic's crossroads: the northbound connection (lane 1 into internal lane
        // 3) gives way to the eastbound one (lane 0 into internal lane 2); they cross at (100, 0).
        let map = super::junction::tests::crossroads(NONE_U32);
        let mut north = agent(100.0, 1, -15.0, 5.0);
        north.state.heading = core::f32::consts::FRAC_PI_2;
        north.state.route = [3, 5, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        north.state.route_len = 2;
        let inside_at = |x: f32| {
            let mut east = agent(x, 2, 0.0, 8.0);
            east.state.id = 7;
            east.state.route = [4, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
            east
        };
        // Short of the crossing point it is committed: the northbound car waits at its line.
        let s = run(&map, &[north, inside_at(95.0)], &[], 0);
        assert!(s.yield_at.is_some_and(|y| y < 6.0), "{:?}", s.yield_at);
        // Past it, the way north is free.
        let s = run(&map, &[north, inside_at(108.0)], &[], 0);
        assert_eq!(s.yield_at, None);
    }

    /// On [`super::junction::tests::u_turn`]: a car eastbound on `e_0` at x = 80, 5 m/s, 10 m
    /// before its U-turn onto `w_1`.
    fn u_turner() -> Agent {
        let mut turner = agent(80.0, 0, -1.6, 5.0);
        turner.state.route = [2, 4, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        turner.state.route_len = 2;
        turner
    }

    #[test]
    fn a_u_turn_gives_way_to_a_vehicle_inside_whose_way_runs_beside_its_way_out() {
        // The U-turn is drawn onto the inner westbound lane, 3.2 m from the outer one the car
        // inside the junction drives on: driven wider than drawn, it would sweep that lane.
        let map = super::junction::tests::u_turn();
        let turner = u_turner();
        let mut west = agent(100.0, 3, 4.8, 8.0);
        west.state.id = 7;
        west.state.heading = core::f32::consts::PI;
        west.state.route = [5, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        let s = run(&map, &[turner, west], &[], 0);
        let y = s.yield_at.expect("waits for the westbound car");
        assert!(y <= 10.0 + 1e-3, "waits at its stop line, got {y}");
        // Once that car has left the junction, the U-turn goes.
        west.state.x = 80.0;
        west.state.lane = 5;
        west.state.route_len = 0;
        assert_eq!(run(&map, &[turner, west], &[], 0).yield_at, None);
    }

    #[test]
    fn a_u_turn_is_not_begun_while_a_vehicle_stands_just_past_its_way_out() {
        let map = super::junction::tests::u_turn();
        let turner = u_turner();
        let standing_at = |x: f32| {
            let mut o = agent(x, 4, 1.6, 0.0);
            o.state.id = 7;
            o.state.heading = core::f32::consts::PI;
            o.state.route_len = 0;
            o
        };
        // Its rear a metre past the way out (x = 90): the U-turner waits at its line.
        let s = run(&map, &[turner, standing_at(84.5)], &[], 0);
        assert!(s.leader.is_some_and(|l| l.agent == 1), "{:?}", s.leader);
        let y = s.yield_at.expect("waits for room past the U-turn");
        assert!(y <= 10.0 + 1e-3, "waits at its stop line, got {y}");
        // Nor while that vehicle moves off.
        let mut moving_off = standing_at(84.5);
        moving_off.state.speed = 4.0;
        let s = run(&map, &[turner, moving_off], &[], 0);
        assert!(
            s.yield_at.is_some_and(|y| y <= 10.0 + 1e-3),
            "{:?}",
            s.yield_at
        );
        // With room for a car past the way out, it goes and follows.
        let s = run(&map, &[turner, standing_at(70.0)], &[], 0);
        assert!(s.leader.is_some_and(|l| l.agent == 1), "{:?}", s.leader);
        assert_eq!(s.yield_at, None);
    }

    #[test]
    fn a_u_turn_begun_is_not_driven_on_while_a_vehicle_stands_just_past_its_way_out() {
        let map = super::junction::tests::u_turn();
        // Just inside the U-turn, creeping.
        let mut turner = agent(91.0, 2, -1.45, 0.5);
        turner.state.route = [4, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        let mut standing = agent(85.0, 4, 1.6, 0.0);
        standing.state.id = 7;
        standing.state.heading = core::f32::consts::PI;
        standing.state.route_len = 0;
        let s = run(&map, &[turner, standing], &[], 0);
        assert!(s.leader.is_some_and(|l| l.agent == 1), "{:?}", s.leader);
        assert_eq!(s.yield_at, Some(0.0), "holds where it is");
        // Once the vehicle ahead has moved on, the U-turn goes on.
        standing.state.x = 70.0;
        assert_eq!(run(&map, &[turner, standing], &[], 0).yield_at, None);
    }

    #[test]
    fn a_connection_that_waits_inside_stops_short_of_the_way_it_yields_to() {
        // The northbound connection waits inside, 8 m past its stop line (y = -10); the eastbound
        // way it gives way to runs along y = 0.
        let map = super::junction::tests::crossroads_with_wait_point(NONE_U32);
        let [north, east] = north_and_east(-15.0, 5.0);
        let s = run(&map, &[north, east], &[], 0);
        let y = s.yield_at.expect("gives way to the eastbound car");
        let front_clear = 15.0 - 0.5 * (north.state.width + east.state.width);
        assert!(y > 5.0 && y <= 13.0 && y < front_clear, "{y}");
    }

    #[test]
    fn a_lane_change_needs_room_for_the_closing_speed_and_sees_the_leader_there() {
        // Standing still, a car's length and a little more is room enough; closing at speed is not.
        assert!(change_gap(0.0, 0.0) < 3.0);
        assert!(change_gap(12.0, 0.0) > 25.0);
        assert!(change_gap(12.0, 12.0) < change_gap(12.0, 6.0));
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        // On lane 1, the route goes on from lane 0; a car on lane 0 22 m ahead of our front.
        let me = agent(10.0, 1, 3.2, 10.0);
        let ahead = agent(36.5, 0, 0.0, 10.0);
        let s = run(&map, &[me, ahead], &[SIGNAL_GREEN], 0);
        assert_eq!(s.change, Some((Side::Right, 0)));
        assert!(!s.change_blocked);
        let l = s.change_leader.expect("the car on the target lane");
        assert_eq!(l.agent, 1);
        assert!((l.gap - 22.0).abs() < 0.1, "gap {}", l.gap);
        // The same car standing 8 m ahead blocks the change at 10 m/s.
        let standing = agent(22.5, 0, 0.0, 0.0);
        let s = run(&map, &[me, standing], &[SIGNAL_GREEN], 0);
        assert!(s.change_blocked);
    }

    #[test]
    fn a_lane_change_sees_a_vehicle_coming_onto_the_target_lane_from_behind_its_start() {
        // Lane 0 starts where a junction's internal lane (3) ends. A car still inside the
        // junction, 5 m short of lane 0, is not on it yet, but it closes on a slow car changing
        // onto lane 0 near its start.
        let mut elements = two_lane_road();
        elements.extend([
            MapElement::lane(3, ":k_0_0", 13.9, 3.2, 20.0, LANE_INTERNAL),
            MapElement::point(-20.0, 0.0),
            MapElement::point(0.0, 0.0),
            MapElement::successor(0, NONE_U32, LINK_PRIORITY),
        ]);
        let map = MapIndex::build(&elements, 1).unwrap();
        let me = agent(10.0, 1, 3.2, 2.0);
        let mut coming = agent(0.0, 3, 0.0, 12.0);
        coming.state.id = 9;
        coming.state.x = -5.0;
        coming.state.route = [0, 2, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        coming.state.route_len = 2;
        let s = run(&map, &[me, coming], &[SIGNAL_GREEN], 0);
        assert_eq!(s.change, Some((Side::Right, 0)));
        assert!(s.change_blocked, "12 m/s coming up 10 m behind");
        // Standing further back, it leaves room.
        coming.state.x = -15.0;
        coming.state.speed = 0.0;
        let s = run(&map, &[me, coming], &[SIGNAL_GREEN], 0);
        assert!(!s.change_blocked);
    }

    /// [`two_lane_road`] with a way on from the left lane too: `e_1` (lane 1) continues onto
    /// `g_0` (lane 3), which only the left lane reaches, as `f_0` (lane 2) only the right one.
    pub fn fork_road() -> MapIndex {
        let mut m = two_lane_road();
        m.insert(9, MapElement::successor(3, 0, LINK_PRIORITY));
        m.extend([
            MapElement::lane(3, "g_0", 13.9, 3.2, 50.0, 0),
            MapElement::point(100.0, 3.2),
            MapElement::point(150.0, 6.0),
        ]);
        MapIndex::build(&m, 1).unwrap()
    }

    /// On [`fork_road`], 25 m before the fork: a car on the right lane whose route takes the
    /// left one, with id 1 and its front at `x_right`, and one beside it on the left lane whose
    /// route takes the right one, with id 2 and its front at `x_left`; both at 5 m/s.
    pub fn swapping(x_right: f32, x_left: f32) -> [Agent; 2] {
        let mut right = agent(x_right, 0, 0.0, 5.0);
        right.state.id = 1;
        right.state.route = [3, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32];
        let mut left = agent(x_left, 1, 3.2, 5.0);
        left.state.id = 2;
        [right, left]
    }

    #[test]
    fn of_two_vehicles_that_need_each_others_lane_the_one_behind_lets_the_other_go() {
        let map = fork_road();
        let agents = swapping(73.0, 76.0);
        let behind = run(&map, &agents, &[SIGNAL_GREEN], 0);
        let ahead = run(&map, &agents, &[SIGNAL_GREEN], 1);
        assert!(behind.change_blocked && ahead.change_blocked);
        assert_eq!(behind.swap.map(|p| p.agent), Some(1));
        assert_eq!(ahead.swap, None);
        // The one that lets the other go waits a car's length and some room short of the lane
        // end; the other waits at the end.
        let end = behind.path.end_of(&map, 0);
        let wait = behind.change_wait(&map).unwrap();
        assert!(
            (wait - (end - 4.5 - SWAP_ROOM)).abs() < 1e-3,
            "{wait} of {end}"
        );
        assert_eq!(ahead.change_wait(&map), Some(ahead.path.end_of(&map, 0)));
        // Side by side, the higher id lets the other go.
        let agents = swapping(75.0, 75.0);
        assert_eq!(run(&map, &agents, &[SIGNAL_GREEN], 0).swap, None);
        assert_eq!(
            run(&map, &agents, &[SIGNAL_GREEN], 1).swap.map(|p| p.agent),
            Some(0)
        );
    }

    #[test]
    fn a_route_from_the_neighbour_lane_asks_for_a_change() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        // On lane 1 (left), but the route continues on lane 2, reachable only from lane 0.
        let agents = [agent(10.0, 1, 3.2, 10.0)];
        let s = run(&map, &agents, &[SIGNAL_GREEN], 0);
        assert_eq!(s.change, Some((Side::Right, 0)));
    }
}
