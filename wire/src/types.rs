//! The `#[repr(C)]` types that cross the shared-memory boundary.
//!
//! Every type here is plain old data: fixed-size fields, no pointers, no padding that a C or Python
//! (ctypes) peer could get wrong. Sizes and alignments are pinned by the tests at the bottom of
//! this file; changing one is a protocol change and must bump [`LAYOUT_VERSION`].
//!
//! Two services carry them (names in [`crate::service`]):
//! - **control**: [`ControlHeader`] + a slice of [`MapElement`] (the map, on open) →
//!   [`ControlReplyHeader`] + a slice of `u8` (unused, zero length).
//! - **step**: [`StepHeader`] + a slice of [`AgentState`] → [`StepReplyHeader`] + a slice of
//!   [`AgentControl`], one per agent of the request, in the same order.

use iceoryx2::prelude::*;

/// Version of the memory layout of every type in this module; sent in every header.
pub const LAYOUT_VERSION: u32 = 3;

/// Most signal slots (one per SUMO traffic-light link) a session may declare.
pub const MAX_SIGNAL_SLOTS: usize = 8192;

/// Most lanes ahead on an agent's route carried in [`AgentState::route`].
pub const ROUTE_LANES: usize = 6;

/// Bytes of a session name (UTF-8, zero padded).
pub const NAME_LEN: usize = 64;

/// Bytes of a human-readable message in replies (UTF-8, zero padded).
pub const MESSAGE_LEN: usize = 240;

/// Bytes of a model identifier in replies (UTF-8, zero padded).
pub const MODEL_ID_LEN: usize = 48;

/// Index meaning "no lane" / "no value" in `u32` index fields.
pub const NONE_U32: u32 = u32::MAX;

/// Copies `s` into a zero-padded fixed buffer, cutting at a character boundary if it is too long.
pub fn write_str<const N: usize>(buf: &mut [u8; N], s: &str) {
    buf.fill(0);
    let mut end = s.len().min(N);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    buf[..end].copy_from_slice(&s.as_bytes()[..end]);
}

/// Reads a zero-padded fixed buffer as text (invalid UTF-8 is replaced).
pub fn read_str(buf: &[u8]) -> String {
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

/// What a control request asks for.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlKind {
    /// Open a session; the payload is the map.
    Open = 1,
    /// Close a session and free its resources.
    Close = 2,
    /// Ask for the daemon's status (active model, sessions); no payload.
    Status = 3,
    /// Load the motion model named in `name` (a file of the daemon's `--model-dir`, or a path),
    /// validate it, warm it up off the serving path and switch to it between two steps. The reply
    /// comes when that is done: the new model's id in `motion_model`, or refused with
    /// [`ErrorCode::BadModel`] and the reason, the old model still serving.
    Swap = 4,
}

impl ControlKind {
    /// Decodes the `kind` field of a [`ControlHeader`].
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Open),
            2 => Some(Self::Close),
            3 => Some(Self::Status),
            4 => Some(Self::Swap),
            _ => None,
        }
    }
}

/// Session configuration sent on open.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hilo.v3.SessionConfig")]
pub struct SessionConfig {
    /// Most agents a step request of this session will carry.
    pub max_agents: u32,
    /// Number of signal slots the map's successors refer to (≤ [`MAX_SIGNAL_SLOTS`]).
    pub signal_slots: u32,
    /// Simulated seconds per step.
    pub dt: f32,
    /// Seed for anything stochastic the daemon does for this session.
    pub seed: u32,
    /// World x of the session's origin, m. Every position of the session (map points, agents)
    /// is sent relative to this origin, so that f32 stays exact wherever the network lies.
    pub origin_x: f64,
    /// World y of the session's origin, m.
    pub origin_y: f64,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            max_agents: 0,
            signal_slots: 0,
            dt: 0.1,
            seed: 0,
            origin_x: 0.0,
            origin_y: 0.0,
        }
    }
}

