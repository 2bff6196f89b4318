//! The rule-based expert, the last rung of the fallback ladder: car following longitudinally
//! (towards the command's target speed, the safe speed behind the leader, IDM up to a red line)
//! and Stanley steering laterally along the command's path (the route centreline, or the target
//! lane of a lane change); and the safety shield over a learned controller.

use crate::planner::Command;
use crate::planner::junction::STANDING;
use crate::planner::situation::{Leader, Situation};
use crate::scene::map::MapIndex;
use crate::scene::path::Path;
use hilo_wire::kinematics::{MAX_STEER, clamp_control, wheelbase, wrap_angle};
use hilo_wire::types::{AgentState, Maneuver};
use nalgebra::Vector2;

/// Stanley cross-track gain, 1/s.
const STANLEY_GAIN: f32 = 1.2;
/// Stanley softening speed, m/s.
const STANLEY_SOFT: f32 = 1.0;
/// Largest steering share of the cross-track term (keeps lane changes gentle), rad.
const MAX_CROSS_TRACK: f32 = 0.25;

/// Arc length over which the path's curvature is measured, m.
const CURVATURE_BASE: f32 = 2.0;

/// Largest change of yaw rate in one step, rad/s.
const MAX_YAW_CHANGE: f32 = 0.08;

/// The longitudinal driver: how hard it accelerates and brakes, and the gaps it keeps.
///
/// Three limits, of which the lowest applies:
/// - **free road**: the speed to keep (the lane's limit lowered for the curves ahead, or the
///   command's target) is tracked with a time constant of [`FREE_TAU`], at most `a_max`;
/// - **behind a vehicle**: Gipps' (and SUMO's Krauss model's) safe speed — the fastest speed
///   from which the vehicle still stops behind its leader if the leader brakes at `b`, reacting
///   after `headway` — reached within one control step, so that a queue moves off as its head
///   does;
/// - **before a line** (a stop line, a give-way point, the end of a lane): IDM, which approaches
///   a standing line smoothly.
#[derive(Debug, Clone, Copy)]
pub struct CarFollowing {
    /// Maximum acceleration, m/s².
    pub a_max: f32,
    /// Comfortable deceleration, m/s².
    pub b: f32,
    /// Standstill gap behind a vehicle, m.
    pub s0: f32,
    /// Time headway (the reaction time of the safe speed), s.
    pub headway: f32,
}

impl Default for CarFollowing {
    fn default() -> Self {
        Self {
            a_max: 2.6,
            b: 4.5,
            s0: 2.5,
            headway: 0.8,
        }
    }
}

/// Time constant with which the free-road speed is tracked, s.
pub const FREE_TAU: f32 = 0.5;

/// Time within which the safe speed behind a vehicle is reached: one control step, s.
pub const FOLLOW_TAU: f32 = 0.1;

/// Speed up to which a vehicle drives up to where it is to stop, m/s.
const STOP_APPROACH: f32 = 5.0;

/// A commanded speed below this is a plan to stop, m/s.
const STOP_TARGET: f32 = 0.5;

/// Standstill gap before a line (a stop line, a give-way point, the end of a lane), m.
pub const LINE_STANDSTILL: f32 = 1.0;

/// What an obstacle is: it decides the law the vehicle keeps behind it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObstacleKind {
    /// A vehicle: the safe speed.
    Vehicle,
    /// A line to stop at: IDM.
    Line,
}

/// Something to stay behind: a vehicle, or a line to stop at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obstacle {
    /// Distance from the front bumper, m (≥ 0).
    pub gap: f32,
    /// Its speed along the path, m/s.
    pub speed: f32,
    /// The gap to keep when standing behind it, m.
    pub standstill: f32,
    /// Vehicle or line.
    pub kind: ObstacleKind,
}

impl Obstacle {
    /// A standing line `d` metres ahead.
    pub fn line(d: f32) -> Self {
        Self {
            gap: d.max(0.0),
            speed: 0.0,
            standstill: LINE_STANDSTILL,
            kind: ObstacleKind::Line,
        }
    }

    /// A vehicle ahead, kept `follow.s0` behind.
    pub fn vehicle(l: &Leader, follow: &CarFollowing) -> Self {
        Self {
            gap: l.gap,
            speed: l.speed,
            standstill: follow.s0,
            kind: ObstacleKind::Vehicle,
        }
    }

