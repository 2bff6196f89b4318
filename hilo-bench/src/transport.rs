//! Transport comparison: the same step payloads and the same server loop over
//! iceoryx2, a Unix domain socket and TCP loopback, round-trip latency side by side, and what the
//! way the server waits costs CPU-bound work running beside it.
//!
//! - **Payload**: the real wire types. A request is a [`StepHeader`] and `N` [`AgentState`]s of a
//!   synthetic scene ([`scene_agent`], filled from [`scene`] with two adds an agent), a reply a
//!   [`StepReplyHeader`] and `N` [`AgentControl`]s ([`control_for`]: a function of every field
//!   of its agent, so the server really reads each one).
//!   `payload_bytes` is the request's size, the same on every transport.
//! - **Server loop**: one function (`serve`) generic over the transport: receive a request, read
//!   every agent (not for [`Work::Bare`]), write the `N` controls, reply. iceoryx2 reads the
//!   request and writes the reply in place in shared memory; the sockets copy the bytes of the
//!   same structs in and out of the kernel (length-prefixed frames, no serialization beyond that
//!   copy, `TCP_NODELAY`).
//! - **Two measures per transport** ([`TransportEntry`]): the bare transport ([`Work::Bare`], both
//!   ends busy-polling; sleeping waits as variants), whose round trip leaves out the server's
//!   writing of the controls (measured on the server, reported beside as `rtt_with_fill_us`), and
//!   the whole step exchange ([`Work::Exchange`]) waiting as a deployment does.
//! - **iceoryx2** uses the project's real services (`hilo_wire::service::step_service` and
//!   `wake_service` under a unique prefix) and the real client (`hilo_wire::client::Client`, which
//!   notifies the wake event after each request; the bare round trip uses the step service's
//!   client port directly, so that the request is filled before the clock starts). The exchange
//!   waits the way hilod and the bridge do ([`ServerWait::Events`], [`ClientWait::Bridge`]) unless
//!   the options say otherwise; its `variants` hold the other ways (busy-poll, hybrid, a spinning
//!   client).
//! - **Cost of waiting** (`waiting`): CPU-bound threads (a stand-in for inference) run beside a
//!   server that waits by events, by spinning or by a hybrid, while a client sends steps at a
//!   steady pace; their throughput against the same threads alone is the price of each way, and
//!   `server_cpu_share` (the server thread's CPU time over its wall time, from
//!   `/proc/thread-self/schedstat`) what the waiter itself burns. Every entry of the comparison
//!   carries that share too.
//! - **Fairness on a shared machine**: the transports take turns ([`TransportOptions::rounds`]),
//!   each turn with a fresh server and client and its own warm-up, so that a change in the
//!   machine's other load falls on all of them alike.
//!
//! Server and client run as two threads of one process: iceoryx2 still goes through shared
//! memory and its event (a Unix datagram socket), the sockets still through the kernel.
//!
//! ```no_run
//! let opts = hilo_bench::transport::TransportOptions::default();
//! let report = hilo_bench::transport::compare(&opts)?;
//! println!("{}", serde_json::to_string_pretty(&report)?);
//! # Ok::<(), anyhow::Error>(())
//! ```

mod iox;
mod socket;
mod waiting;

pub use waiting::{WaitingMode, WaitingOptions, WaitingReport};

use anyhow::{Context, Result, anyhow, ensure};
use hilo_daemon::priority::{Serving, make_current_thread_realtime};
use hilo_wire::types::{
    AgentControl, AgentState, ErrorCode, LAYOUT_VERSION, ROUTE_LANES, Source, StageTimes,
    StepHeader, StepReplyHeader,
};
use serde::Serialize;
use serde::ser::{SerializeMap, Serializer};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// How long an events waiter sleeps at most before looking again (hilod's `timed_wait`).
pub const EVENT_TIMEOUT: Duration = Duration::from_millis(5);

/// hilod's default `--rt-priority` for its serving thread.
pub const HILOD_RT_PRIORITY: i32 = 10;

/// Session id written into every bench request.
pub const BENCH_SESSION: u64 = 1;

/// Signal slots the bench requests fill (the header always carries all of them).
const SIGNALS: usize = 64;

/// How a server waits for the next request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServerWait {
    /// hilod's way: sleep on the iceoryx2 wake event (a `timed_wait` of [`EVENT_TIMEOUT`]) that
    /// the client notifies after each request.
    Events,
    /// Spin on the server port, never sleeping: lowest latency, one core taken all the time.
    BusyPoll,
    /// Spin for this long after the last request, then sleep on the event as [`ServerWait::Events`].
    Hybrid(Duration),
}

impl ServerWait {
    /// A short name (`events`, `busy-poll`, `hybrid`).
    pub fn name(self) -> &'static str {
        match self {
            ServerWait::Events => "events",
            ServerWait::BusyPoll => "busy-poll",
            ServerWait::Hybrid(_) => "hybrid",
        }
    }

    /// A description with the spin window, for reports.
    pub fn describe(self) -> String {
        match self {
            ServerWait::Events => format!(
                "events (listener timed_wait {} ms, as hilod)",
                EVENT_TIMEOUT.as_millis()
            ),
            ServerWait::BusyPoll => "busy-poll (spin on receive)".into(),
            ServerWait::Hybrid(spin) => format!(
                "hybrid (spin {} us after each request, then events)",
                spin.as_micros()
            ),
        }
    }
}

