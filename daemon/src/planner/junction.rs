//! Right of way at junctions from the network's own junction logic: which internal lanes conflict
//! and which of two conflicting connections gives way (the map's foe records), under the signal
//! state of the moment (a major green `G` never gives way, a minor green `g` gives way like an
//! unsignalled minor connection), and the timing of the vehicles approaching.

use crate::scene::map::MapIndex;
use crate::scene::path::Path;
use hilo_wire::types::{NONE_U32, SIGNAL_GREEN, SIGNAL_RED, SIGNAL_YELLOW};

/// Look-ahead for vehicles approaching a conflicting connection, s.
pub const LOOKAHEAD_S: f32 = 8.0;
/// Margin between a priority vehicle's arrival and the moment a giving-way one has cleared, s.
pub const MARGIN_S: f32 = 1.0;
/// Below this speed an approaching vehicle is standing (it waits for something itself), m/s.
pub const STANDING: f32 = 0.3;
/// Acceleration assumed for a vehicle crossing from where it is, m/s².
const CROSSING_ACCEL: f32 = 2.6;
/// Braking with which a vehicle stops for amber, m/s².
const AMBER_DECEL: f32 = 3.0;
/// How much wider than drawn a U-turn is driven: SUMO draws it from one inner lane to the other,
/// tighter than a vehicle's turning circle, so it is driven across the lane beside its way out, m.
pub const TURNAROUND_SWEEP: f32 = 3.2;

/// Whether a vehicle at `speed`, `dist` metres before an amber light, stops for it: it has room
/// to stop comfortably.
pub fn stops_for_amber(speed: f32, dist: f32) -> bool {
    speed * speed / (2.0 * AMBER_DECEL) < dist
}

/// An agent's way through the next junction on its path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Approach {
    /// The first internal lane of the path.
    pub lane: u32,
    /// Distance to where it gives way: its start (the stop line), or the wait point inside the
    /// junction where the connection has one; 0 when past it.
    pub entry: f32,
    /// Distance to the end of the path's internal lanes there (where it leaves the junction), m.
    pub exit: f32,
    /// The connection into it has right of way now: a major green, or an unsignalled connection.
    /// (Unsignalled connections give way by the junction logic's foe records.)
    pub major_green: bool,
    /// The connection into it is open: not red.
    pub open: bool,
    /// The connection into it is amber.
    pub amber: bool,
    /// It gives way at a wait point inside the junction, not at the stop line.
    pub waits_inside: bool,
    /// It turns back (a U-turn): driven wider than drawn, by [`TURNAROUND_SWEEP`].
    pub turnaround: bool,
}

impl Approach {
    /// The approach of `path` to its first junction, if the path reaches one; with
    /// `wait_points`, a connection that waits inside the junction gives way there.
    pub fn of(map: &MapIndex, path: &Path, signals: &[u8], wait_points: bool) -> Option<Self> {
        Self::from_lane(map, path, signals, wait_points, 0).map(|(a, _)| a)
    }

    /// The approach of `path` to the first junction at or after its lane `from`, and the index
    /// of the last internal lane of its way through.
    fn from_lane(
        map: &MapIndex,
        path: &Path,
        signals: &[u8],
        wait_points: bool,
        from: usize,
    ) -> Option<(Self, usize)> {
        let lanes = path.lanes();
        let k = from
            + lanes
                .get(from..)?
                .iter()
                .position(|&l| map.lane(l).internal)?;
        let last = lanes[k..]
            .iter()
            .take_while(|&&l| map.lane(l).internal)
            .count()
            + k
            - 1;
        // A connection with a wait point inside the junction (`Lane::wait_into`: SUMO's internal
        // junction, where its way first crosses those it yields to) is entered on an open signal
        // and given way at that point.
        let waits_inside =
            wait_points && last > k && map.lane(lanes[k]).wait_into == Some(lanes[k + 1]);
        let entry = if waits_inside {
            let first = map.lane(lanes[k]);
            (path.end_of(map, k) - (first.length() - first.wait_at)).max(0.0)
        } else if k == 0 {
            0.0
        } else {
            path.end_of(map, k - 1).max(0.0)
        };
        let signal = if k == 0 {
            None
        } else {
            map.lane(lanes[k - 1])
                .link_to(lanes[k])
                .filter(|l| l.slot != NONE_U32)
                .map(|l| signals.get(l.slot as usize).copied().unwrap_or(0))
        };
        let turnaround = lanes[k..=last].iter().any(|&l| map.lane(l).turnaround);
        let approach = Self {
            lane: lanes[k],
            entry,
            exit: path.end_of(map, last).max(entry),
            major_green: signal == Some(SIGNAL_GREEN),
            open: signal != Some(SIGNAL_RED),
            amber: signal == Some(SIGNAL_YELLOW),
            waits_inside,
            turnaround,
        };
        Some((approach, last))
    }

