//! One bridge's session: its map, per-agent history rings, the agents of the current step and the
//! last rollout of each agent (for the shifted-plan rung of the fallback ladder).
//!
//! Everything is sized at open from the session's `max_agents`; a step allocates nothing.

use super::map::MapIndex;
use crate::schema::{T_F, T_H};
use hilo_wire::types::{AGENT_CONTROLLED, AgentState, ErrorCode, NONE_U32, StepHeader};
use std::collections::HashMap;
use std::time::Instant;

/// How far from a lane an agent reported off-lane may be and still be matched to it, m.
pub const OFF_LANE_MATCH: f32 = 6.0;

/// One past state of an agent.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Snapshot {
    /// x, m.
    pub x: f32,
    /// y, m.
    pub y: f32,
    /// Heading, rad.
    pub heading: f32,
    /// Speed, m/s.
    pub speed: f32,
    /// Acceleration, m/s².
    pub accel: f32,
    /// Yaw rate, rad/s.
    pub yaw_rate: f32,
}

/// The last `T_H` states of one agent, newest last.
#[derive(Debug, Clone, Default)]
pub struct History {
    buf: [Snapshot; T_H],
    head: usize,
    len: usize,
    last_step: u64,
}

impl History {
    /// Adds the state of `step`; a gap in steps restarts the history.
    pub fn push(&mut self, step: u64, s: Snapshot) {
        if self.len > 0 && step != self.last_step + 1 {
            self.len = 0;
        }
        self.buf[self.head] = s;
        self.head = (self.head + 1) % T_H;
        self.len = (self.len + 1).min(T_H);
        self.last_step = step;
    }

    /// Number of valid states.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether there is no state.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// State `k` steps ago (0 = now), if known.
    pub fn ago(&self, k: usize) -> Option<&Snapshot> {
        (k < self.len).then(|| &self.buf[(self.head + T_H - 1 - k) % T_H])
    }

    /// Applies `f` to every known state.
    pub fn map_states(&mut self, mut f: impl FnMut(&mut Snapshot)) {
        for k in 0..self.len {
            f(&mut self.buf[(self.head + T_H - 1 - k) % T_H]);
        }
    }
}

/// The last rollout the model produced for an agent.
#[derive(Debug, Clone, Copy)]
pub struct Plan {
    /// Step at which it was produced.
    pub step: u64,
    /// Controls per future step.
    pub controls: [[f32; 2]; T_F],
}

/// An agent of the current step.
#[derive(Debug, Clone, Copy)]
pub struct Agent {
    /// The state as received.
    pub state: AgentState,
    /// Slot of its history ring and plan.
    pub slot: u32,
    /// Whether the agent is controlled (answer wanted).
    pub controlled: bool,
    /// Why the agent was refused, or `None`.
    pub error: ErrorCode,
}

/// A request-level refusal: the error code, the offending agent (if any) and a message that names
/// the field and the agent.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    /// What kind of error.
    pub code: ErrorCode,
    /// Index of the agent in the request, or [`NONE_U32`].
    pub agent: u32,
    /// Human-readable message.
    pub message: String,
}

impl Refusal {
    fn new(code: ErrorCode, agent: u32, message: String) -> Self {
        Self {
            code,
            agent,
            message,
        }
    }
}

/// Session state.
#[derive(Debug)]
pub struct Session {
    /// Session id.
    pub id: u64,
    /// Name given by the client.
    pub name: String,
    /// The map.
    pub map: MapIndex,
    /// Capacity: most agents per step.
    pub max_agents: usize,
    /// Declared signal slots.
    pub signal_slots: usize,
    /// Seconds per step.
    pub dt: f32,
    /// Last step served.
    pub last_step: Option<u64>,
    /// When the last request arrived.
    pub last_seen: Instant,
    /// Agents of the current step, in request order.
    pub agents: Vec<Agent>,
    /// Signal states of the current step.
    pub signals: Vec<u8>,
    /// The current step number.
    pub step: u64,
    /// Whether the current step asked for its model inputs to be dumped (`STEP_DUMP`).
    pub dump: bool,
    slots: HashMap<u64, u32>,
    histories: Vec<History>,
    plans: Vec<Option<Plan>>,
    seen: Vec<u64>,
    free: Vec<u32>,
}