/// How an iceoryx2 client waits for its reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClientWait {
    /// The bridge's way: `PendingStep::wait_response` (a spin of
    /// [`hilo_wire::client::POLL_SPIN`], then sleeps of [`hilo_wire::client::POLL_SLEEP`]).
    Bridge,
    /// Spin on the pending response until it is there.
    Spin,
    /// Spin, and send through the step service's client port directly instead of
    /// `hilo_wire::client::Client` (each agent written once: `send_step` initialises every
    /// agent before the fill writes it): the floor of the iceoryx2 round trip.
    SpinRaw,
}

impl ClientWait {
    /// A description for reports.
    pub fn describe(self) -> String {
        match self {
            ClientWait::Bridge => format!(
                "hilo_wire::client wait_response (spin {} us, then {} us sleeps)",
                hilo_wire::client::POLL_SPIN.as_micros(),
                hilo_wire::client::POLL_SLEEP.as_micros()
            ),
            ClientWait::Spin => "spin on the pending response".into(),
            ClientWait::SpinRaw => {
                "spin; requests written once through the raw step client port".into()
            }
        }
    }
}

/// One way of carrying the step exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// iceoryx2 request-response over the project's step and wake services.
    Iceoryx2 {
        /// How the server waits for requests.
        server: ServerWait,
        /// How the client waits for replies.
        client: ClientWait,
    },
    /// A Unix domain stream socket.
    Uds(SocketWait),
    /// TCP over loopback with `TCP_NODELAY`.
    Tcp(SocketWait),
}

/// How both ends of a socket wait for the peer's bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SocketWait {
    /// Blocking reads (the thread sleeps in the kernel until the bytes come).
    Blocking,
    /// Non-blocking reads and writes retried at once on `EAGAIN`: the socket's busy-poll.
    Spin,
}

impl SocketWait {
    /// A description for reports.
    pub fn describe(self) -> String {
        match self {
            SocketWait::Blocking => "blocking read".into(),
            SocketWait::Spin => "busy-poll (non-blocking, retried at once on EAGAIN)".into(),
        }
    }
}

/// What the two ends do with the payload inside the timed round trip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Work {
    /// The whole step exchange: the client fills the request (every agent), the server reads
    /// every agent and writes each control from it ([`control_for`]), the client reads every
    /// control. What a step costs end to end, reading the data included.
    Exchange,
    /// The transport alone: the request is filled before the clock starts, the server checks
    /// the header and writes the `N` controls without reading the agents ([`bare_control`]),
    /// the client takes the reply without reading its controls (they are checked after the
    /// clock stops). What carrying the bytes costs: the copies through the kernel for the
    /// sockets, handing over a chunk of shared memory for iceoryx2.
    Bare,
}

impl Transport {
    /// iceoryx2 waiting the way hilod and the bridge do.
    pub const ICEORYX2: Transport = Transport::Iceoryx2 {
        server: ServerWait::Events,
        client: ClientWait::Bridge,
    };
    /// iceoryx2 with both ends spinning and the request written once in place: the bare
    /// transport's way.
    pub const ICEORYX2_BUSY_POLL: Transport = Transport::Iceoryx2 {
        server: ServerWait::BusyPoll,
        client: ClientWait::SpinRaw,
    };
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct TransportOptions {
    /// Agents per step; one `agents_<N>` entry each (default 300 and 3000).
    pub agents: Vec<usize>,
    /// Timed round trips per transport and agent count, all rounds together.
    pub round_trips: usize,
    /// Round trips before the timed ones of each segment (not counted).
    pub warmup: usize,
    /// Rounds: the transports take turns, each with `round_trips / rounds` timed round trips per
    /// round (a fresh server and client each time), so that a change of the machine's other load
    /// falls on all of them alike.
    pub rounds: usize,
    /// iceoryx2 service prefix; each run adds a suffix of its own, so runs never share services.
    pub service_prefix: String,
    /// Pause of the client between two round trips (the simulation's own work), so that a server
    /// that sleeps while waiting is really asleep when the next request comes. Zero: back to back.
    pub pause: Duration,
    /// Spin window of the hybrid waiter.
    pub hybrid_spin: Duration,
    /// How the server of the headline `iceoryx2` entry waits (default: as hilod, by events).
    pub server_wait: ServerWait,
    /// How the client of the headline `iceoryx2` entry waits (default: as the bridge).
    pub client_wait: ClientWait,
    /// Also measure the other iceoryx2 ways of waiting (the entry's `variants`).
    pub iceoryx2_variants: bool,
    /// `SCHED_FIFO` priority of the server threads that sleep while they wait (iceoryx2 by
    /// events, the sockets' blocking reads), as hilod's serving thread (`--rt-priority`, default
    /// 10); 0: normal scheduling. Servers that spin (busy-poll, hybrid) always run normally: a
    /// spinning real-time thread would starve its core. Where the policy is refused, the server
    /// runs normally and `server_policy` says why.
    pub server_rt_priority: i32,
    /// Longest wait for one reply before the run fails.
    pub timeout: Duration,
    /// The cost-of-waiting measurement (`waiting`); `None` skips it.
    pub waiting: Option<WaitingOptions>,
}

impl Default for TransportOptions {
    fn default() -> Self {
        Self {
            agents: vec![300, 3000],
            round_trips: 2000,
            warmup: 100,
            rounds: 4,
            service_prefix: format!("hilo-bench-transport-{}", std::process::id()),
            pause: Duration::from_micros(100),
            hybrid_spin: Duration::from_micros(50),
            server_wait: ServerWait::Events,
            client_wait: ClientWait::Bridge,
            iceoryx2_variants: true,
            server_rt_priority: HILOD_RT_PRIORITY,
            timeout: Duration::from_secs(2),
            waiting: Some(WaitingOptions::default()),
        }
    }
}

/// Two quantiles of a distribution, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Quantiles {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
}

