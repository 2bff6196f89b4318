//! Scenes for the daemon's benches, built the way hilod sees them: a map uploaded as
//! [`MapElement`] records and steps of [`AgentState`]s ingested into a [`Session`].
//!
//! The map is a Manhattan grid shaped like the default scenario (`scripts/make_scenario.py`: 4 × 4
//! signalised junctions 200 m apart, two lanes per direction, 13.89 m/s), with SUMO's structure:
//! internal junction lanes (straight, right-turn and left-turn arcs) as the successors of the
//! approach lanes, one signal slot per connection (red, amber, green and minor green), left and
//! right neighbours. Agents are spread over every lane, internal lanes included, with routes
//! through the junctions (some needing a lane change), varied speeds and sizes, one in ten
//! uncontrolled, and `T_H` steps of history (one in seven entered only 3 steps ago), so every path
//! of the featurizer and the planner runs: partial histories, more and fewer than `K` neighbours
//! and `M` lanes, stop lines, leaders, crossing conflicts, lane changes, context agents.
#![allow(dead_code)] // each bench uses a part of this module

use hilo_daemon::planner::rules::RulePolicy;
use hilo_daemon::planner::situation::{self, Situation, Tracks};
use hilo_daemon::planner::{Command, Planner};
use hilo_daemon::scene::Vector2;
use hilo_daemon::scene::featurizer::{FeatureBatch, Featurizer, SessionView};
use hilo_daemon::scene::map::MapIndex;
use hilo_daemon::scene::neighbors::AgentGrid;
use hilo_daemon::scene::session::Session;
use hilo_daemon::schema::{K, T_H};
use hilo_wire::types::{
    AGENT_CONTROLLED, AgentState, ErrorCode, LANE_INTERNAL, LINK_PRIORITY, MapElement,
    NEIGHBOUR_LEFT, NEIGHBOUR_RIGHT, NONE_U32, ROUTE_LANES, SIGNAL_GREEN, SIGNAL_GREEN_MINOR,
    SIGNAL_RED, SIGNAL_YELLOW, StepHeader,
};
use std::time::Instant;

/// Junctions per side.
pub const JUNCTIONS: usize = 4;
/// Distance between junction centres, m (`street_m` of the default scenario).
pub const STREET: f32 = 200.0;
/// Half the size of a junction: approach lanes end this far from its centre, m.
const HALF_JUNCTION: f32 = 12.0;
/// Lane width, m.
const LANE_WIDTH: f32 = 3.2;
/// Urban speed limit, m/s.
const SPEED: f32 = 13.89;

/// Deterministic pseudo-random numbers: the same scene on every run.
pub use hilo_wire::rng::SplitMix64 as Rng;

struct LaneDef {
    name: String,
    pts: Vec<Vector2<f32>>,
    speed: f32,
    internal: bool,
    succ: Vec<(u32, u32, bool)>,
    left: Option<u32>,
    right: Option<u32>,
}

/// The grid's map upload and the signal state of each of its slots.
pub struct GridMap {
    /// The upload, as the bridge sends it on session open.
    pub elements: Vec<MapElement>,
    /// Number of signal slots.
    pub signal_slots: u32,
    /// `SIGNAL_*` state of every slot.
    pub signals: Vec<u8>,
}

const DIRS: [(f32, f32); 4] = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)];

/// Rotated 90° counter-clockwise.
fn left(v: Vector2<f32>) -> Vector2<f32> {
    Vector2::new(-v.y, v.x)
}

fn centre(i: usize, j: usize) -> Vector2<f32> {
    Vector2::new(i as f32 * STREET, j as f32 * STREET)
}

fn neighbour(i: usize, j: usize, d: usize) -> Option<(usize, usize)> {
    let (di, dj) = [(1, 0), (0, 1), (-1, 0), (0, -1)][d];
    let (ni, nj) = (i as i64 + di, j as i64 + dj);
    (0..JUNCTIONS as i64)
        .contains(&ni)
        .then_some(())
        .filter(|_| (0..JUNCTIONS as i64).contains(&nj))
        .map(|_| (ni as usize, nj as usize))
}

/// A quadratic Bézier from `p0` (heading `u`) to `p1` (heading `v`), as a polyline.
fn arc(p0: Vector2<f32>, u: Vector2<f32>, p1: Vector2<f32>) -> Vec<Vector2<f32>> {
    let q = p0 + u * (p1 - p0).dot(&u);
    (0..=8)
        .map(|k| {
            let t = k as f32 / 8.0;
            p0 * ((1.0 - t) * (1.0 - t)) + q * (2.0 * t * (1.0 - t)) + p1 * (t * t)
        })
        .collect()
}