    /// Whether the agent is past where it gives way (committed to its way through).
    pub fn inside(&self) -> bool {
        self.entry <= 0.0
    }
}

/// An agent's ways through the next two junctions on its path. Junctions follow one another
/// closely in real networks: a vehicle still inside one is already approaching the next, and
/// the vehicles it meets there must see it coming.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Ways {
    /// Through the first junction on the path (the one it is inside, if any).
    pub first: Option<Approach>,
    /// Through the junction after it, if the path reaches one.
    pub then: Option<Approach>,
}

impl Ways {
    /// The ways of `path` through its next two junctions (see [`Approach::of`]).
    pub fn of(map: &MapIndex, path: &Path, signals: &[u8], wait_points: bool) -> Self {
        let Some((first, last)) = Approach::from_lane(map, path, signals, wait_points, 0) else {
            return Self::default();
        };
        let then = Approach::from_lane(map, path, signals, wait_points, last + 1).map(|(a, _)| a);
        Self {
            first: Some(first),
            then,
        }
    }

    /// The ways, nearest first.
    pub fn iter(&self) -> impl Iterator<Item = Approach> {
        self.first.into_iter().chain(self.then)
    }

    /// The first of our ways (nearest first) and of theirs whose connections are foes in the
    /// junction logic: where the two meet.
    pub fn conflict(map: &MapIndex, mine: &Ways, theirs: &Ways) -> Option<(Approach, Approach)> {
        mine.iter().find_map(|ma| {
            theirs
                .iter()
                .find(|oa| map.lane(ma.lane).foe(oa.lane).is_some())
                .map(|oa| (ma, oa))
        })
    }
}

/// One of the two vehicles at a conflict: its approach, speed and length.
#[derive(Debug, Clone, Copy)]
pub struct Party {
    /// Its way through the junction.
    pub approach: Approach,
    /// Speed, m/s.
    pub speed: f32,
    /// Length, m.
    pub length: f32,
    /// Agent id (the last tie-break).
    pub id: u64,
}

/// Time to cover `d` metres from speed `v`, speeding up at [`CROSSING_ACCEL`] (no faster than
/// `v_max`), s.
fn time_to_cover(d: f32, v: f32, v_max: f32) -> f32 {
    let v_max = v_max.max(v).max(1.0);
    let a = CROSSING_ACCEL;
    let d_ramp = (v_max * v_max - v * v) / (2.0 * a);
    if d <= d_ramp {
        ((v * v + 2.0 * a * d).sqrt() - v) / a
    } else {
        (v_max - v) / a + (d - d_ramp) / v_max
    }
}

/// Two vehicles inside the junction on conflicting ways: one order for both of them, so that
/// they never wait for each other — the junction logic's priority, else the one further through,
/// else the lower id.
fn both_inside(map: &MapIndex, me: &Party, other: &Party, me_yields: bool) -> Verdict {
    let other_yields = map
        .lane(other.approach.lane)
        .foe(me.approach.lane)
        .is_some_and(|f| f.yields);
    let other_first = if me_yields != other_yields {
        me_yields
    } else if (me.approach.exit - other.approach.exit).abs() > SAME_PROGRESS {
        other.approach.exit < me.approach.exit
    } else {
        other.id < me.id
    };
    if other_first {
        Verdict::GiveWayInside
    } else {
        Verdict::Go
    }
}