/// Header of a control request.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("hilo.v3.ControlHeader")]
pub struct ControlHeader {
    /// Must equal [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// A [`ControlKind`] as `u32`.
    pub kind: u32,
    /// Session id for `Close` (from the open reply); ignored otherwise.
    pub session: u64,
    /// Session name, for logs (zero padded UTF-8).
    pub name: [u8; NAME_LEN],
    /// Configuration for `Open`.
    pub config: SessionConfig,
}

impl Default for ControlHeader {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            kind: 0,
            session: 0,
            name: [0; NAME_LEN],
            config: SessionConfig::default(),
        }
    }
}

/// Which record of the map a [`MapElement`] is.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapElementKind {
    /// Starts lane number `lane` (lanes come in index order 0, 1, 2 …): `a` = speed limit m/s,
    /// `b` = width m, `c` = length m, `flags` = [`LANE_INTERNAL`] etc., `name` = lane id.
    Lane = 1,
    /// A centreline point of the lane opened last: (`a`, `b`) = (x, y) in metres, relative to the
    /// session's origin ([`SessionConfig::origin_x`]).
    Point = 2,
    /// A successor of the lane opened last: `index` = successor lane, `slot` = signal slot
    /// controlling that connection or [`NONE_U32`], `flags` = [`LINK_PRIORITY`] if it has right of way.
    Successor = 3,
    /// A lateral neighbour of the lane opened last: `index` = lane, `flags` = [`NEIGHBOUR_LEFT`] or
    /// [`NEIGHBOUR_RIGHT`].
    Neighbour = 4,
    /// A conflict of the lane opened last (an internal lane) with another internal lane of the
    /// same junction, from the network's own junction logic: `index` = the conflicting lane,
    /// `flags` = [`FOE_YIELD`] when a vehicle on the lane opened last must give way to one on
    /// `index` (on a signalled connection, only while its signal is a minor green). Optional: a map
    /// without them has its crossings judged from the geometry.
    Foe = 5,
}

/// Lane flag: the lane is inside a junction.
pub const LANE_INTERNAL: u32 = 1;
/// Successor flag: the connection has priority (no yield needed).
pub const LINK_PRIORITY: u32 = 1;
/// Foe flag: the lane opened last gives way to the foe lane.
pub const FOE_YIELD: u32 = 1;
/// Neighbour flag: the neighbour is to the left.
pub const NEIGHBOUR_LEFT: u32 = 1;
/// Neighbour flag: the neighbour is to the right.
pub const NEIGHBOUR_RIGHT: u32 = 2;

/// One record of the map upload: a tagged union of lane, centreline point, successor, neighbour and
/// foe.
///
/// The map is the sequence of records in upload order; see [`MapElementKind`] for what each field
/// means per kind. A flat tagged record keeps the upload one zero-copy slice of one fixed type.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hilo.v3.MapElement")]
pub struct MapElement {
    /// A [`MapElementKind`] as `u32`.
    pub kind: u32,
    /// Lane index (Lane) or referenced lane index (Successor, Neighbour).
    pub index: u32,
    /// Signal slot (Successor) or [`NONE_U32`].
    pub slot: u32,
    /// Kind-specific flags.
    pub flags: u32,
    /// First value (see [`MapElementKind`]).
    pub a: f32,
    /// Second value.
    pub b: f32,
    /// Third value.
    pub c: f32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Lane id (Lane records only), zero padded.
    pub name: [u8; 32],
}

impl MapElement {
    fn blank(kind: MapElementKind) -> Self {
        Self {
            kind: kind as u32,
            index: NONE_U32,
            slot: NONE_U32,
            flags: 0,
            a: 0.0,
            b: 0.0,
            c: 0.0,
            reserved: 0,
            name: [0; 32],
        }
    }

    /// A lane record.
    pub fn lane(
        index: u32,
        name: &str,
        speed_limit: f32,
        width: f32,
        length: f32,
        flags: u32,
    ) -> Self {
        let mut e = Self::blank(MapElementKind::Lane);
        e.index = index;
        e.a = speed_limit;
        e.b = width;
        e.c = length;
        e.flags = flags;
        write_str(&mut e.name, name);
        e
    }

