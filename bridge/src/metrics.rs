//! The closed-loop metrics of Table 1, over the vehicles hilo controls (docs/architecture.md).
//!
//! - average speed: mean speed over controlled vehicle-steps;
//! - hard accel: events with |longitudinal acceleration| > 2.5 m/s²;
//! - sharp turn: events with |yaw rate| > 20°/s;
//! - safety flag: events with time to collision < 1.5 s (constant velocity, footprints), against
//!   any other vehicle;
//! - collision: contacts between footprints or SUMO collision reports, once per pair per contact,
//!   for pairs with at least one controlled vehicle.
//!
//! An event starts when a vehicle (or pair) crosses the threshold after being below it; a vehicle
//! seen for the first time starts below. Rates are per kilometre driven by controlled vehicles.

use crate::footprint::{Footprint, time_to_collision};
use nalgebra::Vector2;
use std::collections::{HashMap, HashSet};

/// Hard acceleration threshold, m/s².
pub const HARD_ACCEL_MPS2: f32 = 2.5;
/// Sharp turn threshold, rad/s (20°/s).
pub const SHARP_TURN_RAD_S: f32 = 20.0 * core::f32::consts::PI / 180.0;
/// Time-to-collision threshold, s.
pub const TTC_S: f32 = 1.5;

/// One vehicle at one step, as the metrics see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Agent id.
    pub agent: u64,
    /// Whether hilo controls it (its events are counted).
    pub controlled: bool,
    /// Footprint now.
    pub footprint: Footprint,
    /// Velocity, m/s.
    pub velocity: Vector2<f32>,
    /// Speed, m/s.
    pub speed: f32,
    /// Longitudinal acceleration, m/s².
    pub accel: f32,
    /// Yaw rate, rad/s.
    pub yaw_rate: f32,
    /// Whether `accel` and `yaw_rate` are meaningful this step (false on the first step of a
    /// vehicle and after a jump such as a teleport).
    pub dynamics_valid: bool,
}

/// Above-threshold state of one vehicle.
#[derive(Debug, Clone, Copy, Default)]
struct Above {
    accel: bool,
    turn: bool,
    unsafe_ttc: bool,
}

/// A collision event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Collision {
    /// Step at which the contact started.
    pub step: u64,
    /// The agents (smaller id first).
    pub pair: (u64, u64),
    /// Whether the footprints overlapped during the contact.
    pub footprints: bool,
    /// Whether SUMO reported it during the contact.
    pub sumo: bool,
}

/// What one step added.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepMetrics {
    /// Controlled vehicles this step.
    pub controlled: usize,
    /// Mean speed of the controlled vehicles, m/s (0 without any).
    pub mean_speed: f32,
    /// Hard-acceleration events started.
    pub hard_accel: u32,
    /// Sharp-turn events started.
    pub sharp_turn: u32,
    /// Safety-flag events started.
    pub safety_flag: u32,
    /// Collision events started.
    pub collisions: u32,
}

/// Totals and rates over the run.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Totals {
    /// Controlled vehicle-steps.
    pub vehicle_steps: u64,
    /// Kilometres driven by controlled vehicles.
    pub km_driven: f64,
    /// Mean speed over controlled vehicle-steps, m/s.
    pub avg_speed_mps: f64,
    /// Hard-acceleration events.
    pub hard_accel: u64,
    /// Sharp-turn events.
    pub sharp_turn: u64,
    /// Safety-flag events.
    pub safety_flag: u64,
    /// Collision events.
    pub collisions: u64,
    /// Collision events SUMO reported (a subset of `collisions`).
    pub sumo_collisions: u64,
    /// Collision events SUMO alone reported, whose footprints never touched (a subset of
    /// `sumo_collisions`): SUMO builds the body of a vehicle the bridge placed along the lane it
    /// maps it onto, which on a curve is not where the bridge placed it.
    pub sumo_only_collisions: u64,
    /// Hard-acceleration events per km.
    pub hard_accel_per_km: f64,
    /// Sharp-turn events per km.
    pub sharp_turn_per_km: f64,
    /// Safety-flag events per km.
    pub safety_flag_per_km: f64,
    /// Collision events per km.
    pub collision_per_km: f64,
}

/// Accumulates the metrics step by step.
#[derive(Debug)]
pub struct Metrics {
    dt: f64,
    step: u64,
    vehicle_steps: u64,
    speed_sum: f64,
    metres: f64,
    hard_accel: u64,
    sharp_turn: u64,
    safety_flag: u64,
    above: HashMap<u64, Above>,
    contacts: HashMap<(u64, u64), usize>,
    now_contacts: HashMap<(u64, u64), (bool, bool)>,
    unsafe_now: HashSet<u64>,
    order: Vec<(f32, f32, usize)>,
    collisions: Vec<Collision>,
}

