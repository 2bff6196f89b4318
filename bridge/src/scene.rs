//! The scene: one [`Track`] per vehicle in the simulation, turning what SUMO reports into the
//! [`AgentState`] rows of a step request and the samples of the metrics.
//!
//! For a vehicle hilo drove in the last step, the bridge's own integrated pose is the truth (after
//! `moveToXY` SUMO's speed and acceleration are not the vehicle's: docs/architecture.md, pitfalls);
//! lane and lane position still come from SUMO. For every other vehicle (SUMO-driven, or hilo's
//! after a fallback step) the pose is re-synced from SUMO and acceleration and yaw rate are
//! differences over one step.

use crate::footprint::Footprint;
use crate::metrics::Sample;
use crate::sumo::VehicleRead;
use hilo_wire::kinematics::{Pose, wrap_angle};
use hilo_wire::{AGENT_CONTROLLED, AgentState, NONE_U32, ROUTE_LANES};
use nalgebra::Vector2;
use std::collections::HashMap;

/// A jump larger than the distance covered plus this (m) marks the step's dynamics invalid
/// (teleports, re-placements).
const JUMP_SLACK_M: f32 = 5.0;

/// SUMO's angle (degrees clockwise from north) as a heading (radians counter-clockwise from +x).
pub fn heading_from_sumo(angle_deg: f64) -> f32 {
    wrap_angle((90.0 - angle_deg).to_radians() as f32)
}

/// A heading as SUMO's angle, in `[0, 360)`.
pub fn sumo_angle(heading: f32) -> f64 {
    (90.0 - (heading as f64).to_degrees()).rem_euclid(360.0)
}

/// One vehicle as the bridge tracks it.
#[derive(Debug, Clone)]
pub struct Track {
    /// Whether hilo controls it (decided when it first appears).
    pub controlled: bool,
    /// The row sent this step.
    pub state: AgentState,
    /// Whether `state` is meaningful for accelerations and yaw rates (see [`Sample`]).
    pub dynamics_valid: bool,
    /// The pose hilo placed the vehicle at for the next step, with the control that produced it.
    next: Option<Applied>,
    /// The lane the cached route was read for.
    route_lane: u32,
    /// Whether `route_lane` is on the last edge of the vehicle's route.
    final_edge: bool,
    /// Whether the vehicle has been seen before (so differences are defined).
    seen_before: bool,
    /// Consecutive steps on no lane.
    off_lane_steps: u32,
    /// Whether the bridge placed the vehicle for this step (else SUMO drove it).
    placed: bool,
    /// The way through a fork the vehicle's route takes, while SUMO maps the placed vehicle onto
    /// the fork's other way (the two overlap where they start).
    fork: Option<u32>,
}

/// A control applied by the bridge: the pose it leads to and the implied accel and yaw rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    /// The pose at the next step.
    pub pose: Pose,
    /// Acceleration over the step, m/s² (after clamping and the no-reverse clip).
    pub accel: f32,
    /// Yaw rate over the step, rad/s.
    pub yaw_rate: f32,
}

impl Track {
    /// The pose now.
    pub fn pose(&self) -> Pose {
        Pose {
            x: self.state.x,
            y: self.state.y,
            heading: self.state.heading,
            speed: self.state.speed,
        }
    }

    /// Records that the bridge placed the vehicle at `applied.pose` for the next step.
    pub fn drive(&mut self, applied: Applied) {
        self.next = Some(applied);
    }

    /// Consecutive steps SUMO has placed the vehicle on no lane of its route.
    pub fn off_lane_steps(&self) -> u32 {
        self.off_lane_steps
    }

    /// Records that SUMO drives the vehicle this step.
    pub fn release(&mut self) {
        self.next = None;
    }
}

/// Every vehicle of the simulation.
#[derive(Debug)]
pub struct Scene {
    dt: f32,
    tracks: HashMap<u64, Track>,
    order: Vec<u64>,
    stale_routes: Vec<u64>,
}

impl Scene {
    /// An empty scene for steps of `dt` seconds.
    pub fn new(dt: f32) -> Self {
        Self {
            dt,
            tracks: HashMap::new(),
            order: Vec::new(),
            stale_routes: Vec::new(),
        }
    }

