//! The road map sent on session open: SUMO's lanes (internal junction lanes included) as
//! [`MapElement`] records, and the global numbering of traffic-light links into signal slots.
//!
//! Upload order, for each lane index `i` in `0..n`: the `Lane` record, its centreline `Point`s,
//! its `Successor`s (the internal `via` lane when the link has one, else the approached lane; with
//! the signal slot of that connection), then its `Neighbour`s (lanes of the same edge: SUMO lane
//! index + 1 is to the left, − 1 to the right).
//!
//! Signal slots: traffic lights in sorted id order, each taking as many consecutive slots as it
//! has link indices; the slot of a connection is `base(tls) + link index`.

use hilo_wire::{
    FOE_YIELD, LANE_INTERNAL, LINK_PRIORITY, MAX_SIGNAL_SLOTS, MapElement, NEIGHBOUR_LEFT,
    NEIGHBOUR_RIGHT, NONE_U32,
};
use std::collections::HashMap;

/// A lane as read from SUMO.
#[derive(Debug, Clone, PartialEq)]
pub struct LaneRaw {
    /// SUMO lane id (`<edge>_<index>`; internal lanes start with `:`).
    pub id: String,
    /// SUMO edge id.
    pub edge: String,
    /// Speed limit, m/s.
    pub speed_limit: f64,
    /// Width, m.
    pub width: f64,
    /// Length, m.
    pub length: f64,
    /// Centreline, m.
    pub shape: Vec<(f64, f64)>,
    /// Outgoing connections.
    pub links: Vec<LaneLink>,
    /// Internal lanes of the same junction whose paths conflict with this one (internal lanes
    /// only; SUMO's `lane.getInternalFoes`).
    pub internal_foes: Vec<String>,
}

/// One outgoing connection of a lane.
#[derive(Debug, Clone, PartialEq)]
pub struct LaneLink {
    /// The approached lane.
    pub to: String,
    /// The internal lane the connection runs through, or empty.
    pub via: String,
    /// Whether the connection has right of way.
    pub priority: bool,
    /// The lanes whose connections this one gives way to (SUMO's `lane.getFoes`: the junction
    /// logic's response).
    pub yields_to: Vec<String>,
}

/// A traffic light as read from SUMO.
#[derive(Debug, Clone, PartialEq)]
pub struct TlsRaw {
    /// Traffic-light id.
    pub id: String,
    /// Per link index: the `(from, to, via)` lanes it controls.
    pub links: Vec<Vec<(String, String, String)>>,
}

/// A traffic light's range of signal slots.
#[derive(Debug, Clone, PartialEq)]
pub struct LightSlots {
    /// Traffic-light id.
    pub id: String,
    /// First slot.
    pub base: u32,
    /// Number of slots (link indices).
    pub count: u32,
}

/// The global numbering of traffic-light links.
#[derive(Debug, Clone, Default)]
pub struct SignalSlots {
    lights: Vec<LightSlots>,
    total: u32,
    by_connection: HashMap<(String, String), u32>,
}

impl SignalSlots {
    /// Numbers the links of `tls`: lights in sorted id order, `base + link index` each.
    pub fn assign(tls: &[TlsRaw]) -> Self {
        let mut order: Vec<&TlsRaw> = tls.iter().collect();
        order.sort_by(|a, b| a.id.cmp(&b.id));
        let mut s = Self::default();
        for t in order {
            let base = s.total;
            for (i, links) in t.links.iter().enumerate() {
                for (from, to, _via) in links {
                    s.by_connection
                        .entry((from.clone(), to.clone()))
                        .or_insert(base + i as u32);
                }
            }
            s.lights.push(LightSlots {
                id: t.id.clone(),
                base,
                count: t.links.len() as u32,
            });
            s.total += t.links.len() as u32;
        }
        s
    }

    /// Total number of slots.
    pub fn total(&self) -> u32 {
        self.total
    }

    /// The lights in slot order.
    pub fn lights(&self) -> &[LightSlots] {
        &self.lights
    }

