//! Builds the model input tensors of `hilo.features.v1` (see `docs/features.md`) for a batch of
//! sessions into buffers that are kept across steps: after warm-up a step allocates nothing.

use super::map::MapIndex;
use super::neighbors::AgentGrid;
use super::session::Session;
use crate::planner::Command;
use crate::planner::situation::Situation;
use crate::schema::*;
use hilo_wire::types::{
    ErrorCode, NONE_U32, SIGNAL_GREEN, SIGNAL_GREEN_MINOR, SIGNAL_RED, SIGNAL_YELLOW,
};
use nalgebra::Vector2;
use std::time::Instant;

/// [`Featurizer::build_until`] looks at its deadline every this many rows (a row costs a few
/// microseconds).
pub const DEADLINE_EVERY: usize = 16;

/// Input tensors of one batched model run, flat in C order, plus which agent each row is.
#[derive(Debug, Default)]
pub struct FeatureBatch {
    /// Rows in the batch.
    pub rows: usize,
    /// (session position in the batch, agent index in the session) of each row.
    pub owner: Vec<(u32, u32)>,
    /// `agent_hist` (B, T_H, 8).
    pub agent_hist: Vec<f32>,
    /// `agent_attr` (B, 4).
    pub agent_attr: Vec<f32>,
    /// `nbr_idx` (B, K).
    pub nbr_idx: Vec<i64>,
    /// `nbr_feat` (B, K, 8).
    pub nbr_feat: Vec<f32>,
    /// `map_pts` (B, M, L, 4).
    pub map_pts: Vec<f32>,
    /// `map_attr` (B, M, 8).
    pub map_attr: Vec<f32>,
    /// `cmd_maneuver` (B,).
    pub cmd_maneuver: Vec<i64>,
    /// `cmd_waypoints` (B, W, 2).
    pub cmd_waypoints: Vec<f32>,
    /// `cmd_attr` (B, 2).
    pub cmd_attr: Vec<f32>,
}

impl FeatureBatch {
    /// A batch of `b` all-padding rows (neighbours point at themselves): for warm-up and tests.
    pub fn zeros(b: usize) -> Self {
        let mut f = Self::default();
        f.resize(b);
        for r in 0..b {
            f.nbr_idx[r * K..(r + 1) * K].fill(r as i64);
        }
        f
    }

    fn resize(&mut self, b: usize) {
        self.rows = b;
        self.agent_hist.resize(b * T_H * D_HIST, 0.0);
        self.agent_attr.resize(b * D_ATTR, 0.0);
        self.nbr_idx.resize(b * K, 0);
        self.nbr_feat.resize(b * K * D_NBR, 0.0);
        self.map_pts.resize(b * M * L * D_PT, 0.0);
        self.map_attr.resize(b * M * D_MAP, 0.0);
        self.cmd_maneuver.resize(b, 0);
        self.cmd_waypoints.resize(b * W * 2, 0.0);
        self.cmd_attr.resize(b * 2, 0.0);
    }

    /// Each session's rows (they are contiguous): (session position in the batch, rows).
    pub fn session_rows(&self) -> impl Iterator<Item = (usize, std::ops::Range<usize>)> + '_ {
        let mut start = 0;
        std::iter::from_fn(move || {
            let v = self.owner.get(start)?.0;
            let end = start + self.owner[start..].iter().take_while(|o| o.0 == v).count();
            let rows = start..end;
            start = end;
            Some((v as usize, rows))
        })
    }

    /// The float input named `name`, if it is one.
    pub fn f32_input(&self, name: &str) -> Option<&[f32]> {
        Some(match name {
            "agent_hist" => &self.agent_hist,
            "agent_attr" => &self.agent_attr,
            "nbr_feat" => &self.nbr_feat,
            "map_pts" => &self.map_pts,
            "map_attr" => &self.map_attr,
            "cmd_waypoints" => &self.cmd_waypoints,
            "cmd_attr" => &self.cmd_attr,
            _ => return None,
        })
    }

    /// The integer input named `name`, if it is one.
    pub fn i64_input(&self, name: &str) -> Option<&[i64]> {
        Some(match name {
            "nbr_idx" => &self.nbr_idx,
            "cmd_maneuver" => &self.cmd_maneuver,
            _ => return None,
        })
    }
}

/// A session's part of a batch: the session, its agents' situations and commands, and its grid.
pub struct SessionView<'a> {
    /// The session.
    pub session: &'a Session,
    /// Situation per agent.
    pub situations: &'a [Situation],
    /// Command per agent.
    pub commands: &'a [Command],
    /// Spatial hash of its agents.
    pub grid: &'a AgentGrid,
}

/// The featurizer, holding its scratch buffers.
#[derive(Debug, Default)]
pub struct Featurizer {
    row_of: Vec<u32>,
    near: Vec<(f32, u32)>,
    lanes: Vec<u32>,
    ranked: Vec<(f32, u32, f32)>,
}