impl GridMap {
    /// The default-scenario-shaped grid.
    pub fn new() -> Self {
        let mut lanes: Vec<LaneDef> = Vec::new();
        // Approach lanes: edge (junction, direction) → [lane 0 (right), lane 1 (left)].
        let mut edge = vec![[None::<[u32; 2]>; 4]; JUNCTIONS * JUNCTIONS];
        for i in 0..JUNCTIONS {
            for j in 0..JUNCTIONS {
                for (d, &(ux, uy)) in DIRS.iter().enumerate() {
                    let Some((ni, nj)) = neighbour(i, j, d) else {
                        continue;
                    };
                    let u = Vector2::new(ux, uy);
                    let n = left(u);
                    let base = lanes.len() as u32;
                    for k in 0..2u32 {
                        let off = -(0.5 * LANE_WIDTH + LANE_WIDTH * (1 - k) as f32);
                        let a = centre(i, j) + u * HALF_JUNCTION + n * off;
                        let b = centre(ni, nj) - u * HALF_JUNCTION + n * off;
                        lanes.push(LaneDef {
                            name: format!("J{i}{j}J{ni}{nj}_{k}"),
                            pts: vec![a, (a + b) * 0.5, b],
                            speed: SPEED,
                            internal: false,
                            succ: Vec::new(),
                            left: (k == 0).then_some(base + 1),
                            right: (k == 1).then_some(base),
                        });
                    }
                    edge[i * JUNCTIONS + j][d] = Some([base, base + 1]);
                }
            }
        }
        // Internal lanes and signal slots, junction by junction.
        let mut signals = Vec::new();
        for i in 0..JUNCTIONS {
            for j in 0..JUNCTIONS {
                // Alternate phases across the grid; one junction shows amber.
                let ns_green = (i + j) % 2 == 0;
                let amber = (i, j) == (1, 2);
                let mut internal = 0;
                for (d_in, &(ux, uy)) in DIRS.iter().enumerate() {
                    let u = Vector2::new(ux, uy);
                    // The approach arriving here heading `u` leaves the junction behind us.
                    let Some((pi, pj)) = neighbour(i, j, (d_in + 2) % 4) else {
                        continue;
                    };
                    let approach = edge[pi * JUNCTIONS + pj][d_in].expect("both ways exist");
                    let green = (u.x == 0.0) == ns_green;
                    let mut moves: Vec<([u32; 2], u8)> = Vec::new(); // (out lanes, kind)
                    for (d_out, &(vx, vy)) in DIRS.iter().enumerate() {
                        let v = Vector2::new(vx, vy);
                        if d_out == (d_in + 2) % 4 || neighbour(i, j, d_out).is_none() {
                            continue;
                        }
                        let kind = if v == u {
                            0 // straight
                        } else if v == left(u) {
                            2 // left
                        } else {
                            1 // right
                        };
                        let out = edge[i * JUNCTIONS + j][d_out].expect("checked");
                        moves.push((out, kind));
                    }
                    let has = |k: u8| moves.iter().any(|m| m.1 == k);
                    for &(out, kind) in &moves {
                        // (from lane, to lane) pairs: straight on both lanes, right from the right
                        // lane, left from the left; at a corner the one turn takes both lanes.
                        let pairs: Vec<(usize, usize)> = match kind {
                            0 => vec![(0, 0), (1, 1)],
                            1 if !has(0) && !has(2) => vec![(0, 0), (1, 1)],
                            1 => vec![(0, 0)],
                            _ if !has(0) && !has(1) => vec![(0, 0), (1, 1)],
                            _ => vec![(1, 1)],
                        };
                        for (lf, lt) in pairs {
                            let from = approach[lf];
                            let to = out[lt];
                            let p0 = *lanes[from as usize].pts.last().expect("3 points");
                            let p1 = lanes[to as usize].pts[0];
                            let pts = if kind == 0 {
                                vec![p0, p1]
                            } else {
                                arc(p0, u, p1)
                            };
                            let idx = lanes.len() as u32;
                            lanes.push(LaneDef {
                                name: format!(":J{i}{j}_{internal}_0"),
                                pts,
                                speed: [SPEED, 6.51, 9.84][kind as usize],
                                internal: true,
                                succ: vec![(to, NONE_U32, true)],
                                left: None,
                                right: None,
                            });
                            internal += 1;
                            let slot = signals.len() as u32;
                            signals.push(match (green, kind, amber) {
                                (false, _, _) => SIGNAL_RED,
                                (true, _, true) => SIGNAL_YELLOW,
                                (true, 2, false) => SIGNAL_GREEN_MINOR,
                                (true, _, false) => SIGNAL_GREEN,
                            });
                            lanes[from as usize].succ.push((idx, slot, kind != 2));
                        }
                    }
                }
            }
        }
        let mut elements = Vec::new();
        for (i, l) in lanes.iter().enumerate() {
            let len: f32 = l.pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
            let flags = if l.internal { LANE_INTERNAL } else { 0 };
            elements.push(MapElement::lane(
                i as u32, &l.name, l.speed, LANE_WIDTH, len, flags,
            ));
            elements.extend(l.pts.iter().map(|p| MapElement::point(p.x, p.y)));
            for &(to, slot, prio) in &l.succ {
                let flags = if prio { LINK_PRIORITY } else { 0 };
                elements.push(MapElement::successor(to, slot, flags));
            }
            if let Some(left) = l.left {
                elements.push(MapElement::neighbour(left, NEIGHBOUR_LEFT));
            }
            if let Some(right) = l.right {
                elements.push(MapElement::neighbour(right, NEIGHBOUR_RIGHT));
            }
        }
        Self {
            elements,
            signal_slots: signals.len() as u32,
            signals,
        }
    }

