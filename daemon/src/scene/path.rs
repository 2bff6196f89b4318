//! A path along lane centrelines: the lane an agent is on (from its projection) and the lanes that
//! follow on its route. Commands' waypoints, the expert's pure pursuit and leader search all
//! measure distance along a [`Path`].

use super::map::{Lane, MapIndex};
use hilo_wire::types::{AgentState, NONE_U32};
use nalgebra::Vector2;

/// Most lanes in a path.
pub const MAX_PATH_LANES: usize = 8;

/// Lanes to follow, starting `s0` metres into the first one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Path {
    lanes: [u32; MAX_PATH_LANES],
    n: usize,
    /// Arc length of the start point on the first lane.
    pub s0: f32,
}

impl Path {
    /// A path with only `lane`, starting at `s0`.
    pub fn on(lane: u32, s0: f32) -> Self {
        let mut lanes = [NONE_U32; MAX_PATH_LANES];
        lanes[0] = lane;
        Self { lanes, n: 1, s0 }
    }

    /// The lanes of the path.
    pub fn lanes(&self) -> &[u32] {
        &self.lanes[..self.n]
    }

    /// Appends a lane (ignored when full).
    pub fn push(&mut self, lane: u32) {
        if self.n < MAX_PATH_LANES {
            self.lanes[self.n] = lane;
            self.n += 1;
        }
    }

    /// The path an agent follows on `lane` from arc length `s0`: its route lanes while each one is
    /// reachable from the previous, then the first successor (priority first) until `min_len` is covered.
    pub fn follow(map: &MapIndex, lane: u32, s0: f32, route: &[u32], min_len: f32) -> Self {
        let mut path = Self::on(lane, s0);
        let mut len = map.lane(lane).length() - s0;
        let mut last = lane;
        let mut route = route
            .iter()
            .copied()
            .filter(|&l| l != NONE_U32 && (l as usize) < map.len());
        let mut on_route = true;
        while path.n < MAX_PATH_LANES && len < min_len {
            let here: &Lane = map.lane(last);
            let next = if on_route {
                match route.next() {
                    Some(r) if here.link_to(r).is_some() => Some(r),
                    _ => {
                        on_route = false;
                        None
                    }
                }
            } else {
                None
            };
            let next = next.or_else(|| {
                here.succ
                    .iter()
                    .find(|l| l.priority)
                    .or_else(|| here.succ.first())
                    .map(|l| l.lane)
            });
            match next {
                Some(n) => {
                    path.push(n);
                    len += map.lane(n).length();
                    last = n;
                }
                None => break,
            }
        }
        path
    }

    /// The path of an agent: its lane from its projection, then its route.
    pub fn of_agent(map: &MapIndex, a: &AgentState, min_len: f32) -> Self {
        let (s, _, _) = map.lane(a.lane).project(Vector2::new(a.x, a.y));
        let n = (a.route_len as usize).min(a.route.len());
        Self::follow(map, a.lane, s, &a.route[..n], min_len)
    }

    /// Total length ahead of the start point, m.
    pub fn length(&self, map: &MapIndex) -> f32 {
        self.lanes()
            .iter()
            .map(|&l| map.lane(l).length())
            .sum::<f32>()
            - self.s0
    }

    /// Point and direction `s` metres ahead of the start along the path (clamped to its end), and
    /// the index in [`Self::lanes`] of the lane it lies on.
    pub fn at(&self, map: &MapIndex, s: f32) -> (Vector2<f32>, Vector2<f32>, usize) {
        let mut rest = s.max(0.0) + self.s0;
        for (i, &l) in self.lanes().iter().enumerate() {
            let lane = map.lane(l);
            if rest <= lane.length() || i + 1 == self.n {
                let (p, d) = lane.at(rest);
                return (p, d, i);
            }
            rest -= lane.length();
        }
        unreachable!("a path has at least one lane")
    }

    /// Distance from the start to the end of path lane `i` (the stop line before lane `i + 1`).
    pub fn end_of(&self, map: &MapIndex, i: usize) -> f32 {
        self.lanes()[..=i]
            .iter()
            .map(|&l| map.lane(l).length())
            .sum::<f32>()
            - self.s0
    }

    /// Longitudinal position and lateral offset of `p` relative to the path's first `horizon`
    /// metres; `None` when `p` is behind the start.
    pub fn locate(&self, map: &MapIndex, p: Vector2<f32>, horizon: f32) -> Option<(f32, f32)> {
        Samples::of(map, self, horizon).locate(p)
    }

    /// Longitudinal position and lateral offset of the agent whose path this is, at `p`, over the
    /// path's first `horizon` metres. The path starts at the agent's own projection, so `p` is
    /// never refused as behind the start (rounding puts it there every other step); (0, 0) when
    /// the path has a single sample.
    pub fn offset_of(&self, map: &MapIndex, p: Vector2<f32>, horizon: f32) -> (f32, f32) {
        Samples::of(map, self, horizon).offset_of(p)
    }
}