    /// Whether a vehicle standing behind it waits rather than creeps up: it stands itself, and
    /// the vehicle is within a metre of its standstill gap.
    fn holds(&self) -> bool {
        self.speed < STANDING && self.gap < self.standstill + 1.0
    }
}

impl CarFollowing {
    /// Acceleration at speed `v` towards `v0` on a free road.
    pub fn free(&self, v: f32, v0: f32) -> f32 {
        ((v0.max(0.0) - v) / FREE_TAU).clamp(-self.b, self.a_max)
    }

    /// Gipps' safe speed at `gap` metres beyond the standstill gap behind a leader at `v_lead`,
    /// m/s.
    pub fn safe_speed(&self, gap: f32, v_lead: f32) -> f32 {
        let tb = self.headway * self.b;
        -tb + (tb * tb + v_lead * v_lead + 2.0 * self.b * gap.max(0.0)).sqrt()
    }

    /// Acceleration at speed `v` behind one obstacle, with `v0` the speed to keep.
    pub fn behind(&self, v: f32, v0: f32, o: &Obstacle) -> f32 {
        match o.kind {
            ObstacleKind::Vehicle => {
                (self.safe_speed(o.gap - o.standstill, o.speed) - v) / FOLLOW_TAU
            }
            ObstacleKind::Line => {
                let v0 = v0.max(0.1);
                // Above the desired speed slow down comfortably, not with the free-road term's
                // runaway braking.
                let free = (1.0 - (v / v0).powi(4)).max(-self.b / self.a_max);
                let s_star = o.standstill
                    + (v * self.headway + v * (v - o.speed) / (2.0 * (self.a_max * self.b).sqrt()))
                        .max(0.0);
                self.a_max * (free - (s_star / o.gap.max(0.1)).powi(2))
            }
        }
    }

    /// Acceleration at speed `v` towards `v0`, behind every obstacle of `obstacles`: the lowest
    /// of the limits.
    pub fn accel(&self, v: f32, v0: f32, obstacles: &[Obstacle]) -> f32 {
        obstacles
            .iter()
            .fold(self.free(v, v0), |a, o| a.min(self.behind(v, v0, o)))
            .max(hilo_wire::kinematics::MIN_ACCEL)
    }

    /// The shield's margins: the expert's braking, a shorter standstill gap and reaction time.
    /// The shield uses only [`CarFollowing::safe_speed`], so every controller at least as careful
    /// as the expert passes it uncapped.
    pub fn shield() -> Self {
        Self {
            s0: 1.0,
            headway: 0.5,
            ..Self::default()
        }
    }

    /// The shield's cap at speed `v` behind `obstacles`: when `v` is above the safe speed behind
    /// one of them, the acceleration that brings it back within one control step, else `None`.
    /// A line does not brake: before one the reaction time is a single control step.
    pub fn cap(&self, v: f32, obstacles: &[Obstacle]) -> Option<f32> {
        let line = Self {
            headway: FOLLOW_TAU,
            ..*self
        };
        let safe = obstacles
            .iter()
            .map(|o| {
                let law = if o.kind == ObstacleKind::Line {
                    &line
                } else {
                    self
                };
                // Nearer to a vehicle than the standstill gap (one cutting in, or beside us
                // where our ways merge), no speed but standing is safe.
                if o.kind == ObstacleKind::Vehicle && o.gap < o.standstill {
                    0.0
                } else {
                    law.safe_speed(o.gap - o.standstill, o.speed)
                }
            })
            .min_by(f32::total_cmp)?;
        (safe <= v).then(|| ((safe - v) / FOLLOW_TAU).max(hilo_wire::kinematics::MIN_ACCEL))
    }
}

/// The obstacles ahead: the leader, and the lines — a stop line at red, a give-way point
/// (traffic with right of way first), the end of a lane whose needed lane change has no gap yet.
fn obstacles(map: &MapIndex, sit: &Situation, follow: &CarFollowing) -> Obstacles {
    let lane_end = sit.change_wait(map);
    let mut out = Obstacles::default();
    for d in [sit.stop, sit.yield_at, lane_end].into_iter().flatten() {
        out.push(Obstacle::line(d));
    }
    if let Some(l) = sit.leader {
        out.push(Obstacle::vehicle(&l, follow));
    }
    out
}