    /// The slot of the connection `from` → `to`, or [`NONE_U32`] when no light controls it.
    pub fn slot(&self, from: &str, to: &str) -> u32 {
        self.by_connection
            .get(&(from.to_string(), to.to_string()))
            .copied()
            .unwrap_or(NONE_U32)
    }
}

/// Failure to build the map.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// More traffic-light links than the protocol's signal array holds.
    #[error(
        "the network has {0} traffic-light links; the protocol carries at most {MAX_SIGNAL_SLOTS}"
    )]
    TooManySignals(u32),
}

/// The junction logic of every internal lane: its conflicting internal lanes, each with whether
/// it gives way. An internal lane is entered by one connection (from the lane before it, through
/// it or straight to it); it gives way to a foe when the lane before the foe is one whose
/// connections that entering connection yields to.
fn foes(lanes: &[LaneRaw]) -> HashMap<&str, Vec<(&str, bool)>> {
    // internal lane → (lane before it, the lanes its entering connection yields to)
    let mut entered: HashMap<&str, (&str, &[String])> = HashMap::new();
    for l in lanes {
        for link in &l.links {
            let into = if link.via.is_empty() {
                &link.to
            } else {
                &link.via
            };
            if into.starts_with(':') {
                entered
                    .entry(into.as_str())
                    .or_insert((l.id.as_str(), link.yields_to.as_slice()));
            }
        }
    }
    let mut out = HashMap::new();
    for l in lanes.iter().filter(|l| !l.internal_foes.is_empty()) {
        let Some(&(_, yields_to)) = entered.get(l.id.as_str()) else {
            continue;
        };
        let list = l
            .internal_foes
            .iter()
            .map(|f| {
                let before = entered.get(f.as_str()).map(|&(b, _)| b);
                let yields = yields_to
                    .iter()
                    .any(|y| y == f || before.is_some_and(|b| b == y));
                (f.as_str(), yields)
            })
            .collect();
        out.insert(l.id.as_str(), list);
    }
    out
}

/// Counts of what the map holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct MapStats {
    /// Lanes (normal and internal).
    pub lanes: usize,
    /// Internal (junction) lanes.
    pub internal_lanes: usize,
    /// Centreline points.
    pub points: usize,
    /// Successor records.
    pub successors: usize,
    /// Neighbour records.
    pub neighbours: usize,
    /// Foe records (conflicts between internal lanes).
    pub foes: usize,
    /// Traffic lights.
    pub traffic_lights: usize,
    /// Signal slots.
    pub signal_slots: u32,
}

/// The map of one scenario, ready to upload.
#[derive(Debug, Clone)]
pub struct RoadMap {
    /// SUMO lane id → map index.
    pub index: HashMap<String, u32>,
    /// Map index → SUMO lane id.
    pub names: Vec<String>,
    /// Map index → lane length, m.
    pub lengths: Vec<f32>,
    /// Map index → whether the lane is internal (inside a junction).
    pub internal: Vec<bool>,
    /// Map index → the lane's centreline, m (the local frame).
    shapes: Vec<Vec<(f64, f64)>>,
    /// Signal slot numbering.
    pub slots: SignalSlots,
    /// (lane, approached lane) → the internal lane of their connection.
    vias: HashMap<(u32, u32), u32>,
    /// The upload, in protocol order.
    pub elements: Vec<MapElement>,
    /// Counts.
    pub stats: MapStats,
}

impl RoadMap {
    /// The internal lane through which `from` connects to `to`, if they connect through one.
    pub fn via(&self, from: u32, to: u32) -> Option<u32> {
        self.vias.get(&(from, to)).copied()
    }