/// Round-trip figures of one transport at one agent count.
#[derive(Debug, Clone, Serialize)]
pub struct TransportResult {
    /// Bytes of one request (`StepHeader` + `N` × `AgentState`), the same on every transport.
    pub payload_bytes: u64,
    /// Round trip, client side, µs. The whole exchange: from the start of the request's fill to
    /// having read every control. Bare: from sending the filled request to holding the reply,
    /// less the server's writing of the controls (`fill_us`): what the transport itself costs.
    pub rtt_us: Quantiles,
    /// 99.9th percentile of the round trip, µs.
    pub p999: f64,
    /// Longest round trip, µs.
    pub max: f64,
    /// Mean round trip, µs.
    pub mean: f64,
    /// Bytes of one reply (`StepReplyHeader` + `N` × `AgentControl`).
    pub response_bytes: u64,
    /// Client side: from the start of the clock to the request sent and the server notified
    /// (the fill in place, unless bare, and the send for iceoryx2; the fill, unless bare, then
    /// the copy into the kernel for sockets), µs.
    pub send_us: Quantiles,
    /// Server side: from holding the request to the reply sent (reading every agent unless bare,
    /// writing every control, sending; the sockets' receive copy is not in it), µs.
    pub server_us: Quantiles,
    /// Server side: writing the reply's controls (in place in shared memory, or into the socket
    /// server's buffer before its copy into the kernel), µs.
    pub fill_us: Quantiles,
    /// Bare only: the round trip with the server's writing of the controls left in, µs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rtt_with_fill_us: Option<Quantiles>,
    /// CPU time of the server thread over its wall time, waiting included (1 = a whole core);
    /// absent where the kernel does not tell.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server_cpu_share: Option<f64>,
    /// The server thread's scheduling (see [`TransportOptions::server_rt_priority`]).
    pub server_policy: String,
    /// How the server waits.
    pub wait: String,
    /// How the client waits.
    pub client_wait: String,
    /// Timed round trips.
    pub round_trips: usize,
    /// iceoryx2 entries only: the Unix socket's p50 over this one, at the same agent count and
    /// work; for the bare transport against the faster of the socket's two ways of waiting
    /// (busy-poll, blocking), for the exchange against its blocking reads.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub p50_speedup_vs_uds: Option<f64>,
    /// Bare iceoryx2 only: the same ratio of the round trips with the server's writing of the
    /// controls left in (`rtt_with_fill_us`), which for iceoryx2 is a write into shared memory
    /// that the client read last (cross-core traffic) and for the sockets into a private buffer.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub p50_speedup_vs_uds_with_fill: Option<f64>,
    /// The other ways of waiting, by name (iceoryx2 only, with
    /// [`TransportOptions::iceoryx2_variants`]).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub variants: BTreeMap<String, TransportResult>,
}

/// One transport at one agent count, measured two ways.
#[derive(Debug, Clone, Serialize)]
pub struct TransportEntry {
    /// The bare transport ([`Work::Bare`]), both ends busy-polling: the entry's own `rtt_us`.
    /// Its `variants` hold the same with sleeping waits (`events` for iceoryx2, `blocking` for
    /// the sockets).
    #[serde(flatten)]
    pub bare: TransportResult,
    /// The whole step exchange ([`Work::Exchange`]), waiting the way a deployment would: iceoryx2
    /// as [`TransportOptions::server_wait`] and [`TransportOptions::client_wait`] say (default:
    /// as hilod and the bridge do; the other ways in its `variants`), the sockets by blocking
    /// reads.
    pub exchange: TransportResult,
}

/// The three transports at one agent count.
#[derive(Debug, Clone, Serialize)]
pub struct AgentsResult {
    /// iceoryx2.
    pub iceoryx2: TransportEntry,
    /// Unix domain stream socket.
    pub uds: TransportEntry,
    /// TCP loopback.
    pub tcp: TransportEntry,
}

/// The whole comparison. Serializes as `{"agents_<N>": {"iceoryx2": …, "uds": …, "tcp": …}, …,
/// "waiting": …}`, agent counts in the order asked for.
#[derive(Debug, Clone)]
pub struct TransportReport {
    /// Per agent count, in the order of [`TransportOptions::agents`].
    pub agents: Vec<(usize, AgentsResult)>,
    /// The cost of waiting, if measured.
    pub waiting: Option<WaitingReport>,
}

impl Serialize for TransportReport {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(None)?;
        for (n, r) in &self.agents {
            m.serialize_entry(&format!("agents_{n}"), r)?;
        }
        if let Some(w) = &self.waiting {
            m.serialize_entry("waiting", w)?;
        }
        m.end()
    }
}

/// Raw samples of one run.
#[derive(Debug, Clone, Default)]
pub struct RunSamples {
    /// Client-side round trips, in order.
    pub rtt: Vec<Duration>,
    /// Client-side sending part of each round trip (fill and send), in order.
    pub send: Vec<Duration>,
    /// Server-side handling times, in order.
    pub server: Vec<Duration>,
    /// Time the server spent writing each reply's controls (part of `server`), in order.
    pub server_fill: Vec<Duration>,
    /// CPU time the server thread used (its waiting included), where the kernel tells it.
    pub server_cpu: Option<Duration>,
    /// Wall time of the server loop.
    pub server_wall: Duration,
    /// The server thread's scheduling (`SCHED_FIFO 10`, `normal`, or why real time was refused).
    pub server_policy: String,
}

