//! A blocking client for `hilod`: probe, open a session with its map, send steps written in place
//! into shared memory, wait for answers with a deadline, close.
//!
//! Used by the SUMO bridge, the benchmark and the integration tests; any other simulator can use
//! it the same way. Waiting is a short spin followed by sleeps of [`POLL_SLEEP`]: on a small
//! machine a spinning waiter would take a core away from the daemon's inference.
//!
//! Nothing borrows the [`Client`]: a [`PendingStep`] or [`PendingControl`] owns its channel and
//! can be kept past the next request (e.g. to tell a late answer from a missing one), and a
//! control request can be sent and polled without blocking ([`Client::send_status`],
//! [`PendingControl::try_take`]).
//!
//! ```no_run
//! use hilo_wire::client::{Client, ClientConfig};
//! use hilo_wire::types::*;
//! use std::time::{Duration, Instant};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let client = Client::connect(&ClientConfig::new("hilo", "example", 16))?;
//! let map = [MapElement::lane(0, "a_0", 13.9, 3.2, 100.0, 0), MapElement::point(0.0, 0.0), MapElement::point(100.0, 0.0)];
//! let cfg = SessionConfig { max_agents: 16, dt: 0.1, seed: 1, ..SessionConfig::default() };
//! let session = client.open(cfg, &map, Duration::from_secs(2))?.session;
//! let pending = client.send_step(1, |h, agents| {
//!     h.session = session;
//!     h.step = 1;
//!     agents[0] = AgentState { id: 1, flags: AGENT_CONTROLLED, lane: 0, x: 10.0, speed: 5.0, ..AgentState::default() };
//! })?;
//! let mut controls = Vec::new();
//! let reply = pending.wait(Instant::now() + Duration::from_millis(50), &mut controls)?;
//! println!("{} controls, status {}", controls.len(), reply.status);
//! # Ok(())
//! # }
//! ```

use crate::service::{self, Ipc, ServiceNames};
use crate::types::*;

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client as IoxClient;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::response::Response;
use std::time::{Duration, Instant};

/// Sleep between polls once the initial spin is over.
pub const POLL_SLEEP: Duration = Duration::from_micros(50);
/// Initial busy-wait before sleeping: long enough for a reply that needs no inference (a control
/// request, a small step on an idle machine, whose wake-up alone can take ~100 µs in a VM), short
/// enough to leave the cores to the daemon during a real step (0.2 ms of a ~10 ms step).
pub const POLL_SPIN: Duration = Duration::from_micros(200);

/// Client settings.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Service prefix of the daemon.
    pub prefix: String,
    /// Node and session name.
    pub name: String,
    /// Most agents per step (sizes the request pool up front).
    pub max_agents: usize,
    /// Map records the first open request has room for (larger maps grow the pool).
    pub map_len: usize,
}

impl ClientConfig {
    /// Settings for `name` talking to the daemon under `prefix`, with room for `max_agents` per step.
    pub fn new(prefix: &str, name: &str, max_agents: usize) -> Self {
        Self {
            prefix: prefix.into(),
            name: name.into(),
            max_agents,
            map_len: 4096,
        }
    }
}

/// Why a client call failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// iceoryx2 refused a service, port or loan.
    #[error("shared memory: {0}")]
    Ipc(String),
    /// No answer before the deadline.
    #[error("no answer from hilod within {0:?}")]
    Timeout(Duration),
    /// The daemon answered with an error.
    #[error("hilod refused the request ({code:?}): {message}")]
    Refused {
        /// Error code.
        code: ErrorCode,
        /// The daemon's message.
        message: String,
    },
    /// More agents than the client was sized for.
    #[error("{0} agents exceed the client's capacity of {1}")]
    Capacity(usize, usize),
}

fn ipc<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> ClientError {
    move |e| ClientError::Ipc(format!("{what}: {e:?}"))
}

/// Ports to one daemon.
pub struct Client {
    node: Node<Ipc>,
    ports: Ports,
    cfg: ClientConfig,
}

/// The three ports of a client: control and step requests, and the wake-up event.
struct Ports {
    control: IoxClient<Ipc, [MapElement], ControlHeader, [u8], ControlReplyHeader>,
    step: IoxClient<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>,
    wake: Notifier<Ipc>,
}

