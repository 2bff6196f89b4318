//! The map of one session: lanes as polylines with width, speed limit, successors (with the signal
//! slot of each connection) and lateral neighbours, plus a uniform grid for nearest-lane queries.
//!
//! Built once at session open from the uploaded [`MapElement`] records; read-only afterwards.
//! Lanes without two distinct centreline points are kept as short segments
//! ([`super::repair`]); the repairs are listed in [`MapIndex::repairs`].

use super::repair::{LaneRepair, SAME_POINT_M, repair_degenerate};
use hilo_wire::types::{
    FOE_YIELD, LANE_INTERNAL, LINK_PRIORITY, MapElement, MapElementKind, NEIGHBOUR_LEFT,
    NEIGHBOUR_RIGHT, NONE_U32, read_str,
};
use nalgebra::Vector2;
use std::collections::HashMap;

/// Side of a grid cell, metres.
const CELL: f32 = 20.0;

/// A connection from a lane to a successor lane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Link {
    /// Successor lane index.
    pub lane: u32,
    /// Signal slot of the connection, or [`NONE_U32`].
    pub slot: u32,
    /// The connection has right of way.
    pub priority: bool,
}

/// A conflict between two internal lanes of a junction, from the network's junction logic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Foe {
    /// The conflicting internal lane.
    pub lane: u32,
    /// A vehicle on this lane gives way to one on the foe lane (on a signalled connection only
    /// while its signal is a minor green).
    pub yields: bool,
}

/// One lane.
#[derive(Debug, Clone)]
pub struct Lane {
    /// SUMO lane id.
    pub name: String,
    /// Centreline points.
    pub pts: Vec<Vector2<f32>>,
    /// Arc length at each point.
    pub cum: Vec<f32>,
    /// Speed limit, m/s.
    pub speed_limit: f32,
    /// Width, m.
    pub width: f32,
    /// Inside a junction.
    pub internal: bool,
    /// Outgoing connections.
    pub succ: Vec<Link>,
    /// Conflicting internal lanes (internal lanes of maps that carry junction logic only).
    pub foes: Vec<Foe>,
    /// Lane to the left, if any.
    pub left: Option<u32>,
    /// Lane to the right, if any.
    pub right: Option<u32>,
    /// The internal successor at whose start this internal lane waits (SUMO's internal junction:
    /// the link into it gives way, and every way this lane gives way to is crossed beyond that
    /// point), if any.
    pub wait_into: Option<u32>,
    /// Where along this lane a vehicle waiting at its wait point stands with its front bumper: the
    /// end of the lane, or short of it where the lane already comes within a vehicle's width of a
    /// way the wait point gives way to (SUMO places wait points for vehicles without a body), m.
    pub wait_at: f32,
    /// An internal lane of a way through its junction that turns back (a U-turn): the way leaves
    /// in the direction opposite to the one it came in.
    pub turnaround: bool,
}

/// How far along a lane from a vehicle's projection its direction is compared with the
/// vehicle's heading, m ([`Lane::runs_along`]).
pub const ALONG_WINDOW: f32 = 2.5;

impl Lane {
    /// Length along the centreline, m.
    pub fn length(&self) -> f32 {
        *self
            .cum
            .last()
            .expect("a lane has at least two points: made so at build")
    }