impl RunSamples {
    /// Appends `other`'s samples; the server's CPU and wall times add up.
    pub fn append(&mut self, other: RunSamples) {
        let first = self.server_wall.is_zero() && self.rtt.is_empty();
        self.server_cpu = if first {
            other.server_cpu
        } else {
            self.server_cpu.zip(other.server_cpu).map(|(a, b)| a + b)
        };
        self.server_wall += other.server_wall;
        if first {
            self.server_policy = other.server_policy;
        }
        self.rtt.extend(other.rtt);
        self.send.extend(other.send);
        self.server.extend(other.server);
        self.server_fill.extend(other.server_fill);
    }
}

/// Bytes of a request of `agents` agents.
pub fn request_bytes(agents: usize) -> u64 {
    (size_of::<StepHeader>() + agents * size_of::<AgentState>()) as u64
}

/// Bytes of a reply of `agents` controls.
pub fn response_bytes(agents: usize) -> u64 {
    (size_of::<StepReplyHeader>() + agents * size_of::<AgentControl>()) as u64
}

/// Agent `i` of the synthetic scene at step 0 (every field set, deterministic).
pub fn base_agent(i: usize) -> AgentState {
    let s = i as f32 * 7.5;
    let mut route = [0u32; ROUTE_LANES];
    for (k, r) in route.iter_mut().enumerate() {
        *r = ((i + k + 1) % 97) as u32;
    }
    AgentState {
        id: 1000 + i as u64,
        flags: u32::from(i % 4 != 3),
        lane: (i % 97) as u32,
        x: s,
        y: (i % 13) as f32 * 3.2,
        heading: (i % 628) as f32 * 0.01,
        speed: 5.0 + (i % 11) as f32,
        accel: 0.1 * (i % 5) as f32 - 0.2,
        yaw_rate: 0.001 * (i % 7) as f32,
        length: 4.0 + 0.1 * (i % 10) as f32,
        width: 1.8,
        lane_pos: s % 200.0,
        route_len: (i % (ROUTE_LANES + 1)) as u32,
        route,
    }
}

/// The synthetic scene of `agents` agents at step 0.
pub fn scene(agents: usize) -> Vec<AgentState> {
    (0..agents).map(base_agent).collect()
}

/// How the scene moves at a step: computed once per step, applied to each agent with two adds
/// (a client fills its request from state it already has, as the bridge does from libsumo).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepMotion {
    /// Added to `x` and `lane_pos`, m.
    pub dx: f32,
    /// Added to `speed`, m/s.
    pub dv: f32,
}

impl StepMotion {
    /// The motion of step `step`.
    pub fn at(step: u64) -> Self {
        Self {
            dx: step as f32,
            dv: 0.01 * (step % 100) as f32,
        }
    }

    /// `base` moved to this step.
    #[inline]
    pub fn apply(self, base: &AgentState) -> AgentState {
        AgentState {
            x: base.x + self.dx,
            lane_pos: base.lane_pos + self.dx,
            speed: base.speed + self.dv,
            ..*base
        }
    }
}

/// Agent `i` of the synthetic scene at `step`: what the clients send.
pub fn scene_agent(i: usize, step: u64) -> AgentState {
    StepMotion::at(step).apply(&base_agent(i))
}

/// Writes the header of bench step `step` of `agents` agents.
pub fn fill_header(h: &mut StepHeader, step: u64, agents: usize) {
    h.layout_version = LAYOUT_VERSION;
    h.flags = 0;
    h.session = BENCH_SESSION;
    h.step = step;
    h.sim_time = step as f64 * 0.1;
    h.dt = 0.1;
    h.agents = agents as u32;
    h.signal_count = SIGNALS as u32;
    h.seed = step as u32;
    for (k, s) in h.signals[..SIGNALS].iter_mut().enumerate() {
        *s = ((k as u64 + step) % 6) as u8;
    }
}

/// The control the bench server answers for `a`: a cheap function of every field of the agent.
pub fn control_for(a: &AgentState) -> AgentControl {
    let route = a
        .route
        .iter()
        .fold(a.route_len, |h, &l| h.wrapping_mul(31).wrapping_add(l));
    let desired = 8.0 + (a.lane % 8) as f32;
    AgentControl {
        id: a.id,
        accel: ((desired - a.speed) * 0.5 - 0.1 * a.accel).clamp(-4.5, 2.5),
        steer: (0.05 * (a.y - a.heading) - 0.1 * a.yaw_rate).clamp(-0.5, 0.5),
        maneuver: (route ^ a.flags) % 6,
        source: Source::Expert as u32,
        error: ErrorCode::None as u32,
        target_speed: desired + 1e-3 * (a.x + a.lane_pos) + 0.01 * (a.length - a.width),
    }
}

/// The control the bench server answers for agent `i` when it does not read the request
/// ([`Work::Bare`]): written, never computed from the agent.
pub fn bare_control(i: usize) -> AgentControl {
    AgentControl {
        id: i as u64,
        accel: 0.0,
        steer: 0.0,
        maneuver: 0,
        source: Source::Expert as u32,
        error: ErrorCode::None as u32,
        target_speed: 0.0,
    }
}

/// The reply header the bench server writes for request `h` of `agents` agents.
pub fn reply_header(h: &StepHeader, agents: usize) -> StepReplyHeader {
    StepReplyHeader {
        session: h.session,
        step: h.step,
        from_expert: agents as u32,
        times: StageTimes {
            batch_sessions: 1,
            batch_agents: agents as u32,
            ..StageTimes::default()
        },
        ..StepReplyHeader::default()
    }
}