    /// The map index hilod builds from the upload.
    pub fn index(&self) -> MapIndex {
        MapIndex::build(&self.elements, self.signal_slots).expect("the bench grid is a valid map")
    }
}

impl Default for GridMap {
    fn default() -> Self {
        Self::new()
    }
}

/// A route from `lane`: through-junction lanes and the lanes they reach, as the bridge sends it
/// (`via` then approached lane), picking turns at random from this lane or its neighbour.
fn route(map: &MapIndex, lane: u32, rng: &mut Rng) -> ([u32; ROUTE_LANES], u32) {
    let mut out = [NONE_U32; ROUTE_LANES];
    let mut n = 0;
    let mut cur = lane;
    while n < ROUTE_LANES {
        let l = map.lane(cur);
        let next = if l.internal {
            l.succ.first().map(|s| s.lane)
        } else {
            // Turns from this lane or, for one agent in four, also from the neighbour (some of those
            // need a lane change).
            let mut options: Vec<u32> = l.succ.iter().map(|s| s.lane).collect();
            if n == 0 && rng.unit() < 0.25 {
                for nb in [l.left, l.right].into_iter().flatten() {
                    options.extend(map.lane(nb).succ.iter().map(|s| s.lane));
                }
            }
            (!options.is_empty()).then(|| options[rng.below(options.len())])
        };
        let Some(next) = next else { break };
        out[n] = next;
        n += 1;
        cur = next;
    }
    (out, n as u32)
}

/// Where agent `a` (as it is now) was `ago` steps earlier: back along its lane by `speed · dt`
/// per step, with the same lateral offset and heading error.
fn state_at(map: &MapIndex, a: &AgentState, ago: usize) -> AgentState {
    let lane = map.lane(a.lane);
    let (p_now, d_now) = lane.at(a.lane_pos);
    let lateral = (a.x - p_now.x) * -d_now.y + (a.y - p_now.y) * d_now.x;
    let heading_error = a.heading - d_now.y.atan2(d_now.x);
    let s = (a.lane_pos - a.speed * 0.1 * ago as f32).max(0.0);
    let (p, d) = lane.at(s);
    AgentState {
        x: p.x - d.y * lateral,
        y: p.y + d.x * lateral,
        heading: d.y.atan2(d.x) + heading_error,
        lane_pos: s,
        ..*a
    }
}