/// Distances to the way out that count as equally far through a junction, m.
const SAME_PROGRESS: f32 = 1.0;

/// What the junction logic says about `me` and `other` this step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Their ways through the junction do not conflict.
    NoConflict,
    /// `me` waits at its stop line.
    GiveWay,
    /// `me` goes.
    Go,
    /// Both are inside already and `me` lets the other through first: it waits before the
    /// point where their ways cross.
    GiveWayInside,
}

/// Decides whether `me`, approaching a junction, gives way to `other`; `speed_limit` is the speed
/// `me` crosses at, at most.
pub fn judge(map: &MapIndex, me: &Party, other: &Party, speed_limit: f32) -> Verdict {
    let Some(foe) = map.lane(me.approach.lane).foe(other.approach.lane) else {
        return Verdict::NoConflict;
    };
    // A vehicle standing inside the junction holds nobody up: where it stands in the way, it is a
    // leader; elsewhere, waiting for it could close a circle of vehicles waiting for each other.
    let other_moving_inside = other.approach.inside() && other.speed >= STANDING;
    if me.approach.inside() {
        return if other_moving_inside {
            both_inside(map, me, other, foe.yields)
        } else {
            Verdict::Go
        };
    }
    // A vehicle driving inside the junction on a conflicting way is committed: wait until it
    // has left.
    if other_moving_inside {
        return Verdict::GiveWay;
    }
    if other.approach.inside() {
        return Verdict::Go;
    }
    // A foe held by red, or by amber it has room to stop for, is not coming.
    let held = !other.approach.open
        || (other.approach.amber && stops_for_amber(other.speed, other.approach.entry));
    if !foe.yields || me.approach.major_green || held {
        return Verdict::Go;
    }
    if other.speed < STANDING {
        return Verdict::Go;
    }
    let t_other = other.approach.entry / other.speed.max(1.0);
    if t_other > LOOKAHEAD_S {
        return Verdict::Go;
    }
    let t_clear = time_to_cover(me.approach.exit + me.length, me.speed, speed_limit);
    if t_other < t_clear + MARGIN_S {
        Verdict::GiveWay
    } else {
        Verdict::Go
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use hilo_wire::types::{FOE_YIELD, LANE_INTERNAL, MapElement, SIGNAL_GREEN_MINOR};

    /// A crossroads: `w_0` runs east into internal lane 2 (`:j_0_0`), `s_0` runs north into
    /// internal lane 3 (`:j_1_0`), both on to `e_0` / `n_0`. The northbound connection gives way
    /// to the eastbound one; `slot` is the signal slot of both connections (or none).
    pub(crate) fn crossroads(slot: u32) -> MapIndex {
        crossroads_built(slot, false)
    }

    /// [`crossroads`] with the northbound connection split where it crosses the eastbound one, as
    /// SUMO builds a left turn that waits inside: `:j_1_0` runs to 8 m before the crossing, then
    /// `:j_1_1` (lane 6) continues through a link that gives way.
    pub(crate) fn crossroads_with_wait_point(slot: u32) -> MapIndex {
        crossroads_built(slot, true)
    }

    /// A straight lane from (`x0`, `y0`) to (`x1`, `y1`), 3.2 m wide, limited to 13.9 m/s.
    fn straight_lane(
        i: u32,
        name: &str,
        x0: f32,
        y0: f32,
        x1: f32,
        y1: f32,
        flags: u32,
    ) -> [MapElement; 3] {
        let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
        [
            MapElement::lane(i, name, 13.9, 3.2, len, flags),
            MapElement::point(x0, y0),
            MapElement::point(x1, y1),
        ]
    }

    fn crossroads_built(slot: u32, wait_point: bool) -> MapIndex {
        let mut m = Vec::new();
        m.extend(straight_lane(0, "w_0", 0.0, 0.0, 90.0, 0.0, 0));
        m.push(MapElement::successor(2, slot, 1));
        m.extend(straight_lane(1, "s_0", 100.0, -100.0, 100.0, -10.0, 0));
        m.push(MapElement::successor(3, slot, 0));
        m.extend(straight_lane(
            2,
            ":j_0_0",
            90.0,
            0.0,
            110.0,
            0.0,
            LANE_INTERNAL,
        ));
        m.push(MapElement::successor(4, NONE_U32, 1));
        m.push(MapElement::foe(3, 0));
        if wait_point {
            m.push(MapElement::foe(6, 0));
            m.extend(straight_lane(
                3,
                ":j_1_0",
                100.0,
                -10.0,
                100.0,
                -2.0,
                LANE_INTERNAL,
            ));
            m.push(MapElement::successor(6, NONE_U32, 0));
        } else {
            m.extend(straight_lane(
                3,
                ":j_1_0",
                100.0,
                -10.0,
                100.0,
                10.0,
                LANE_INTERNAL,
            ));
            m.push(MapElement::successor(5, NONE_U32, 1));
        }
        m.push(MapElement::foe(2, FOE_YIELD));
        m.extend(straight_lane(4, "e_0", 110.0, 0.0, 200.0, 0.0, 0));
        m.extend(straight_lane(5, "n_0", 100.0, 10.0, 100.0, 100.0, 0));
        if wait_point {
            m.extend(straight_lane(
                6,
                ":j_1_1",
                100.0,
                -2.0,
                100.0,
                10.0,
                LANE_INTERNAL,
            ));
            m.push(MapElement::successor(5, NONE_U32, 1));
            m.push(MapElement::foe(2, FOE_YIELD));
        }
        let slots = if slot == NONE_U32 { 0 } else { slot + 1 };
        MapIndex::build(&m, slots).unwrap()
    }

    /// A U-turn at the end of a divided road: `e_0` (lane 0) runs east along y = -1.6 and turns
    /// back through internal lane 2 (`:j_0_0`, drawn 3.2 m across) onto the inner westbound lane
    /// `w_1` (lane 4, y = 1.6). Westbound traffic on the outer lane `f_0` (lane 1, y = 4.8) goes
    /// straight through internal lane 3 (`:j_1_0`) onto `w_0` (lane 5); the U-turn gives way to
    /// it.
    pub(crate) fn u_turn() -> MapIndex {
        let mut m = Vec::new();
        m.extend(straight_lane(0, "e_0", 0.0, -1.6, 90.0, -1.6, 0));
        m.push(MapElement::successor(2, NONE_U32, 0));
        m.extend(straight_lane(1, "f_0", 200.0, 4.8, 110.0, 4.8, 0));
        m.push(MapElement::successor(3, NONE_U32, 1));
        m.push(MapElement::lane(2, ":j_0_0", 13.9, 3.2, 7.0, LANE_INTERNAL));
        for (x, y) in [
            (90.0, -1.6),
            (92.0, -1.1),
            (93.0, 0.0),
            (92.0, 1.1),
            (90.0, 1.6),
        ] {
            m.push(MapElement::point(x, y));
        }
        m.push(MapElement::successor(4, NONE_U32, 0));
        m.push(MapElement::foe(3, FOE_YIELD));
        m.extend(straight_lane(
            3,
            ":j_1_0",
            110.0,
            4.8,
            90.0,
            4.8,
            LANE_INTERNAL,
        ));
        m.push(MapElement::successor(5, NONE_U32, 1));
        m.push(MapElement::foe(2, 0));
        m.extend(straight_lane(4, "w_1", 90.0, 1.6, 0.0, 1.6, 0));
        m.extend(straight_lane(5, "w_0", 90.0, 4.8, 0.0, 4.8, 0));
        MapIndex::build(&m, 0).unwrap()
    }

    #[test]
    fn a_way_that_turns_back_is_a_u_turn_and_a_straight_way_is_not() {
        let map = u_turn();
        assert!(map.lane(2).turnaround);
        assert!(!map.lane(3).turnaround);
        let back = Path::follow(&map, 0, 80.0, &[2, 4], 40.0);
        assert!(Approach::of(&map, &back, &[], false).unwrap().turnaround);
        let straight = Path::follow(&map, 1, 50.0, &[3, 5], 80.0);
        assert!(
            !Approach::of(&map, &straight, &[], false)
                .unwrap()
                .turnaround
        );
    }

    /// Two junctions in quick succession: `a_0` runs east through junction `i` (internal lane 1)
    /// onto the 10 m link `b_0` and through the crossroads `j` (internal lane 3) onto `e_0`;
    /// `s_0` (lane 7) runs north into `j` (internal lane 4, onto `n_0`), giving way to the
    /// eastbound connection.
    pub(crate) fn two_junctions() -> MapIndex {
        let mut m = Vec::new();
        m.extend(straight_lane(0, "a_0", 0.0, 0.0, 70.0, 0.0, 0));
        m.push(MapElement::successor(1, NONE_U32, 1));
        m.extend(straight_lane(
            1,
            ":i_0_0",
            70.0,
            0.0,
            80.0,
            0.0,
            LANE_INTERNAL,
        ));
        m.push(MapElement::successor(2, NONE_U32, 1));
        m.extend(straight_lane(2, "b_0", 80.0, 0.0, 90.0, 0.0, 0));
        m.push(MapElement::successor(3, NONE_U32, 1));
        m.extend(straight_lane(
            3,
            ":j_0_0",
            90.0,
            0.0,
            110.0,
            0.0,
            LANE_INTERNAL,
        ));
        m.push(MapElement::successor(5, NONE_U32, 1));
        m.push(MapElement::foe(4, 0));
        m.extend(straight_lane(
            4,
            ":j_1_0",
            100.0,
            -10.0,
            100.0,
            10.0,
            LANE_INTERNAL,
        ));
        m.push(MapElement::successor(6, NONE_U32, 1));
        m.push(MapElement::foe(3, FOE_YIELD));
        m.extend(straight_lane(5, "e_0", 110.0, 0.0, 200.0, 0.0, 0));
        m.extend(straight_lane(6, "n_0", 100.0, 10.0, 100.0, 100.0, 0));
        m.extend(straight_lane(7, "s_0", 100.0, -100.0, 100.0, -10.0, 0));
        m.push(MapElement::successor(4, NONE_U32, 0));
        MapIndex::build(&m, 0).unwrap()
    }

    fn party(
        map: &MapIndex,
        lane: u32,
        s: f32,
        route: &[u32],
        speed: f32,
        signals: &[u8],
    ) -> Party {
        let path = Path::follow(map, lane, s, route, 120.0);
        Party {
            approach: Approach::of(map, &path, signals, true).expect("reaches the junction"),
            speed,
            length: 4.5,
            id: lane as u64,
        }
    }

    #[test]
    fn the_approach_measures_entry_and_exit_along_the_path() {
        let map = crossroads(NONE_U32);
        let p = party(&map, 0, 60.0, &[4], 10.0, &[]);
        assert_eq!(p.approach.lane, 2);
        assert!((p.approach.entry - 30.0).abs() < 1e-3);
        assert!((p.approach.exit - 50.0).abs() < 1e-3);
        assert!(p.approach.open && !p.approach.major_green);
        let inside = party(&map, 2, 5.0, &[4], 10.0, &[]);
        assert!(inside.approach.inside());
    }

    #[test]
    fn a_vehicle_inside_one_junction_is_already_approaching_the_next() {
        let map = two_junctions();
        let path = Path::follow(&map, 1, 5.0, &[2, 3, 5], 120.0);
        let ways = Ways::of(&map, &path, &[], false);
        let first = ways.first.expect("inside junction i");
        assert_eq!(first.lane, 1);
        assert!(first.inside());
        let then = ways.then.expect("junction j follows");
        assert_eq!(then.lane, 3);
        assert!((then.entry - 15.0).abs() < 1e-3, "{}", then.entry);
        assert!((then.exit - 35.0).abs() < 1e-3, "{}", then.exit);
        // Where the two meet is the second junction: its connection is a foe of the
        // northbound one; the first junction's is not.
        let north = Ways::of(
            &map,
            &Path::follow(&map, 7, 85.0, &[4, 6], 120.0),
            &[],
            false,
        );
        let (mine, theirs) = Ways::conflict(&map, &north, &ways).expect("they meet in j");
        assert_eq!((mine.lane, theirs.lane), (4, 3));
        let east_before = Ways::of(
            &map,
            &Path::follow(&map, 0, 50.0, &[1, 2], 25.0),
            &[],
            false,
        );
        assert_eq!(east_before.then, None, "the path ends before j");
        assert_eq!(Ways::conflict(&map, &north, &east_before), None);
    }

    #[test]
    fn the_minor_connection_gives_way_to_an_arriving_major_one_and_not_the_reverse() {
        let map = crossroads(NONE_U32);
        let minor = party(&map, 1, 85.0, &[5], 2.0, &[]); // 5 m before its stop line
        let major = party(&map, 0, 50.0, &[4], 12.0, &[]); // 40 m out at 12 m/s
        assert_eq!(judge(&map, &minor, &major, 13.9), Verdict::GiveWay);
        assert_eq!(judge(&map, &major, &minor, 13.9), Verdict::Go);
        // A major vehicle far away, or standing, does not hold the minor one up.
        let far = party(&map, 0, 0.0, &[4], 5.0, &[]);
        assert_eq!(judge(&map, &minor, &far, 13.9), Verdict::Go);
        let standing = party(&map, 0, 80.0, &[4], 0.0, &[]);
        assert_eq!(judge(&map, &minor, &standing, 13.9), Verdict::Go);
    }

    #[test]
    fn a_vehicle_inside_the_junction_goes_first_whoever_has_priority() {
        let map = crossroads(NONE_U32);
        let major = party(&map, 0, 80.0, &[4], 10.0, &[]);
        let minor_inside = party(&map, 3, 2.0, &[5], 3.0, &[]);
        assert_eq!(judge(&map, &major, &minor_inside, 13.9), Verdict::GiveWay);
        assert_eq!(judge(&map, &minor_inside, &major, 13.9), Verdict::Go);
        // Both inside: the junction logic's order holds for both, so neither waits for the other.
        let major_inside = party(&map, 2, 2.0, &[4], 3.0, &[]);
        assert_eq!(
            judge(&map, &minor_inside, &major_inside, 13.9),
            Verdict::GiveWayInside
        );
        assert_eq!(judge(&map, &major_inside, &minor_inside, 13.9), Verdict::Go);
    }

    #[test]
    fn a_vehicle_standing_inside_the_junction_holds_nobody_up() {
        let map = crossroads(NONE_U32);
        let major = party(&map, 0, 80.0, &[4], 10.0, &[]);
        let standing_inside = party(&map, 3, 2.0, &[5], 0.0, &[]);
        assert_eq!(judge(&map, &major, &standing_inside, 13.9), Verdict::Go);
        let major_inside = party(&map, 2, 2.0, &[4], 3.0, &[]);
        assert_eq!(
            judge(&map, &major_inside, &standing_inside, 13.9),
            Verdict::Go
        );
    }

    #[test]
    fn signals_decide_over_the_junction_logic() {
        let map = crossroads(0);
        // Under a major green the connection never gives way to arriving traffic.
        let minor = party(&map, 1, 85.0, &[5], 2.0, &[SIGNAL_GREEN]);
        let major = party(&map, 0, 50.0, &[4], 12.0, &[SIGNAL_GREEN]);
        assert!(minor.approach.major_green);
        assert_eq!(judge(&map, &minor, &major, 13.9), Verdict::Go);
        // Under a minor green it gives way as the logic says.
        let minor = party(&map, 1, 85.0, &[5], 2.0, &[SIGNAL_GREEN_MINOR]);
        assert_eq!(judge(&map, &minor, &major, 13.9), Verdict::GiveWay);
        // A foe held by red is not coming.
        let held = party(&map, 0, 50.0, &[4], 12.0, &[SIGNAL_RED]);
        assert!(!held.approach.open);
        assert_eq!(judge(&map, &minor, &held, 13.9), Verdict::Go);
        // Nor is one at amber with room to stop (12 m/s stops within 24 m); one too close to stop
        // for it comes on.
        let stopping = party(&map, 0, 50.0, &[4], 12.0, &[SIGNAL_YELLOW]);
        assert!(stopping.approach.amber);
        assert_eq!(judge(&map, &minor, &stopping, 13.9), Verdict::Go);
        let through = party(&map, 0, 75.0, &[4], 12.0, &[SIGNAL_YELLOW]);
        assert_eq!(judge(&map, &minor, &through, 13.9), Verdict::GiveWay);
    }

    #[test]
    fn a_connection_with_a_wait_point_inside_gives_way_there() {
        let map = crossroads_with_wait_point(0);
        let signals = [SIGNAL_GREEN_MINOR];
        // 5 m before the stop line: it gives way at the wait point, 8 m into the junction, where
        // its way comes within 2 m of the eastbound way: a car's body there would stand in that
        // way, so its front stops a metre before the point 2.1 m from it (7 m in).
        let minor = party(&map, 1, 85.0, &[5], 2.0, &signals);
        assert!(
            (minor.approach.entry - 12.0).abs() < 1e-3,
            "{:?}",
            minor.approach
        );
        assert!((map.lane(3).wait_at - 7.0).abs() < 1e-3);
        // Without wait points (the caution under a learned driver) it gives way at the line.
        let path = Path::follow(&map, 1, 85.0, &[5], 120.0);
        let at_line = Approach::of(&map, &path, &signals, false).unwrap();
        assert!((at_line.entry - 5.0).abs() < 1e-3 && !at_line.waits_inside);
        let major = party(&map, 0, 50.0, &[4], 12.0, &signals);
        assert_eq!(judge(&map, &minor, &major, 13.9), Verdict::GiveWay);
        // Driving up to the wait point it is not yet committed: the major vehicle goes on.
        let creeping = party(&map, 3, 3.0, &[5], 2.0, &signals);
        assert!(!creeping.approach.inside());
        assert_eq!(judge(&map, &major, &creeping, 13.9), Verdict::Go);
        assert_eq!(judge(&map, &creeping, &major, 13.9), Verdict::GiveWay);
        // Once the major traffic is held by red, the waiting vehicle clears the junction.
        let held = party(&map, 0, 50.0, &[4], 12.0, &[SIGNAL_RED]);
        assert_eq!(judge(&map, &creeping, &held, 13.9), Verdict::Go);
        // Past the wait point it is committed: arriving traffic lets it through.
        let through = party(&map, 6, 1.0, &[5], 4.0, &signals);
        assert!(through.approach.inside());
        assert_eq!(judge(&map, &major, &through, 13.9), Verdict::GiveWay);
    }

    #[test]
    fn lanes_that_do_not_conflict_never_hold_each_other_up() {
        let map = crossroads(NONE_U32);
        let a = party(&map, 0, 80.0, &[4], 10.0, &[]);
        let b = party(&map, 0, 60.0, &[4], 10.0, &[]);
        assert_eq!(judge(&map, &a, &b, 13.9), Verdict::NoConflict);
    }
}