/// Checks a reply to bench step `step` of the scene `base` (see [`scene`]) done with `work`:
/// header fields and every control.
pub fn verify_reply(
    step: u64,
    base: &[AgentState],
    work: Work,
    h: &StepReplyHeader,
    controls: &[AgentControl],
) -> Result<()> {
    let agents = base.len();
    ensure!(
        h.session == BENCH_SESSION && h.step == step,
        "reply to session {} step {}, expected session {BENCH_SESSION} step {step}",
        h.session,
        h.step
    );
    ensure!(
        h.from_expert as usize == agents && controls.len() == agents,
        "reply with {} controls (header says {}), expected {agents}",
        controls.len(),
        h.from_expert
    );
    let m = StepMotion::at(step);
    for (i, (c, b)) in controls.iter().zip(base).enumerate() {
        let want = match work {
            Work::Exchange => control_for(&m.apply(b)),
            Work::Bare => bare_control(i),
        };
        ensure!(
            *c == want,
            "step {step}: control {i} is {c:?}, expected {want:?}"
        );
    }
    Ok(())
}

/// A check of the reply to a step: `(step, header, controls)`.
type StepCheck<'a> = dyn FnMut(u64, &StepReplyHeader, &[AgentControl]) -> Result<()> + 'a;

/// A check of one reply: `(header, controls)`.
type ReplyCheck<'a> = dyn FnMut(&StepReplyHeader, &[AgentControl]) -> Result<()> + 'a;

/// Reads every control of a reply (what a client applying them touches).
fn touch(controls: &[AgentControl]) -> u64 {
    controls.iter().fold(0u64, |h, c| {
        h.wrapping_add(c.id ^ u64::from(c.accel.to_bits() ^ c.steer.to_bits()))
    })
}

/// A request in hand on the server side.
trait Incoming {
    /// The request's header.
    fn header(&self) -> &StepHeader;
    /// The request's agents.
    fn agents(&self) -> &[AgentState];
    /// Sends `header` and one control per agent, `control(agent)`, written straight into the
    /// reply (in place in shared memory, or into the send buffer of a socket). Returns the time
    /// the controls took to write (the server's own work, the same on every transport).
    fn reply(
        self,
        header: &StepReplyHeader,
        control: impl FnMut(&AgentState) -> AgentControl,
    ) -> Result<Duration>;
}

/// The server side of a transport.
trait ServerEnd {
    /// A received request; it may borrow the end's buffers.
    type Request<'a>: Incoming
    where
        Self: 'a;
    /// Waits (in the end's way) for the next request; `None` when `stop` is set or the peer is gone.
    fn receive(&mut self, stop: &AtomicBool) -> Result<Option<Self::Request<'_>>>;
}

/// The client side of a transport.
trait ClientEnd {
    /// Sends bench step `step` of `agents` agents, waits for the reply and reads every control;
    /// returns that round trip's time. `check` sees the reply afterwards, outside the timed part.
    fn round_trip(
        &mut self,
        step: u64,
        agents: usize,
        check: &mut ReplyCheck<'_>,
    ) -> Result<Timing>;
}

/// Times of one round trip, client side.
#[derive(Debug, Clone, Copy)]
struct Timing {
    /// From the start of the fill to having read every control of the reply.
    rtt: Duration,
    /// From the start of the fill to the request sent (and the server notified).
    send: Duration,
}

/// The server loop, the same for every transport: receive, read every agent (unless `work` is
/// [`Work::Bare`]), write the controls, reply. Returns the handling time of each request.
fn serve<E: ServerEnd>(end: &mut E, stop: &AtomicBool, work: Work) -> Result<Served> {
    let cpu0 = thread_cpu_time();
    let wall0 = Instant::now();
    let mut times = Vec::with_capacity(4096);
    let mut fills = Vec::with_capacity(4096);
    while let Some(req) = end.receive(stop)? {
        let t0 = Instant::now();
        let h = req.header();
        let n = req.agents().len();
        ensure!(
            h.layout_version == LAYOUT_VERSION && h.agents as usize == n,
            "bad request: layout version {}, header says {} agents, payload has {n}",
            h.layout_version,
            h.agents
        );
        let reply = reply_header(h, n);
        let fill = match work {
            Work::Exchange => req.reply(&reply, control_for)?,
            Work::Bare => {
                // The agents are not read: the reference is never dereferenced.
                let mut i = 0;
                req.reply(&reply, |_| {
                    i += 1;
                    bare_control(i - 1)
                })?
            }
        };
        times.push(t0.elapsed());
        fills.push(fill);
    }
    let wall = wall0.elapsed();
    let cpu = thread_cpu_time()
        .zip(cpu0)
        .map(|(b, a)| b.saturating_sub(a));
    Ok(Served {
        times,
        fills,
        cpu,
        wall,
        policy: Serving::Normal,
    })
}

/// What the server loop did.
struct Served {
    /// Handling time of each request.
    times: Vec<Duration>,
    /// Time the server took to write each reply's controls.
    fills: Vec<Duration>,
    /// CPU time of the server thread over the loop.
    cpu: Option<Duration>,
    /// Wall time of the loop.
    wall: Duration,
    /// The scheduling the server thread got.
    policy: Serving,
}

/// CPU time the calling thread has run (`/proc/thread-self/schedstat`, ns), where available.
fn thread_cpu_time() -> Option<Duration> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = s.split_whitespace().next()?.parse().ok()?;
    Some(Duration::from_nanos(ns))
}

/// How long a client drives its server.
#[derive(Debug, Clone, Copy)]
enum Length {
    /// This many round trips.
    Count(usize),
    /// Round trips for this long from the first one (at least one).
    For(Duration),
}

/// One run: agent count, length and pacing.
#[derive(Debug, Clone)]
struct RunSpec {
    agents: usize,
    length: Length,
    pause: Duration,
    timeout: Duration,
    prefix: String,
    /// `SCHED_FIFO` priority of the server thread (0: normal scheduling).
    server_rt_priority: i32,
    /// What the ends do with the payload.
    work: Work,
}

