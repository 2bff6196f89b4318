//! Hindsight commands: the command the high level would have had to give an agent for it to drive
//! the future that was logged. Training labels every recorded agent-step with one; `W_ref` comes
//! from [`rules::waypoints`], the definition the rule-based policy uses at run time, so training
//! and serving see the same kind of waypoints. The rules are in `docs/dataset.md`.

use super::rules;
use crate::scene::map::MapIndex;
use crate::scene::path::Path;
use crate::schema::{T_F, W};
use hilo_wire::types::{AgentState, Maneuver, NONE_U32};
use nalgebra::Vector2;

/// Final speed below which the agent stopped, m/s.
pub const STOPPED: f32 = 0.5;
/// Speed change over the horizon that counts as slowing down or speeding up, m/s.
pub const SPEED_CHANGE: f32 = 1.0;
/// Highest target speed the bisection considers, m/s.
const MAX_TARGET: f32 = 60.0;

/// One logged future state of an agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FutureState {
    /// Front bumper x, m (world).
    pub x: f32,
    /// Front bumper y, m (world).
    pub y: f32,
    /// Heading, rad.
    pub heading: f32,
    /// Speed, m/s.
    pub speed: f32,
    /// Lane index, or `NONE_U32`.
    pub lane: u32,
}

impl FutureState {
    /// The future state an agent's state is.
    pub fn of(s: &AgentState) -> Self {
        Self {
            x: s.x,
            y: s.y,
            heading: s.heading,
            speed: s.speed,
            lane: s.lane,
        }
    }
}

/// A hindsight command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Label {
    /// Manoeuvre.
    pub maneuver: Maneuver,
    /// Target speed, m/s.
    pub target_speed: f32,
    /// `W_ref` in world coordinates.
    pub waypoints: [[f32; 2]; W],
}

/// Labels an agent at `now`, following `path` (its route path this step), from its logged future
/// (steps 1..=T_F). `None` when the future is incomplete.
pub fn label(
    map: &MapIndex,
    now: &AgentState,
    path: &Path,
    future: &[Option<FutureState>; T_F],
) -> Option<Label> {
    let mut fut = [FutureState {
        x: 0.0,
        y: 0.0,
        heading: 0.0,
        speed: 0.0,
        lane: NONE_U32,
    }; T_F];
    for (f, s) in fut.iter_mut().zip(future) {
        *f = (*s)?;
    }
    let v0 = now.speed;
    let v_end = fut[T_F - 1].speed;
    let mut prev = Vector2::new(now.x, now.y);
    let mut driven = 0.0;
    for f in &fut {
        let p = Vector2::new(f.x, f.y);
        driven += (p - prev).norm();
        prev = p;
    }

    let mut path = *path;
    let change = lane_change(map, now.lane, &fut);
    let maneuver = if let Some((m, lane)) = change {
        let (s, _, _) = map.lane(lane).project(Vector2::new(now.x, now.y));
        let n = (now.route_len as usize).min(now.route.len());
        path = Path::follow(map, lane, s, &now.route[..n], 60.0);
        m
    } else if v_end < STOPPED {
        Maneuver::Stop
    } else if v_end < v0 - SPEED_CHANGE {
        Maneuver::Yield
    } else if v_end > v0 + SPEED_CHANGE {
        Maneuver::Accelerate
    } else {
        Maneuver::Keep
    };
    let (target, stop_at) = if maneuver == Maneuver::Stop {
        (0.0, Some(driven + 1.0))
    } else {
        (target_for(v0, driven), None)
    };
    Some(Label {
        maneuver,
        target_speed: target,
        waypoints: rules::waypoints(map, &path, v0, target, stop_at),
    })
}

/// The first future lane that is a left or right neighbour of `lane` (internal lanes skipped).
fn lane_change(map: &MapIndex, lane: u32, fut: &[FutureState]) -> Option<(Maneuver, u32)> {
    if lane == NONE_U32 || lane as usize >= map.len() {
        return None;
    }
    let here = map.lane(lane);
    for f in fut {
        if f.lane == lane || f.lane == NONE_U32 || f.lane as usize >= map.len() {
            continue;
        }
        if map.lane(f.lane).internal {
            continue;
        }
        if here.left == Some(f.lane) {
            return Some((Maneuver::ChangeLeft, f.lane));
        }
        if here.right == Some(f.lane) {
            return Some((Maneuver::ChangeRight, f.lane));
        }
        // Another lane (the next one of the route): no change of lane before it.
        return None;
    }
    None
}