    /// Takes this step's reads. `describe(agent)` gives a new vehicle's (controlled, length, width).
    ///
    /// `fork(a, b)`: whether lanes `a` and `b` are the two ways of a fork (internal lanes that
    /// start at the same point). A placed vehicle that SUMO maps onto the other way of the fork
    /// its route takes stays on its route's lane, with the rest of its route, until SUMO's mapping
    /// agrees or it has left the junction: otherwise the route would be read again from the other
    /// way, and the vehicle would take it.
    pub fn update(
        &mut self,
        reads: &[VehicleRead],
        gone: &[u64],
        mut describe: impl FnMut(u64) -> (bool, f32, f32),
        fork: impl Fn(u32, u32) -> bool,
    ) {
        for agent in gone {
            self.tracks.remove(agent);
        }
        self.order.clear();
        self.stale_routes.clear();
        let dt = self.dt;
        for r in reads {
            self.order.push(r.agent);
            let track = self.tracks.entry(r.agent).or_insert_with(|| {
                let (controlled, length, width) = describe(r.agent);
                Track {
                    controlled,
                    state: AgentState {
                        id: r.agent,
                        flags: if controlled { AGENT_CONTROLLED } else { 0 },
                        length,
                        width,
                        ..AgentState::default()
                    },
                    dynamics_valid: false,
                    next: None,
                    route_lane: NONE_U32,
                    final_edge: false,
                    seen_before: false,
                    off_lane_steps: 0,
                    placed: false,
                    fork: None,
                }
            });
            let prev = track.state;
            let s = &mut track.state;
            track.placed = track.next.is_some();
            match track.next.take() {
                Some(applied) => {
                    s.x = applied.pose.x;
                    s.y = applied.pose.y;
                    s.heading = applied.pose.heading;
                    s.speed = applied.pose.speed;
                    s.accel = applied.accel;
                    s.yaw_rate = applied.yaw_rate;
                    track.dynamics_valid = true;
                }
                None => {
                    s.x = r.x as f32;
                    s.y = r.y as f32;
                    s.heading = heading_from_sumo(r.angle_deg);
                    s.speed = r.speed as f32;
                    if track.seen_before {
                        s.accel = (s.speed - prev.speed) / dt;
                        s.yaw_rate = wrap_angle(s.heading - prev.heading) / dt;
                        let moved = (s.x - prev.x).hypot(s.y - prev.y);
                        track.dynamics_valid = moved <= prev.speed.max(s.speed) * dt + JUMP_SLACK_M;
                    } else {
                        s.accel = r.accel as f32;
                        s.yaw_rate = 0.0;
                        track.dynamics_valid = false;
                    }
                }
            }
            s.lane = r.lane;
            s.lane_pos = r.lane_pos as f32;
            track.fork = track.fork.filter(|&f| track.placed && fork(r.lane, f));
            let next_on_route = (prev.route_len > 0).then_some(prev.route[0]);
            if track.fork.is_none()
                && track.placed
                && r.lane != prev.lane
                && let Some(want) = next_on_route.filter(|&w| fork(r.lane, w))
            {
                track.fork = Some(want);
                let n = prev.route_len as usize;
                s.route.copy_within(1..n, 0);
                s.route[n - 1] = NONE_U32;
                s.route_len -= 1;
                track.route_lane = want;
            }
            if let Some(f) = track.fork {
                s.lane = f;
            }
            track.off_lane_steps = if r.lane == NONE_U32 {
                track.off_lane_steps + 1
            } else {
                0
            };
            track.seen_before = true;
            // Off the network the last route is kept (and the final-edge mark with it).
            if s.lane != track.route_lane && r.lane != NONE_U32 {
                self.stale_routes.push(r.agent);
            }
        }
    }

    /// Vehicles whose lane changed since their route was read: call [`Scene::set_route`] for each.
    pub fn stale_routes(&self) -> &[u64] {
        &self.stale_routes
    }

    /// Sets the route ahead of `agent` (read on `agent`'s current lane); `final_edge`: the lane is
    /// on the last edge of the vehicle's route.
    pub fn set_route(
        &mut self,
        agent: u64,
        route: &[u32; ROUTE_LANES],
        len: u32,
        final_edge: bool,
    ) {
        if let Some(t) = self.tracks.get_mut(&agent) {
            t.state.route = *route;
            t.state.route_len = len;
            t.route_lane = t.state.lane;
            t.final_edge = final_edge;
        }
    }