static RUNS: AtomicU64 = AtomicU64::new(0);

impl RunSpec {
    fn new(opts: &TransportOptions, agents: usize, length: Length) -> Self {
        let run = RUNS.fetch_add(1, Ordering::Relaxed);
        Self {
            agents,
            length,
            pause: opts.pause,
            timeout: opts.timeout,
            prefix: format!("{}-{run}", opts.service_prefix),
            server_rt_priority: 0,
            work: Work::Exchange,
        }
    }
}

/// Runs a server thread (made by `make_server` on that thread) and a client on this one.
fn run_pair<E, C>(
    name: &str,
    spec: &RunSpec,
    make_server: impl FnOnce(&AtomicBool) -> Result<E> + Send + 'static,
    make_client: impl FnOnce() -> Result<C>,
    check: &mut StepCheck<'_>,
) -> Result<RunSamples>
where
    E: ServerEnd,
    C: ClientEnd,
{
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel::<std::result::Result<(), String>>();
    let server_stop = Arc::clone(&stop);
    let rt = spec.server_rt_priority;
    let work = spec.work;
    let server = std::thread::Builder::new()
        .name(format!("{name}-server"))
        .spawn(move || -> Result<Served> {
            let policy = make_current_thread_realtime(rt);
            let mut end = match make_server(&server_stop) {
                Ok(e) => e,
                Err(e) => {
                    let _ = ready_tx.send(Err(format!("{e:#}")));
                    return Err(e);
                }
            };
            let _ = ready_tx.send(Ok(()));
            let mut served = serve(&mut end, &server_stop, work)?;
            served.policy = policy;
            Ok(served)
        })
        .with_context(|| format!("cannot start the {name} server thread"))?;
    let client_side = (|| -> Result<Vec<Timing>> {
        let mut client = make_client().with_context(|| format!("{name} client"))?;
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .map_err(|e| anyhow!("{name} server not ready: {e}"))?
            .map_err(|e| anyhow!("{name} server: {e}"))?;
        drive(&mut client, spec, check).with_context(|| format!("{name} round trips"))
    })();
    stop.store(true, Ordering::Release);
    let server_side = server
        .join()
        .map_err(|_| anyhow!("the {name} server thread panicked"))?;
    let timings = client_side?;
    let served = server_side.with_context(|| format!("{name} server"))?;
    Ok(RunSamples {
        rtt: timings.iter().map(|t| t.rtt).collect(),
        send: timings.iter().map(|t| t.send).collect(),
        server: served.times,
        server_fill: served.fills,
        server_cpu: served.cpu,
        server_wall: served.wall,
        server_policy: describe_policy(&served.policy),
    })
}

/// The scheduling a server thread got, for reports.
fn describe_policy(p: &Serving) -> String {
    match p {
        Serving::Realtime(prio) => format!("SCHED_FIFO {prio}"),
        Serving::Normal => "normal".into(),
        Serving::Refused(why) => format!("normal (SCHED_FIFO refused: {why})"),
    }
}

/// Drives `client` for `spec`, checking every reply.
fn drive<C: ClientEnd>(
    client: &mut C,
    spec: &RunSpec,
    check: &mut StepCheck<'_>,
) -> Result<Vec<Timing>> {
    let mut rtt = Vec::with_capacity(match spec.length {
        Length::Count(n) => n,
        Length::For(_) => 4096,
    });
    let start = Instant::now();
    for step in 1u64.. {
        match spec.length {
            Length::Count(n) if rtt.len() >= n => break,
            Length::For(d) if step > 1 && start.elapsed() >= d => break,
            _ => {}
        }
        let d = client
            .round_trip(step, spec.agents, &mut |h, c| check(step, h, c))
            .with_context(|| format!("step {step} of {} agents", spec.agents))?;
        rtt.push(d);
        if !spec.pause.is_zero() {
            std::thread::sleep(spec.pause);
        }
    }
    Ok(rtt)
}

fn run_transport(
    transport: Transport,
    spec: &RunSpec,
    check: &mut StepCheck<'_>,
) -> Result<RunSamples> {
    match transport {
        Transport::Iceoryx2 { server, client } => iox::run(server, client, spec, check),
        Transport::Uds(wait) => socket::run_uds(spec, wait, check),
        Transport::Tcp(wait) => socket::run_tcp(spec, wait, check),
    }
}

/// The `SCHED_FIFO` priority a server waiting this way gets: hilod's priority for servers that
/// sleep while they wait (events, blocking reads), normal scheduling for those that spin.
fn rt_priority_for(transport: Transport, opts: &TransportOptions) -> i32 {
    match transport {
        Transport::Iceoryx2 {
            server: ServerWait::Events,
            ..
        }
        | Transport::Uds(SocketWait::Blocking)
        | Transport::Tcp(SocketWait::Blocking) => opts.server_rt_priority,
        Transport::Iceoryx2 { .. } | Transport::Uds(_) | Transport::Tcp(_) => 0,
    }
}

/// Runs `count` round trips of `agents` agents over `transport`, doing `work`, with `opts`'
/// pacing and prefix; `check(step, header, controls)` sees every reply (outside the timed part).
pub fn round_trips(
    transport: Transport,
    work: Work,
    agents: usize,
    count: usize,
    opts: &TransportOptions,
    mut check: impl FnMut(u64, &StepReplyHeader, &[AgentControl]) -> Result<()>,
) -> Result<RunSamples> {
    if work == Work::Bare
        && let Transport::Iceoryx2 { client, .. } = transport
    {
        ensure!(
            client == ClientWait::SpinRaw,
            "the bare iceoryx2 round trip needs the raw client (it fills the request before the \
             clock starts)"
        );
    }
    let spec = RunSpec {
        server_rt_priority: rt_priority_for(transport, opts),
        work,
        ..RunSpec::new(opts, agents, Length::Count(count))
    };
    run_transport(transport, &spec, &mut check)
}