    /// Point and unit direction at arc length `s` (clamped to the lane).
    pub fn at(&self, s: f32) -> (Vector2<f32>, Vector2<f32>) {
        let s = s.clamp(0.0, self.length());
        let i = match self.cum.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(self.pts.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.pts.len() - 2),
        };
        let seg = self.pts[i + 1] - self.pts[i];
        let len = self.cum[i + 1] - self.cum[i];
        let dir = if len > 1e-6 {
            seg / len
        } else {
            Vector2::new(1.0, 0.0)
        };
        (self.pts[i] + dir * (s - self.cum[i]), dir)
    }

    /// Projection of `p` on the centreline: (arc length, signed lateral offset (+ = left), distance).
    pub fn project(&self, p: Vector2<f32>) -> (f32, f32, f32) {
        let mut best = (0.0, 0.0, f32::INFINITY);
        for i in 0..self.pts.len() - 1 {
            let a = self.pts[i];
            let seg = self.pts[i + 1] - a;
            let len2 = seg.norm_squared();
            let t = if len2 > 1e-9 {
                ((p - a).dot(&seg) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let q = a + seg * t;
            let d = (p - q).norm();
            if d < best.2 {
                let cross = seg.x * (p - a).y - seg.y * (p - a).x;
                let lat = if cross >= 0.0 { d } else { -d };
                best = (self.cum[i] + t * len2.sqrt(), lat, d);
            }
        }
        best
    }

    /// Whether the lane runs the way of unit vector `dir` (within 60°) somewhere within
    /// [`ALONG_WINDOW`] of arc length `s`. At a corner drawn as one vertex, a vehicle turning
    /// through it projects past the vertex while still facing the segment before it: the lane
    /// runs its way there, though not where it projects.
    pub fn runs_along(&self, s: f32, dir: Vector2<f32>) -> bool {
        let (lo, hi) = (s - ALONG_WINDOW, s + ALONG_WINDOW);
        (0..self.pts.len() - 1).any(|i| {
            let len = self.cum[i + 1] - self.cum[i];
            len > 1e-6
                && self.cum[i + 1] >= lo
                && self.cum[i] <= hi
                && (self.pts[i + 1] - self.pts[i]).dot(&dir) / len > 0.5
        })
    }

    /// The connection to `next`, if the lane has one.
    pub fn link_to(&self, next: u32) -> Option<&Link> {
        self.succ.iter().find(|l| l.lane == next)
    }

    /// The conflict with internal lane `other`, if the junction logic has one.
    pub fn foe(&self, other: u32) -> Option<&Foe> {
        self.foes.iter().find(|f| f.lane == other)
    }
}

/// The internal successor at whose start internal lane `lane` waits, if any (see
/// [`Lane::wait_into`]); `lanes` holds every lane, references checked.
fn wait_into(lane: &Lane, lanes: &[Lane]) -> Option<u32> {
    if !lane.internal {
        return None;
    }
    let next = lane
        .succ
        .iter()
        .find(|s| !s.priority && lanes[s.lane as usize].internal)?
        .lane;
    let second = &lanes[next as usize];
    lane.foes
        .iter()
        .filter(|f| f.yields)
        .all(|f| second.foe(f.lane).is_some())
        .then_some(next)
}

/// Distance between a waiting vehicle's path and a way it gives way to below which its body
/// stands in that way: two half vehicle widths and a margin, m.
const WAIT_CLEARANCE: f32 = 2.1;

/// Room kept between the front bumper and the first point of the path that close, m.
const WAIT_MARGIN: f32 = 1.0;

/// [`Lane::wait_at`] of `lane` (`lanes` with their arc lengths).
fn wait_at(lane: &Lane, lanes: &[Lane]) -> f32 {
    let Some(next) = lane.wait_into else {
        return lane.length();
    };
    let ways: Vec<&Lane> = lanes[next as usize]
        .foes
        .iter()
        .filter(|f| f.yields)
        .map(|f| &lanes[f.lane as usize])
        .collect();
    let steps = (lane.length() / 0.5).ceil() as usize;
    (0..=steps)
        .map(|k| lane.length() * k as f32 / steps.max(1) as f32)
        .find(|&s| {
            let (p, _) = lane.at(s);
            ways.iter().any(|w| w.project(p).2 < WAIT_CLEARANCE)
        })
        .map_or(lane.length(), |s| (s - WAIT_MARGIN).max(0.0))
}

/// Why a map upload was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MapError {
    /// The upload has no lanes.
    #[error("map has no lanes")]
    Empty,
    /// A record of unknown kind.
    #[error("map record {record}: unknown kind {kind}")]
    UnknownKind {
        /// Record index.
        record: usize,
        /// The kind value.
        kind: u32,
    },
    /// A point, successor or neighbour before any lane.
    #[error("map record {record}: {what} before the first lane")]
    Orphan {
        /// Record index.
        record: usize,
        /// Which record kind.
        what: &'static str,
    },
    /// Lanes must come in index order 0, 1, 2 ….
    #[error("map record {record}: lane index {got}, expected {expected}")]
    LaneOrder {
        /// Record index.
        record: usize,
        /// Index given.
        got: u32,
        /// Index expected.
        expected: u32,
    },
    /// A non-finite or out-of-range number.
    #[error("map record {record} (lane {lane}): field `{field}` is {value}")]
    BadValue {
        /// Record index.
        record: usize,
        /// Lane name.
        lane: String,
        /// Field name.
        field: &'static str,
        /// The value.
        value: f32,
    },
    /// A lane with no centreline point and no connected lane to anchor it at.
    #[error("lane {lane} has no centreline point and no connected lane with one")]
    NoShape {
        /// Lane name.
        lane: String,
    },
    /// A successor or neighbour names a lane the map does not have.
    #[error("lane {lane}: {what} refers to lane index {index}, but the map has {lanes} lanes")]
    UnknownLane {
        /// Lane name.
        lane: String,
        /// "successor", "neighbour" or "foe".
        what: &'static str,
        /// The index.
        index: u32,
        /// Number of lanes.
        lanes: usize,
    },
    /// A signal slot beyond the session's declared slot count.
    #[error("lane {lane}: signal slot {slot} ≥ declared signal_slots {slots}")]
    BadSlot {
        /// Lane name.
        lane: String,
        /// The slot.
        slot: u32,
        /// Declared slot count.
        slots: u32,
    },
}