impl Session {
    /// A new session with capacity for `max_agents` agents per step.
    pub fn new(
        id: u64,
        name: String,
        map: MapIndex,
        max_agents: usize,
        signal_slots: usize,
        dt: f32,
    ) -> Self {
        // Agents come and go: twice the capacity of slots keeps departed agents' slots reusable.
        let slots = 2 * max_agents;
        Self {
            id,
            name,
            map,
            max_agents,
            signal_slots,
            dt,
            last_step: None,
            last_seen: Instant::now(),
            agents: Vec::with_capacity(max_agents),
            signals: vec![0; signal_slots],
            step: 0,
            dump: false,
            slots: HashMap::with_capacity(slots),
            histories: vec![History::default(); slots],
            plans: vec![None; slots],
            seen: vec![u64::MAX; slots],
            free: (0..slots as u32).rev().collect(),
        }
    }

    /// History of the agent in `slot`.
    pub fn history(&self, slot: u32) -> &History {
        &self.histories[slot as usize]
    }

    /// History of the agent in `slot`, to change (record mode's perturbations).
    pub fn history_mut(&mut self, slot: u32) -> &mut History {
        &mut self.histories[slot as usize]
    }

    /// The last plan of the agent in `slot`.
    pub fn plan(&self, slot: u32) -> Option<&Plan> {
        self.plans[slot as usize].as_ref()
    }

    /// Stores the plan of the agent in `slot`.
    pub fn set_plan(&mut self, slot: u32, plan: Option<Plan>) {
        self.plans[slot as usize] = plan;
    }

    /// Checks a request header against the session; `n` is the payload length.
    pub fn check_header(&self, h: &StepHeader, n: usize) -> Result<(), Refusal> {
        let none = NONE_U32;
        if h.agents as usize != n {
            return Err(Refusal::new(
                ErrorCode::BadHeader,
                none,
                format!(
                    "header field `agents` = {} but the payload has {n} agents",
                    h.agents
                ),
            ));
        }
        if n > self.max_agents {
            return Err(Refusal::new(
                ErrorCode::TooManyAgents,
                none,
                format!(
                    "{n} agents exceed the session's capacity of {}",
                    self.max_agents
                ),
            ));
        }
        if let Some(last) = self.last_step
            && h.step <= last
        {
            return Err(Refusal::new(
                ErrorCode::OutOfOrderStep,
                none,
                format!(
                    "header field `step` = {} is not after the last step {last}",
                    h.step
                ),
            ));
        }
        if !(h.dt.is_finite() && h.dt > 0.0 && h.dt <= 1.0) {
            return Err(Refusal::new(
                ErrorCode::BadHeader,
                none,
                format!("header field `dt` = {} is not in (0, 1] s", h.dt),
            ));
        }
        if !h.sim_time.is_finite() {
            return Err(Refusal::new(
                ErrorCode::NotFinite,
                none,
                "header field `sim_time` is not finite".into(),
            ));
        }
        if h.signal_count as usize > self.signal_slots {
            return Err(Refusal::new(
                ErrorCode::BadHeader,
                none,
                format!(
                    "header field `signal_count` = {} exceeds the session's {} signal slots",
                    h.signal_count, self.signal_slots
                ),
            ));
        }
        Ok(())
    }

    /// Takes in one step: validates each agent, updates histories, and frees the slots of agents
    /// that left. Returns the first agent-level refusal, if any (those agents get an error code
    /// and are left out of the scene; the others are served).
    pub fn ingest(
        &mut self,
        h: &StepHeader,
        agents: &[AgentState],
        now: Instant,
    ) -> Option<Refusal> {
        self.last_step = Some(h.step);
        self.last_seen = now;
        self.step = h.step;
        self.dump = h.flags & hilo_wire::types::STEP_DUMP != 0;
        let count = (h.signal_count as usize).min(self.signals.len());
        self.signals[..count].copy_from_slice(&h.signals[..count]);
        self.signals[count..].fill(0);
        self.agents.clear();
        let mut first: Option<Refusal> = None;
        for (i, a) in agents.iter().enumerate() {
            let a = self.on_its_lane(a);
            let (agent, refusal) = self.take_in(i, &a, h.step);
            self.agents.push(agent);
            if first.is_none() {
                first = refusal;
            }
        }
        self.free_the_unseen(h.step);
        first
    }