    /// Whether `a` and `b` are the two ways of a fork: two lanes of one internal edge (between the
    /// same two edges) that start at the same point, where one lane feeds two.
    pub fn fork(&self, a: u32, b: u32) -> bool {
        let edge = |l: u32| {
            let l = l as usize;
            (self.internal.get(l) == Some(&true))
                .then(|| {
                    self.names
                        .get(l)
                        .and_then(|n| n.rsplit_once('_'))
                        .map(|(e, _)| e)
                })
                .flatten()
        };
        let start = |l: u32| self.shapes.get(l as usize).and_then(|s| s.first()).copied();
        let together = match (start(a), start(b)) {
            (Some(p), Some(q)) => (p.0 - q.0).hypot(p.1 - q.1) < FORK_START_M,
            _ => false,
        };
        a != b && together && edge(a).is_some() && edge(a) == edge(b)
    }
}

impl RoadMap {
    /// The lane nearest to `(x, y)` (the local frame) within `max_dist` m whose centreline there
    /// runs within [`GOING_ITS_WAY_DEG`] of `heading` (rad): not against the vehicle.
    pub fn lane_going(&self, x: f64, y: f64, heading: f64, max_dist: f64) -> Option<u32> {
        let (hx, hy) = (heading.cos(), heading.sin());
        let min_cos = GOING_ITS_WAY_DEG.to_radians().cos();
        let mut best: Option<(f64, u32)> = None;
        for (l, shape) in self.shapes.iter().enumerate() {
            for w in shape.windows(2) {
                let ((ax, ay), (bx, by)) = (w[0], w[1]);
                let (dx, dy) = (bx - ax, by - ay);
                let len = dx.hypot(dy);
                if len < 1e-6 || (dx * hx + dy * hy) / len < min_cos {
                    continue;
                }
                let t = (((x - ax) * dx + (y - ay) * dy) / (len * len)).clamp(0.0, 1.0);
                let d = (x - ax - t * dx).hypot(y - ay - t * dy);
                if d <= max_dist && best.is_none_or(|(b, _)| d < b) {
                    best = Some((d, l as u32));
                }
            }
        }
        best.map(|(_, l)| l)
    }

    /// SUMO's edge id and index within it of lane `l`.
    pub fn sumo_lane(&self, l: u32) -> Option<(&str, i32)> {
        let name = self.names.get(l as usize)?;
        let (edge, _) = name.rsplit_once('_')?;
        Some((edge, lane_number(name)? as i32))
    }
}

/// Largest angle between a vehicle's heading and a lane that runs its way, degrees. Wide, since a
/// vehicle that swung out of a turn is still turning.
pub const GOING_ITS_WAY_DEG: f64 = 85.0;

/// Distance within which two lanes start at the same point, m.
const FORK_START_M: f64 = 0.5;

/// SUMO's index of a lane within its edge (the number after the last `_`).
pub fn lane_number(id: &str) -> Option<u32> {
    id.rsplit_once('_').and_then(|(_, n)| n.parse().ok())
}