/// A session's map with its spatial index.
#[derive(Debug)]
pub struct MapIndex {
    /// Lanes by index.
    pub lanes: Vec<Lane>,
    /// The degenerate lanes that were kept as segments, in lane order.
    pub repairs: Vec<LaneRepair>,
    junction_logic: bool,
    grid: HashMap<(i32, i32), Vec<u32>>,
}

fn cell_of(p: Vector2<f32>) -> (i32, i32) {
    ((p.x / CELL).floor() as i32, (p.y / CELL).floor() as i32)
}

/// The lanes of an upload, each with what its records attach to it, and the length each lane
/// record states.
fn read_records(
    records: &[MapElement],
    signal_slots: u32,
) -> Result<(Vec<Lane>, Vec<f32>), MapError> {
    let mut lanes: Vec<Lane> = Vec::new();
    let mut stated_length: Vec<f32> = Vec::new();
    for (r, e) in records.iter().enumerate() {
        let kind = match e.kind {
            1 => MapElementKind::Lane,
            2 => MapElementKind::Point,
            3 => MapElementKind::Successor,
            4 => MapElementKind::Neighbour,
            5 => MapElementKind::Foe,
            k => return Err(MapError::UnknownKind { record: r, kind: k }),
        };
        if kind == MapElementKind::Lane {
            if e.index as usize != lanes.len() {
                return Err(MapError::LaneOrder {
                    record: r,
                    got: e.index,
                    expected: lanes.len() as u32,
                });
            }
            stated_length.push(e.c);
            lanes.push(lane_of_record(r, e)?);
            continue;
        }
        let what = match kind {
            MapElementKind::Point => "point",
            MapElementKind::Successor => "successor",
            MapElementKind::Foe => "foe",
            _ => "neighbour",
        };
        let lane = lanes
            .last_mut()
            .ok_or(MapError::Orphan { record: r, what })?;
        attach(lane, kind, r, e, signal_slots)?;
    }
    Ok((lanes, stated_length))
}

fn bad_value(record: usize, lane: &str, field: &'static str, value: f32) -> MapError {
    MapError::BadValue {
        record,
        lane: lane.to_string(),
        field,
        value,
    }
}