    /// The agent with its lane matched: an agent reported off any lane is matched to the nearest
    /// lane going its way. A lane that runs against the agent's heading (the simulator mapped a
    /// swerving vehicle onto a neighbouring or opposite lane) is replaced by the best lane going
    /// its way; its route then no longer applies. A vehicle turning through a sharp corner of its
    /// own lane faces the lane just behind its projection, and keeps it.
    fn on_its_lane(&self, a: &AgentState) -> AgentState {
        let mut matched = *a;
        if !(a.x.is_finite() && a.y.is_finite() && a.heading.is_finite()) {
            return matched;
        }
        let p = nalgebra::Vector2::new(a.x, a.y);
        if a.lane == NONE_U32 {
            matched.lane = self
                .map
                .match_lane(p, a.heading, OFF_LANE_MATCH)
                .unwrap_or(NONE_U32);
        }
        if (a.lane as usize) < self.map.len() {
            let lane = self.map.lane(a.lane);
            let (s, _, _) = lane.project(p);
            let heading = nalgebra::Vector2::new(a.heading.cos(), a.heading.sin());
            if !lane.runs_along(s, heading)
                && let Some(l) = self.map.match_lane(p, a.heading, OFF_LANE_MATCH)
            {
                matched.lane = l;
                matched.route_len = 0;
            }
        }
        matched
    }

    /// Agent `i` of step `step`, validated; a valid one gets its history slot and this step's
    /// snapshot. An invalid or duplicate one is kept with its error code, and its refusal.
    fn take_in(&mut self, i: usize, a: &AgentState, step: u64) -> (Agent, Option<Refusal>) {
        let controlled = a.flags & AGENT_CONTROLLED != 0;
        let refused = |error: ErrorCode, msg: &str| {
            let agent = Agent {
                state: *a,
                slot: NONE_U32,
                controlled,
                error,
            };
            let why = Refusal::new(error, i as u32, format!("agent {i} (id {}): {msg}", a.id));
            (agent, Some(why))
        };
        if let Err((code, msg)) = validate(a, self.map.len()) {
            return refused(code, &msg);
        }
        let slot = match self.slot_for(a.id) {
            Some(s) if self.seen[s as usize] == step => {
                return refused(
                    ErrorCode::DuplicateAgent,
                    "field `id` appears twice in the step",
                );
            }
            Some(s) => s,
            None => NONE_U32,
        };
        if slot != NONE_U32 {
            self.seen[slot as usize] = step;
            self.histories[slot as usize].push(
                step,
                Snapshot {
                    x: a.x,
                    y: a.y,
                    heading: a.heading,
                    speed: a.speed,
                    accel: a.accel,
                    yaw_rate: a.yaw_rate,
                },
            );
        }
        let agent = Agent {
            state: *a,
            slot,
            controlled,
            error: ErrorCode::None,
        };
        (agent, None)
    }

    /// Frees the slots of agents not seen in step `step`.
    fn free_the_unseen(&mut self, step: u64) {
        let seen = &self.seen;
        let free = &mut self.free;
        let histories = &mut self.histories;
        let plans = &mut self.plans;
        self.slots.retain(|_, s| {
            let keep = seen[*s as usize] == step;
            if !keep {
                histories[*s as usize] = History::default();
                plans[*s as usize] = None;
                free.push(*s);
            }
            keep
        });
    }

    fn slot_for(&mut self, id: u64) -> Option<u32> {
        if let Some(&s) = self.slots.get(&id) {
            return Some(s);
        }
        let s = self.free.pop()?;
        self.slots.insert(id, s);
        self.seen[s as usize] = u64::MAX;
        Some(s)
    }
}