fn pair(a: u64, b: u64) -> (u64, u64) {
    if a < b { (a, b) } else { (b, a) }
}

fn per_km(events: u64, km: f64) -> f64 {
    if km > 0.0 { events as f64 / km } else { 0.0 }
}

impl Metrics {
    /// New accumulator for steps of `dt` seconds.
    pub fn new(dt: f64) -> Self {
        Self {
            dt,
            step: 0,
            vehicle_steps: 0,
            speed_sum: 0.0,
            metres: 0.0,
            hard_accel: 0,
            sharp_turn: 0,
            safety_flag: 0,
            above: HashMap::new(),
            contacts: HashMap::new(),
            now_contacts: HashMap::new(),
            unsafe_now: HashSet::new(),
            order: Vec::new(),
            collisions: Vec::new(),
        }
    }

    /// Adds one step: every vehicle in the scene (controlled or not), and the pairs SUMO reported
    /// as colliding in the step that led to this state.
    pub fn observe(
        &mut self,
        step: u64,
        samples: &[Sample],
        sumo_reports: &[(u64, u64)],
    ) -> StepMetrics {
        self.step = step;
        let mut out = StepMetrics::default();
        let mut speed_sum = 0.0f64;
        for s in samples.iter().filter(|s| s.controlled) {
            out.controlled += 1;
            speed_sum += s.speed as f64;
            self.metres += s.speed as f64 * self.dt;
            let above = self.above.entry(s.agent).or_default();
            if s.dynamics_valid {
                let a = s.accel.abs() > HARD_ACCEL_MPS2;
                let t = s.yaw_rate.abs() > SHARP_TURN_RAD_S;
                out.hard_accel += (a && !above.accel) as u32;
                out.sharp_turn += (t && !above.turn) as u32;
                above.accel = a;
                above.turn = t;
            }
        }
        self.vehicle_steps += out.controlled as u64;
        self.speed_sum += speed_sum;
        if out.controlled > 0 {
            out.mean_speed = (speed_sum / out.controlled as f64) as f32;
        }

        self.pairs(samples);
        for &(a, b) in sumo_reports {
            let ca = samples.iter().any(|s| s.agent == a && s.controlled);
            let cb = samples.iter().any(|s| s.agent == b && s.controlled);
            if ca || cb {
                self.now_contacts
                    .entry(pair(a, b))
                    .or_insert((false, false))
                    .1 = true;
            }
        }
        for s in samples.iter().filter(|s| s.controlled) {
            let now = self.unsafe_now.contains(&s.agent);
            let above = self.above.entry(s.agent).or_default();
            out.safety_flag += (now && !above.unsafe_ttc) as u32;
            above.unsafe_ttc = now;
        }
        // Ongoing contacts keep their event (and learn whether SUMO reported them too); new ones
        // start an event.
        let mut started: Vec<((u64, u64), (bool, bool))> = self
            .now_contacts
            .iter()
            .filter(|(p, _)| !self.contacts.contains_key(p))
            .map(|(&p, &f)| (p, f))
            .collect();
        started.sort_by_key(|(p, _)| *p);
        let mut ongoing = HashMap::with_capacity(self.now_contacts.len());
        for (p, &(footprints, sumo)) in &self.now_contacts {
            if let Some(&i) = self.contacts.get(p) {
                let c = &mut self.collisions[i];
                c.footprints |= footprints;
                c.sumo |= sumo;
                ongoing.insert(*p, i);
            }
        }
        out.collisions = started.len() as u32;
        for (pair, (footprints, sumo)) in started {
            ongoing.insert(pair, self.collisions.len());
            self.collisions.push(Collision {
                step,
                pair,
                footprints,
                sumo,
            });
        }
        self.contacts = ongoing;

        self.hard_accel += out.hard_accel as u64;
        self.sharp_turn += out.sharp_turn as u64;
        self.safety_flag += out.safety_flag as u64;
        out
    }