/// `n` agents spread over every lane of `map`, in random request order.
pub fn agents(map: &MapIndex, n: usize, seed: u64) -> Vec<AgentState> {
    let mut rng = Rng::new(seed);
    let total: f32 = map.lanes.iter().map(|l| l.length()).sum();
    let spacing = total / n.max(1) as f32;
    let mut out = Vec::with_capacity(n);
    let mut lane = 0usize;
    let mut start = 0.0f32; // arc length of `lane`'s start along all lanes
    for k in 0..n {
        let mut at = (k as f32 + 0.5 + rng.range(-0.3, 0.3)) * spacing;
        while lane + 1 < map.len() && at > start + map.lanes[lane].length() {
            start += map.lanes[lane].length();
            lane += 1;
        }
        at = (at - start).clamp(0.0, map.lanes[lane].length());
        let l = &map.lanes[lane];
        let (p, d) = l.at(at);
        let truck = rng.unit() < 0.1;
        // Slower near the end of a lane (queues at the lights), some standing.
        let speed = if rng.unit() < 0.15 {
            0.0
        } else {
            rng.range(0.3, 1.0) * l.speed_limit
        };
        let (r, route_len) = route(map, lane as u32, &mut rng);
        let lateral = rng.range(-0.3, 0.3);
        out.push(AgentState {
            id: 1000 + k as u64,
            flags: if k % 10 == 9 { 0 } else { AGENT_CONTROLLED },
            lane: lane as u32,
            x: p.x - d.y * lateral,
            y: p.y + d.x * lateral,
            heading: d.y.atan2(d.x) + rng.range(-0.05, 0.05),
            speed,
            accel: rng.range(-2.0, 1.0),
            yaw_rate: rng.range(-0.05, 0.05),
            length: if truck { 12.0 } else { 4.5 },
            width: if truck { 2.5 } else { 1.8 },
            lane_pos: at,
            route_len,
            route: r,
        });
    }
    // Request order is not road order.
    for i in (1..out.len()).rev() {
        out.swap(i, rng.below(i + 1));
    }
    out
}

/// One session's step after ingest, with the per-step state the later stages need, built as
/// hilod's serving loop builds it (`server.rs`, `serve_batch`).
pub struct BenchScene {
    /// The session: map, histories, this step's agents and signals.
    pub session: Session,
    /// Spatial hash of the agents.
    pub grid: AgentGrid,
    /// Every agent's path and samples.
    pub tracks: Tracks,
    /// Situation per agent.
    pub situations: Vec<Situation>,
    /// Command per agent.
    pub commands: Vec<Command>,
    scratch: situation::Scratch,
}

impl BenchScene {
    /// `n` agents on `map` after `T_H` ingested steps, assessed and planned by the rule policy.
    pub fn new(map: &GridMap, n: usize, seed: u64) -> Self {
        let index = map.index();
        let now = agents(&index, n, seed);
        let mut session = Session::new(
            1,
            "bench".into(),
            index,
            n.max(1),
            map.signal_slots as usize,
            0.1,
        );
        let mut header = StepHeader {
            session: 1,
            signal_count: map.signal_slots,
            ..StepHeader::default()
        };
        header.signals[..map.signals.len()].copy_from_slice(&map.signals);
        for step in 1..=T_H as u64 {
            let ago = T_H - step as usize;
            // One agent in seven entered the scene 3 steps ago: a partial history.
            let states: Vec<AgentState> = now
                .iter()
                .enumerate()
                .filter(|(k, _)| k % 7 != 3 || ago < 3)
                .map(|(_, a)| state_at(&session.map, a, ago))
                .collect();
            header.step = step;
            header.sim_time = step as f64 * 0.1;
            header.agents = states.len() as u32;
            session
                .check_header(&header, states.len())
                .expect("bench header");
            if let Some(r) = session.ingest(&header, &states, Instant::now()) {
                panic!("the bench scene was refused: {}", r.message);
            }
        }
        let mut scene = Self {
            session,
            grid: AgentGrid::default(),
            tracks: Tracks::default(),
            situations: Vec::new(),
            commands: Vec::new(),
            scratch: situation::Scratch::default(),
        };
        scene.assess();
        scene.plan(&mut Planner::default(), &mut RulePolicy);
        scene
    }

    /// Agent grid, tracks and every agent's situation (leaders, stop lines, crossings and lane
    /// changes for controlled agents, the path only for context agents).
    pub fn assess(&mut self) {
        let sess = &self.session;
        self.grid.rebuild(
            sess.agents
                .iter()
                .map(|a| (a.error == ErrorCode::None).then(|| Vector2::new(a.state.x, a.state.y))),
        );
        self.tracks
            .build(&sess.map, &sess.agents, &sess.signals, true);
        self.situations.clear();
        let scene = situation::Scene {
            map: &sess.map,
            agents: &sess.agents,
            tracks: &self.tracks,
            grid: &self.grid,
            signals: &sess.signals,
        };
        for (i, a) in sess.agents.iter().enumerate() {
            let sit = if a.error != ErrorCode::None {
                Situation::none()
            } else if a.controlled {
                situation::assess(&scene, i, &mut self.scratch)
            } else {
                Situation::on_path(
                    self.tracks.paths[i],
                    sess.map.lane(a.state.lane).speed_limit,
                )
            };
            self.situations.push(sit);
        }
    }