/// The server thread's CPU time over its wall time.
fn cpu_share(s: &RunSamples) -> Option<f64> {
    let wall = s.server_wall.as_secs_f64();
    s.server_cpu
        .filter(|_| wall > 0.0)
        .map(|c| c.as_secs_f64() / wall)
}

/// Nearest-rank quantile of sorted microseconds (NaN without any).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    hilo_wire::quantile::nearest_rank(sorted, q).unwrap_or(f64::NAN)
}

fn sorted_us(d: &[Duration]) -> Vec<f64> {
    let mut v: Vec<f64> = d.iter().map(|d| d.as_secs_f64() * 1e6).collect();
    hilo_wire::quantile::sort(&mut v);
    v
}

fn quantiles(d: &[Duration]) -> Quantiles {
    let v = sorted_us(d);
    Quantiles {
        p50: quantile(&v, 0.5),
        p99: quantile(&v, 0.99),
    }
}

/// One timed segment of `transport` at `agents`: a fresh server and client, `warmup` round trips,
/// then `count` timed ones, every reply verified. Returns the timed samples.
fn segment(
    transport: Transport,
    work: Work,
    agents: usize,
    count: usize,
    opts: &TransportOptions,
) -> Result<RunSamples> {
    let total = opts.warmup + count;
    let base = scene(agents);
    let mut s = round_trips(transport, work, agents, total, opts, |step, h, c| {
        verify_reply(step, &base, work, h, c)
    })?;
    ensure!(
        s.rtt.len() == total && s.send.len() == total && s.server.len() == total,
        "{} round trips and {} served, expected {total}",
        s.rtt.len(),
        s.server.len()
    );
    s.rtt.drain(..opts.warmup);
    s.send.drain(..opts.warmup);
    s.server.drain(..opts.warmup);
    s.server_fill.drain(..opts.warmup);
    Ok(s)
}

/// The figures of `transport` at `agents` from its pooled timed samples.
fn result(
    transport: Transport,
    work: Work,
    agents: usize,
    samples: &RunSamples,
) -> TransportResult {
    // The bare round trip leaves out the server's writing of the controls (the same work on
    // every transport, measured on the server within the client's interval).
    let us = match work {
        Work::Exchange => sorted_us(&samples.rtt),
        Work::Bare => sorted_us(
            &samples
                .rtt
                .iter()
                .zip(&samples.server_fill)
                .map(|(r, f)| r.saturating_sub(*f))
                .collect::<Vec<_>>(),
        ),
    };
    let (wait, client_wait) = match transport {
        Transport::Iceoryx2 { server, client } => (server.describe(), client.describe()),
        Transport::Uds(w) | Transport::Tcp(w) => (w.describe(), w.describe()),
    };
    TransportResult {
        payload_bytes: request_bytes(agents),
        rtt_us: Quantiles {
            p50: quantile(&us, 0.5),
            p99: quantile(&us, 0.99),
        },
        p999: quantile(&us, 0.999),
        max: us.last().copied().unwrap_or(f64::NAN),
        mean: us.iter().sum::<f64>() / us.len().max(1) as f64,
        response_bytes: response_bytes(agents),
        send_us: quantiles(&samples.send),
        server_us: quantiles(&samples.server),
        fill_us: quantiles(&samples.server_fill),
        rtt_with_fill_us: (work == Work::Bare).then(|| quantiles(&samples.rtt)),
        server_cpu_share: cpu_share(samples),
        server_policy: samples.server_policy.clone(),
        wait,
        client_wait,
        round_trips: us.len(),
        p50_speedup_vs_uds: None,
        p50_speedup_vs_uds_with_fill: None,
        variants: BTreeMap::new(),
    }
}

/// The iceoryx2 ways of waiting measured in the exchange besides the headline one, by name.
fn variants(opts: &TransportOptions) -> Vec<(&'static str, Transport)> {
    let hybrid = ServerWait::Hybrid(opts.hybrid_spin);
    [
        ("events", ServerWait::Events, ClientWait::Bridge),
        ("events+client-spin", ServerWait::Events, ClientWait::Spin),
        ("busy-poll", ServerWait::BusyPoll, ClientWait::Spin),
        (
            "busy-poll+raw-client",
            ServerWait::BusyPoll,
            ClientWait::SpinRaw,
        ),
        ("hybrid", hybrid, ClientWait::Bridge),
        ("hybrid+client-spin", hybrid, ClientWait::Spin),
    ]
    .into_iter()
    .filter(|&(_, server, client)| (server, client) != (opts.server_wait, opts.client_wait))
    .map(|(name, server, client)| (name, Transport::Iceoryx2 { server, client }))
    .collect()
}

/// The smallest `p50(…)` of `r` and its variants.
fn fastest(r: &TransportResult, p50: impl Fn(&TransportResult) -> f64) -> f64 {
    r.variants.values().map(&p50).fold(p50(r), f64::min)
}

/// One measured way: which entry it fills, whether it is the entry's headline or a variant.
struct Way {
    /// 0: iceoryx2, 1: UDS, 2: TCP.
    entry: usize,
    work: Work,
    /// `None`: the headline figure of its entry and work; else the variant's name.
    variant: Option<&'static str>,
    transport: Transport,
}