/// A lane from its record `r`, its values checked.
fn lane_of_record(r: usize, e: &MapElement) -> Result<Lane, MapError> {
    let name = read_str(&e.name);
    if !(e.a.is_finite() && e.a >= 0.0 && e.a < 100.0) {
        return Err(bad_value(r, &name, "speed_limit", e.a));
    }
    if !(e.b.is_finite() && e.b > 0.0 && e.b < 50.0) {
        return Err(bad_value(r, &name, "width", e.b));
    }
    if !(e.c.is_finite() && e.c >= 0.0) {
        return Err(bad_value(r, &name, "length", e.c));
    }
    Ok(Lane {
        name,
        pts: Vec::new(),
        cum: Vec::new(),
        speed_limit: e.a,
        width: e.b,
        internal: e.flags & LANE_INTERNAL != 0,
        succ: Vec::new(),
        foes: Vec::new(),
        left: None,
        right: None,
        wait_into: None,
        wait_at: 0.0,
        turnaround: false,
    })
}

/// Attaches record `r` (a point, successor, foe or neighbour) to the lane it follows.
fn attach(
    lane: &mut Lane,
    kind: MapElementKind,
    r: usize,
    e: &MapElement,
    signal_slots: u32,
) -> Result<(), MapError> {
    match kind {
        MapElementKind::Point => {
            if !e.a.is_finite() || e.a.abs() > 1e7 {
                return Err(bad_value(r, &lane.name, "x", e.a));
            }
            if !e.b.is_finite() || e.b.abs() > 1e7 {
                return Err(bad_value(r, &lane.name, "y", e.b));
            }
            let p = Vector2::new(e.a, e.b);
            // Drop repeated points: they carry no direction.
            if lane
                .pts
                .last()
                .is_none_or(|q| (p - q).norm() > SAME_POINT_M)
            {
                lane.pts.push(p);
            }
        }
        MapElementKind::Successor => {
            if e.slot != NONE_U32 && e.slot >= signal_slots {
                return Err(MapError::BadSlot {
                    lane: lane.name.clone(),
                    slot: e.slot,
                    slots: signal_slots,
                });
            }
            lane.succ.push(Link {
                lane: e.index,
                slot: e.slot,
                priority: e.flags & LINK_PRIORITY != 0,
            });
        }
        MapElementKind::Foe => lane.foes.push(Foe {
            lane: e.index,
            yields: e.flags & FOE_YIELD != 0,
        }),
        MapElementKind::Neighbour => {
            if e.flags & NEIGHBOUR_LEFT != 0 {
                lane.left = Some(e.index);
            } else if e.flags & NEIGHBOUR_RIGHT != 0 {
                lane.right = Some(e.index);
            }
        }
        MapElementKind::Lane => unreachable!("lane records start a lane, they are not attached"),
    }
    Ok(())
}

/// Below this cosine of the angle between the directions into and out of a way through a
/// junction, the way turns back.
const TURNAROUND_COS: f32 = -0.8;

/// The internal lanes of every way through a junction that turns back (see [`Lane::turnaround`]):
/// from a normal lane along internal lanes to the next normal lane, the direction at the end
/// opposite to the direction the normal lane ends in. A lane on two such ways is listed twice.
fn turnarounds(lanes: &[Lane]) -> Vec<u32> {
    let mut out = Vec::new();
    for lane in lanes.iter().filter(|l| !l.internal) {
        let (_, into) = lane.at(lane.length());
        for link in &lane.succ {
            let mut way: Vec<u32> = Vec::new();
            let mut next = Some(link.lane);
            while let Some(i) = next.filter(|&i| lanes[i as usize].internal && !way.contains(&i)) {
                way.push(i);
                next = lanes[i as usize].succ.first().map(|l| l.lane);
            }
            let Some(&last) = way.last() else {
                continue;
            };
            let last = &lanes[last as usize];
            let (_, out_of) = last.at(last.length());
            if into.dot(&out_of) < TURNAROUND_COS {
                out.extend(way);
            }
        }
    }
    out
}

/// Refuses a successor, foe or neighbour that names no lane of the map.
fn check_references(lanes: &[Lane]) -> Result<(), MapError> {
    let n = lanes.len();
    for lane in lanes {
        let refs = lane
            .succ
            .iter()
            .map(|l| ("successor", l.lane))
            .chain(lane.foes.iter().map(|f| ("foe", f.lane)))
            .chain(lane.left.map(|l| ("neighbour", l)))
            .chain(lane.right.map(|l| ("neighbour", l)));
        for (what, index) in refs {
            if index as usize >= n {
                return Err(MapError::UnknownLane {
                    lane: lane.name.clone(),
                    what,
                    index,
                    lanes: n,
                });
            }
        }
    }
    Ok(())
}