    /// Vehicles the bridge placed that have reached the end of their route: on the last edge
    /// within `slack` m of its end (`lane_length(lane)`), or off the network after it. SUMO never
    /// ends the trip of a vehicle placed with `moveToXY`, so the bridge removes these as arrived
    /// (SUMO-driven vehicles, controlled or not, end their trips themselves).
    pub fn arrivals(
        &self,
        lane_length: impl Fn(u32) -> Option<f32>,
        slack: f32,
        out: &mut Vec<u64>,
    ) {
        out.clear();
        for a in &self.order {
            let Some(t) = self.tracks.get(a) else {
                continue;
            };
            if !t.placed || !t.final_edge {
                continue;
            }
            let s = &t.state;
            let at_end = match lane_length(s.lane) {
                Some(len) => s.lane_pos >= len - slack,
                None => s.lane == NONE_U32,
            };
            if at_end {
                out.push(*a);
            }
        }
    }

    /// Drops `agent` (removed from the simulation by the bridge).
    pub fn remove(&mut self, agent: u64) {
        self.tracks.remove(&agent);
        self.order.retain(|a| *a != agent);
    }

    /// Agent ids in SUMO's order this step.
    pub fn order(&self) -> &[u64] {
        &self.order
    }

    /// Number of vehicles.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Whether the scene is empty.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// Number of controlled vehicles.
    pub fn controlled(&self) -> usize {
        self.tracks.values().filter(|t| t.controlled).count()
    }

    /// Number of controlled vehicles SUMO places on no lane (off the road network).
    pub fn controlled_off_lane(&self) -> usize {
        self.tracks
            .values()
            .filter(|t| t.controlled && t.state.lane == NONE_U32)
            .count()
    }

    /// The track of `agent`.
    pub fn track(&self, agent: u64) -> Option<&Track> {
        self.tracks.get(&agent)
    }

    /// The track of `agent`, mutable.
    pub fn track_mut(&mut self, agent: u64) -> Option<&mut Track> {
        self.tracks.get_mut(&agent)
    }

    /// The agents of a request holding at most `max_agents`: all of them in SUMO's order, or,
    /// when there are more, the controlled ones first.
    pub fn request_order(&self, max_agents: usize, out: &mut Vec<u64>) {
        out.clear();
        if self.order.len() <= max_agents {
            out.extend_from_slice(&self.order);
            return;
        }
        let controlled = |a: &u64| self.tracks.get(a).is_some_and(|t| t.controlled);
        out.extend(self.order.iter().copied().filter(controlled));
        out.extend(self.order.iter().copied().filter(|a| !controlled(a)));
        out.truncate(max_agents);
    }