/// Agent-frame transform: origin at the agent's front bumper, +x along its heading.
#[derive(Clone, Copy)]
pub struct Frame {
    o: Vector2<f32>,
    c: f32,
    s: f32,
    h: f32,
}

impl Frame {
    /// The frame of an agent at (`x`, `y`) heading `h`.
    pub fn new(x: f32, y: f32, h: f32) -> Self {
        Self {
            o: Vector2::new(x, y),
            c: h.cos(),
            s: h.sin(),
            h,
        }
    }
    /// A world point in this frame.
    pub fn point(&self, p: Vector2<f32>) -> [f32; 2] {
        let d = p - self.o;
        [self.c * d.x + self.s * d.y, -self.s * d.x + self.c * d.y]
    }
    fn dir(&self, d: Vector2<f32>) -> [f32; 2] {
        [self.c * d.x + self.s * d.y, -self.s * d.x + self.c * d.y]
    }
}

fn signal_one_hot(map: &MapIndex, lane: u32, next: Option<u32>, signals: &[u8]) -> [f32; 3] {
    let l = map.lane(lane);
    let link = match next {
        Some(n) => l.link_to(n),
        None => l.succ.iter().find(|k| k.slot != NONE_U32),
    };
    let state = link
        .filter(|k| k.slot != NONE_U32)
        .and_then(|k| signals.get(k.slot as usize).copied())
        .unwrap_or(0);
    match state {
        SIGNAL_RED => [1.0, 0.0, 0.0],
        SIGNAL_YELLOW => [0.0, 1.0, 0.0],
        SIGNAL_GREEN | SIGNAL_GREEN_MINOR => [0.0, 0.0, 1.0],
        _ => [0.0; 3],
    }
}