/// The few obstacles of one agent, kept on the stack.
#[derive(Debug, Clone, Copy)]
struct Obstacles {
    items: [Obstacle; 5],
    len: usize,
}

impl Default for Obstacles {
    fn default() -> Self {
        Self {
            items: [Obstacle::line(f32::INFINITY); 5],
            len: 0,
        }
    }
}

impl Obstacles {
    fn push(&mut self, o: Obstacle) {
        self.items[self.len] = o;
        self.len += 1;
    }

    fn as_slice(&self) -> &[Obstacle] {
        &self.items[..self.len]
    }
}

/// The safety shield over a learned controller: the most acceleration allowed for an agent, when
/// it is faster than it may be to still stop behind every obstacle ahead (leader, red stop line,
/// give-way point, the end of a lane it must leave) should that obstacle brake at `follow.b`, by
/// Gipps' safe speed with the shield's short margins, else `None`. Nearer to a vehicle than the
/// shield's standstill gap, the safe speed is standing, however fast that vehicle drives on: it
/// is beside us or cutting across (where two ways merge), not ahead. The cap brings the agent back
/// to that speed within one control step. The model's acceleration is capped at this; its
/// steering is kept. Keeping to a speed (the lane's limit, a curve) is the driver's task, not the
/// shield's.
pub fn shield(
    map: &MapIndex,
    me: &AgentState,
    sit: &Situation,
    follow: &CarFollowing,
) -> Option<f32> {
    follow.cap(me.speed, obstacles(map, sit, follow).as_slice())
}

/// Where a stop command stops: just past its last waypoint along its path, m ahead of `s_here`
/// (the agent's arc length on that path).
fn stop_point(map: &MapIndex, s_here: f32, cmd: &Command) -> Option<f32> {
    let [x, y] = cmd.waypoints[cmd.waypoints.len() - 1];
    let (s_stop, _) = cmd.path.locate(map, Vector2::new(x, y), 120.0)?;
    Some(s_stop - s_here + LINE_STANDSTILL)
}

/// The turn (rad, + = left) of the sharpest corner within `radius` metres ahead of `s_here` on
/// `path`, if there is one: a place where the path's heading turns by more than [`CORNER_TURN`]
/// over [`CURVATURE_BASE`] (a turn drawn as an arc, however tight, is no corner), and by less
/// than [`U_TURN`] from before it to well after it (a U-turn is driven round as it is drawn: no
/// lock turns it inside the road's width).
fn corner_ahead(map: &MapIndex, path: &Path, s_here: f32, radius: f32) -> Option<f32> {
    let heading = |s: f32| {
        let (_, d, _) = path.at(map, s);
        d.y.atan2(d.x)
    };
    // Headings every CORNER_STEP, each taken once: the window at `s` turns from `s` to
    // `s + CURVATURE_BASE`, two steps on.
    const LAG: usize = (CURVATURE_BASE / CORNER_STEP) as usize;
    let mut window = [0.0f32; LAG + 1];
    for (k, h) in window.iter_mut().enumerate() {
        *h = heading(s_here + k as f32 * CORNER_STEP);
    }
    let mut sharpest: Option<(f32, f32)> = None;
    let mut s = 0.0;
    while s <= radius {
        let turn = wrap_angle(window[LAG] - window[0]);
        if turn.abs() > CORNER_TURN && sharpest.is_none_or(|(_, t)| turn.abs() > t.abs()) {
            sharpest = Some((s, turn));
        }
        s += CORNER_STEP;
        window.rotate_left(1);
        window[LAG] = heading(s_here + s + CURVATURE_BASE);
    }
    let (at, turn) = sharpest?;
    let before = heading(s_here + at - CURVATURE_BASE);
    let after = heading(s_here + at + CURVATURE_BASE + 2.0 * radius);
    (wrap_angle(after - before).abs() < U_TURN).then_some(turn)
}

/// Turn over [`CURVATURE_BASE`] beyond which the path has a corner, rad (60°).
const CORNER_TURN: f32 = 1.05;

/// Turn through a corner from which it is a U-turn, rad (135°).
const U_TURN: f32 = 2.36;

/// Spacing of the looks for a corner ahead, m.
const CORNER_STEP: f32 = 1.0;