    /// A centreline point of the current lane.
    pub fn point(x: f32, y: f32) -> Self {
        let mut e = Self::blank(MapElementKind::Point);
        e.a = x;
        e.b = y;
        e
    }

    /// A successor connection of the current lane.
    pub fn successor(lane: u32, slot: u32, flags: u32) -> Self {
        let mut e = Self::blank(MapElementKind::Successor);
        e.index = lane;
        e.slot = slot;
        e.flags = flags;
        e
    }

    /// A conflicting internal lane of the current (internal) lane.
    pub fn foe(lane: u32, flags: u32) -> Self {
        let mut e = Self::blank(MapElementKind::Foe);
        e.index = lane;
        e.flags = flags;
        e
    }

    /// A lateral neighbour of the current lane.
    pub fn neighbour(lane: u32, flags: u32) -> Self {
        let mut e = Self::blank(MapElementKind::Neighbour);
        e.index = lane;
        e.flags = flags;
        e
    }
}

/// Status of a reply.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// All agents answered.
    Ok = 0,
    /// The request was refused; see the error fields.
    Error = 1,
    /// Some agents were answered, some carry an error code.
    Partial = 2,
}

/// Why a request or an agent was refused.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorCode {
    /// No error.
    None = 0,
    /// A header field has a value the daemon cannot use.
    BadHeader = 1,
    /// The layout version does not match the daemon's.
    WrongVersion = 2,
    /// The session id is not open.
    UnknownSession = 3,
    /// More agents than the session's capacity.
    TooManyAgents = 4,
    /// The step number did not increase.
    OutOfOrderStep = 5,
    /// A non-finite number in an agent field.
    NotFinite = 6,
    /// A lane index that the session's map does not have.
    UnknownLane = 7,
    /// A value out of its physical range.
    OutOfRange = 8,
    /// The map upload is malformed.
    BadMap = 9,
    /// The daemon cannot take another session.
    NoCapacity = 10,
    /// Two agents with the same id.
    DuplicateAgent = 11,
    /// A model to swap in could not be loaded or does not match the schema or signature.
    BadModel = 12,
}

impl ErrorCode {
    /// Decodes an error code field.
    pub fn from_u32(v: u32) -> Option<Self> {
        use ErrorCode::*;
        Some(match v {
            0 => None,
            1 => BadHeader,
            2 => WrongVersion,
            3 => UnknownSession,
            4 => TooManyAgents,
            5 => OutOfOrderStep,
            6 => NotFinite,
            7 => UnknownLane,
            8 => OutOfRange,
            9 => BadMap,
            10 => NoCapacity,
            11 => DuplicateAgent,
            12 => BadModel,
            _ => return Option::None,
        })
    }
}

/// The daemon's counters since it started, as a status reply carries them.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("hilo.v3.DaemonCounters")]
pub struct DaemonCounters {
    /// Steps answered.
    pub steps: u64,
    /// Steps whose response went out after the budget.
    pub late: u64,
    /// Model runs that missed their deadline.
    pub model_late: u64,
    /// Steps whose model run was not started: predicted not to end before its deadline.
    pub model_skipped: u64,
    /// Steps whose featurizing was still going at the model's deadline (no run).
    pub featurize_cut: u64,
    /// Steps whose model output was taken for only part of the agents.
    pub apply_cut: u64,
    /// Times the serving thread stepped down from real time (the kernel's throttle was near).
    pub rt_demotions: u64,
    /// Controlled agent-steps the planner had no time to assess (they braked).
    pub unassessed: u64,
    /// Requests refused whole.
    pub refused: u64,
    /// Batches that served more than one session at once.
    pub multi_session_batches: u64,
    /// Controlled agent-steps answered by this step's model.
    pub from_model: u64,
    /// Controlled agent-steps answered from the model's previous rollout, shifted.
    pub from_shifted: u64,
    /// Controlled agent-steps answered by the rule-based expert.
    pub from_expert: u64,
    /// Of the model's agent-steps, those whose acceleration the safety shield capped.
    pub shielded: u64,
    /// Models swapped in.
    pub swaps: u64,
    /// Swap requests refused (the file missing or unusable, or a swap already in progress).
    pub swaps_refused: u64,
    /// Sessions open.
    pub sessions: u32,
    /// Most sessions served in one batch.
    pub max_batch_sessions: u32,
    /// 1 when a motion model is configured (the expert is then a fallback), else 0.
    pub has_model: u32,
    /// Median, 99th percentile and largest time from a request's arrival to its response over
    /// the recent steps, µs.
    pub p50_us: u32,
    /// See `p50_us`.
    pub p99_us: u32,
    /// See `p50_us`.
    pub max_us: u32,
}