impl Featurizer {
    /// Fills `out` with one row per valid agent of every session (controlled or not: neighbours
    /// need their rows), sessions in order.
    pub fn build(&mut self, views: &[SessionView<'_>], out: &mut FeatureBatch) {
        let whole = self.build_until(views, out, None);
        debug_assert!(whole, "no deadline, so every row is built");
    }

    /// As [`Featurizer::build`], but stops once `deadline` has passed (looked at every
    /// [`DEADLINE_EVERY`] rows) and returns `false`: the batch is then incomplete and must not
    /// be run. Returns `true` when every row was built.
    pub fn build_until(
        &mut self,
        views: &[SessionView<'_>],
        out: &mut FeatureBatch,
        deadline: Option<Instant>,
    ) -> bool {
        let total: usize = views
            .iter()
            .map(|v| {
                v.session
                    .agents
                    .iter()
                    .filter(|a| a.error == ErrorCode::None)
                    .count()
            })
            .sum();
        out.resize(total);
        out.owner.clear();
        out.agent_hist.fill(0.0);
        out.nbr_feat.fill(0.0);
        out.map_pts.fill(0.0);
        out.map_attr.fill(0.0);
        out.cmd_waypoints.fill(0.0);
        out.cmd_attr.fill(0.0);
        out.cmd_maneuver.fill(0);
        let mut base = 0usize;
        for (v, view) in views.iter().enumerate() {
            let sess = view.session;
            self.row_of.clear();
            let mut r = base as u32;
            for (i, a) in sess.agents.iter().enumerate() {
                if a.error == ErrorCode::None {
                    self.row_of.push(r);
                    out.owner.push((v as u32, i as u32));
                    r += 1;
                } else {
                    self.row_of.push(NONE_U32);
                }
            }
            for i in 0..sess.agents.len() {
                let row = self.row_of[i];
                if row == NONE_U32 {
                    continue;
                }
                if let Some(d) = deadline
                    && (row as usize).is_multiple_of(DEADLINE_EVERY)
                    && Instant::now() >= d
                {
                    return false;
                }
                self.fill_row(view, i, row as usize, out);
            }
            base = r as usize;
        }
        true
    }

    fn fill_row(&mut self, view: &SessionView<'_>, i: usize, row: usize, out: &mut FeatureBatch) {
        let me = &view.session.agents[i].state;
        let f = Frame::new(me.x, me.y, me.heading);
        fill_history(view, i, row, &f, out);
        self.fill_neighbours(view, i, row, &f, out);
        self.fill_lanes(view, i, row, &f, out);
        fill_command(view, i, row, &f, out);
    }

    /// Neighbours, nearest first; padding points at the agent itself.
    fn fill_neighbours(
        &mut self,
        view: &SessionView<'_>,
        i: usize,
        row: usize,
        f: &Frame,
        out: &mut FeatureBatch,
    ) {
        let sess = view.session;
        let me = &sess.agents[i].state;
        self.near.clear();
        view.grid.near(
            Vector2::new(me.x, me.y),
            NBR_RADIUS,
            i as u32,
            &mut self.near,
        );
        let kk = self.near.len().min(K);
        if self.near.len() > K {
            self.near
                .select_nth_unstable_by(K - 1, |a, b| a.0.total_cmp(&b.0));
        }
        self.near[..kk].sort_by(|a, b| a.0.total_cmp(&b.0));
        for k in 0..K {
            out.nbr_idx[row * K + k] = row as i64;
        }
        for (k, &(_, j)) in self.near[..kk].iter().enumerate() {
            let o = &sess.agents[j as usize].state;
            let p = f.point(Vector2::new(o.x, o.y));
            let dh = o.heading - f.h;
            out.nbr_idx[row * K + k] = self.row_of[j as usize] as i64;
            let b = (row * K + k) * D_NBR;
            out.nbr_feat[b..b + D_NBR].copy_from_slice(&[
                p[0],
                p[1],
                dh.cos(),
                dh.sin(),
                o.speed * dh.cos(),
                o.speed * dh.sin(),
                o.length,
                1.0,
            ]);
        }
    }

    /// Lanes: the path (current lane, then route) first, then the nearest others.
    fn fill_lanes(
        &mut self,
        view: &SessionView<'_>,
        i: usize,
        row: usize,
        f: &Frame,
        out: &mut FeatureBatch,
    ) {
        let sess = view.session;
        let map = &sess.map;
        let me = &sess.agents[i].state;
        let sit = &view.situations[i];
        let path = sit.path.lanes();
        self.ranked.clear();
        for (k, &l) in path.iter().enumerate() {
            let s0 = if k == 0 { sit.path.s0 } else { 0.0 };
            self.ranked.push((-1.0 + k as f32 * 1e-3, l, s0));
        }
        self.lanes.clear();
        map.lanes_near(Vector2::new(me.x, me.y), MAP_RADIUS, &mut self.lanes);
        for &l in &self.lanes {
            if path.contains(&l) {
                continue;
            }
            let (s, _, d) = map.lane(l).project(Vector2::new(me.x, me.y));
            if d <= MAP_RADIUS {
                self.ranked.push((d, l, s));
            }
        }
        let mm = self.ranked.len().min(M);
        if self.ranked.len() > M {
            self.ranked
                .select_nth_unstable_by(M - 1, |a, b| a.0.total_cmp(&b.0));
        }
        self.ranked[..mm].sort_by(|a, b| a.0.total_cmp(&b.0));
        for (m, &(_, l, s0)) in self.ranked[..mm].iter().enumerate() {
            let lane = map.lane(l);
            let pb = (row * M + m) * L * D_PT;
            for k in 0..L {
                let (p, d) = lane.at(s0 + k as f32 * L_SPACING);
                let p = f.point(p);
                let d = f.dir(d);
                out.map_pts[pb + k * D_PT..pb + (k + 1) * D_PT]
                    .copy_from_slice(&[p[0], p[1], d[0], d[1]]);
            }
            let pos = path.iter().position(|&x| x == l);
            let next = pos.and_then(|k| path.get(k + 1).copied());
            let sig = signal_one_hot(map, l, next, &sess.signals);
            let ab = (row * M + m) * D_MAP;
            out.map_attr[ab..ab + D_MAP].copy_from_slice(&[
                lane.speed_limit,
                lane.width,
                if pos.is_some() { 1.0 } else { 0.0 },
                sig[0],
                sig[1],
                sig[2],
                if l == me.lane { 1.0 } else { 0.0 },
                1.0,
            ]);
        }
    }
}

/// The agent's history, oldest first, and its attributes.
fn fill_history(view: &SessionView<'_>, i: usize, row: usize, f: &Frame, out: &mut FeatureBatch) {
    let sess = view.session;
    let me = &sess.agents[i].state;
    let hist = sess.history(sess.agents[i].slot);
    let hb = row * T_H * D_HIST;
    for t in 0..T_H {
        if let Some(s) = hist.ago(T_H - 1 - t) {
            let p = f.point(Vector2::new(s.x, s.y));
            let dh = s.heading - f.h;
            out.agent_hist[hb + t * D_HIST..hb + (t + 1) * D_HIST].copy_from_slice(&[
                p[0],
                p[1],
                dh.cos(),
                dh.sin(),
                s.speed,
                s.accel,
                s.yaw_rate,
                1.0,
            ]);
        }
    }
    let lane = sess.map.lane(me.lane);
    out.agent_attr[row * D_ATTR..(row + 1) * D_ATTR].copy_from_slice(&[
        me.length,
        me.width,
        lane.speed_limit,
        if sess.agents[i].controlled { 1.0 } else { 0.0 },
    ]);
}

/// The agent's command, in its frame.
fn fill_command(view: &SessionView<'_>, i: usize, row: usize, f: &Frame, out: &mut FeatureBatch) {
    let cmd = &view.commands[i];
    if cmd.valid {
        out.cmd_maneuver[row] = cmd.maneuver as i64;
        for (w, p) in cmd.waypoints.iter().enumerate() {
            let q = f.point(Vector2::new(p[0], p[1]));
            out.cmd_waypoints[(row * W + w) * 2..(row * W + w) * 2 + 2].copy_from_slice(&q);
        }
        out.cmd_attr[row * 2..row * 2 + 2].copy_from_slice(&[cmd.target_speed, 1.0]);
    }
}