/// Which lanes cross each grid cell: every lane sampled every half cell, so that every cell it
/// crosses knows it.
fn cell_grid(lanes: &[Lane]) -> HashMap<(i32, i32), Vec<u32>> {
    let mut grid: HashMap<(i32, i32), Vec<u32>> = HashMap::new();
    for (i, lane) in lanes.iter().enumerate() {
        let steps = (lane.length() / (0.5 * CELL)).ceil() as usize + 1;
        for k in 0..=steps {
            let (p, _) = lane.at(lane.length() * k as f32 / steps as f32);
            let cell = grid.entry(cell_of(p)).or_default();
            if cell.last() != Some(&(i as u32)) && !cell.contains(&(i as u32)) {
                cell.push(i as u32);
            }
        }
    }
    grid
}

impl MapIndex {
    /// Builds the map from upload records; `signal_slots` is the session's declared slot count.
    pub fn build(records: &[MapElement], signal_slots: u32) -> Result<Self, MapError> {
        let (mut lanes, stated_length) = read_records(records, signal_slots)?;
        if lanes.is_empty() {
            return Err(MapError::Empty);
        }
        check_references(&lanes)?;
        let waits: Vec<Option<u32>> = lanes.iter().map(|l| wait_into(l, &lanes)).collect();
        for (lane, w) in lanes.iter_mut().zip(waits) {
            lane.wait_into = w;
        }
        let repairs =
            repair_degenerate(&mut lanes, &stated_length).map_err(|i| MapError::NoShape {
                lane: lanes[i].name.clone(),
            })?;
        for lane in &mut lanes {
            let mut s = 0.0;
            lane.cum.push(0.0);
            for w in lane.pts.windows(2) {
                s += (w[1] - w[0]).norm();
                lane.cum.push(s);
            }
        }
        let wait_at: Vec<f32> = lanes.iter().map(|l| wait_at(l, &lanes)).collect();
        for (lane, w) in lanes.iter_mut().zip(wait_at) {
            lane.wait_at = w;
        }
        for i in turnarounds(&lanes) {
            lanes[i as usize].turnaround = true;
        }
        Ok(Self {
            junction_logic: lanes.iter().any(|l| !l.foes.is_empty()),
            grid: cell_grid(&lanes),
            lanes,
            repairs,
        })
    }

    /// Whether the map carries the network's junction logic (foe records).
    pub fn has_junction_logic(&self) -> bool {
        self.junction_logic
    }

    /// Number of lanes.
    pub fn len(&self) -> usize {
        self.lanes.len()
    }

    /// Whether the map has no lanes (never true for a built map).
    pub fn is_empty(&self) -> bool {
        self.lanes.is_empty()
    }

    /// Lane by index.
    pub fn lane(&self, i: u32) -> &Lane {
        &self.lanes[i as usize]
    }

    /// The lane nearest to `p` whose direction there is within 60° of `heading`, if one is within
    /// `max_dist` metres: for agents the simulator reports off any lane (e.g. mid-junction).
    pub fn match_lane(&self, p: Vector2<f32>, heading: f32, max_dist: f32) -> Option<u32> {
        let mut cand = Vec::new();
        self.lanes_near(p, max_dist, &mut cand);
        let dir = Vector2::new(heading.cos(), heading.sin());
        cand.into_iter()
            .filter_map(|l| {
                let lane = self.lane(l);
                let (s, _, d) = lane.project(p);
                (d <= max_dist && lane.runs_along(s, dir)).then_some((d, l))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, l)| l)
    }