/// Spacing of path samples, m.
pub const SAMPLE_STEP: f32 = 2.0;
/// Most samples of a path (covers 94 m).
pub const MAX_SAMPLES: usize = 48;

/// A path sampled every [`SAMPLE_STEP`] metres from its start, computed once per agent and step so
/// that leader search, crossing checks and steering measure against a polyline.
#[derive(Debug, Clone, Copy)]
pub struct Samples {
    pts: [Vector2<f32>; MAX_SAMPLES],
    n: usize,
    /// Bounding box of the points: (min, max).
    lo: Vector2<f32>,
    hi: Vector2<f32>,
}

impl Samples {
    /// Samples of `path` over its first `horizon` metres.
    pub fn of(map: &MapIndex, path: &Path, horizon: f32) -> Self {
        let mut pts = [Vector2::zeros(); MAX_SAMPLES];
        let total = path.length(map).min(horizon).max(0.0);
        let n = ((total / SAMPLE_STEP).floor() as usize + 1).min(MAX_SAMPLES);
        let mut lo = Vector2::repeat(f32::INFINITY);
        let mut hi = Vector2::repeat(f32::NEG_INFINITY);
        for (k, p) in pts.iter_mut().enumerate().take(n) {
            *p = path.at(map, k as f32 * SAMPLE_STEP).0;
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        Self { pts, n, lo, hi }
    }

    /// The sample points, every [`SAMPLE_STEP`] metres.
    pub fn points(&self) -> &[Vector2<f32>] {
        &self.pts[..self.n]
    }

    /// Longitudinal position and lateral offset (+ = left) of `p` relative to the path; `None`
    /// when `p` is nearest to the start and behind it, or the path has a single sample.
    pub fn locate(&self, p: Vector2<f32>) -> Option<(f32, f32)> {
        self.locate_within(p, f32::INFINITY)
    }

    /// [`Path::offset_of`] on these samples: the agent whose path this is, at `p`, is never
    /// refused as behind the start; (0, 0) when the path has a single sample.
    pub fn offset_of(&self, p: Vector2<f32>) -> (f32, f32) {
        self.nearest(p, f32::INFINITY)
            .map_or((0.0, 0.0), |(along, lat, _)| (along, lat))
    }

    /// [`Samples::locate`] for a point at most `max_lat` from the path: `None` when it is
    /// farther (or behind the start). The same answer as `locate` filtered on `|lat| <= max_lat`,
    /// but a point outside the path's bounding box widened by `max_lat` is refused at once, and
    /// distances are compared squared (the leader and crossing search ask this for every
    /// neighbour, and most are nowhere near the path).
    pub fn locate_within(&self, p: Vector2<f32>, max_lat: f32) -> Option<(f32, f32)> {
        self.nearest(p, max_lat)
            .filter(|&(_, _, behind)| !behind)
            .map(|(along, lat, _)| (along, lat))
    }

    /// The nearest point of the path to `p` if it is at most `max_lat` away: (distance along,
    /// lateral offset (+ = left), whether `p` is nearest to the start and behind it).
    fn nearest(&self, p: Vector2<f32>, max_lat: f32) -> Option<(f32, f32, bool)> {
        if p.x < self.lo.x - max_lat
            || p.y < self.lo.y - max_lat
            || p.x > self.hi.x + max_lat
            || p.y > self.hi.y + max_lat
        {
            return None;
        }
        let pts = self.points();
        let mut best: Option<(f32, usize, f32)> = None; // (squared distance, segment, t)
        for (k, w) in pts.windows(2).enumerate() {
            let seg = w[1] - w[0];
            let len2 = seg.norm_squared();
            if len2 < 1e-6 {
                continue;
            }
            let t = ((p - w[0]).dot(&seg) / len2).clamp(0.0, 1.0);
            let d2 = (p - (w[0] + seg * t)).norm_squared();
            if best.is_none_or(|b| d2 < b.0) {
                best = Some((d2, k, t));
            }
        }
        let (d2, k, t) = best?;
        let d = d2.sqrt();
        if d > max_lat {
            return None;
        }
        let (a, seg) = (pts[k], pts[k + 1] - pts[k]);
        let cross = seg.x * (p - a).y - seg.y * (p - a).x;
        let along = k as f32 * SAMPLE_STEP + t * seg.norm();
        let behind = along < 1e-3 && (p - pts[0]).dot(&(pts[1] - pts[0])) < 0.0;
        Some((along, if cross >= 0.0 { d } else { -d }, behind))
    }

    /// The highest speed at which the agent can follow the path's curves ahead: at each sample
    /// the speed that keeps lateral acceleration under `a_lat`, relaxed by the distance left to
    /// brake for it at `decel`.
    pub fn curve_speed(&self, a_lat: f32, decel: f32) -> f32 {
        let pts = self.points();
        let mut v = f32::INFINITY;
        // Turn over a 4 m baseline each side, so that small kinks where lanes join do not count
        // as sharp curves.
        for k in 2..pts.len().saturating_sub(2) {
            let d1 = pts[k] - pts[k - 2];
            let d2 = pts[k + 2] - pts[k];
            let turn = (d1.x * d2.y - d1.y * d2.x).atan2(d1.dot(&d2)).abs();
            let kappa = turn / (2.0 * SAMPLE_STEP);
            if kappa > 1e-3 {
                let v_here = (a_lat / kappa).sqrt();
                let dist = k as f32 * SAMPLE_STEP;
                v = v.min((v_here * v_here + 2.0 * decel * dist).sqrt());
            }
        }
        v
    }

    /// The first place where this path and `other` come within `clearance` of each other:
    /// (distance along this path, distance along `other`).
    pub fn crossing(&self, other: &Samples, clearance: f32) -> Option<(f32, f32)> {
        let theirs = other.points();
        for (k, p) in self.points().iter().enumerate() {
            if let Some(l) = theirs
                .iter()
                .position(|q| (p - q).norm_squared() < clearance * clearance)
            {
                return Some((k as f32 * SAMPLE_STEP, l as f32 * SAMPLE_STEP));
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::map::tests::two_lane_road;

    #[test]
    fn locate_within_is_locate_filtered_on_the_lateral_offset() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let path = Path::follow(&map, 0, 60.0, &[2], 80.0);
        let samples = Samples::of(&map, &path, 80.0);
        for k in 0..400 {
            let p = Vector2::new(40.0 + (k % 20) as f32 * 7.3, -9.0 + (k / 20) as f32 * 0.93);
            for max_lat in [0.5f32, 1.2, 2.0, 5.0] {
                let want = samples.locate(p).filter(|&(_, lat)| lat.abs() <= max_lat);
                assert_eq!(
                    samples.locate_within(p, max_lat),
                    want,
                    "{p:?} within {max_lat}"
                );
            }
        }
    }

    #[test]
    fn follows_the_route_across_lanes() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let p = Path::follow(&map, 0, 90.0, &[2], 30.0);
        assert_eq!(p.lanes(), &[0, 2]);
        let (q, _, i) = p.at(&map, 20.0);
        assert!((q.x - 110.0).abs() < 1e-3 && i == 1);
        assert!((p.end_of(&map, 0) - 10.0).abs() < 1e-4);
    }

    #[test]
    fn curves_ahead_limit_the_speed_and_straights_do_not() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let straight = Samples::of(&map, &Path::follow(&map, 0, 10.0, &[2], 100.0), 60.0);
        assert!(straight.curve_speed(2.5, 2.0).is_infinite());
        // A quarter circle of radius 10 m sampled as a lane.
        let mut els = vec![hilo_wire::types::MapElement::lane(
            0, "arc", 13.9, 3.2, 15.7, 0,
        )];
        for k in 0..=16 {
            let a = core::f32::consts::FRAC_PI_2 * k as f32 / 16.0;
            els.push(hilo_wire::types::MapElement::point(
                10.0 * a.sin(),
                10.0 - 10.0 * a.cos(),
            ));
        }
        let arc = MapIndex::build(&els, 0).unwrap();
        let v = Samples::of(&arc, &Path::on(0, 0.0), 15.0).curve_speed(2.5, 2.0);
        // sqrt(2.5 · 10) = 5 m/s on the arc, a little more allowed 2 m before it.
        assert!(v > 4.5 && v < 6.5, "curve speed {v}");
    }

    #[test]
    fn the_agent_itself_is_never_behind_its_own_path() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        // Its path starts at its projection; a hair behind it, as rounding puts it.
        let p = Path::follow(&map, 0, 10.0, &[2], 100.0);
        let me = Vector2::new(10.0 - 1e-4, 1.5);
        assert!(p.locate(&map, me, 60.0).is_none());
        let (along, lat) = p.offset_of(&map, me, 60.0);
        assert!(
            along.abs() < 1e-3 && (lat - 1.5).abs() < 1e-3,
            "{along} {lat}"
        );
    }

    #[test]
    fn locates_points_ahead_and_ignores_points_behind() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let p = Path::follow(&map, 0, 10.0, &[2], 100.0);
        let (s, lat) = p.locate(&map, Vector2::new(40.0, 0.5), 60.0).unwrap();
        assert!((s - 30.0).abs() < 1e-3 && (lat - 0.5).abs() < 1e-3);
        assert!(p.locate(&map, Vector2::new(5.0, 0.0), 60.0).is_none());
    }
}