impl DaemonCounters {
    /// Fraction of controlled agent-steps not answered by this step's model (0 without a model:
    /// the expert is then the controller, not a fallback).
    pub fn fallback_fraction(&self) -> f64 {
        let total = self.from_model + self.from_shifted + self.from_expert;
        if self.has_model == 0 || total == 0 {
            return 0.0;
        }
        (self.from_shifted + self.from_expert) as f64 / total as f64
    }

    /// Of the model's agent-steps, the fraction the safety shield capped.
    pub fn shielded_fraction(&self) -> f64 {
        if self.from_model == 0 {
            return 0.0;
        }
        self.shielded as f64 / self.from_model as f64
    }

    /// Every counter by name, with the fractions derived from them, in a fixed order: what a
    /// status line, `hiloctl status` and its JSON print.
    pub fn fields(&self) -> Vec<(&'static str, CounterValue)> {
        use CounterValue::{Count, Fraction, Ms};
        let ms = |us: u32| Ms(us as f64 / 1000.0);
        vec![
            ("sessions", Count(self.sessions as u64)),
            ("steps", Count(self.steps)),
            ("late", Count(self.late)),
            ("model_late", Count(self.model_late)),
            ("model_skipped", Count(self.model_skipped)),
            ("featurize_cut", Count(self.featurize_cut)),
            ("apply_cut", Count(self.apply_cut)),
            ("rt_demotions", Count(self.rt_demotions)),
            ("unassessed", Count(self.unassessed)),
            ("refused", Count(self.refused)),
            ("multi_session_batches", Count(self.multi_session_batches)),
            ("max_batch_sessions", Count(self.max_batch_sessions as u64)),
            ("from_model", Count(self.from_model)),
            ("from_shifted", Count(self.from_shifted)),
            ("from_expert", Count(self.from_expert)),
            ("shielded", Count(self.shielded)),
            ("swaps", Count(self.swaps)),
            ("swaps_refused", Count(self.swaps_refused)),
            ("p50_ms", ms(self.p50_us)),
            ("p99_ms", ms(self.p99_us)),
            ("max_ms", ms(self.max_us)),
            ("fallback", Fraction(self.fallback_fraction())),
            ("shielded_fraction", Fraction(self.shielded_fraction())),
        ]
    }
}

/// One of [`DaemonCounters::fields`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CounterValue {
    /// A count.
    Count(u64),
    /// A time, ms.
    Ms(f64),
    /// A fraction in [0, 1].
    Fraction(f64),
}

impl std::fmt::Display for CounterValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Count(n) => write!(f, "{n}"),
            Self::Ms(ms) => write!(f, "{ms:.3}"),
            Self::Fraction(x) => write!(f, "{x:.4}"),
        }
    }
}

/// Header of a control reply.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("hilo.v3.ControlReplyHeader")]
pub struct ControlReplyHeader {
    /// [`LAYOUT_VERSION`] of the daemon.
    pub layout_version: u32,
    /// A [`Status`] as `u32`.
    pub status: u32,
    /// An [`ErrorCode`] as `u32`.
    pub error: u32,
    /// Number of open sessions after this request.
    pub sessions: u32,
    /// The session id (on open).
    pub session: u64,
    /// Most agents one step of this session may carry (on open).
    pub max_agents: u32,
    /// Budget in microseconds the daemon guarantees per step.
    pub budget_us: u32,
    /// The daemon's counters since it started (status replies; zero in the others).
    pub counters: DaemonCounters,
    /// Active motion model id.
    pub motion_model: [u8; MODEL_ID_LEN],
    /// Active command policy id.
    pub policy_model: [u8; MODEL_ID_LEN],
    /// Human-readable message (error detail or status text).
    pub message: [u8; MESSAGE_LEN],
}

