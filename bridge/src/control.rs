//! Turning the daemon's answer into vehicle placements: each controlled vehicle with a valid
//! control is advanced through the kinematic bicycle model ([`hilo_wire::kinematics`]) from its
//! current pose; every other controlled vehicle is handed to SUMO for the step.

use crate::scene::{Applied, Scene};
use hilo_wire::kinematics::{self, Pose, wrap_angle};
use hilo_wire::{AgentControl, ErrorCode, Source};

/// Steps a driven vehicle may spend on no lane of its route before it is mapped onto whatever
/// lane it is on (and rerouted from there): it missed its turn or left the road.
pub const REMAP_AFTER_STEPS: u32 = 3;
/// While it stays on no lane at all (off the road network), the mapping is tried again this often.
pub const REMAP_RETRY_STEPS: u32 = 10;

/// Whether a vehicle `off_lane_steps` steps on no lane is to be mapped onto any lane this step.
pub fn remap_due(off_lane_steps: u32) -> bool {
    off_lane_steps >= REMAP_AFTER_STEPS
        && (off_lane_steps - REMAP_AFTER_STEPS).is_multiple_of(REMAP_RETRY_STEPS)
}

/// What to do with one controlled vehicle this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Actuation {
    /// Place it at the pose the control leads to.
    Place {
        /// The agent.
        agent: u64,
        /// What was applied.
        applied: Applied,
        /// The vehicle has been off its route for a while: map it onto whatever lane is there.
        remap: bool,
    },
    /// Let SUMO's driver model drive it this step.
    Release {
        /// The agent.
        agent: u64,
        /// Where it is a step from now at its speed and heading (on a handover, SUMO's driver
        /// takes it over from there).
        onward: Pose,
    },
}

/// Where this step's controls came from, counted over controlled vehicles.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SourceCounts {
    /// This step's model output.
    pub model: u64,
    /// The previous rollout shifted by one step.
    pub shifted: u64,
    /// The daemon's rule-based expert.
    pub expert: u64,
    /// SUMO's driver model (no answer, a refused request, an agent error, or no room in the request).
    pub sumo: u64,
    /// Of `model`: those whose acceleration the daemon's safety shield capped.
    pub shielded: u64,
}

impl SourceCounts {
    /// Adds `other`.
    pub fn add(&mut self, other: &SourceCounts) {
        self.model += other.model;
        self.shifted += other.shifted;
        self.expert += other.expert;
        self.sumo += other.sumo;
        self.shielded += other.shielded;
    }

    /// All counted vehicle-steps.
    pub fn total(&self) -> u64 {
        self.model + self.shifted + self.expert + self.sumo
    }
}

/// The control of one agent, if it can be applied: same id, no error, finite numbers.
fn usable(c: &AgentControl, agent: u64) -> bool {
    c.id == agent && c.error == ErrorCode::None as u32 && c.accel.is_finite() && c.steer.is_finite()
}

