//! The rule-based expert, the last rung of the fallback ladder: IDM longitudinally (towards the
//! command's target speed, behind the leader, stopping at red) and Stanley steering laterally along
//! the command's path (the route centreline, or the target lane of a lane change).

use crate::planner::Command;
use crate::planner::situation::Situation;
use crate::scene::map::MapIndex;
use hilo_wire::kinematics::{MAX_STEER, clamp_control, wheelbase, wrap_angle};
use hilo_wire::types::{AgentState, Maneuver};
use nalgebra::Vector2;

/// Stanley cross-track gain, 1/s.
const STANLEY_GAIN: f32 = 1.2;
/// Stanley softening speed, m/s.
const STANLEY_SOFT: f32 = 1.0;
/// Largest steering share of the cross-track term (keeps lane changes gentle), rad.
const MAX_CROSS_TRACK: f32 = 0.25;

/// Largest change of yaw rate in one step, rad/s.
const MAX_YAW_CHANGE: f32 = 0.08;

/// IDM parameters.
#[derive(Debug, Clone, Copy)]
pub struct Idm {
    /// Maximum acceleration, m/s².
    pub a_max: f32,
    /// Comfortable deceleration, m/s².
    pub b: f32,
    /// Standstill gap, m.
    pub s0: f32,
    /// Time headway, s.
    pub headway: f32,
}

impl Default for Idm {
    fn default() -> Self {
        Self {
            a_max: 1.8,
            b: 2.5,
            s0: 2.0,
            headway: 1.2,
        }
    }
}

impl Idm {
    /// Acceleration at speed `v` towards `v0`, with an obstacle `gap` metres ahead moving at `v_lead`.
    pub fn accel(&self, v: f32, v0: f32, obstacle: Option<(f32, f32)>) -> f32 {
        let v0 = v0.max(0.1);
        // Above the desired speed (a lower limit or a curve ahead) slow down comfortably, not with
        // the free-road term's runaway braking.
        let free = (1.0 - (v / v0).powi(4)).max(-self.b / self.a_max);
        let interaction = match obstacle {
            Some((gap, v_lead)) => {
                let s_star = self.s0
                    + (v * self.headway + v * (v - v_lead) / (2.0 * (self.a_max * self.b).sqrt()))
                        .max(0.0);
                (s_star / gap.max(0.1)).powi(2)
            }
            None => 0.0,
        };
        self.a_max * (free - interaction)
    }
}

/// The nearest obstacle ahead as (gap m, speed m/s): the leader, or a standing one — a stop line
/// at red, a give-way point (crossing traffic first), the end of a lane whose needed lane change
/// has no gap yet — whichever is nearer.
fn obstacle(map: &MapIndex, sit: &Situation) -> Option<(f32, f32)> {
    let mut obstacle = sit.leader.map(|l| (l.gap, l.speed));
    let lane_end =
        (sit.change.is_some() && sit.change_blocked).then(|| sit.path.end_of(map, 0) - 2.0);
    for d in [sit.stop.map(|d| d - 1.0), sit.yield_at, lane_end]
        .into_iter()
        .flatten()
    {
        let line = (d.max(0.0), 0.0);
        if obstacle.is_none_or(|(g, _)| line.0 < g) {
            obstacle = Some(line);
        }
    }
    obstacle
}

/// The safety shield over a learned controller: the most acceleration allowed for an agent, when
/// the obstacle ahead (leader, red stop line, give-way point) demands braking by the shield's IDM
/// (a short headway: it intervenes only where a careful driver would already be braking), else
/// `None`. The model's acceleration is capped at this; its steering is kept.
pub fn shield(map: &MapIndex, me: &AgentState, sit: &Situation, idm: &Idm) -> Option<f32> {
    let obstacle = obstacle(map, sit)?;
    let a = idm.accel(me.speed, sit.speed_limit.max(me.speed), Some(obstacle));
    (a < 0.0).then_some(a.max(hilo_wire::kinematics::MIN_ACCEL))
}

impl Idm {
    /// The shield's IDM: the expert's acceleration and braking, a shorter gap and headway.
    pub fn shield() -> Self {
        Self {
            s0: 1.0,
            headway: 0.5,
            ..Self::default()
        }
    }
}