impl Default for ControlReplyHeader {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            status: Status::Ok as u32,
            error: ErrorCode::None as u32,
            sessions: 0,
            session: 0,
            max_agents: 0,
            budget_us: 0,
            counters: DaemonCounters::default(),
            motion_model: [0; MODEL_ID_LEN],
            policy_model: [0; MODEL_ID_LEN],
            message: [0; MESSAGE_LEN],
        }
    }
}

/// Step request flag: the daemon dumps this step's model inputs (when started with `--dump-inputs`).
pub const STEP_DUMP: u32 = 1;
/// Step request flag: the command policy may explore (sample instead of argmax).
pub const STEP_EXPLORE: u32 = 2;

/// Header of a step request.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("hilo.v3.StepHeader")]
pub struct StepHeader {
    /// Must equal [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// `STEP_*` flags.
    pub flags: u32,
    /// Session id from the open reply.
    pub session: u64,
    /// Step number; must increase within a session.
    pub step: u64,
    /// Simulation time, seconds.
    pub sim_time: f64,
    /// Seconds per step.
    pub dt: f32,
    /// Number of agents in the payload (equals the slice length).
    pub agents: u32,
    /// Number of valid entries of `signals`.
    pub signal_count: u32,
    /// Seed for this step.
    pub seed: u32,
    /// State of every signal slot: one of the `SIGNAL_*` codes.
    pub signals: [u8; MAX_SIGNAL_SLOTS],
}

impl Default for StepHeader {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            flags: 0,
            session: 0,
            step: 0,
            sim_time: 0.0,
            dt: 0.1,
            agents: 0,
            signal_count: 0,
            seed: 0,
            signals: [SIGNAL_NONE; MAX_SIGNAL_SLOTS],
        }
    }
}

/// Signal code: no signal on this connection.
pub const SIGNAL_NONE: u8 = 0;
/// Signal code: red, stop (also a stop sign's "stop first").
pub const SIGNAL_RED: u8 = 1;
/// Signal code: amber, stop if it can be done safely.
pub const SIGNAL_YELLOW: u8 = 2;
/// Signal code: green with priority over conflicting traffic.
pub const SIGNAL_GREEN: u8 = 3;
/// Signal code: green without priority, yield to conflicting traffic.
pub const SIGNAL_GREEN_MINOR: u8 = 4;
/// Signal code: off or blinking: drive with care.
pub const SIGNAL_OFF: u8 = 5;

/// Agent flag: hilo controls this agent (answer wanted); otherwise it is context only.
pub const AGENT_CONTROLLED: u32 = 1;

/// One agent of a step request.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hilo.v3.AgentState")]
pub struct AgentState {
    /// Stable agent id within the session.
    pub id: u64,
    /// `AGENT_*` flags.
    pub flags: u32,
    /// Lane index in the session's map, or [`NONE_U32`] when not on a lane.
    pub lane: u32,
    /// Position of the front bumper centre, x (m, relative to the session's origin).
    pub x: f32,
    /// Position of the front bumper centre, y (m, relative to the session's origin).
    pub y: f32,
    /// Heading, radians counter-clockwise from +x.
    pub heading: f32,
    /// Speed along the heading, m/s.
    pub speed: f32,
    /// Longitudinal acceleration, m/s².
    pub accel: f32,
    /// Yaw rate, rad/s.
    pub yaw_rate: f32,
    /// Length, m.
    pub length: f32,
    /// Width, m.
    pub width: f32,
    /// Distance from the lane start along the lane, m.
    pub lane_pos: f32,
    /// Number of valid entries of `route`.
    pub route_len: u32,
    /// The next lanes of the agent's route after `lane` (map indices).
    pub route: [u32; ROUTE_LANES],
}