    /// Finds, among pairs with at least one controlled vehicle, the footprints in contact and the
    /// controlled vehicles with a time to collision under the threshold.
    fn pairs(&mut self, samples: &[Sample]) {
        self.now_contacts.clear();
        self.unsafe_now.clear();
        // Sweep and prune on x: a pair can only meet within TTC_S if their centres are closer than
        // the sum of their radii plus the distances they cover in TTC_S.
        self.order.clear();
        self.order.extend(samples.iter().enumerate().map(|(i, s)| {
            let reach = s.footprint.radius() + s.speed.abs() * TTC_S;
            (
                s.footprint.centre.x - reach,
                s.footprint.centre.x + reach,
                i,
            )
        }));
        self.order.sort_by(|a, b| a.0.total_cmp(&b.0));
        for k in 0..self.order.len() {
            let (_, hi, i) = self.order[k];
            let a = &samples[i];
            let reach_a = a.footprint.radius() + a.speed.abs() * TTC_S;
            for &(lo_j, _, j) in &self.order[k + 1..] {
                if lo_j > hi {
                    break;
                }
                let b = &samples[j];
                if !a.controlled && !b.controlled {
                    continue;
                }
                let reach_b = b.footprint.radius() + b.speed.abs() * TTC_S;
                if (a.footprint.centre - b.footprint.centre).norm() > reach_a + reach_b {
                    continue;
                }
                let Some(t) =
                    time_to_collision(&a.footprint, a.velocity, &b.footprint, b.velocity, TTC_S)
                else {
                    continue;
                };
                if t < TTC_S {
                    for s in [a, b] {
                        if s.controlled {
                            self.unsafe_now.insert(s.agent);
                        }
                    }
                }
                if t == 0.0 {
                    self.now_contacts
                        .insert(pair(a.agent, b.agent), (true, false));
                }
            }
        }
    }

    /// Forgets a vehicle that left the simulation.
    pub fn forget(&mut self, agent: u64) {
        self.above.remove(&agent);
    }

    /// Every collision event so far.
    pub fn collisions(&self) -> &[Collision] {
        &self.collisions
    }