/// The expert's control for one agent: (acceleration, steering angle).
pub fn control(
    map: &MapIndex,
    me: &AgentState,
    sit: &Situation,
    cmd: &Command,
    idm: &Idm,
) -> (f32, f32) {
    let v = me.speed;
    let v0 = if cmd.valid {
        cmd.target_speed.min(sit.speed_limit)
    } else {
        sit.speed_limit
    };
    let obstacle = obstacle(map, sit);
    let mut accel = idm.accel(
        v,
        v0.max(if cmd.maneuver == Maneuver::Stop {
            0.1
        } else {
            0.5
        }),
        obstacle,
    );
    // Stand still rather than creep when stopped at an obstacle.
    if v < 0.2 && obstacle.is_some_and(|(g, _)| g < idm.s0) {
        accel = accel.min(0.0);
    }

    // Stanley steering for the front-bumper reference: the path's heading a little ahead plus a
    // cross-track term that brings the front point back onto the path.
    let path = if cmd.valid { &cmd.path } else { &sit.path };
    let p = Vector2::new(me.x, me.y);
    let (s_here, lat) = path.locate(map, p, 20.0).unwrap_or((0.0, 0.0));
    let preview = (0.3 * v).clamp(0.5, 4.0);
    let (_, dir, _) = path.at(map, s_here + preview);
    let heading_err = wrap_angle(dir.y.atan2(dir.x) - me.heading);
    let cross = (STANLEY_GAIN * lat / (v + STANLEY_SOFT))
        .atan()
        .clamp(-MAX_CROSS_TRACK, MAX_CROSS_TRACK);
    let steer = (heading_err - cross).clamp(-MAX_STEER, MAX_STEER);
    // Limit how fast the yaw rate may change, so the path is followed without jerks.
    let wb = wheelbase(me.length);
    let steer = if v > 0.5 {
        let yaw = v * steer.sin() / wb;
        let limited = yaw.clamp(me.yaw_rate - MAX_YAW_CHANGE, me.yaw_rate + MAX_YAW_CHANGE);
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
    use crate::planner::situation::Leader;
    use crate::scene::map::tests::two_lane_road;
    use crate::scene::path::Path;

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
            yield_at: None,
        };
        (map, me, sit)
    }

    #[test]
    fn free_road_accelerates_and_holds_the_lane() {
        let (map, me, sit) = setup(0.0, 0.0, 5.0);
        let (a, d) = control(&map, &me, &sit, &Command::none(), &Idm::default());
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
        let (a, _) = control(&map, &me, &sit, &Command::none(), &Idm::default());
        assert!(a < -3.0, "accel {a}");
    }

    #[test]
    fn a_lower_speed_limit_ahead_slows_down_comfortably() {
        let idm = Idm::default();
        let a = idm.accel(12.0, 5.0, None);
        assert!((-idm.b - 1e-3..0.0).contains(&a), "accel {a}");
    }

    #[test]
    fn stops_at_red_and_stays_stopped() {
        let (map, mut me, mut sit) = setup(0.0, 0.0, 0.0);
        sit.stop = Some(1.5);
        me.speed = 0.0;
        let (a, _) = control(&map, &me, &sit, &Command::none(), &Idm::default());
        assert!(a <= 0.0, "accel {a}");
    }

    #[test]
    fn the_shield_caps_only_where_braking_is_due() {
        let idm = Idm::shield();
        // Free road, or a leader far ahead: no cap.
        let (map, me, mut sit) = setup(0.0, 0.0, 10.0);
        assert_eq!(shield(&map, &me, &sit, &idm), None);
        sit.leader = Some(Leader {
            agent: 1,
            gap: 40.0,
            speed: 10.0,
        });
        assert_eq!(shield(&map, &me, &sit, &idm), None);
        // Closing fast on a stopped leader: a hard cap.
        sit.leader = Some(Leader {
            agent: 1,
            gap: 8.0,
            speed: 0.0,
        });
        let cap = shield(&map, &me, &sit, &idm).expect("must brake");
        assert!(cap < -4.0, "cap {cap}");
        // A red stop line close ahead caps too; a stopped car at it may not creep on.
        let (map, mut me, mut sit) = setup(0.0, 0.0, 6.0);
        sit.stop = Some(6.0);
        assert!(shield(&map, &me, &sit, &idm).is_some_and(|a| a < -1.0));
        me.speed = 0.0;
        sit.stop = Some(1.2);
        assert!(shield(&map, &me, &sit, &idm).is_some_and(|a| a <= 0.0));
    }

    #[test]
    fn steers_back_towards_the_centreline() {
        let (map, me, sit) = setup(1.0, 0.0, 8.0); // 1 m left of the lane centre
        let (_, d) = control(&map, &me, &sit, &Command::none(), &Idm::default());
        assert!(d < -0.01, "should steer right, got {d}");
    }
}