impl Ports {
    fn open(node: &Node<Ipc>, cfg: &ClientConfig) -> Result<Self, ClientError> {
        let names = ServiceNames::new(&cfg.prefix);
        let control = service::control_service(node, &names)
            .map_err(ipc("control service"))?
            .client_builder()
            .initial_max_slice_len(cfg.map_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc("control client"))?;
        let step = service::step_service(node, &names)
            .map_err(ipc("step service"))?
            .client_builder()
            .initial_max_slice_len(cfg.max_agents.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(ipc("step client"))?;
        let wake = service::wake_service(node, &names)
            .map_err(ipc("wake service"))?
            .notifier_builder()
            .create()
            .map_err(ipc("wake notifier"))?;
        Ok(Self {
            control,
            step,
            wake,
        })
    }
}

/// A step reply in shared memory: the header and one [`AgentControl`] per agent of the request.
pub type StepResponse = Response<Ipc, [AgentControl], StepReplyHeader>;

/// A step sent and not yet answered. It owns its channel: it may outlive the [`Client`] and be
/// kept while later requests are sent.
pub struct PendingStep {
    pending: PendingResponse<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>,
    sent: Instant,
}

/// A control request (status, open, close) sent and not yet answered; it owns its channel.
pub struct PendingControl {
    pending: PendingResponse<Ipc, [MapElement], ControlHeader, [u8], ControlReplyHeader>,
    sent: Instant,
}

/// Waits on `ready` with a short spin, then sleeps, until `deadline`.
fn poll<T>(
    deadline: Instant,
    mut ready: impl FnMut() -> Result<Option<T>, ClientError>,
) -> Result<T, ClientError> {
    let start = Instant::now();
    loop {
        if let Some(v) = ready()? {
            return Ok(v);
        }
        let now = Instant::now();
        if now >= deadline {
            return Err(ClientError::Timeout(now - start));
        }
        if now - start < POLL_SPIN {
            core::hint::spin_loop();
        } else {
            fine_timer_slack();
            std::thread::sleep(POLL_SLEEP.min(deadline - now));
        }
    }
}

/// Timer slack of a waiting thread, ns. Linux's default (50 µs) stretches every 50 µs poll sleep
/// to ~120 µs (measured), and a reply to wait that long.
const TIMER_SLACK_NS: libc::c_ulong = 1_000;

thread_local! {
    static SLACK_SET: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Sets the calling thread's timer slack to [`TIMER_SLACK_NS`], once per thread.
fn fine_timer_slack() {
    SLACK_SET.with(|set| {
        if !set.get() {
            // SAFETY: PR_SET_TIMERSLACK takes one integer argument and changes only the calling
            // thread's timer slack.
            unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, TIMER_SLACK_NS) };
            set.set(true);
        }
    });
}

impl Client {
    /// Creates the ports (on a node of its own, named `cfg.name`). This succeeds whether or not
    /// a daemon is running.
    pub fn connect(cfg: &ClientConfig) -> Result<Self, ClientError> {
        let node = service::node(&cfg.name, false).map_err(ipc("node"))?;
        Self::connect_on(node, cfg)
    }

    /// Creates the ports on `node` (e.g. one that handles signals for the caller).
    pub fn connect_on(node: Node<Ipc>, cfg: &ClientConfig) -> Result<Self, ClientError> {
        let ports = Ports::open(&node, cfg)?;
        Ok(Self {
            node,
            ports,
            cfg: cfg.clone(),
        })
    }

    /// Opens the ports again, after cleaning up dead nodes, so that a daemon that restarted is
    /// reached through fresh ports; requests still pending keep their channels. On error the old
    /// ports stay.
    pub fn reopen(&mut self) -> Result<(), ClientError> {
        let _ = self.node.try_cleanup_dead_nodes();
        self.ports = Ports::open(&self.node, &self.cfg)?;
        Ok(())
    }

    /// The client's settings.
    pub fn config(&self) -> &ClientConfig {
        &self.cfg
    }

    /// The client's iceoryx2 node.
    pub fn node(&self) -> &Node<Ipc> {
        &self.node
    }