    /// Totals and rates so far.
    pub fn totals(&self) -> Totals {
        let km = self.metres / 1000.0;
        let collisions = self.collisions.len() as u64;
        Totals {
            vehicle_steps: self.vehicle_steps,
            km_driven: km,
            avg_speed_mps: if self.vehicle_steps > 0 {
                self.speed_sum / self.vehicle_steps as f64
            } else {
                0.0
            },
            hard_accel: self.hard_accel,
            sharp_turn: self.sharp_turn,
            safety_flag: self.safety_flag,
            collisions,
            sumo_collisions: self.collisions.iter().filter(|c| c.sumo).count() as u64,
            sumo_only_collisions: self
                .collisions
                .iter()
                .filter(|c| c.sumo && !c.footprints)
                .count() as u64,
            hard_accel_per_km: per_km(self.hard_accel, km),
            sharp_turn_per_km: per_km(self.sharp_turn, km),
            safety_flag_per_km: per_km(self.safety_flag, km),
            collision_per_km: per_km(collisions, km),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A car heading east with its front bumper at `x`, on lane y = `y`.
    fn car(agent: u64, controlled: bool, x: f32, y: f32, speed: f32) -> Sample {
        Sample {
            agent,
            controlled,
            footprint: Footprint::from_front(x, y, 0.0, 5.0, 2.0),
            velocity: Vector2::new(speed, 0.0),
            speed,
            accel: 0.0,
            yaw_rate: 0.0,
            dynamics_valid: true,
        }
    }

    #[test]
    fn an_event_starts_only_when_crossing_the_threshold_from_below() {
        let mut m = Metrics::new(0.1);
        let accels = [0.0, 3.0, 3.5, 3.0, 1.0, -2.6, -3.0, 0.0, 2.5];
        let mut events = 0;
        for (k, &a) in accels.iter().enumerate() {
            let mut s = car(1, true, 0.0, 0.0, 10.0);
            s.accel = a;
            events += m.observe(k as u64, &[s], &[]).hard_accel;
        }
        // 3.0 (start), 3.5, 3.0 (same event), 1.0 (below), -2.6 (start), -3.0, 0.0, 2.5 (not above)
        assert_eq!(events, 2);
        assert_eq!(m.totals().hard_accel, 2);
    }

    #[test]
    fn a_vehicle_above_the_threshold_when_first_seen_counts_once() {
        let mut m = Metrics::new(0.1);
        let mut s = car(1, true, 0.0, 0.0, 10.0);
        s.yaw_rate = 0.5; // 28.6°/s
        assert_eq!(m.observe(0, &[s], &[]).sharp_turn, 1);
        assert_eq!(m.observe(1, &[s], &[]).sharp_turn, 0);
    }

    #[test]
    fn invalid_dynamics_neither_start_nor_end_an_event() {
        let mut m = Metrics::new(0.1);
        let mut s = car(1, true, 0.0, 0.0, 10.0);
        s.accel = 5.0;
        s.dynamics_valid = false;
        assert_eq!(m.observe(0, &[s], &[]).hard_accel, 0);
        s.dynamics_valid = true;
        assert_eq!(m.observe(1, &[s], &[]).hard_accel, 1);
    }

    #[test]
    fn rates_are_per_km_of_controlled_vehicles_only() {
        let mut m = Metrics::new(0.1);
        // one controlled car at 10 m/s and one uncontrolled with hard braking, for 1000 steps = 1 km
        for k in 0..1000u64 {
            let c = car(1, true, k as f32, 0.0, 10.0);
            let mut u = car(2, false, k as f32, 100.0, 20.0);
            u.accel = if k % 2 == 0 { 5.0 } else { 0.0 };
            m.observe(k, &[c, u], &[]);
        }
        let t = m.totals();
        assert!((t.km_driven - 1.0).abs() < 1e-9);
        assert!((t.avg_speed_mps - 10.0).abs() < 1e-9);
        assert_eq!(t.hard_accel, 0);
        assert_eq!(t.vehicle_steps, 1000);
    }

    #[test]
    fn closing_in_under_the_ttc_threshold_raises_one_flag_per_approach() {
        let mut m = Metrics::new(0.1);
        // leader stopped with its rear at x = 15; follower at 10 m/s, gap 20 m → 2 s, then 10 m → 1 s
        let lead = car(2, false, 20.0, 0.0, 0.0);
        let far = car(1, true, -5.0, 0.0, 10.0);
        assert_eq!(m.observe(0, &[far, lead], &[]).safety_flag, 0);
        let near = car(1, true, 5.0, 0.0, 10.0);
        assert_eq!(m.observe(1, &[near, lead], &[]).safety_flag, 1);
        assert_eq!(m.observe(2, &[near, lead], &[]).safety_flag, 0);
        let stopped = car(1, true, 12.0, 0.0, 0.0);
        assert_eq!(m.observe(3, &[stopped, lead], &[]).safety_flag, 0);
        assert_eq!(m.observe(4, &[near, lead], &[]).safety_flag, 1);
    }

    #[test]
    fn a_contact_counts_once_per_pair_until_it_ends() {
        let mut m = Metrics::new(0.1);
        let a = car(1, true, 10.0, 0.0, 0.0);
        let touching = car(2, false, 6.0, 0.0, 0.0); // overlaps a by 1 m
        let apart = car(2, false, 3.0, 0.0, 0.0);
        let steps = [touching, touching, apart, touching];
        let counts: Vec<u32> = steps
            .iter()
            .enumerate()
            .map(|(k, b)| m.observe(k as u64, &[a, *b], &[]).collisions)
            .collect();
        assert_eq!(counts, [1, 0, 0, 1]);
        assert_eq!(m.totals().collisions, 2);
    }

    #[test]
    fn sumo_reports_and_footprint_overlap_of_the_same_pair_are_one_contact() {
        let mut m = Metrics::new(0.1);
        let a = car(1, true, 10.0, 0.0, 0.0);
        let b = car(2, false, 6.0, 0.0, 0.0);
        assert_eq!(m.observe(0, &[a, b], &[(2, 1)]).collisions, 1);
        assert_eq!(m.observe(1, &[a, b], &[(1, 2)]).collisions, 0);
        let c = m.collisions()[0];
        assert_eq!((c.pair, c.footprints, c.sumo), ((1, 2), true, true));
        assert_eq!(m.totals().sumo_collisions, 1);
        assert_eq!(m.totals().sumo_only_collisions, 0);
    }

    #[test]
    fn a_sumo_report_of_footprints_apart_is_a_contact_seen_by_sumo_alone() {
        let mut m = Metrics::new(0.1);
        let a = car(1, true, 10.0, 0.0, 0.0);
        // Beside it, a metre clear.
        let b = car(2, true, 10.0, 3.0, 0.0);
        assert_eq!(m.observe(0, &[a, b], &[(2, 1)]).collisions, 1);
        let c = m.collisions()[0];
        assert_eq!((c.footprints, c.sumo), (false, true));
        let t = m.totals();
        assert_eq!(
            (t.collisions, t.sumo_collisions, t.sumo_only_collisions),
            (1, 1, 1)
        );
    }

    #[test]
    fn a_sumo_report_during_an_ongoing_contact_marks_that_contact() {
        let mut m = Metrics::new(0.1);
        let a = car(1, true, 10.0, 0.0, 0.0);
        let b = car(2, false, 6.0, 0.0, 0.0);
        assert_eq!(m.observe(0, &[a, b], &[]).collisions, 1);
        assert_eq!(m.observe(1, &[a, b], &[(1, 2)]).collisions, 0);
        assert!(m.collisions()[0].sumo);
        assert_eq!(m.totals().sumo_collisions, 1);
    }

    #[test]
    fn contacts_between_uncontrolled_vehicles_are_not_counted() {
        let mut m = Metrics::new(0.1);
        let a = car(1, false, 10.0, 0.0, 0.0);
        let b = car(2, false, 6.0, 0.0, 0.0);
        assert_eq!(m.observe(0, &[a, b], &[(1, 2)]).collisions, 0);
    }
}