/// Every way the comparison measures, in the order of one round.
fn ways(opts: &TransportOptions) -> Vec<Way> {
    let way = |entry, work, variant, transport| Way {
        entry,
        work,
        variant,
        transport,
    };
    let mut all = vec![
        way(1, Work::Bare, None, Transport::Uds(SocketWait::Spin)),
        way(2, Work::Bare, None, Transport::Tcp(SocketWait::Spin)),
        way(0, Work::Bare, None, Transport::ICEORYX2_BUSY_POLL),
        way(
            1,
            Work::Bare,
            Some("blocking"),
            Transport::Uds(SocketWait::Blocking),
        ),
        way(
            2,
            Work::Bare,
            Some("blocking"),
            Transport::Tcp(SocketWait::Blocking),
        ),
        way(
            0,
            Work::Bare,
            Some("events"),
            Transport::Iceoryx2 {
                server: ServerWait::Events,
                client: ClientWait::SpinRaw,
            },
        ),
        way(
            1,
            Work::Exchange,
            None,
            Transport::Uds(SocketWait::Blocking),
        ),
        way(
            2,
            Work::Exchange,
            None,
            Transport::Tcp(SocketWait::Blocking),
        ),
        way(
            0,
            Work::Exchange,
            None,
            Transport::Iceoryx2 {
                server: opts.server_wait,
                client: opts.client_wait,
            },
        ),
    ];
    if opts.iceoryx2_variants {
        all.extend(
            variants(opts)
                .into_iter()
                .map(|(name, t)| way(0, Work::Exchange, Some(name), t)),
        );
    }
    all
}

/// Runs the whole comparison: for each agent count every way of `ways` (the bare transports,
/// then the whole exchange, iceoryx2's variants included), taking turns for
/// [`TransportOptions::rounds`] rounds, then the cost of waiting.
pub fn compare(opts: &TransportOptions) -> Result<TransportReport> {
    ensure!(opts.round_trips > 0, "round_trips must be at least 1");
    ensure!(!opts.agents.is_empty(), "no agent counts to measure");
    let ways = ways(opts);
    let rounds = opts.rounds.clamp(1, opts.round_trips);
    let mut agents = Vec::with_capacity(opts.agents.len());
    for &n in &opts.agents {
        ensure!(n > 0, "agent counts must be at least 1");
        let mut pooled: Vec<RunSamples> = ways.iter().map(|_| RunSamples::default()).collect();
        for round in 0..rounds {
            // Split the round trips over the rounds; the first rounds take the remainder.
            let count = opts.round_trips / rounds + usize::from(round < opts.round_trips % rounds);
            for (w, pool) in ways.iter().zip(&mut pooled) {
                let s = segment(w.transport, w.work, n, count, opts).with_context(|| {
                    format!(
                        "{:?} ({:?}), {n} agents, round {}",
                        w.transport,
                        w.work,
                        round + 1
                    )
                })?;
                pool.append(s);
            }
        }
        // [entry][bare, exchange]: the headline figures, then the variants.
        let mut heads: [[Option<TransportResult>; 2]; 3] = Default::default();
        let mut extra: [[BTreeMap<String, TransportResult>; 2]; 3] = Default::default();
        for (w, s) in ways.iter().zip(&pooled) {
            let k = usize::from(w.work == Work::Exchange);
            let r = result(w.transport, w.work, n, s);
            match w.variant {
                None => heads[w.entry][k] = Some(r),
                Some(name) => {
                    extra[w.entry][k].insert(name.to_string(), r);
                }
            }
        }
        let mut entries = Vec::with_capacity(3);
        for (head, extra) in heads.into_iter().zip(extra) {
            let [Some(mut bare), Some(mut exchange)] = head else {
                return Err(anyhow!("a transport was not measured"));
            };
            let [bare_variants, exchange_variants] = extra;
            bare.variants = bare_variants;
            exchange.variants = exchange_variants;
            entries.push(TransportEntry { bare, exchange });
        }
        let uds = &entries[1];
        let uds_p50 = [
            fastest(&uds.bare, |r| r.rtt_us.p50),
            uds.exchange.rtt_us.p50,
        ];
        let speedup = |r: &mut TransportResult, uds: f64| {
            r.p50_speedup_vs_uds = Some(uds / r.rtt_us.p50);
            for v in r.variants.values_mut() {
                v.p50_speedup_vs_uds = Some(uds / v.rtt_us.p50);
            }
        };
        let with_fill = |r: &TransportResult| r.rtt_with_fill_us.map_or(f64::NAN, |q| q.p50);
        let uds_with_fill = fastest(&uds.bare, with_fill);
        speedup(&mut entries[0].bare, uds_p50[0]);
        entries[0].bare.p50_speedup_vs_uds_with_fill =
            Some(uds_with_fill / with_fill(&entries[0].bare));
        speedup(&mut entries[0].exchange, uds_p50[1]);
        let mut it = entries.into_iter();
        let (Some(iceoryx2), Some(uds), Some(tcp)) = (it.next(), it.next(), it.next()) else {
            return Err(anyhow!("a transport was not measured"));
        };
        agents.push((n, AgentsResult { iceoryx2, uds, tcp }));
    }
    let waiting = match &opts.waiting {
        Some(w) => Some(waiting::measure(opts, w).context("cost of waiting")?),
        None => None,
    };
    Ok(TransportReport { agents, waiting })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert_eq!(quantile(&[3.0], 0.5), 3.0);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn payload_sizes_follow_the_wire_types() {
        assert_eq!(request_bytes(300), 8240 + 300 * 80);
        assert_eq!(response_bytes(3000), 416 + 3000 * 32);
    }
}