    /// Sends a control request without waiting for its answer.
    fn send_control(
        &self,
        header: ControlHeader,
        map: &[MapElement],
    ) -> Result<PendingControl, ClientError> {
        let mut req = self
            .ports
            .control
            .loan_slice_uninit(map.len())
            .map_err(ipc("control loan"))?;
        *req.user_header_mut() = header;
        let req = req.write_from_slice(map);
        let sent = Instant::now();
        let pending = req.send().map_err(ipc("control send"))?;
        let _ = self.ports.wake.notify();
        Ok(PendingControl { pending, sent })
    }

    /// Sends a status request and returns at once: poll it with [`PendingControl::try_take`] (a
    /// cheap probe for a daemon while doing other work) or wait with [`PendingControl::wait`].
    pub fn send_status(&self) -> Result<PendingControl, ClientError> {
        let h = ControlHeader {
            kind: ControlKind::Status as u32,
            ..ControlHeader::default()
        };
        self.send_control(h, &[])
    }

    /// Sends an open request for a session with `map` and returns at once.
    pub fn send_open(
        &self,
        config: SessionConfig,
        map: &[MapElement],
    ) -> Result<PendingControl, ClientError> {
        let mut h = ControlHeader {
            kind: ControlKind::Open as u32,
            config,
            ..ControlHeader::default()
        };
        write_str(&mut h.name, &self.cfg.name);
        self.send_control(h, map)
    }

    /// Sends a close request for `session` and returns at once.
    pub fn send_close(&self, session: u64) -> Result<PendingControl, ClientError> {
        let h = ControlHeader {
            kind: ControlKind::Close as u32,
            session,
            ..ControlHeader::default()
        };
        self.send_control(h, &[])
    }

    /// Asks the daemon to swap its motion model for the one named `model` (a file of its model
    /// directory, or a path of at most 63 bytes) and returns at once; the reply comes when the
    /// new model serves, or with the reason it was refused.
    pub fn send_swap(&self, model: &str) -> Result<PendingControl, ClientError> {
        let mut h = ControlHeader {
            kind: ControlKind::Swap as u32,
            ..ControlHeader::default()
        };
        write_str(&mut h.name, model);
        self.send_control(h, &[])
    }

    /// Swaps the daemon's motion model (see [`Client::send_swap`]) and waits for the outcome.
    pub fn swap(&self, model: &str, timeout: Duration) -> Result<ControlReplyHeader, ClientError> {
        self.send_swap(model)?.wait(Instant::now() + timeout)
    }

    /// Asks the daemon for its status; a [`ClientError::Timeout`] means no daemon answers.
    pub fn status(&self, timeout: Duration) -> Result<ControlReplyHeader, ClientError> {
        self.send_status()?.wait(Instant::now() + timeout)
    }

    /// Opens a session with `map`; the reply carries the session id, capacity and budget.
    pub fn open(
        &self,
        config: SessionConfig,
        map: &[MapElement],
        timeout: Duration,
    ) -> Result<ControlReplyHeader, ClientError> {
        self.send_open(config, map)?.wait(Instant::now() + timeout)
    }

    /// Closes a session.
    pub fn close(
        &self,
        session: u64,
        timeout: Duration,
    ) -> Result<ControlReplyHeader, ClientError> {
        self.send_close(session)?.wait(Instant::now() + timeout)
    }

    /// Sends one step of `n` agents; `fill` writes the header and the agents in place in shared
    /// memory. `layout_version` and `agents` are set for the caller; every agent starts as
    /// [`AgentState::default`].
    pub fn send_step(
        &self,
        n: usize,
        fill: impl FnOnce(&mut StepHeader, &mut [AgentState]),
    ) -> Result<PendingStep, ClientError> {
        let mut req = self.loan_step(n)?;
        {
            let h = req.user_header_mut();
            h.layout_version = LAYOUT_VERSION;
            h.agents = n as u32;
        }
        for a in req.payload_mut() {
            a.write(AgentState::default());
        }
        // SAFETY: every agent was initialised just above.
        let mut req = unsafe { req.assume_init() };
        // The header and the payload are two disjoint places in the sample.
        let header: *mut StepHeader = req.user_header_mut();
        // SAFETY: `header` points into the shared-memory sample owned by `req`, disjoint from the
        // payload, and both borrows end before `req` is used again.
        fill(unsafe { &mut *header }, req.payload_mut());
        self.send_loaned(req)
    }

