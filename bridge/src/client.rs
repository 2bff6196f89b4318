//! The bridge's session with `hilod`, on top of [`hilo_wire::client::Client`] (ports, polling,
//! control requests): opening the session (map upload) and closing it, one step request per
//! simulation step with a hard deadline, and reconnection when the daemon goes away.
//!
//! A step waits for its answer until budget + grace. Without an answer in time the step is the
//! caller's to drive with SUMO; the request is kept one more step to tell a late answer from a
//! missing one. When the daemon is gone (no server, or many deadlines missed in a row) the ports
//! are opened again and a cheap non-blocking Status probe runs every ~0.5 s of wall time; when it
//! is answered the session is opened again (new id, map uploaded again). Meanwhile each step still
//! takes budget + grace, spent probing, so the simulation keeps its pace instead of racing ahead.

use hilo_wire::client::{self, Client, PendingControl, PendingStep};
use hilo_wire::service::{Ipc, ServiceNames};
use hilo_wire::{AgentState, ErrorCode, MapElement, Origin, SessionConfig, Status, read_str};
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

pub use hilo_wire::client::{ClientError, StepResponse};

/// Deadlines missed in a row after which the daemon is taken for gone.
const MISSES_BEFORE_RECONNECT: u32 = 20;

/// How the bridge talks to the daemon.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Session name, for the daemon's logs.
    pub name: String,
    /// Most agents one step will carry.
    pub max_agents: u32,
    /// Signal slots of the map.
    pub signal_slots: u32,
    /// Records of the map upload (the control client's slice capacity).
    pub map_len: usize,
    /// Seconds per step.
    pub dt: f32,
    /// Seed of the session.
    pub seed: u32,
    /// World coordinates of the session's origin, m: every position sent is relative to it.
    pub origin: Origin,
    /// Budget to use when the daemon does not state one.
    pub budget: Duration,
    /// Extra wait past the budget before falling back.
    pub grace: Duration,
    /// Wall time between reconnection probes.
    pub probe_interval: Duration,
    /// How long a probe waits for its answer.
    pub probe_timeout: Duration,
    /// How long opening a session (map upload) may take.
    pub open_timeout: Duration,
}

/// What the daemon said when the session opened.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionInfo {
    /// Session id.
    pub session: u64,
    /// Most agents per step.
    pub max_agents: u32,
    /// The daemon's per-step budget, µs.
    pub budget_us: u32,
    /// Active motion model (`expert` without a model).
    pub motion_model: String,
    /// Active command policy.
    pub policy_model: String,
    /// The daemon's message.
    pub message: String,
}

/// The daemon's answer to a status probe.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonStatus {
    /// Open sessions.
    pub sessions: u32,
    /// Active motion model.
    pub motion_model: String,
    /// Budget, µs.
    pub budget_us: u32,
    /// Status text.
    pub message: String,
}

/// Counters over the run.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientStats {
    /// Steps answered in time.
    pub answered: u64,
    /// Steps with no answer within budget + grace (SUMO drove them).
    pub late: u64,
    /// Of those, answers that arrived by the next step.
    pub late_arrived: u64,
    /// Of those, answers that never arrived (or were dropped on reconnect).
    pub missed: u64,
    /// Steps refused as a whole (status Error).
    pub refused: u64,
    /// Steps not sent because no session was open.
    pub offline: u64,
    /// Answers in time whose daemon-side total exceeded the budget.
    pub over_budget: u64,
    /// Sessions opened again after the daemon went away.
    pub reconnects: u64,
}

/// The result of one step exchange.
pub enum StepAnswer {
    /// The daemon answered in time (status Ok or Partial).
    Answered(StepResponse),
    /// The daemon refused the whole request.
    Refused {
        /// Its error code.
        code: Option<ErrorCode>,
        /// Its message (names the field and the agent).
        message: String,
    },
    /// No answer within budget + grace.
    Late,
    /// No session: nothing was sent.
    Offline,
}

enum Probe {
    Idle {
        next_at: Instant,
    },
    Waiting {
        pending: PendingControl,
        since: Instant,
    },
}