/// The target speed whose waypoint ramp from `v0` covers `driven` metres over the waypoints'
/// horizon (bisection; the ramp's distance grows with the target).
pub fn target_for(v0: f32, driven: f32) -> f32 {
    let reach = |t: f32| rules::ramp(v0, t)[W - 1];
    let (mut lo, mut hi) = (0.0f32, MAX_TARGET);
    if reach(lo) >= driven {
        return lo;
    }
    if reach(hi) <= driven {
        return hi;
    }
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if reach(mid) < driven {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::map::tests::two_lane_road;
    use crate::schema::{DT, W_DT};

    /// An agent on lane `lane` of the two-lane road at `x`, speed `v`, route continuing on lane 2.
    fn agent(lane: u32, x: f32, v: f32) -> AgentState {
        let mut a = AgentState {
            id: 1,
            lane,
            x,
            y: 3.2 * lane as f32,
            speed: v,
            length: 4.5,
            width: 1.8,
            ..AgentState::default()
        };
        a.route[0] = 2;
        a.route_len = 1;
        a
    }

    /// A future along +x with speed `v(t)`, moving from lane 0 to lane `to_lane` at y(t).
    fn future(
        a: &AgentState,
        v: impl Fn(f32) -> f32,
        y: impl Fn(f32) -> f32,
        lane: impl Fn(f32) -> u32,
    ) -> [Option<FutureState>; T_F] {
        let mut out = [None; T_F];
        let mut x = a.x;
        let mut speed = a.speed;
        for (k, f) in out.iter_mut().enumerate() {
            let t = (k + 1) as f32 * DT;
            let v1 = v(t);
            x += 0.5 * (speed + v1) * DT;
            speed = v1;
            *f = Some(FutureState {
                x,
                y: y(t),
                heading: 0.0,
                speed: v1,
                lane: lane(t),
            });
        }
        out
    }

    fn path_of(map: &MapIndex, a: &AgentState) -> Path {
        Path::of_agent(map, a, 60.0)
    }

    #[test]
    fn constant_speed_is_keep_at_that_speed_with_waypoints_where_it_drove() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let a = agent(0, 10.0, 10.0);
        let f = future(&a, |_| 10.0, |_| 0.0, |_| 0);
        let l = label(&map, &a, &path_of(&map, &a), &f).unwrap();
        assert_eq!(l.maneuver, Maneuver::Keep);
        assert!((l.target_speed - 10.0).abs() < 0.05, "{}", l.target_speed);
        // W waypoints over W·W_DT = 2 s at 10 m/s: the last one 20 m ahead, on lane 0.
        let last = l.waypoints[W - 1];
        assert!(
            (last[0] - 30.0).abs() < 0.1 && last[1].abs() < 1e-3,
            "{last:?}"
        );
        let first = l.waypoints[0];
        assert!((first[0] - (10.0 + 10.0 * W_DT)).abs() < 0.1, "{first:?}");
    }

    #[test]
    fn braking_to_a_standstill_is_stop_and_the_waypoints_end_where_it_stopped() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let a = agent(0, 10.0, 6.0);
        // 4 m/s² from 6 m/s: stopped after 1.5 s, 4.5 m on.
        let f = future(&a, |t| (6.0 - 4.0 * t).max(0.0), |_| 0.0, |_| 0);
        let l = label(&map, &a, &path_of(&map, &a), &f).unwrap();
        assert_eq!(l.maneuver, Maneuver::Stop);
        assert_eq!(l.target_speed, 0.0);
        let stop_x = f[T_F - 1].unwrap().x;
        assert!(l.waypoints.iter().all(|w| w[0] <= stop_x + 1e-3));
        // The ramp (3 m/s²) stops later than the vehicle did; the end is capped at its stop.
        assert!(
            (l.waypoints[W - 1][0] - stop_x).abs() < 0.05,
            "{:?}",
            l.waypoints
        );
    }

    #[test]
    fn slowing_down_is_yield_and_speeding_up_is_accelerate() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let a = agent(0, 10.0, 10.0);
        let slow = future(&a, |t| 10.0 - 1.5 * t, |_| 0.0, |_| 0);
        let l = label(&map, &a, &path_of(&map, &a), &slow).unwrap();
        assert_eq!(l.maneuver, Maneuver::Yield);
        assert!(
            l.target_speed < 10.0 && l.target_speed > 5.0,
            "{}",
            l.target_speed
        );

        let fast = future(&a, |t| 10.0 + 1.2 * t, |_| 0.0, |_| 0);
        let l = label(&map, &a, &path_of(&map, &a), &fast).unwrap();
        assert_eq!(l.maneuver, Maneuver::Accelerate);
        // 22.4 m in 2 s: the 1.5 m/s² ramp gets there heading for ~11.7 m/s.
        assert!((l.target_speed - 11.66).abs() < 0.05, "{}", l.target_speed);

        let gentle = future(&a, |t| 10.0 + 0.3 * t, |_| 0.0, |_| 0);
        let l = label(&map, &a, &path_of(&map, &a), &gentle).unwrap();
        assert_eq!(l.maneuver, Maneuver::Keep);
    }

    #[test]
    fn the_target_speed_reproduces_the_distance_driven() {
        for (v0, d) in [(0.0, 3.0), (5.0, 12.0), (12.0, 20.0), (8.0, 16.0)] {
            let t = target_for(v0, d);
            let reached = rules::ramp(v0, t)[W - 1];
            assert!(
                (reached - d).abs() < 1e-2,
                "v0 {v0} d {d}: target {t} reaches {reached}"
            );
        }
        // Unreachable distances clamp to the ends of the search.
        assert_eq!(target_for(10.0, 0.0), 0.0);
    }

    #[test]
    fn moving_onto_the_left_neighbour_is_change_left_with_waypoints_on_that_lane() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let a = agent(0, 10.0, 10.0);
        let f = future(&a, |_| 10.0, |t| 1.6 * t, |t| if t > 1.0 { 1 } else { 0 });
        let l = label(&map, &a, &path_of(&map, &a), &f).unwrap();
        assert_eq!(l.maneuver, Maneuver::ChangeLeft);
        assert!(
            l.waypoints.iter().all(|w| (w[1] - 3.2).abs() < 1e-3),
            "{:?}",
            l.waypoints
        );

        let b = agent(1, 10.0, 10.0);
        let f = future(
            &b,
            |_| 10.0,
            |t| 3.2 - 1.6 * t,
            |t| if t > 1.0 { 0 } else { 1 },
        );
        let l = label(&map, &b, &path_of(&map, &b), &f).unwrap();
        assert_eq!(l.maneuver, Maneuver::ChangeRight);
        assert!(l.waypoints.iter().all(|w| w[1].abs() < 1e-3));
    }

    #[test]
    fn driving_on_to_the_next_lane_of_the_route_is_not_a_lane_change() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let a = agent(0, 90.0, 10.0);
        let f = future(&a, |_| 10.0, |_| 0.0, |t| if t > 1.0 { 2 } else { 0 });
        let l = label(&map, &a, &path_of(&map, &a), &f).unwrap();
        assert_eq!(l.maneuver, Maneuver::Keep);
        // The waypoints follow the route onto lane 2, past the end of lane 0.
        assert!(l.waypoints[W - 1][0] > 105.0, "{:?}", l.waypoints);
    }

    #[test]
    fn an_incomplete_future_has_no_label() {
        let map = MapIndex::build(&two_lane_road(), 1).unwrap();
        let a = agent(0, 10.0, 10.0);
        let mut f = future(&a, |_| 10.0, |_| 0.0, |_| 0);
        f[T_F - 3] = None;
        assert!(label(&map, &a, &path_of(&map, &a), &f).is_none());
    }
}