/// The expert's control for one agent: (acceleration, steering angle).
pub fn control(
    map: &MapIndex,
    me: &AgentState,
    sit: &Situation,
    cmd: &Command,
    follow: &CarFollowing,
) -> (f32, f32) {
    let v = me.speed;
    // Where the agent is on the path it follows (the command's, else its own).
    let path = if cmd.valid { &cmd.path } else { &sit.path };
    let p = Vector2::new(me.x, me.y);
    let (s_here, lat) = path.offset_of(map, p, 20.0);
    let mut obstacles = obstacles(map, sit, follow);
    // Changing lanes: the vehicle ahead on the target lane is a leader too.
    if cmd.valid
        && matches!(cmd.maneuver, Maneuver::ChangeLeft | Maneuver::ChangeRight)
        && let Some(l) = sit.change_leader
    {
        obstacles.push(Obstacle::vehicle(&l, follow));
    }
    // A stop command stops behind what the situation has ahead, or, with nothing ahead, at the
    // command's own stopping point: without speeding up towards it, but driving up to it from a
    // standstill short of it. Any other command sets the speed to keep.
    let approach = sit.speed_limit.min(v.max(STOP_APPROACH));
    let v0 = if cmd.valid && cmd.maneuver == Maneuver::Stop {
        if obstacles.len == 0
            && let Some(d) = stop_point(map, s_here, cmd)
        {
            obstacles.push(Obstacle::line(d));
        }
        approach
    } else if cmd.valid && cmd.target_speed < STOP_TARGET && obstacles.len > 0 {
        // A stop plan under another manoeuvre (a lane change while slowing for a red light):
        // the obstacles ahead stop it.
        approach
    } else if cmd.valid {
        cmd.target_speed.min(sit.speed_limit).max(0.5)
    } else {
        sit.speed_limit
    };
    let mut accel = follow.accel(v, v0, obstacles.as_slice());
    // Stand still rather than creep when stopped close behind a standing obstacle.
    if v < 0.2 && obstacles.as_slice().iter().any(Obstacle::holds) {
        accel = accel.min(0.0);
    }

    // Stanley steering for the front-bumper reference: the path's heading a little ahead plus a
    // cross-track term that brings the front point back onto the path. A corner sharper than the
    // vehicle can turn is turned into from a turning radius before it, at full lock: followed
    // from its start it would be driven through wide, into the next lane. (Inside a junction the
    // turn has begun: it is followed as drawn.)
    let wb = wheelbase(me.length);
    let radius = wb / MAX_STEER.sin();
    let corner = if map.lane(me.lane).internal {
        None
    } else {
        corner_ahead(map, path, s_here, radius)
    };
    let preview = (0.3 * v).clamp(0.5, 4.0);
    let preview = if corner.is_some() {
        preview.max(radius)
    } else {
        preview
    };
    let (_, dir, _) = path.at(map, s_here + preview);
    let heading_err = wrap_angle(dir.y.atan2(dir.x) - me.heading);
    let cross = (STANLEY_GAIN * lat / (v + STANLEY_SOFT))
        .atan()
        .clamp(-MAX_CROSS_TRACK, MAX_CROSS_TRACK);
    let steer = (heading_err - cross).clamp(-MAX_STEER, MAX_STEER);
    // Limit how fast the yaw rate may change, so the path is followed without jerks — except
    // towards the yaw rate the path's own curvature asks for at this speed (feed-forward: a turn
    // is entered as it comes, not late and wide).
    let steer = if v > 0.5 {
        let yaw = v * steer.sin() / wb;
        let path_yaw = match corner {
            Some(turn) => turn.signum() * v / radius,
            None => {
                let (_, dir_on, _) = path.at(map, s_here + preview + CURVATURE_BASE);
                v * wrap_angle(dir_on.y.atan2(dir_on.x) - dir.y.atan2(dir.x)) / CURVATURE_BASE
            }
        };
        let lo = me.yaw_rate.min(path_yaw) - MAX_YAW_CHANGE;
        let hi = me.yaw_rate.max(path_yaw) + MAX_YAW_CHANGE;
        let limited = yaw.clamp(lo, hi);
        (limited * wb / v)
            .clamp(-1.0, 1.0)
            .asin()
            .clamp(-MAX_STEER, MAX_STEER)
    } else {
        steer
    };
    clamp_control(accel, steer)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::map::tests::two_lane_road;
    use core::f32::consts::FRAC_PI_2;
    use hilo_wire::kinematics::{Pose, step};
    use hilo_wire::types::{LINK_PRIORITY, MapElement, NONE_U32};

    fn setup(y: f32, heading: f32, speed: f32) -> (MapIndex, AgentState, Situation) {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let me = AgentState {
            lane: 0,
            x: 20.0,
            y,
            heading,
            speed,
            ..AgentState::default()
        };
        let sit = Situation {
            path: Path::follow(&map, 0, 20.0, &[2], 80.0),
            leader: None,
            stop: None,
            speed_limit: 13.9,
            change: None,
            change_blocked: false,
            change_leader: None,
            yield_at: None,
            swap: None,
        };
        (map, me, sit)
    }

    #[test]
    fn free_road_accelerates_and_holds_the_lane() {
        let (map, me, sit) = setup(0.0, 0.0, 5.0);
        let (a, d) = control(&map, &me, &sit, &Command::none(), &CarFollowing::default());
        assert!(a > 1.0, "accel {a}");
        assert!(d.abs() < 1e-3, "steer {d}");
    }

    #[test]
    fn brakes_for_a_slow_leader_close_ahead() {
        let (map, me, mut sit) = setup(0.0, 0.0, 12.0);
        sit.leader = Some(Leader {
            agent: 1,
            gap: 6.0,
            speed: 2.0,
        });
        let (a, _) = control(&map, &me, &sit, &Command::none(), &CarFollowing::default());
        assert!(a < -3.0, "accel {a}");
    }

    #[test]
    fn a_lower_speed_limit_ahead_slows_down_comfortably() {
        let follow = CarFollowing::default();
        let a = follow.accel(12.0, 5.0, &[]);
        assert!((-follow.b - 1e-3..0.0).contains(&a), "accel {a}");
    }

    #[test]
    fn free_road_speeds_up_at_full_acceleration_and_eases_into_the_target() {
        let follow = CarFollowing::default();
        assert_eq!(follow.accel(2.0, 13.9, &[]), follow.a_max);
        let near = follow.accel(13.5, 13.9, &[]);
        assert!(near > 0.0 && near < 1.0, "accel {near}");
        assert_eq!(follow.accel(13.9, 13.9, &[]), 0.0);
    }

    #[test]
    fn the_safe_speed_stops_behind_a_leader_that_brakes() {
        let follow = CarFollowing::default();
        for (gap, v_lead) in [
            (0.0, 0.0),
            (5.0, 0.0),
            (10.0, 5.0),
            (30.0, 13.9),
            (2.0, 8.0),
        ] {
            let v = follow.safe_speed(gap, v_lead);
            // Reacting after the headway, then braking at b, it stops no further than the leader
            // braking at b from where it is.
            let own = v * follow.headway + v * v / (2.0 * follow.b);
            let leader = gap + v_lead * v_lead / (2.0 * follow.b);
            assert!(
                v >= 0.0 && own <= leader + 1e-3,
                "gap {gap}, leader {v_lead}: {v}"
            );
            // And it is the fastest such speed.
            let faster = v + 0.1;
            assert!(faster * follow.headway + faster * faster / (2.0 * follow.b) > leader);
        }
    }

    #[test]
    fn standing_close_behind_a_standing_leader_it_waits_and_moves_off_with_it() {
        let (map, me, mut sit) = setup(0.0, 0.0, 0.0);
        let follow = CarFollowing::default();
        let leader = |speed| Leader {
            agent: 1,
            gap: follow.s0 + 0.3,
            speed,
        };
        sit.leader = Some(leader(0.0));
        let (a, _) = control(&map, &me, &sit, &Command::none(), &follow);
        assert!(a <= 0.0, "creeps: accel {a}");
        sit.leader = Some(leader(1.0));
        let (a, _) = control(&map, &me, &sit, &Command::none(), &follow);
        assert!(a > 0.5, "accel {a}");
    }

    #[test]
    fn a_queue_moves_off_as_its_head_does() {
        let follow = CarFollowing::default();
        let standing = |gap: f32, speed: f32| Obstacle {
            gap,
            speed,
            standstill: follow.s0,
            kind: ObstacleKind::Vehicle,
        };
        // Its leader has moved off: it follows at once.
        let a = follow.accel(0.0, 13.9, &[standing(follow.s0 + 0.3, 1.0)]);
        assert!(a > 0.5, "accel {a}");
        // Close behind a leader slower than itself, it brakes.
        assert!(follow.accel(6.0, 13.9, &[standing(follow.s0 + 1.0, 2.0)]) < -3.0);
        // The nearest limit applies: a red line before the leader stops it.
        let line = Obstacle::line(3.0);
        assert!(follow.accel(8.0, 13.9, &[standing(30.0, 8.0), line]) < -4.0);
    }

    #[test]
    fn stops_at_red_and_stays_stopped() {
        let (map, mut me, mut sit) = setup(0.0, 0.0, 0.0);
        sit.stop = Some(1.5);
        me.speed = 0.0;
        let (a, _) = control(&map, &me, &sit, &Command::none(), &CarFollowing::default());
        assert!(a <= 0.0, "accel {a}");
    }

    #[test]
    fn the_shield_caps_only_where_braking_is_due() {
        let follow = CarFollowing::shield();
        // Free road, or a leader far ahead: no cap.
        let (map, me, mut sit) = setup(0.0, 0.0, 10.0);
        assert_eq!(shield(&map, &me, &sit, &follow), None);
        sit.leader = Some(Leader {
            agent: 1,
            gap: 40.0,
            speed: 10.0,
        });
        assert_eq!(shield(&map, &me, &sit, &follow), None);
        // Closing fast on a stopped leader: a hard cap.
        sit.leader = Some(Leader {
            agent: 1,
            gap: 8.0,
            speed: 0.0,
        });
        let cap = shield(&map, &me, &sit, &follow).expect("must brake");
        assert!(cap < -4.0, "cap {cap}");
        // A red stop line ahead caps once the car could not stop before it braking at `b` (6 m/s
        // stops within 4 m, 10 m/s needs 11 m); a stopped car at it (within the standstill gap
        // kept before a line) may not creep on.
        let (map, mut me, mut sit) = setup(0.0, 0.0, 6.0);
        sit.stop = Some(6.0);
        assert_eq!(shield(&map, &me, &sit, &follow), None);
        me.speed = 10.0;
        assert!(shield(&map, &me, &sit, &follow).is_some_and(|a| a < -4.0));
        me.speed = 0.0;
        sit.stop = Some(0.9 * LINE_STANDSTILL);
        assert!(shield(&map, &me, &sit, &follow).is_some_and(|a| a <= 0.0));
    }

    #[test]
    fn nearer_than_the_standstill_gap_to_a_vehicle_the_shield_lets_nobody_speed_up() {
        // A vehicle merging in beside us (its rear in our corridor, no gap left) drives on
        // faster than we do: by the safe speed alone we could follow it, but it is beside us.
        let follow = CarFollowing::shield();
        let (map, me, mut sit) = setup(0.0, 0.0, 2.0);
        sit.leader = Some(Leader {
            agent: 1,
            gap: 0.0,
            speed: 5.0,
        });
        let cap = shield(&map, &me, &sit, &follow).expect("must brake");
        assert!(cap < -4.0, "cap {cap}");
        // Standing there it may not creep on; once the gap is the standstill gap, it follows.
        let (map, me, _) = setup(0.0, 0.0, 0.0);
        assert!(shield(&map, &me, &sit, &follow).is_some_and(|a| a <= 0.0));
        sit.leader = Some(Leader {
            agent: 1,
            gap: follow.s0 + 0.5,
            speed: 5.0,
        });
        assert_eq!(shield(&map, &me, &sit, &follow), None);
    }

    /// A lane with one car ahead (gap and speed) or one line, driven by the expert for `steps`
    /// control steps; at every step the shield's cap must not lie below the expert's choice.
    struct Drive {
        v: f32,
        ahead: Option<(f32, f32)>,
        line: Option<f32>,
        lead_accel: f32,
    }

    impl Drive {
        fn check(mut self, steps: usize) {
            let (expert, guard) = (CarFollowing::default(), CarFollowing::shield());
            let dt = 0.1;
            for step in 0..steps {
                let seen = |f: &CarFollowing| -> Vec<Obstacle> {
                    let car = self.ahead.map(|(gap, speed)| Obstacle {
                        gap,
                        speed,
                        standstill: f.s0,
                        kind: ObstacleKind::Vehicle,
                    });
                    car.into_iter()
                        .chain(self.line.map(Obstacle::line))
                        .collect()
                };
                let a = expert.accel(self.v, 13.9, &seen(&expert));
                if let Some(cap) = guard.cap(self.v, &seen(&guard)) {
                    assert!(
                        a <= cap + 1e-3,
                        "step {step}: expert {a} at {} m/s, cap {cap}",
                        self.v
                    );
                }
                let v = (self.v + a * dt).max(0.0);
                let moved = 0.5 * (self.v + v) * dt;
                self.v = v;
                if let Some((gap, speed)) = &mut self.ahead {
                    let lead = (*speed + self.lead_accel * dt).clamp(0.0, 13.9);
                    *gap += 0.5 * (*speed + lead) * dt - moved;
                    *speed = lead;
                }
                if let Some(d) = &mut self.line {
                    *d = (*d - moved).max(0.0);
                }
            }
        }
    }

    #[test]
    fn the_shield_never_caps_the_expert_it_guards_a_model_by() {
        let b = CarFollowing::default().b;
        // Up to a red line from far away, and to a standing queue.
        Drive {
            v: 13.9,
            ahead: None,
            line: Some(150.0),
            lead_accel: 0.0,
        }
        .check(300);
        Drive {
            v: 13.9,
            ahead: Some((120.0, 0.0)),
            line: None,
            lead_accel: 0.0,
        }
        .check(300);
        // Behind a leader that brakes to a stop as hard as the expert's comfortable limit.
        let v = 13.9;
        let gap = CarFollowing::default().s0 + v * 1.2;
        Drive {
            v,
            ahead: Some((gap, v)),
            line: None,
            lead_accel: -b,
        }
        .check(200);
        // A queue moving off: the leader speeds up from standing, the expert follows.
        Drive {
            v: 0.0,
            ahead: Some((2.8, 0.0)),
            line: None,
            lead_accel: 2.0,
        }
        .check(200);
    }

    fn command(map: &MapIndex, me: &AgentState, sit: &Situation, maneuver: Maneuver) -> Command {
        let target = if maneuver == Maneuver::Stop {
            0.0
        } else {
            13.9
        };
        Command {
            maneuver,
            target_speed: target,
            path: sit.path,
            waypoints: crate::planner::rules::waypoints(map, &sit.path, me.speed, target, None),
            valid: true,
        }
    }

    #[test]
    fn a_stop_command_drives_up_to_the_red_line_ahead_instead_of_standing_short_of_it() {
        let (map, me, mut sit) = setup(0.0, 0.0, 0.0);
        sit.stop = Some(30.0);
        let cmd = command(&map, &me, &sit, Maneuver::Stop);
        let (a, _) = control(&map, &me, &sit, &cmd, &CarFollowing::default());
        assert!(a > 1.0, "moves up towards the line 30 m ahead: accel {a}");
        // Close to the line it stops.
        sit.stop = Some(0.5 * LINE_STANDSTILL);
        let (a, _) = control(&map, &me, &sit, &cmd, &CarFollowing::default());
        assert!(a <= 0.0, "accel {a}");
    }

    #[test]
    fn a_stop_command_with_nothing_ahead_stops_at_its_own_stopping_point() {
        let (map, me, sit) = setup(0.0, 0.0, 8.0);
        let cmd = command(&map, &me, &sit, Maneuver::Stop);
        let (a, _) = control(&map, &me, &sit, &cmd, &CarFollowing::default());
        assert!(a < -2.0, "brakes towards the waypoints' end: accel {a}");
    }

    #[test]
    fn a_lane_change_while_slowing_for_a_red_line_brakes_for_the_line_only() {
        let (map, me, mut sit) = setup(0.0, 0.0, 10.0);
        sit.stop = Some(60.0);
        let mut cmd = command(&map, &me, &sit, Maneuver::ChangeLeft);
        cmd.target_speed = 0.0;
        let (a, _) = control(&map, &me, &sit, &cmd, &CarFollowing::default());
        assert!(a > -2.0, "no hard braking 60 m before the line: accel {a}");
    }

    #[test]
    fn a_slow_vehicle_on_the_target_lane_is_a_leader_during_the_change() {
        let (map, me, mut sit) = setup(0.0, 0.0, 10.0);
        let cmd = command(&map, &me, &sit, Maneuver::ChangeLeft);
        let (free, _) = control(&map, &me, &sit, &cmd, &CarFollowing::default());
        sit.change_leader = Some(Leader {
            agent: 1,
            gap: 6.0,
            speed: 2.0,
        });
        let (a, _) = control(&map, &me, &sit, &cmd, &CarFollowing::default());
        assert!(free > 0.0 && a < -3.0, "free {free}, behind it {a}");
        // Keeping the lane, the vehicle beside is not in the way.
        let keep = command(&map, &me, &sit, Maneuver::Keep);
        let (a, _) = control(&map, &me, &sit, &keep, &CarFollowing::default());
        assert!(a > 0.0, "accel {a}");
    }

    #[test]
    fn a_turn_is_entered_with_the_yaw_rate_its_curvature_asks_for() {
        // A quarter circle of radius 20 m, turning left, after a short straight.
        let r = 20.0f32;
        let mut m = vec![
            MapElement::lane(0, "arc_0", 13.9, 3.2, 10.0 + r * FRAC_PI_2, 0),
            MapElement::point(-10.0, 0.0),
        ];
        for k in 0..=16 {
            let t = FRAC_PI_2 * k as f32 / 16.0;
            m.push(MapElement::point(r * t.sin(), r * (1.0 - t.cos())));
        }
        let map = MapIndex::build(&m, 0).unwrap();
        let v = 8.0;
        let me = AgentState {
            lane: 0,
            x: 1.0,
            y: 0.0,
            speed: v,
            ..AgentState::default()
        };
        let sit = Situation {
            path: Path::follow(&map, 0, 11.0, &[], 40.0),
            ..Situation::on_path(Path::follow(&map, 0, 11.0, &[], 40.0), 13.9)
        };
        let (_, steer) = control(&map, &me, &sit, &Command::none(), &CarFollowing::default());
        let yaw = v * steer.sin() / wheelbase(me.length);
        // Far more than one step's change from going straight: most of v / r.
        assert!(
            yaw > 0.6 * v / r,
            "yaw rate {yaw} for a curve asking {}",
            v / r
        );
    }

    #[test]
    fn a_square_corner_is_turned_without_running_wide() {
        // North for 40 m, then east: a corner no car follows from its start.
        let map = MapIndex::build(
            &[
                MapElement::lane(0, "north", 13.9, 3.2, 40.0, 0),
                MapElement::point(0.0, 0.0),
                MapElement::point(0.0, 40.0),
                MapElement::successor(1, NONE_U32, LINK_PRIORITY),
                MapElement::lane(1, "east", 13.9, 3.2, 40.0, 0),
                MapElement::point(0.0, 40.0),
                MapElement::point(40.0, 40.0),
            ],
            0,
        )
        .unwrap();
        let mut me = AgentState {
            lane: 0,
            x: 0.0,
            y: 20.0,
            heading: FRAC_PI_2,
            speed: 4.0,
            route_len: 1,
            route: [1, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32],
            ..AgentState::default()
        };
        let wb = wheelbase(me.length);
        let mut wide = 0.0f32;
        for _ in 0..100 {
            if me.lane == 0 && me.y > 40.0 - 0.5 {
                me.lane = 1;
                me.route_len = 0;
            }
            let path = Path::of_agent(&map, &me, 40.0);
            let sit = Situation::on_path(path, 4.0);
            let (a, d) = control(&map, &me, &sit, &Command::none(), &CarFollowing::default());
            let next = step(
                Pose {
                    x: me.x,
                    y: me.y,
                    heading: me.heading,
                    speed: me.speed,
                },
                a,
                d,
                wb,
                0.1,
            );
            me.yaw_rate = wrap_angle(next.heading - me.heading) / 0.1;
            (me.x, me.y, me.heading, me.speed) = (next.x, next.y, next.heading, next.speed);
            // How far outside the corner: beyond the northern road's line, or north of the eastern.
            wide = wide.max(me.y - 40.0).max(-me.x);
        }
        assert!(me.x > 15.0, "drove on east: {me:?}");
        assert!(wide < 1.0, "ran {wide} m wide of the corner");
    }

    #[test]
    fn steers_back_towards_the_centreline() {
        let (map, me, sit) = setup(1.0, 0.0, 8.0); // 1 m left of the lane centre
        let (_, d) = control(&map, &me, &sit, &Command::none(), &CarFollowing::default());
        assert!(d < -0.01, "should steer right, got {d}");
    }
}