impl Default for AgentState {
    fn default() -> Self {
        Self {
            id: 0,
            flags: 0,
            lane: NONE_U32,
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            speed: 0.0,
            accel: 0.0,
            yaw_rate: 0.0,
            length: 4.5,
            width: 1.8,
            lane_pos: 0.0,
            route_len: 0,
            route: [NONE_U32; ROUTE_LANES],
        }
    }
}

/// Per-stage times of a step, microseconds.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("hilo.v3.StageTimes")]
pub struct StageTimes {
    /// From the request's arrival to the start of work on it (batching and queueing).
    pub queue_us: u32,
    /// Ingesting the request into the session state and validating it.
    pub ingest_us: u32,
    /// Building model input tensors.
    pub featurize_us: u32,
    /// Ordering, dependency levels and command policy.
    pub planner_us: u32,
    /// Motion model (or its fallback).
    pub motion_us: u32,
    /// From arrival to the response being sent (the budget's measure).
    pub total_us: u32,
    /// Number of sessions in the batch this step ran in.
    pub batch_sessions: u32,
    /// Number of agents in that batch.
    pub batch_agents: u32,
}

/// Header of a step reply.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("hilo.v3.StepReplyHeader")]
pub struct StepReplyHeader {
    /// [`LAYOUT_VERSION`] of the daemon.
    pub layout_version: u32,
    /// A [`Status`] as `u32`.
    pub status: u32,
    /// Session id.
    pub session: u64,
    /// Step number this answers.
    pub step: u64,
    /// Request-level [`ErrorCode`] as `u32`.
    pub error: u32,
    /// Index of the offending agent in the request, or [`NONE_U32`].
    pub error_agent: u32,
    /// Agents answered by the model this step.
    pub from_model: u32,
    /// Agents answered by the previous rollout shifted by one step.
    pub from_shifted: u32,
    /// Agents answered by the rule-based expert.
    pub from_expert: u32,
    /// Agents with an error code.
    pub errors: u32,
    /// Per-stage times.
    pub times: StageTimes,
    /// Active motion model id.
    pub motion_model: [u8; MODEL_ID_LEN],
    /// Active command policy id.
    pub policy_model: [u8; MODEL_ID_LEN],
    /// Human-readable error detail, naming the field and the agent.
    pub message: [u8; MESSAGE_LEN],
}

impl Default for StepReplyHeader {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            status: Status::Ok as u32,
            session: 0,
            step: 0,
            error: ErrorCode::None as u32,
            error_agent: NONE_U32,
            from_model: 0,
            from_shifted: 0,
            from_expert: 0,
            errors: 0,
            times: StageTimes::default(),
            motion_model: [0; MODEL_ID_LEN],
            policy_model: [0; MODEL_ID_LEN],
            message: [0; MESSAGE_LEN],
        }
    }
}

/// Discrete manoeuvres of a command (the high level's `a_RL`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Maneuver {
    /// Keep lane and speed.
    Keep = 0,
    /// Speed up towards the target speed.
    Accelerate = 1,
    /// Slow down to yield.
    Yield = 2,
    /// Stop (at a stop line or behind a stopped leader).
    Stop = 3,
    /// Change to the left lane.
    ChangeLeft = 4,
    /// Change to the right lane.
    ChangeRight = 5,
}

impl Maneuver {
    /// Every manoeuvre, in code order.
    pub const ALL: [Maneuver; 6] = [
        Maneuver::Keep,
        Maneuver::Accelerate,
        Maneuver::Yield,
        Maneuver::Stop,
        Maneuver::ChangeLeft,
        Maneuver::ChangeRight,
    ];

    /// The names, in code order, as written into model metadata (`hilo.maneuvers`).
    pub const NAMES: [&'static str; 6] = [
        "keep",
        "accelerate",
        "yield",
        "stop",
        "change_left",
        "change_right",
    ];