    /// The metrics' view of every vehicle, in SUMO's order.
    pub fn samples(&self, out: &mut Vec<Sample>) {
        out.clear();
        out.extend(
            self.order
                .iter()
                .filter_map(|a| self.tracks.get(a))
                .map(|t| {
                    let s = &t.state;
                    Sample {
                        agent: s.id,
                        controlled: t.controlled,
                        footprint: Footprint::from_front(s.x, s.y, s.heading, s.length, s.width),
                        velocity: Vector2::new(s.heading.cos(), s.heading.sin()) * s.speed,
                        speed: s.speed,
                        accel: s.accel,
                        yaw_rate: s.yaw_rate,
                        dynamics_valid: t.dynamics_valid,
                    }
                }),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(agent: u64, x: f64, angle_deg: f64, speed: f64) -> VehicleRead {
        VehicleRead {
            agent,
            x,
            y: 0.0,
            angle_deg,
            speed,
            accel: 0.7,
            lane: 3,
            lane_pos: x,
        }
    }

    #[test]
    fn sumo_angles_and_headings_convert_both_ways() {
        assert!((heading_from_sumo(90.0)).abs() < 1e-6); // east
        assert!((heading_from_sumo(0.0) - core::f32::consts::FRAC_PI_2).abs() < 1e-6); // north
        assert!((sumo_angle(core::f32::consts::PI) - 270.0).abs() < 1e-4); // west
        assert!((sumo_angle(-core::f32::consts::FRAC_PI_2) - 180.0).abs() < 1e-4); // south
    }

    #[test]
    fn a_sumo_driven_vehicle_gets_differences_after_its_first_step() {
        let mut s = Scene::new(0.1);
        s.update(
            &[read(1, 0.0, 90.0, 10.0)],
            &[],
            |_| (false, 5.0, 2.0),
            |_, _| false,
        );
        let t = s.track(1).unwrap();
        assert_eq!(t.state.accel, 0.7); // SUMO's own on the first step
        assert!(!t.dynamics_valid);
        s.update(
            &[read(1, 1.0, 89.0, 10.5)],
            &[],
            |_| (false, 5.0, 2.0),
            |_, _| false,
        );
        let t = s.track(1).unwrap();
        assert!((t.state.accel - 5.0).abs() < 1e-4);
        assert!((t.state.yaw_rate - 1f32.to_radians() / 0.1).abs() < 1e-4);
        assert!(t.dynamics_valid);
        // a teleport: dynamics invalid
        s.update(
            &[read(1, 500.0, 89.0, 10.5)],
            &[],
            |_| (false, 5.0, 2.0),
            |_, _| false,
        );
        assert!(!s.track(1).unwrap().dynamics_valid);
    }

    #[test]
    fn a_driven_vehicle_reports_the_bridge_pose_not_sumo_s() {
        let mut s = Scene::new(0.1);
        s.update(
            &[read(1, 0.0, 90.0, 10.0)],
            &[],
            |_| (true, 5.0, 2.0),
            |_, _| false,
        );
        let applied = Applied {
            pose: Pose {
                x: 1.0,
                y: 0.1,
                heading: 0.05,
                speed: 10.2,
            },
            accel: 2.0,
            yaw_rate: 0.5,
        };
        s.track_mut(1).unwrap().drive(applied);
        s.update(
            &[read(1, 1.0, 87.0, 3.0)],
            &[],
            |_| unreachable!(),
            |_, _| false,
        );
        let st = s.track(1).unwrap().state;
        assert_eq!(
            (st.x, st.y, st.heading, st.speed, st.accel, st.yaw_rate),
            (1.0, 0.1, 0.05, 10.2, 2.0, 0.5)
        );
        assert_eq!(st.flags, AGENT_CONTROLLED);
        // without a control for the next step the pose is re-synced from SUMO
        s.update(
            &[read(1, 2.0, 90.0, 10.0)],
            &[],
            |_| unreachable!(),
            |_, _| false,
        );
        assert_eq!(s.track(1).unwrap().state.x, 2.0);
    }

    #[test]
    fn a_placed_vehicle_mapped_onto_the_other_lane_of_a_fork_keeps_its_route_through_it() {
        // Lane 3 forks into internal lanes 10 and 11 (one internal edge); the route takes 11,
        // then lane 20. SUMO maps the placed vehicle onto 10 where the two still overlap.
        let fork = |a: u32, b: u32| a != b && (10..12).contains(&a) && (10..12).contains(&b);
        let mut s = Scene::new(0.1);
        s.update(&[read(1, 0.0, 90.0, 10.0)], &[], |_| (true, 5.0, 2.0), fork);
        let route = [11, 20, 21, NONE_U32, NONE_U32, NONE_U32];
        s.set_route(1, &route, 3, false);
        let step = |s: &mut Scene, lane: u32| {
            s.track_mut(1).unwrap().drive(Applied {
                pose: Pose {
                    x: 1.0,
                    y: 0.0,
                    heading: 0.0,
                    speed: 10.0,
                },
                accel: 0.0,
                yaw_rate: 0.0,
            });
            s.update(
                &[VehicleRead {
                    lane,
                    ..read(1, 1.0, 90.0, 10.0)
                }],
                &[],
                |_| unreachable!(),
                fork,
            );
        };
        for _ in 0..3 {
            step(&mut s, 10);
            let st = s.track(1).unwrap().state;
            assert_eq!(st.lane, 11, "stays on its route's way through the fork");
            assert_eq!(&st.route[..2], &[20, 21]);
            assert_eq!(st.route_len, 2);
            assert!(s.stale_routes().is_empty());
        }
        // SUMO agrees, then the vehicle leaves the junction: its route is read again.
        step(&mut s, 11);
        assert_eq!(s.track(1).unwrap().state.lane, 11);
        step(&mut s, 20);
        assert_eq!(s.track(1).unwrap().state.lane, 20);
        assert_eq!(s.stale_routes(), &[1]);
        // A vehicle SUMO drives is taken as SUMO maps it.
        let mut s = Scene::new(0.1);
        s.update(
            &[read(1, 0.0, 90.0, 10.0)],
            &[],
            |_| (false, 5.0, 2.0),
            fork,
        );
        s.set_route(1, &route, 3, false);
        let sumo_read = VehicleRead {
            lane: 10,
            ..read(1, 1.0, 90.0, 10.0)
        };
        s.update(&[sumo_read], &[], |_| unreachable!(), fork);
        assert_eq!(s.track(1).unwrap().state.lane, 10);
        assert_eq!(s.stale_routes(), &[1]);
    }

    #[test]
    fn routes_go_stale_when_the_lane_changes_and_gone_vehicles_are_dropped() {
        let mut s = Scene::new(0.1);
        s.update(
            &[read(1, 0.0, 90.0, 10.0), read(2, 50.0, 90.0, 10.0)],
            &[],
            |_| (false, 5.0, 2.0),
            |_, _| false,
        );
        assert_eq!(s.stale_routes(), &[1, 2]);
        s.set_route(1, &[4, 5, NONE_U32, NONE_U32, NONE_U32, NONE_U32], 2, false);
        s.set_route(2, &[4; ROUTE_LANES], 6, false);
        s.update(
            &[read(1, 1.0, 90.0, 10.0)],
            &[2],
            |_| (false, 5.0, 2.0),
            |_, _| false,
        );
        assert!(s.stale_routes().is_empty());
        assert!(s.track(2).is_none());
        assert_eq!(s.track(1).unwrap().state.route_len, 2);
    }

    #[test]
    fn a_controlled_vehicle_arrives_at_the_end_of_its_last_edge_or_past_it() {
        let mut s = Scene::new(0.1);
        let mut r = read(1, 95.0, 90.0, 10.0); // lane 3, lane_pos 95
        s.update(
            &[r, read(2, 95.0, 90.0, 10.0)],
            &[],
            |a| (a == 1, 5.0, 2.0),
            |_, _| false,
        );
        let none = [NONE_U32; ROUTE_LANES];
        s.set_route(1, &none, 0, true);
        s.set_route(2, &none, 0, true); // not controlled: SUMO ends its trip
        let len = |l: u32| (l == 3).then_some(100.0);
        let mut out = Vec::new();
        s.arrivals(len, 1.0, &mut out);
        assert!(out.is_empty());
        let place = |s: &mut Scene, x: f32| {
            let pose = Pose {
                x,
                y: 0.0,
                heading: 0.0,
                speed: 10.0,
            };
            s.track_mut(1).unwrap().drive(Applied {
                pose,
                accel: 0.0,
                yaw_rate: 0.0,
            });
        };
        r.lane_pos = 99.5;
        r.x = 99.5;
        // SUMO drove it to the end: SUMO ends the trip
        s.update(&[r], &[2], |_| unreachable!(), |_, _| false);
        s.arrivals(len, 1.0, &mut out);
        assert!(out.is_empty());
        // the bridge placed it there: the bridge ends the trip
        place(&mut s, 99.5);
        s.update(&[r], &[], |_| unreachable!(), |_, _| false);
        s.arrivals(len, 1.0, &mut out);
        assert_eq!(out, [1]);
        // off the network past the end of the last edge
        r.lane = NONE_U32;
        place(&mut s, 101.0);
        s.update(&[r], &[], |_| unreachable!(), |_, _| false);
        assert!(s.stale_routes().is_empty());
        s.arrivals(len, 1.0, &mut out);
        assert_eq!(out, [1]);
        s.remove(1);
        assert!(s.is_empty());
    }

    #[test]
    fn a_full_request_keeps_the_controlled_vehicles() {
        let mut s = Scene::new(0.1);
        let reads: Vec<VehicleRead> = (1..=4)
            .map(|a| read(a, a as f64 * 10.0, 90.0, 5.0))
            .collect();
        s.update(&reads, &[], |a| (a % 2 == 0, 5.0, 2.0), |_, _| false);
        let mut order = Vec::new();
        s.request_order(3, &mut order);
        assert_eq!(order, [2, 4, 1]);
        s.request_order(10, &mut order);
        assert_eq!(order, [1, 2, 3, 4]);
    }
}