    /// Loans a step request of `n` agents in shared memory, within the client's capacity.
    fn loan_step(&self, n: usize) -> Result<StepLoan, ClientError> {
        if n > self.cfg.max_agents {
            return Err(ClientError::Capacity(n, self.cfg.max_agents));
        }
        self.ports
            .step
            .loan_slice_uninit(n)
            .map_err(ipc("step loan"))
    }

    /// Sends a written step request and wakes the daemon.
    fn send_loaned(&self, req: StepRequestMut) -> Result<PendingStep, ClientError> {
        let sent = Instant::now();
        let pending = req.send().map_err(ipc("step send"))?;
        let _ = self.ports.wake.notify();
        Ok(PendingStep { pending, sent })
    }
}

/// A step request loaned in shared memory, its agents not yet written.
type StepLoan = iceoryx2::request_mut_uninit::RequestMutUninit<
    Ipc,
    [core::mem::MaybeUninit<AgentState>],
    StepHeader,
    [AgentControl],
    StepReplyHeader,
>;

/// A step request written in shared memory, ready to send.
type StepRequestMut = iceoryx2::request_mut::RequestMut<
    Ipc,
    [AgentState],
    StepHeader,
    [AgentControl],
    StepReplyHeader,
>;

impl Client {
    /// Sends one step of `n` agents, writing each agent once, in place in shared memory:
    /// `header` fills the header (`layout_version` and `agents` are set for the caller), and
    /// `agent(i)` gives agent `i`. Cheaper than [`Client::send_step`] for large steps (no
    /// default-initialisation pass: ~10–20 % of a 3000-agent round trip, measured).
    pub fn send_step_each(
        &self,
        n: usize,
        header: impl FnOnce(&mut StepHeader),
        mut agent: impl FnMut(usize) -> AgentState,
    ) -> Result<PendingStep, ClientError> {
        let mut req = self.loan_step(n)?;
        {
            let h = req.user_header_mut();
            *h = StepHeader::default();
            header(h);
            h.layout_version = LAYOUT_VERSION;
            h.agents = n as u32;
        }
        for (i, a) in req.payload_mut().iter_mut().enumerate() {
            a.write(agent(i));
        }
        // SAFETY: every agent was written just above.
        self.send_loaned(unsafe { req.assume_init() })
    }
}

impl PendingControl {
    /// When the request was sent.
    pub fn sent(&self) -> Instant {
        self.sent
    }

    /// Returns the reply if it is already there, without waiting; a reply with status Error is
    /// [`ClientError::Refused`].
    pub fn try_take(&self) -> Result<Option<ControlReplyHeader>, ClientError> {
        let Some(r) = self.pending.receive().map_err(ipc("control receive"))? else {
            return Ok(None);
        };
        let reply = *r.user_header();
        if reply.status == Status::Error as u32 {
            return Err(ClientError::Refused {
                code: ErrorCode::from_u32(reply.error).unwrap_or(ErrorCode::BadHeader),
                message: read_str(&reply.message),
            });
        }
        Ok(Some(reply))
    }

    /// Waits for the reply until `deadline` (see [`PendingControl::try_take`]).
    pub fn wait(self, deadline: Instant) -> Result<ControlReplyHeader, ClientError> {
        poll(deadline, || self.try_take())
    }
}

impl PendingStep {
    /// When the request was sent.
    pub fn sent(&self) -> Instant {
        self.sent
    }

    /// Whether a daemon's server port received the request: `false` means no daemon is there.
    pub fn reached_a_server(&self) -> bool {
        self.pending.number_of_server_connections() > 0
    }

    /// Whether the daemon can still answer (its server port has not gone away).
    pub fn is_connected(&self) -> bool {
        self.pending.is_connected()
    }

    /// Returns the reply in place in shared memory if it is already there, without waiting.
    pub fn try_receive(&self) -> Result<Option<StepResponse>, ClientError> {
        self.pending.receive().map_err(ipc("step receive"))
    }