    /// Decodes a manoeuvre code.
    pub fn from_u32(v: u32) -> Option<Self> {
        Self::ALL.get(v as usize).copied()
    }

    /// The manoeuvre's name.
    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }
}

/// Where an agent's control came from (the fallback ladder).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// This step's model output.
    Model = 0,
    /// The previous rollout shifted by one step.
    Shifted = 1,
    /// The rule-based expert.
    Expert = 2,
    /// No control: the agent had an error.
    None = 3,
    /// This step's model output with its acceleration capped by the daemon's safety shield (a
    /// leader, red light or give-way point ahead demanded harder braking); steering is the model's.
    Shielded = 4,
}

impl Source {
    /// Decodes a source code.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Model),
            1 => Some(Self::Shifted),
            2 => Some(Self::Expert),
            3 => Some(Self::None),
            4 => Some(Self::Shielded),
            _ => None,
        }
    }
}

/// One agent of a step reply.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hilo.v3.AgentControl")]
pub struct AgentControl {
    /// Agent id (as in the request).
    pub id: u64,
    /// Longitudinal acceleration to apply, m/s².
    pub accel: f32,
    /// Front-wheel steering angle to apply, rad (positive turns left).
    pub steer: f32,
    /// The commanded [`Maneuver`] as `u32`.
    pub maneuver: u32,
    /// The [`Source`] of the control as `u32`.
    pub source: u32,
    /// An [`ErrorCode`] as `u32` for this agent.
    pub error: u32,
    /// Target speed of the command, m/s.
    pub target_speed: f32,
}

impl Default for AgentControl {
    fn default() -> Self {
        Self {
            id: 0,
            accel: 0.0,
            steer: 0.0,
            maneuver: Maneuver::Keep as u32,
            source: Source::None as u32,
            error: ErrorCode::None as u32,
            target_speed: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, size_of};

    #[test]
    fn layouts_are_pinned() {
        assert_eq!(
            (size_of::<SessionConfig>(), align_of::<SessionConfig>()),
            (32, 8)
        );
        assert_eq!(
            (size_of::<ControlHeader>(), align_of::<ControlHeader>()),
            (112, 8)
        );
        assert_eq!((size_of::<MapElement>(), align_of::<MapElement>()), (64, 4));
        assert_eq!(
            (
                size_of::<ControlReplyHeader>(),
                align_of::<ControlReplyHeader>()
            ),
            (520, 8)
        );
        assert_eq!(
            (size_of::<DaemonCounters>(), align_of::<DaemonCounters>()),
            (152, 8)
        );
        assert_eq!(
            (size_of::<StepHeader>(), align_of::<StepHeader>()),
            (48 + MAX_SIGNAL_SLOTS, 8)
        );
        assert_eq!((size_of::<AgentState>(), align_of::<AgentState>()), (80, 8));
        assert_eq!((size_of::<StageTimes>(), align_of::<StageTimes>()), (32, 4));
        assert_eq!(
            (size_of::<StepReplyHeader>(), align_of::<StepReplyHeader>()),
            (416, 8)
        );
        assert_eq!(
            (size_of::<AgentControl>(), align_of::<AgentControl>()),
            (32, 8)
        );
    }

    #[test]
    fn type_names_carry_the_layout_version() {
        unsafe {
            assert_eq!(StepHeader::type_name(), "hilo.v3.StepHeader");
            assert_eq!(AgentState::type_name(), "hilo.v3.AgentState");
            assert_eq!(AgentControl::type_name(), "hilo.v3.AgentControl");
            assert_eq!(MapElement::type_name(), "hilo.v3.MapElement");
        }
    }

    #[test]
    fn strings_round_trip_and_cut_at_char_boundaries() {
        let mut buf = [0u8; 8];
        write_str(&mut buf, "lane_1");
        assert_eq!(read_str(&buf), "lane_1");
        write_str(&mut buf, "ééééé"); // 10 bytes: cut to 8 = 4 characters
        assert_eq!(read_str(&buf), "éééé");
    }
}