    /// Ordering, levels and `policy`'s commands, level by level.
    pub fn plan(
        &mut self,
        planner: &mut Planner,
        policy: &mut dyn hilo_daemon::planner::CommandPolicy,
    ) {
        let sess = &self.session;
        self.commands.resize(sess.agents.len(), Command::none());
        planner
            .plan(
                &sess.map,
                &sess.agents,
                &self.situations,
                &self.grid,
                policy,
                &mut self.commands,
            )
            .expect("the rule policy does not fail");
    }

    /// This session's part of a feature batch.
    pub fn view(&self) -> SessionView<'_> {
        SessionView {
            session: &self.session,
            situations: &self.situations,
            commands: &self.commands,
            grid: &self.grid,
        }
    }

    /// The model inputs of this scene, one row per agent.
    pub fn features(&self) -> FeatureBatch {
        let mut batch = FeatureBatch::default();
        Featurizer::default().build(&[self.view()], &mut batch);
        batch
    }

    /// A one-line account of what the scene exercises.
    pub fn summary(&self) -> String {
        let s = &self.situations;
        let agents = &self.session.agents;
        let controlled = agents.iter().filter(|a| a.controlled).count();
        let count = |f: &dyn Fn(&Situation) -> bool| s.iter().filter(|x| f(x)).count();
        let partial = agents
            .iter()
            .filter(|a| self.session.history(a.slot).len() < T_H)
            .count();
        let mut near = Vec::new();
        let crowded = agents
            .iter()
            .enumerate()
            .filter(|(i, a)| {
                near.clear();
                let p = Vector2::new(a.state.x, a.state.y);
                self.grid
                    .near(p, hilo_daemon::schema::NBR_RADIUS, *i as u32, &mut near);
                near.len() > K
            })
            .count();
        let internal = agents
            .iter()
            .filter(|a| self.session.map.lane(a.state.lane).internal)
            .count();
        format!(
            "{} agents ({controlled} controlled, {internal} inside junctions, {partial} with a \
             partial history, {crowded} with more than K = {K} neighbours): leaders {}, stop \
             lines {}, yields to crossing traffic {}, lane changes {} ({} blocked); {} lanes, {} \
             signal slots",
            agents.len(),
            count(&|x| x.leader.is_some()),
            count(&|x| x.stop.is_some()),
            count(&|x| x.yield_at.is_some()),
            count(&|x| x.change.is_some()),
            count(&|x| x.change_blocked),
            self.session.map.len(),
            self.session.signals.len(),
        )
    }
}

/// The first `b` rows of `full` (a batch of one session), with neighbour indices beyond them
/// turned into padding: a batch of `b` rows with real feature values for any `b`.
pub fn prefix(full: &FeatureBatch, b: usize, out: &mut FeatureBatch) {
    use hilo_daemon::schema::{D_ATTR, D_HIST, D_MAP, D_NBR, D_PT, L, M, W};
    let b = b.min(full.rows);
    fn take<T: Copy>(dst: &mut Vec<T>, src: &[T], n: usize) {
        dst.clear();
        dst.extend_from_slice(&src[..n]);
    }
    out.rows = b;
    take(&mut out.owner, &full.owner, b);
    take(&mut out.agent_hist, &full.agent_hist, b * T_H * D_HIST);
    take(&mut out.agent_attr, &full.agent_attr, b * D_ATTR);
    take(&mut out.nbr_idx, &full.nbr_idx, b * K);
    take(&mut out.nbr_feat, &full.nbr_feat, b * K * D_NBR);
    take(&mut out.map_pts, &full.map_pts, b * M * L * D_PT);
    take(&mut out.map_attr, &full.map_attr, b * M * D_MAP);
    take(&mut out.cmd_maneuver, &full.cmd_maneuver, b);
    take(&mut out.cmd_waypoints, &full.cmd_waypoints, b * W * 2);
    take(&mut out.cmd_attr, &full.cmd_attr, b * 2);
    for r in 0..b {
        for k in 0..K {
            let j = &mut out.nbr_idx[r * K + k];
            if *j as usize >= b {
                *j = r as i64;
                out.nbr_feat[(r * K + k) * D_NBR..(r * K + k + 1) * D_NBR].fill(0.0);
            }
        }
    }
}