/// The bridge's side of the protocol.
pub struct DaemonClient {
    client: Client,
    /// The daemon went away: open the ports again before the next request.
    reopen: bool,
    cfg: ClientConfig,
    session: Option<SessionInfo>,
    last_session: Option<SessionInfo>,
    ever_opened: bool,
    probe: Probe,
    stale: Option<PendingStep>,
    misses_in_row: u32,
    abandoned: Option<u64>,
    map: Vec<MapElement>,
    last_round_trip: Option<Duration>,
    stats: ClientStats,
}

impl DaemonClient {
    /// A client on `node` for the daemon whose services are named by `names`; no session yet.
    pub fn new(
        node: Node<Ipc>,
        names: ServiceNames,
        cfg: ClientConfig,
    ) -> Result<Self, ClientError> {
        let _ = node.try_cleanup_dead_nodes();
        let wire = client::ClientConfig {
            map_len: cfg.map_len,
            ..client::ClientConfig::new(names.prefix(), &cfg.name, cfg.max_agents as usize)
        };
        Ok(Self {
            client: Client::connect_on(node, &wire)?,
            reopen: false,
            cfg,
            session: None,
            last_session: None,
            ever_opened: false,
            probe: Probe::Idle {
                next_at: Instant::now(),
            },
            stale: None,
            misses_in_row: 0,
            abandoned: None,
            map: Vec::new(),
            last_round_trip: None,
            stats: ClientStats::default(),
        })
    }

    /// The node (also used for signal handling by the caller).
    pub fn node(&self) -> &Node<Ipc> {
        self.client.node()
    }

    /// The open session, if any.
    pub fn session(&self) -> Option<&SessionInfo> {
        self.session.as_ref()
    }

    /// The last session opened (open or not any more).
    pub fn last_session(&self) -> Option<&SessionInfo> {
        self.last_session.as_ref()
    }

    /// Counters so far.
    pub fn stats(&self) -> &ClientStats {
        &self.stats
    }

    /// Round trip of the last answered step.
    pub fn last_round_trip(&self) -> Option<Duration> {
        self.last_round_trip
    }

    /// How long a step waits for its answer: the daemon's budget (or the configured one) + grace.
    pub fn deadline(&self) -> Duration {
        self.budget() + self.cfg.grace
    }

    /// The per-step budget in force.
    pub fn budget(&self) -> Duration {
        match &self.session {
            Some(s) if s.budget_us > 0 => Duration::from_micros(s.budget_us as u64),
            _ => self.cfg.budget,
        }
    }

    /// The wire client, with fresh ports if the daemon went away since the last request.
    fn client(&mut self) -> Result<&Client, ClientError> {
        if self.reopen {
            self.client.reopen()?;
            self.reopen = false;
        }
        Ok(&self.client)
    }

    fn session_config(&self) -> SessionConfig {
        SessionConfig {
            max_agents: self.cfg.max_agents,
            signal_slots: self.cfg.signal_slots,
            dt: self.cfg.dt,
            seed: self.cfg.seed,
            origin_x: self.cfg.origin.x,
            origin_y: self.cfg.origin.y,
        }
    }