/// Checks one agent's fields; the error names the field.
fn validate(a: &AgentState, lanes: usize) -> Result<(), (ErrorCode, String)> {
    let fields = [
        ("x", a.x),
        ("y", a.y),
        ("heading", a.heading),
        ("speed", a.speed),
        ("accel", a.accel),
        ("yaw_rate", a.yaw_rate),
        ("length", a.length),
        ("width", a.width),
        ("lane_pos", a.lane_pos),
    ];
    for (name, v) in fields {
        if !v.is_finite() {
            return Err((ErrorCode::NotFinite, format!("field `{name}` is {v}")));
        }
    }
    for (name, v) in [("x", a.x), ("y", a.y)] {
        if v.abs() > 1e7 {
            return Err((
                ErrorCode::OutOfRange,
                format!("field `{name}` = {v} is beyond 1e7 m of the session's origin"),
            ));
        }
    }
    if !(0.0..=100.0).contains(&a.speed) {
        return Err((
            ErrorCode::OutOfRange,
            format!("field `speed` = {} is not in [0, 100] m/s", a.speed),
        ));
    }
    if !(a.length > 0.0 && a.length < 50.0) {
        return Err((
            ErrorCode::OutOfRange,
            format!("field `length` = {} m is not in (0, 50)", a.length),
        ));
    }
    if !(a.width > 0.0 && a.width < 10.0) {
        return Err((
            ErrorCode::OutOfRange,
            format!("field `width` = {} m is not in (0, 10)", a.width),
        ));
    }
    if a.route_len as usize > a.route.len() {
        return Err((
            ErrorCode::OutOfRange,
            format!(
                "field `route_len` = {} is more than the {} route entries",
                a.route_len,
                a.route.len()
            ),
        ));
    }
    if a.lane == NONE_U32 {
        return Err((
            ErrorCode::UnknownLane,
            format!(
                "field `lane` is unset and no lane of the map is within {OFF_LANE_MATCH} m going its way"
            ),
        ));
    }
    if a.lane as usize >= lanes {
        return Err((
            ErrorCode::UnknownLane,
            format!(
                "field `lane` = {} is not a lane of the session's map ({lanes} lanes)",
                a.lane
            ),
        ));
    }
    for (k, &r) in a.route[..(a.route_len as usize).min(a.route.len())]
        .iter()
        .enumerate()
    {
        if r as usize >= lanes {
            return Err((
                ErrorCode::UnknownLane,
                format!(
                    "field `route[{k}]` = {r} is not a lane of the session's map ({lanes} lanes)"
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::map::tests::two_lane_road;

    fn session() -> Session {
        Session::new(
            1,
            "t".into(),
            MapIndex::build(&two_lane_road(), 1).unwrap(),
            4,
            1,
            0.1,
        )
    }

    fn agent(id: u64, x: f32) -> AgentState {
        AgentState {
            id,
            flags: AGENT_CONTROLLED,
            lane: 0,
            x,
            speed: 5.0,
            ..AgentState::default()
        }
    }

    fn header(step: u64, n: usize) -> StepHeader {
        StepHeader {
            step,
            agents: n as u32,
            ..StepHeader::default()
        }
    }

    #[test]
    fn history_keeps_the_newest_states_and_restarts_after_a_gap() {
        let mut h = History::default();
        for s in 0..15u64 {
            h.push(
                s,
                Snapshot {
                    x: s as f32,
                    ..Snapshot::default()
                },
            );
        }
        assert_eq!(h.len(), T_H);
        assert_eq!(h.ago(0).unwrap().x, 14.0);
        assert_eq!(h.ago(T_H - 1).unwrap().x, 5.0);
        h.push(20, Snapshot::default());
        assert_eq!(h.len(), 1);
    }

    #[test]
    fn a_nan_pose_is_refused_naming_the_field_and_agent() {
        let mut s = session();
        let mut bad = agent(7, 10.0);
        bad.y = f32::NAN;
        let r = s
            .ingest(&header(1, 2), &[agent(1, 0.0), bad], Instant::now())
            .unwrap();
        assert_eq!(r.code, ErrorCode::NotFinite);
        assert_eq!(r.agent, 1);
        assert!(
            r.message.contains("`y`") && r.message.contains("id 7"),
            "{}",
            r.message
        );
        assert_eq!(s.agents[0].error, ErrorCode::None);
    }

    #[test]
    fn an_unknown_lane_is_refused() {
        let mut s = session();
        let mut bad = agent(3, 0.0);
        bad.lane = 99;
        let r = s.ingest(&header(1, 1), &[bad], Instant::now()).unwrap();
        assert_eq!(r.code, ErrorCode::UnknownLane);
        assert!(r.message.contains("`lane` = 99"), "{}", r.message);
    }

    #[test]
    fn steps_must_increase_and_capacity_holds() {
        let mut s = session();
        assert!(
            s.ingest(&header(5, 1), &[agent(1, 0.0)], Instant::now())
                .is_none()
        );
        assert_eq!(
            s.check_header(&header(5, 1), 1).unwrap_err().code,
            ErrorCode::OutOfOrderStep
        );
        assert_eq!(
            s.check_header(&header(6, 5), 5).unwrap_err().code,
            ErrorCode::TooManyAgents
        );
        assert_eq!(
            s.check_header(&header(6, 2), 1).unwrap_err().code,
            ErrorCode::BadHeader
        );
    }

    #[test]
    fn departed_agents_free_their_slots() {
        let mut s = session();
        for step in 1..=20u64 {
            // A new agent each step: without freeing, 8 slots would run out.
            s.ingest(&header(step, 1), &[agent(step, 0.0)], Instant::now());
            assert_ne!(s.agents[0].slot, NONE_U32, "step {step}");
        }
    }

    #[test]
    fn a_lane_against_the_heading_is_replaced_by_the_one_going_its_way() {
        use hilo_wire::types::MapElement;
        // Lane 0 runs east along y = 0, lane 1 west along y = 3.2.
        let map = MapIndex::build(
            &[
                MapElement::lane(0, "east_0", 13.9, 3.2, 100.0, 0),
                MapElement::point(0.0, 0.0),
                MapElement::point(100.0, 0.0),
                MapElement::lane(1, "west_0", 13.9, 3.2, 100.0, 0),
                MapElement::point(100.0, 3.2),
                MapElement::point(0.0, 3.2),
            ],
            0,
        )
        .unwrap();
        let mut s = Session::new(1, "t".into(), map, 4, 0, 0.1);
        // Facing west near y = 2 but reported on the eastbound lane: moved to the westbound one.
        let mut a = agent(1, 30.0);
        a.y = 2.0;
        a.heading = core::f32::consts::PI;
        a.route_len = 1;
        s.ingest(&header(1, 1), &[a], Instant::now());
        assert_eq!(s.agents[0].state.lane, 1);
        assert_eq!(
            s.agents[0].state.route_len, 0,
            "the old lane's route no longer applies"
        );
        // Facing east on the eastbound lane: kept.
        let b = agent(2, 30.0);
        s.ingest(&header(2, 1), &[b], Instant::now());
        assert_eq!(s.agents[0].state.lane, 0);
    }

    #[test]
    fn a_vehicle_turning_through_a_sharp_corner_keeps_its_lane() {
        use hilo_wire::types::MapElement;
        // Lane 0 runs east to (20, 0) and turns north there; lane 1 runs east along y = 5.
        let map = MapIndex::build(
            &[
                MapElement::lane(0, "turn_0", 13.9, 3.2, 30.0, 0),
                MapElement::point(0.0, 0.0),
                MapElement::point(20.0, 0.0),
                MapElement::point(20.0, 10.0),
                MapElement::lane(1, "straight_0", 13.9, 3.2, 40.0, 0),
                MapElement::point(0.0, 5.0),
                MapElement::point(40.0, 5.0),
            ],
            0,
        )
        .unwrap();
        let mut s = Session::new(1, "t".into(), map, 4, 0, 0.1);
        // Just past the corner, still facing east: it projects onto the northbound segment.
        let mut a = agent(1, 20.0);
        a.x = 20.6;
        a.y = 0.8;
        a.route_len = 1;
        s.ingest(&header(1, 1), &[a], Instant::now());
        assert_eq!(s.agents[0].state.lane, 0, "the corner's own lane is kept");
        assert_eq!(s.agents[0].state.route_len, 1, "and its route with it");
        // Well up the northbound leg and still facing east, it has left the lane.
        let mut b = agent(2, 22.0);
        b.y = 4.5;
        s.ingest(&header(2, 1), &[b], Instant::now());
        assert_eq!(s.agents[0].state.lane, 1);
    }

    #[test]
    fn a_duplicate_id_is_refused() {
        let mut s = session();
        let r = s
            .ingest(
                &header(1, 2),
                &[agent(1, 0.0), agent(1, 5.0)],
                Instant::now(),
            )
            .unwrap();
        assert_eq!(r.code, ErrorCode::DuplicateAgent);
        assert_eq!(r.agent, 1);
    }
}