    /// Waits for the reply until `deadline` and returns it in place in shared memory.
    pub fn wait_response(&self, deadline: Instant) -> Result<StepResponse, ClientError> {
        poll(deadline, || self.try_receive())
    }

    /// Waits for the reply until `deadline`; the controls are copied into `controls`.
    pub fn wait(
        self,
        deadline: Instant,
        controls: &mut Vec<AgentControl>,
    ) -> Result<StepReplyHeader, ClientError> {
        Ok(copy_reply(&self.wait_response(deadline)?, controls))
    }

    /// Returns the reply if it is already there, without waiting.
    pub fn try_take(
        &self,
        controls: &mut Vec<AgentControl>,
    ) -> Result<Option<StepReplyHeader>, ClientError> {
        Ok(self.try_receive()?.map(|r| copy_reply(&r, controls)))
    }
}

/// Copies a reply's controls into `controls` and returns its header.
fn copy_reply(r: &StepResponse, controls: &mut Vec<AgentControl>) -> StepReplyHeader {
    controls.clear();
    controls.extend_from_slice(r.payload());
    *r.user_header()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lonely_client(test: &str) -> Client {
        let prefix = format!("hilo-wire-test-{}-{test}", std::process::id());
        Client::connect(&ClientConfig::new(&prefix, &format!("wire-{test}"), 2))
            .expect("ports can be created without a daemon")
    }

    #[test]
    fn send_step_each_writes_every_agent_once_and_the_header_whole() {
        let prefix = format!("hilo-wire-test-{}-each", std::process::id());
        let node = service::node("wire-each-server", false).unwrap();
        let server = service::step_service(&node, &ServiceNames::new(&prefix))
            .unwrap()
            .server_builder()
            .initial_max_slice_len(8)
            .create()
            .unwrap();
        let client = Client::connect(&ClientConfig::new(&prefix, "wire-each", 8)).unwrap();
        let mut calls = Vec::new();
        let _pending = client
            .send_step_each(
                5,
                |h| {
                    h.session = 7;
                    h.step = 3;
                    h.agents = 99; // overwritten: the count is the slice's
                },
                |i| {
                    calls.push(i);
                    AgentState {
                        id: 100 + i as u64,
                        x: i as f32,
                        ..AgentState::default()
                    }
                },
            )
            .unwrap();
        assert_eq!(calls, [0, 1, 2, 3, 4]);
        let req = loop {
            if let Some(r) = server.receive().unwrap() {
                break r;
            }
        };
        let h = *req.user_header();
        assert_eq!((h.session, h.step, h.agents), (7, 3, 5));
        assert_eq!(h.layout_version, LAYOUT_VERSION);
        let ids: Vec<u64> = req.payload().iter().map(|a| a.id).collect();
        assert_eq!(ids, [100, 101, 102, 103, 104]);
        assert_eq!(req.payload()[4].x, 4.0);
    }

    #[test]
    fn a_pending_step_can_outlive_its_client() {
        let client = lonely_client("outlive");
        let pending = client
            .send_step(1, |_, agents| {
                agents[0] = AgentState::default();
            })
            .unwrap();
        drop(client);
        assert!(!pending.reached_a_server());
        assert!(pending.try_take(&mut Vec::new()).unwrap().is_none());
    }

    #[test]
    fn reopening_the_ports_keeps_pending_requests() {
        let mut client = lonely_client("reopen");
        let probe = client.send_status().unwrap();
        client.reopen().unwrap();
        assert!(probe.try_take().unwrap().is_none());
        assert!(client.send_status().unwrap().try_take().unwrap().is_none());
    }

    #[test]
    fn a_status_probe_without_a_daemon_returns_at_once_and_times_out_when_waited_on() {
        let client = lonely_client("probe");
        let probe = client.send_status().unwrap();
        assert!(probe.try_take().unwrap().is_none());
        let deadline = Instant::now() + Duration::from_millis(5);
        assert!(matches!(probe.wait(deadline), Err(ClientError::Timeout(_))));
        assert!(matches!(
            client.status(Duration::from_millis(5)),
            Err(ClientError::Timeout(_))
        ));
    }
}