    /// Appends to `out` the lanes with a grid cell within `radius` of `p` (each once, unordered).
    pub fn lanes_near(&self, p: Vector2<f32>, radius: f32, out: &mut Vec<u32>) {
        let (cx, cy) = cell_of(p);
        let r = (radius / CELL).ceil() as i32;
        let start = out.len();
        for dx in -r..=r {
            for dy in -r..=r {
                if let Some(cell) = self
                    .grid
                    .get(&(cx.saturating_add(dx), cy.saturating_add(dy)))
                {
                    for &l in cell {
                        if !out[start..].contains(&l) {
                            out.push(l);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::scene::repair::Toward;

    /// Two straight parallel lanes along +x (0 right, 1 left), 100 m, each followed by lane 2
    /// (0 through signal slot 0), lane 2 continuing 50 m further.
    pub fn two_lane_road() -> Vec<MapElement> {
        vec![
            MapElement::lane(0, "e_0", 13.9, 3.2, 100.0, 0),
            MapElement::point(0.0, 0.0),
            MapElement::point(100.0, 0.0),
            MapElement::successor(2, 0, LINK_PRIORITY),
            MapElement::neighbour(1, NEIGHBOUR_LEFT),
            MapElement::lane(1, "e_1", 13.9, 3.2, 100.0, 0),
            MapElement::point(0.0, 3.2),
            MapElement::point(100.0, 3.2),
            MapElement::neighbour(0, NEIGHBOUR_RIGHT),
            MapElement::lane(2, "f_0", 13.9, 3.2, 50.0, 0),
            MapElement::point(100.0, 0.0),
            MapElement::point(150.0, 0.0),
        ]
    }

    #[test]
    fn builds_lanes_with_lengths_links_and_neighbours() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        assert_eq!(map.len(), 3);
        assert_eq!(map.lane(0).length(), 100.0);
        assert_eq!(map.lane(0).link_to(2).map(|l| l.slot), Some(0));
        assert_eq!(map.lane(0).left, Some(1));
        assert_eq!(map.lane(1).right, Some(0));
    }

    #[test]
    fn projection_gives_arc_length_and_signed_offset() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let (s, lat, d) = map.lane(0).project(Vector2::new(30.0, 1.0));
        assert!((s - 30.0).abs() < 1e-4 && (lat - 1.0).abs() < 1e-4 && (d - 1.0).abs() < 1e-4);
        let (_, lat, _) = map.lane(0).project(Vector2::new(30.0, -2.0));
        assert!(lat < 0.0);
    }

    #[test]
    fn nearby_lanes_are_found_through_the_grid() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let mut out = Vec::new();
        map.lanes_near(Vector2::new(140.0, 0.0), 5.0, &mut out);
        assert!(out.contains(&2));
    }

    #[test]
    fn matches_an_off_lane_position_to_the_nearest_lane_going_its_way() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        assert_eq!(map.match_lane(Vector2::new(50.0, 2.9), 0.0, 5.0), Some(1));
        assert_eq!(map.match_lane(Vector2::new(50.0, 0.4), 0.1, 5.0), Some(0));
        // Facing the other way: no lane goes there.
        assert_eq!(map.match_lane(Vector2::new(50.0, 0.4), 3.1, 5.0), None);
        assert_eq!(map.match_lane(Vector2::new(50.0, 40.0), 0.0, 5.0), None);
    }

    #[test]
    fn refuses_a_successor_to_a_lane_that_does_not_exist() {
        let mut m = two_lane_road();
        m[3] = MapElement::successor(9, NONE_U32, 0);
        let err = MapIndex::build(&m, 1).unwrap_err();
        assert!(
            matches!(err, MapError::UnknownLane { index: 9, .. }),
            "{err}"
        );
    }

    #[test]
    fn foe_records_give_the_junction_logic_and_a_foe_must_exist() {
        let mut m = two_lane_road();
        assert!(!MapIndex::build(&m, 1).unwrap().has_junction_logic());
        // Lane 2 (the last opened) conflicts with lane 1 and gives way to it.
        m.push(MapElement::foe(1, FOE_YIELD));
        let map = MapIndex::build(&m, 1).unwrap();
        assert!(map.has_junction_logic());
        assert_eq!(
            map.lane(2).foe(1),
            Some(&Foe {
                lane: 1,
                yields: true
            })
        );
        assert_eq!(map.lane(2).foe(0), None);
        m.push(MapElement::foe(7, 0));
        let err = MapIndex::build(&m, 1).unwrap_err();
        assert!(
            matches!(
                err,
                MapError::UnknownLane {
                    what: "foe",
                    index: 7,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn refuses_a_nan_point_naming_the_lane_and_field() {
        let mut m = two_lane_road();
        m[1] = MapElement::point(f32::NAN, 0.0);
        let err = MapIndex::build(&m, 1).unwrap_err().to_string();
        assert!(err.contains("e_0") && err.contains("`x`"), "{err}");
    }

    /// A 0.1 m internal lane between lanes 0 and 2 of [`two_lane_road`] (0 → 3 → 2) whose two
    /// points coincide, as SUMO writes some.
    fn with_a_lane_of_one_point(stated_length: f32) -> Vec<MapElement> {
        let mut m = two_lane_road();
        m[3] = MapElement::successor(3, 0, LINK_PRIORITY);
        m.extend([
            MapElement::lane(3, ":j_0_0", 13.9, 3.2, stated_length, LANE_INTERNAL),
            MapElement::point(100.0, 0.0),
            MapElement::point(100.0, 0.0),
            MapElement::successor(2, NONE_U32, LINK_PRIORITY),
        ]);
        m
    }

    #[test]
    fn a_lane_of_one_point_is_kept_as_a_segment_of_its_length_toward_its_successor() {
        let mut m = with_a_lane_of_one_point(0.1);
        // the successor starts 0.1 m further on, as SUMO's shapes do
        m[10] = MapElement::point(100.1, 0.0);
        let map = MapIndex::build(&m, 1).unwrap();
        let lane = map.lane(3);
        assert_eq!(lane.pts.len(), 2);
        assert!((lane.length() - 0.1).abs() < 1e-5);
        let (_, dir) = lane.at(0.05);
        assert!((dir.x - 1.0).abs() < 1e-5, "{dir:?}");
        assert_eq!(map.repairs.len(), 1);
        let r = &map.repairs[0];
        assert_eq!(
            (r.lane.as_str(), r.points, r.toward),
            (":j_0_0", 1, Toward::Successor)
        );
        let text = r.to_string();
        assert!(
            text.contains(":j_0_0") && text.contains("f_0") && text.contains("0.10 m"),
            "{text}"
        );
        // the lane is usable: found near its point, projected onto
        let mut near = Vec::new();
        map.lanes_near(Vector2::new(100.05, 0.0), 1.0, &mut near);
        assert!(near.contains(&3));
    }

    #[test]
    fn a_lane_whose_successor_starts_on_it_continues_its_predecessor() {
        // successor f_0 starts at (100, 0), the very point of the degenerate lane
        let map = MapIndex::build(&with_a_lane_of_one_point(0.1), 1).unwrap();
        let r = &map.repairs[0];
        assert_eq!(
            (r.toward, r.neighbour.as_str()),
            (Toward::Predecessor, "e_0")
        );
        let (_, dir) = map.lane(3).at(0.0);
        assert!((dir.x - 1.0).abs() < 1e-5, "{dir:?}");
    }

    #[test]
    fn a_lane_of_zero_length_still_gets_a_direction() {
        let map = MapIndex::build(&with_a_lane_of_one_point(0.0), 1).unwrap();
        assert!(map.lane(3).length() > 0.0);
    }

    #[test]
    fn a_lane_with_no_point_and_no_connection_is_refused_by_name() {
        let mut m = two_lane_road();
        m.push(MapElement::lane(3, "lonely_0", 13.9, 3.2, 10.0, 0));
        let err = MapIndex::build(&m, 1).unwrap_err();
        assert_eq!(
            err,
            MapError::NoShape {
                lane: "lonely_0".into()
            }
        );
    }

    #[test]
    fn a_sound_map_needs_no_repair() {
        assert!(
            MapIndex::build(&two_lane_road(), 1)
                .unwrap()
                .repairs
                .is_empty()
        );
    }

    #[test]
    fn refuses_a_signal_slot_beyond_the_declared_count() {
        let err = MapIndex::build(&two_lane_road(), 0).unwrap_err();
        assert!(matches!(
            err,
            MapError::BadSlot {
                slot: 0,
                slots: 0,
                ..
            }
        ));
    }
}