impl RoadMap {
    /// Builds the upload from SUMO's lanes and traffic lights.
    pub fn build(lanes: &[LaneRaw], tls: &[TlsRaw]) -> Result<Self, MapError> {
        let slots = SignalSlots::assign(tls);
        if slots.total() as usize > MAX_SIGNAL_SLOTS {
            return Err(MapError::TooManySignals(slots.total()));
        }
        let index: HashMap<String, u32> = lanes
            .iter()
            .enumerate()
            .map(|(i, l)| (l.id.clone(), i as u32))
            .collect();
        // lanes of each edge by SUMO lane number
        let mut by_edge: HashMap<&str, HashMap<u32, u32>> = HashMap::new();
        for (i, l) in lanes.iter().enumerate() {
            if let Some(n) = lane_number(&l.id) {
                by_edge
                    .entry(l.edge.as_str())
                    .or_default()
                    .insert(n, i as u32);
            }
        }
        let mut stats = MapStats {
            lanes: lanes.len(),
            traffic_lights: tls.len(),
            signal_slots: slots.total(),
            ..MapStats::default()
        };
        let foes = foes(lanes);
        let mut vias = HashMap::new();
        let mut elements = Vec::new();
        for (i, l) in lanes.iter().enumerate() {
            let internal = l.id.starts_with(':');
            stats.internal_lanes += internal as usize;
            let flags = if internal { LANE_INTERNAL } else { 0 };
            elements.push(MapElement::lane(
                i as u32,
                &l.id,
                l.speed_limit as f32,
                l.width as f32,
                l.length as f32,
                flags,
            ));
            for &(x, y) in &l.shape {
                elements.push(MapElement::point(x as f32, y as f32));
            }
            stats.points += l.shape.len();
            for link in &l.links {
                let next = if link.via.is_empty() {
                    &link.to
                } else {
                    &link.via
                };
                let Some(&succ) = index.get(next) else {
                    continue;
                };
                if let Some(&to) = index.get(&link.to)
                    && !link.via.is_empty()
                {
                    vias.insert((i as u32, to), succ);
                }
                let flags = if link.priority { LINK_PRIORITY } else { 0 };
                elements.push(MapElement::successor(
                    succ,
                    slots.slot(&l.id, &link.to),
                    flags,
                ));
                stats.successors += 1;
            }
            for &(foe, yields) in foes.get(l.id.as_str()).into_iter().flatten() {
                if let Some(&f) = index.get(foe) {
                    elements.push(MapElement::foe(f, if yields { FOE_YIELD } else { 0 }));
                    stats.foes += 1;
                }
            }
            if let (Some(n), Some(same_edge)) = (lane_number(&l.id), by_edge.get(l.edge.as_str())) {
                if let Some(&left) = same_edge.get(&(n + 1)) {
                    elements.push(MapElement::neighbour(left, NEIGHBOUR_LEFT));
                    stats.neighbours += 1;
                }
                if let Some(&right) = n.checked_sub(1).and_then(|r| same_edge.get(&r)) {
                    elements.push(MapElement::neighbour(right, NEIGHBOUR_RIGHT));
                    stats.neighbours += 1;
                }
            }
        }
        Ok(Self {
            index,
            names: lanes.iter().map(|l| l.id.clone()).collect(),
            lengths: lanes.iter().map(|l| l.length as f32).collect(),
            internal: lanes.iter().map(|l| l.id.starts_with(':')).collect(),
            shapes: lanes.iter().map(|l| l.shape.clone()).collect(),
            slots,
            vias,
            elements,
            stats,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hilo_wire::MapElementKind;

    fn tls(id: &str, links: &[(&str, &str, &str)]) -> TlsRaw {
        TlsRaw {
            id: id.into(),
            links: links
                .iter()
                .map(|&(f, t, v)| vec![(f.to_string(), t.to_string(), v.to_string())])
                .collect(),
        }
    }

    fn lane(id: &str, edge: &str, links: &[(&str, &str, bool)]) -> LaneRaw {
        LaneRaw {
            id: id.into(),
            edge: edge.into(),
            speed_limit: 13.9,
            width: 3.2,
            length: 100.0,
            shape: vec![(0.0, 0.0), (100.0, 0.0)],
            links: links
                .iter()
                .map(|&(to, via, priority)| LaneLink {
                    to: to.into(),
                    via: via.into(),
                    priority,
                    yields_to: Vec::new(),
                })
                .collect(),
            internal_foes: Vec::new(),
        }
    }

    #[test]
    fn signal_slots_follow_sorted_light_ids_and_link_indices() {
        // given out of order: B has 2 links, A has 3
        let s = SignalSlots::assign(&[
            tls("B", &[("b_0", "x_0", ":B_0_0"), ("b_1", "y_0", ":B_1_0")]),
            tls(
                "A",
                &[
                    ("a_0", "p_0", ":A_0_0"),
                    ("a_0", "q_0", ":A_1_0"),
                    ("a_1", "r_0", ":A_2_0"),
                ],
            ),
        ]);
        assert_eq!(s.total(), 5);
        assert_eq!(s.lights()[0].id, "A");
        assert_eq!((s.lights()[1].base, s.lights()[1].count), (3, 2));
        assert_eq!(s.slot("a_0", "q_0"), 1);
        assert_eq!(s.slot("b_1", "y_0"), 4);
        assert_eq!(s.slot("a_0", "y_0"), NONE_U32);
    }

    #[test]
    fn a_remapped_vehicle_is_pointed_to_the_nearest_lane_running_its_way() {
        let road = |id: &str, shape: Vec<(f64, f64)>| LaneRaw {
            shape,
            ..lane(id, id.rsplit_once('_').unwrap().0, &[])
        };
        // A two-way road along x: "e" eastbound at y = 0, "w" westbound at y = 3.2.
        let lanes = vec![
            road("e_0", vec![(0.0, 0.0), (100.0, 0.0)]),
            road("w_0", vec![(100.0, 3.2), (0.0, 3.2)]),
        ];
        let map = RoadMap::build(&lanes, &[]).unwrap();
        // Swung out to 2.4 m: nearer the westbound lane, but heading east.
        let east = map.lane_going(50.0, 2.4, 0.1, 6.0);
        assert_eq!(east.and_then(|l| map.sumo_lane(l)), Some(("e", 0)));
        let west = map.lane_going(50.0, 0.5, std::f64::consts::PI, 6.0);
        assert_eq!(west.and_then(|l| map.sumo_lane(l)), Some(("w", 0)));
        // Crossing the road at right angles runs neither way; too far runs none.
        assert_eq!(map.lane_going(50.0, 1.6, 1.57, 6.0), None);
        assert_eq!(map.lane_going(50.0, 20.0, 0.0, 6.0), None);
    }

    #[test]
    fn two_internal_lanes_of_one_edge_are_a_fork_only_where_they_start_together() {
        let at = |id: &str, start: (f64, f64)| LaneRaw {
            shape: vec![start, (start.0 + 20.0, start.1)],
            ..lane(id, id.rsplit_once('_').unwrap().0, &[])
        };
        let lanes = vec![
            at("in_0", (-100.0, 0.0)),
            at(":J_0_0", (0.0, 0.0)),
            at(":J_0_1", (0.0, 0.0)), // forks off :J_0_0
            at(":J_0_2", (0.0, 3.2)), // beside them: a parallel lane of the same edge
            at(":K_0_0", (0.0, 0.0)), // another junction's lane at the same point
        ];
        let map = RoadMap::build(&lanes, &[]).unwrap();
        let i = |id: &str| map.index[id];
        assert!(map.fork(i(":J_0_0"), i(":J_0_1")));
        assert!(map.fork(i(":J_0_1"), i(":J_0_0")));
        assert!(!map.fork(i(":J_0_0"), i(":J_0_0")));
        assert!(!map.fork(i(":J_0_0"), i(":J_0_2")));
        assert!(!map.fork(i(":J_0_0"), i(":K_0_0")));
        assert!(!map.fork(i("in_0"), i(":J_0_0")));
    }

    #[test]
    fn successors_go_through_the_internal_lane_and_carry_the_slot() {
        let lanes = vec![
            lane("in_0", "in", &[("out_0", ":J_0_0", true)]),
            lane("in_1", "in", &[("out_0", ":J_1_0", false)]),
            lane(":J_0_0", ":J_0", &[("out_0", "", true)]),
            lane(":J_1_0", ":J_1", &[("out_0", "", true)]),
            lane("out_0", "out", &[]),
        ];
        let lights = [tls(
            "J",
            &[("in_0", "out_0", ":J_0_0"), ("in_1", "out_0", ":J_1_0")],
        )];
        let m = RoadMap::build(&lanes, &lights).unwrap();
        assert_eq!(m.stats.internal_lanes, 2);
        let succ: Vec<&MapElement> = m
            .elements
            .iter()
            .filter(|e| e.kind == MapElementKind::Successor as u32)
            .collect();
        // in_0 → :J_0_0 (slot 0, priority), in_1 → :J_1_0 (slot 1), :J_0_0 → out_0, :J_1_0 → out_0
        assert_eq!(
            (succ[0].index, succ[0].slot, succ[0].flags),
            (2, 0, LINK_PRIORITY)
        );
        assert_eq!((succ[1].index, succ[1].slot, succ[1].flags), (3, 1, 0));
        assert_eq!((succ[2].index, succ[2].slot), (4, NONE_U32));
        assert_eq!(m.stats.successors, 4);
    }

    #[test]
    fn internal_lanes_carry_their_conflicts_and_who_gives_way() {
        // A crossroads: w_0 → e_0 through :J_0_0 (major), s_0 → n_0 through :J_1_0, which gives
        // way to w_0's connection (SUMO's getFoes names w_0); both internal lanes conflict.
        let mut lanes = vec![
            lane("w_0", "w", &[("e_0", ":J_0_0", true)]),
            lane("s_0", "s", &[("n_0", ":J_1_0", false)]),
            lane(":J_0_0", ":J_0", &[("e_0", "", true)]),
            lane(":J_1_0", ":J_1", &[("n_0", "", true)]),
            lane("e_0", "e", &[]),
            lane("n_0", "n", &[]),
        ];
        lanes[1].links[0].yields_to = vec!["w_0".into()];
        lanes[2].internal_foes = vec![":J_1_0".into()];
        lanes[3].internal_foes = vec![":J_0_0".into()];
        let m = RoadMap::build(&lanes, &[]).unwrap();
        assert_eq!(m.stats.foes, 2);
        let foes_of = |lane: &str| -> Vec<(u32, u32)> {
            let i = m.index[lane] as usize;
            let start = m
                .elements
                .iter()
                .position(|e| e.kind == MapElementKind::Lane as u32 && e.index == i as u32)
                .unwrap();
            m.elements[start + 1..]
                .iter()
                .take_while(|e| e.kind != MapElementKind::Lane as u32)
                .filter(|e| e.kind == MapElementKind::Foe as u32)
                .map(|e| (e.index, e.flags))
                .collect()
        };
        assert_eq!(foes_of(":J_0_0"), vec![(m.index[":J_1_0"], 0)]);
        assert_eq!(foes_of(":J_1_0"), vec![(m.index[":J_0_0"], FOE_YIELD)]);
        assert!(foes_of("w_0").is_empty());
        // The connections' internal lanes, for routes built from lane sequences.
        assert_eq!(
            m.via(m.index["w_0"], m.index["e_0"]),
            Some(m.index[":J_0_0"])
        );
        assert_eq!(m.via(m.index["w_0"], m.index["n_0"]), None);
    }

    #[test]
    fn records_come_in_lane_points_successors_neighbours_order() {
        let lanes = vec![
            lane("e_0", "e", &[("f_0", "", true)]),
            lane("e_1", "e", &[]),
            lane("f_0", "f", &[]),
        ];
        let m = RoadMap::build(&lanes, &[]).unwrap();
        let kinds: Vec<u32> = m.elements.iter().map(|e| e.kind).collect();
        use MapElementKind::*;
        let expect = [
            Lane, Point, Point, Successor, Neighbour, // e_0: left neighbour e_1
            Lane, Point, Point, Neighbour, // e_1: right neighbour e_0
            Lane, Point, Point,
        ]
        .map(|k| k as u32);
        assert_eq!(kinds, expect);
        assert_eq!(
            (m.elements[4].index, m.elements[4].flags),
            (1, NEIGHBOUR_LEFT)
        );
        assert_eq!(
            (m.elements[8].index, m.elements[8].flags),
            (0, NEIGHBOUR_RIGHT)
        );
    }

    #[test]
    fn too_many_signal_links_are_refused() {
        let links: Vec<(String, String, String)> = vec![("a".into(), "b".into(), String::new())];
        let big = TlsRaw {
            id: "T".into(),
            links: vec![links; MAX_SIGNAL_SLOTS + 1],
        };
        assert!(matches!(
            RoadMap::build(&[], &[big]),
            Err(MapError::TooManySignals(_))
        ));
    }
}