/// Plans this step's actuation of every controlled vehicle.
///
/// `order` is the request's agent order and `controls` the reply's rows (same order), or `None`
/// when there is no usable answer this step. Writes one [`Actuation`] per controlled vehicle of
/// the scene into `out` and records it on the vehicle's track.
pub fn plan(
    scene: &mut Scene,
    order: &[u64],
    controls: Option<&[AgentControl]>,
    dt: f32,
    out: &mut Vec<Actuation>,
) -> SourceCounts {
    out.clear();
    let mut counts = SourceCounts::default();
    let mut answered = std::collections::HashSet::new();
    if let Some(controls) = controls {
        for (&agent, c) in order.iter().zip(controls) {
            let Some(track) = scene.track_mut(agent) else {
                continue;
            };
            if !track.controlled {
                continue;
            }
            if !usable(c, agent) {
                continue;
            }
            let from = track.pose();
            let wheelbase = kinematics::wheelbase(track.state.length);
            let to = kinematics::step(from, c.accel, c.steer, wheelbase, dt);
            let applied = Applied {
                pose: to,
                accel: (to.speed - from.speed) / dt,
                yaw_rate: wrap_angle(to.heading - from.heading) / dt,
            };
            let remap = remap_due(track.off_lane_steps());
            track.drive(applied);
            out.push(Actuation::Place {
                agent,
                applied,
                remap,
            });
            answered.insert(agent);
            match Source::from_u32(c.source) {
                Some(Source::Model) => counts.model += 1,
                Some(Source::Shielded) => {
                    counts.model += 1;
                    counts.shielded += 1;
                }
                Some(Source::Shifted) => counts.shifted += 1,
                _ => counts.expert += 1,
            }
        }
    }
    for i in 0..scene.len() {
        let agent = scene.order()[i];
        if answered.contains(&agent) {
            continue;
        }
        if let Some(track) = scene.track_mut(agent)
            && track.controlled
        {
            let wheelbase = kinematics::wheelbase(track.state.length);
            let onward = kinematics::step(track.pose(), 0.0, 0.0, wheelbase, dt);
            track.release();
            out.push(Actuation::Release { agent, onward });
            counts.sumo += 1;
        }
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sumo::VehicleRead;

    fn scene() -> Scene {
        let mut s = Scene::new(0.1);
        let reads: Vec<VehicleRead> = (1..=3)
            .map(|a| VehicleRead {
                agent: a,
                x: 10.0 * a as f64,
                y: 0.0,
                angle_deg: 90.0,
                speed: 10.0,
                accel: 0.0,
                lane: 0,
                lane_pos: 0.0,
            })
            .collect();
        // 1 and 2 controlled, 3 context only
        s.update(&reads, &[], |a| (a != 3, 5.0, 2.0), |_, _| false);
        s
    }

    fn control(id: u64, accel: f32, steer: f32) -> AgentControl {
        AgentControl {
            id,
            accel,
            steer,
            source: Source::Model as u32,
            ..AgentControl::default()
        }
    }

    #[test]
    fn valid_controls_go_through_the_bicycle_model() {
        let mut s = scene();
        let mut out = Vec::new();
        let controls = [
            control(1, 2.0, 0.0),
            control(2, -1.0, 0.1),
            control(3, 9.0, 0.0),
        ];
        let counts = plan(&mut s, &[1, 2, 3], Some(&controls), 0.1, &mut out);
        assert_eq!(counts.model, 2);
        assert_eq!(out.len(), 2); // the context vehicle is not actuated
        let Actuation::Place {
            agent: 1, applied, ..
        } = out[0]
        else {
            panic!("{:?}", out[0])
        };
        assert!((applied.pose.speed - 10.2).abs() < 1e-5);
        assert!((applied.pose.x - 11.01).abs() < 1e-4);
        assert!((applied.accel - 2.0).abs() < 1e-3);
    }

    #[test]
    fn errors_and_missing_answers_fall_back_to_sumo() {
        let mut s = scene();
        let mut out = Vec::new();
        let mut bad = control(2, 1.0, 0.0);
        bad.error = ErrorCode::UnknownLane as u32;
        let counts = plan(
            &mut s,
            &[1, 2, 3],
            Some(&[control(1, f32::NAN, 0.0), bad, control(3, 0.0, 0.0)]),
            0.1,
            &mut out,
        );
        assert_eq!(counts.sumo, 2);
        let released: Vec<u64> = out
            .iter()
            .map(|a| match a {
                Actuation::Release { agent, onward } => {
                    let now = s.track(*agent).unwrap().pose();
                    assert!((onward.speed - 10.0).abs() < 1e-6);
                    let moved = (onward.x - now.x).hypot(onward.y - now.y);
                    assert!((moved - 1.0).abs() < 1e-4, "{onward:?} from {now:?}");
                    *agent
                }
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(released, [1, 2]);
        let counts = plan(&mut s, &[1, 2, 3], None, 0.1, &mut out);
        assert_eq!((counts.sumo, counts.total()), (2, 2));
    }

    #[test]
    fn a_vehicle_off_its_route_is_remapped_after_a_few_steps_then_now_and_then() {
        let due: Vec<u32> = (0..30).filter(|&n| remap_due(n)).collect();
        assert_eq!(due, [3, 13, 23]);
    }

    #[test]
    fn a_reply_for_another_agent_is_not_applied() {
        let mut s = scene();
        let mut out = Vec::new();
        // rows swapped: ids do not match the request order
        let counts = plan(
            &mut s,
            &[1, 2],
            Some(&[control(2, 0.0, 0.0), control(1, 0.0, 0.0)]),
            0.1,
            &mut out,
        );
        assert_eq!(counts.sumo, 2);
    }
}