    /// Asks for the daemon's status, waiting up to `timeout`; `None` when nobody answers.
    pub fn status(&mut self, timeout: Duration) -> Result<Option<DaemonStatus>, ClientError> {
        match self.client()?.status(timeout) {
            Ok(h) => Ok(Some(DaemonStatus {
                sessions: h.sessions,
                motion_model: read_str(&h.motion_model),
                budget_us: h.budget_us,
                message: read_str(&h.message),
            })),
            Err(ClientError::Timeout(_)) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Closes `session`, waiting briefly for the answer (best effort).
    fn close_session(&mut self, session: u64) {
        let timeout = self.cfg.probe_timeout;
        if let Ok(c) = self.client() {
            let _ = c.close(session, timeout);
        }
    }

    /// Opens a session, uploading `map`; blocks up to the configured open timeout.
    pub fn open(&mut self, map: &[MapElement]) -> Result<&SessionInfo, ClientError> {
        if self.map.as_slice() != map {
            self.map = map.to_vec();
        }
        let config = self.session_config();
        let timeout = self.cfg.open_timeout;
        let h = self.client()?.open(config, map, timeout)?;
        if h.status != Status::Ok as u32 {
            return Err(ClientError::Refused {
                code: ErrorCode::from_u32(h.error).unwrap_or(ErrorCode::BadHeader),
                message: read_str(&h.message),
            });
        }
        let info = SessionInfo {
            session: h.session,
            max_agents: if h.max_agents > 0 {
                h.max_agents.min(self.cfg.max_agents)
            } else {
                self.cfg.max_agents
            },
            budget_us: h.budget_us,
            motion_model: read_str(&h.motion_model),
            policy_model: read_str(&h.policy_model),
            message: read_str(&h.message),
        };
        if self.ever_opened {
            self.stats.reconnects += 1;
        }
        self.ever_opened = true;
        self.misses_in_row = 0;
        self.last_session = Some(info.clone());
        Ok(self.session.insert(info))
    }

    /// Closes the session (best effort: waits briefly for the answer); the next request opens
    /// fresh ports.
    pub fn close(&mut self) {
        if let Some(s) = self.session.take() {
            self.close_session(s.session);
        }
        self.disconnect();
    }

    /// The daemon is known to have exited (its process was reaped): its session went with it,
    /// so no answer is waited for any more and probing for the next daemon starts.
    pub fn daemon_exited(&mut self) {
        self.abandoned = None;
        if self.session.is_some() {
            tracing::warn!("hilod exited: SUMO drives; reconnecting");
        }
        self.disconnect();
    }

    /// Probes for a daemon at the next step rather than after the probe interval (one was just
    /// started).
    pub fn probe_soon(&mut self) {
        if let Probe::Idle { next_at } = &mut self.probe {
            *next_at = Instant::now();
        }
    }

    fn disconnect(&mut self) {
        if self.stale.take().is_some() {
            self.stats.missed += 1;
        }
        self.session = None;
        self.reopen = true;
        self.probe = Probe::Idle {
            next_at: Instant::now() + self.cfg.probe_interval,
        };
    }

    /// Without a session: advances the non-blocking reconnection (a probe every probe interval;
    /// when one is answered, the session is opened again with the map of the last open). Returns
    /// whether a session is open afterwards.
    pub fn reconnect(&mut self) -> bool {
        if self.session.is_some() {
            return true;
        }
        let now = Instant::now();
        match std::mem::replace(&mut self.probe, Probe::Idle { next_at: now }) {
            Probe::Idle { next_at } if now < next_at => self.probe = Probe::Idle { next_at },
            Probe::Idle { .. } => match self.client().and_then(Client::send_status) {
                Ok(pending) => {
                    self.probe = Probe::Waiting {
                        pending,
                        since: now,
                    }
                }
                Err(e) => {
                    tracing::debug!("reconnect probe: {e}");
                    self.reopen = true;
                    self.probe = Probe::Idle {
                        next_at: now + self.cfg.probe_interval,
                    };
                }
            },
            // Any answer, even a refusal, means a daemon is there.
            Probe::Waiting { pending, since } => match pending.try_take() {
                Ok(Some(_)) | Err(ClientError::Refused { .. }) => {
                    drop(pending);
                    let map = std::mem::take(&mut self.map);
                    if let Some(old) = self.abandoned.take() {
                        self.close_session(old);
                    }
                    match self.open(&map) {
                        Ok(s) => tracing::info!("reconnected to hilod: session {}", s.session),
                        Err(e) => {
                            tracing::warn!("hilod answered but the session did not open: {e}");
                            self.disconnect();
                        }
                    }
                    self.map = map;
                }
                Ok(None) if now.duration_since(since) < self.cfg.probe_timeout => {
                    self.probe = Probe::Waiting { pending, since }
                }
                _ => {
                    drop(pending);
                    self.reopen = true;
                    self.probe = Probe::Idle {
                        next_at: since + self.cfg.probe_interval,
                    };
                }
            },
        }
        self.session.is_some()
    }

    /// Without a session, a step still takes its deadline (budget + grace), as a step whose
    /// answer does not come: the time goes to probing for the daemon (so that the simulation does
    /// not race ahead while the daemon restarts). Returns whether a session is open again.
    fn wait_for_daemon(&mut self) -> bool {
        let until = Instant::now() + self.deadline();
        loop {
            if self.reconnect() {
                return true;
            }
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// One step: loans a request of `n` agents, writes the header and lets `fill(i)` produce row
    /// `i` straight into the loaned shared memory, sends it, notifies the daemon and waits until
    /// the deadline. `signals` holds the `SIGNAL_*` code of every slot.
    pub fn step(
        &mut self,
        step: u64,
        sim_time: f64,
        signals: &[u8],
        n: usize,
        fill: impl FnMut(usize) -> AgentState,
    ) -> Result<StepAnswer, ClientError> {
        // The previous step's unanswered request: did its answer come after all?
        if let Some(p) = self.stale.take() {
            match p.try_receive() {
                Ok(Some(_)) => self.stats.late_arrived += 1,
                _ => self.stats.missed += 1,
            }
        }
        if self.session.is_none() && !self.wait_for_daemon() {
            self.stats.offline += 1;
            return Ok(StepAnswer::Offline);
        }
        let Some(session) = self.session.as_ref().map(|s| s.session) else {
            self.stats.offline += 1;
            return Ok(StepAnswer::Offline);
        };
        let deadline = self.deadline();
        let budget = self.budget();
        let (dt, seed) = (self.cfg.dt, self.cfg.seed);
        let pending = self.client()?.send_step_each(
            n,
            |h| {
                h.flags = 0;
                h.session = session;
                h.step = step;
                h.sim_time = sim_time;
                h.dt = dt;
                h.signal_count = signals.len() as u32;
                h.seed = seed ^ (step as u32);
                h.signals[..signals.len()].copy_from_slice(signals);
            },
            fill,
        )?;
        if !pending.reached_a_server() {
            tracing::warn!("hilod is gone (no server): SUMO drives; reconnecting");
            self.stats.late += 1;
            self.stats.missed += 1;
            self.disconnect();
            return Ok(StepAnswer::Late);
        }
        match pending.wait_response(pending.sent() + deadline) {
            Ok(r) => {
                let h = *r.user_header();
                self.last_round_trip = Some(pending.sent().elapsed());
                self.misses_in_row = 0;
                if h.status == Status::Error as u32 {
                    self.stats.refused += 1;
                    let code = ErrorCode::from_u32(h.error);
                    if code == Some(ErrorCode::UnknownSession) {
                        // the daemon restarted under us: open a new session
                        self.disconnect();
                    }
                    return Ok(StepAnswer::Refused {
                        code,
                        message: read_str(&h.message),
                    });
                }
                self.stats.answered += 1;
                if h.times.total_us as u128 > budget.as_micros() {
                    self.stats.over_budget += 1;
                }
                return Ok(StepAnswer::Answered(r));
            }
            Err(ClientError::Timeout(_)) => {}
            Err(e) => return Err(e),
        }
        self.stats.late += 1;
        self.misses_in_row += 1;
        if !pending.is_connected() || self.misses_in_row >= MISSES_BEFORE_RECONNECT {
            tracing::warn!(
                "hilod missed {} deadlines in a row: SUMO drives; reconnecting",
                self.misses_in_row
            );
            self.stats.missed += 1;
            // A hung daemon that wakes up again should not keep the abandoned session until its
            // idle timeout: it is closed when the daemon answers again.
            self.abandoned = self.session.as_ref().map(|s| s.session);
            self.disconnect();
        } else {
            self.stale = Some(pending);
        }
        Ok(StepAnswer::Late)
    }
}

impl Drop for DaemonClient {
    fn drop(&mut self) {
        self.close();
    }
}
