//! The iceoryx2 ends: the project's step and wake services, a server that waits as asked, and
//! the real client (`hilo_wire::client::Client`).

use super::{
    ClientEnd, ClientWait, EVENT_TIMEOUT, Incoming, ReplyCheck, RunSamples, RunSpec, ServerEnd,
    ServerWait, StepCheck, StepMotion, Timing, Work, fill_header, run_pair, scene, touch,
};
use anyhow::{Context, Result, anyhow, bail};
use hilo_wire::client::{Client, ClientConfig, StepResponse};
use hilo_wire::service::{self, Ipc, ServiceNames};
use hilo_wire::types::{AgentControl, AgentState, StepHeader, StepReplyHeader};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

type StepServer = Server<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>;
type StepRequest = ActiveRequest<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>;

/// The server end: a step server port and, unless busy-polling, a wake listener.
struct IoxServer {
    server: StepServer,
    listener: Option<Listener<Ipc>>,
    wait: ServerWait,
    // Dropped last, after its ports.
    _node: Node<Ipc>,
}

impl IoxServer {
    fn create(prefix: &str, max_agents: usize, wait: ServerWait) -> Result<Self> {
        let node = service::node("hilo-bench-server", false).context("server node")?;
        let names = ServiceNames::new(prefix);
        let server = service::step_service(&node, &names)
            .context("step service")?
            .server_builder()
            .initial_max_slice_len(max_agents.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| anyhow!("step server under `{prefix}`: {e:?}"))?;
        let listener = match wait {
            ServerWait::BusyPoll => None,
            ServerWait::Events | ServerWait::Hybrid(_) => Some(
                service::wake_service(&node, &names)
                    .context("wake service")?
                    .listener_builder()
                    .create()
                    .map_err(|e| anyhow!("wake listener under `{prefix}`: {e:?}"))?,
            ),
        };
        Ok(Self {
            server,
            listener,
            wait,
            _node: node,
        })
    }

    fn sleep_on_event(&self) -> Result<()> {
        if let Some(l) = &self.listener {
            l.timed_wait(|_| {}, EVENT_TIMEOUT)
                .map_err(|e| anyhow!("wake listener: {e:?}"))?;
        }
        Ok(())
    }
}

/// A request in shared memory.
struct IoxRequest(StepRequest);

impl Incoming for IoxRequest {
    fn header(&self) -> &StepHeader {
        self.0.user_header()
    }

    fn agents(&self) -> &[AgentState] {
        self.0.payload()
    }

    fn reply(
        self,
        header: &StepReplyHeader,
        mut control: impl FnMut(&AgentState) -> AgentControl,
    ) -> Result<Duration> {
        let agents = self.0.payload();
        let mut resp = self
            .0
            .loan_slice_uninit(agents.len())
            .map_err(|e| anyhow!("cannot loan a reply of {} controls: {e:?}", agents.len()))?;
        *resp.user_header_mut() = *header;
        let t0 = Instant::now();
        let resp = resp.write_from_fn(|i| control(&agents[i]));
        let fill = t0.elapsed();
        resp.send().map_err(|e| anyhow!("reply not sent: {e:?}"))?;
        Ok(fill)
    }
}

impl ServerEnd for IoxServer {
    type Request<'a> = IoxRequest;

    fn receive(&mut self, stop: &AtomicBool) -> Result<Option<IoxRequest>> {
        let start = Instant::now();
        loop {
            if let Some(r) = self
                .server
                .receive()
                .map_err(|e| anyhow!("step receive: {e:?}"))?
            {
                return Ok(Some(IoxRequest(r)));
            }
            if stop.load(Ordering::Acquire) {
                return Ok(None);
            }
            match self.wait {
                ServerWait::BusyPoll => core::hint::spin_loop(),
                ServerWait::Hybrid(spin) if start.elapsed() < spin => core::hint::spin_loop(),
                ServerWait::Hybrid(_) | ServerWait::Events => self.sleep_on_event()?,
            }
        }
    }
}

/// The step service's client port, used directly by [`ClientWait::SpinRaw`].
type StepClientPort =
    iceoryx2::port::client::Client<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>;

/// What sends the requests.
enum Sender {
    /// `hilo_wire::client::Client::send_step`: the project's client (it initialises every agent
    /// to the default, then the fill writes it).
    Wire(Client),
    /// The step service's client port and a wake notifier, each agent written once in place.
    Raw {
        port: StepClientPort,
        wake: Notifier<Ipc>,
        // Dropped last, after its ports.
        _node: Node<Ipc>,
    },
}

impl Sender {
    fn connect(cfg: &ClientConfig, wait: ClientWait) -> Result<Self> {
        if wait != ClientWait::SpinRaw {
            return Ok(Self::Wire(
                Client::connect(cfg).context("iceoryx2 client ports")?,
            ));
        }
        let node = service::node(&cfg.name, false).context("client node")?;
        let names = ServiceNames::new(&cfg.prefix);
        let port = service::step_service(&node, &names)
            .context("step service")?
            .client_builder()
            .initial_max_slice_len(cfg.max_agents.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| anyhow!("step client: {e:?}"))?;
        let wake = service::wake_service(&node, &names)
            .context("wake service")?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("wake notifier: {e:?}"))?;
        Ok(Self::Raw {
            port,
            wake,
            _node: node,
        })
    }
}

/// The client end.
struct IoxClient {
    sender: Sender,
    base: Vec<AgentState>,
    wait: ClientWait,
    timeout: Duration,
    work: Work,
    /// Whether the raw sender notifies the wake event (not for a busy-polling server).
    notify: bool,
}

/// Spins on `receive` until it gives a reply or `deadline` passes.
fn spin_for<T>(
    deadline: Instant,
    mut receive: impl FnMut() -> Result<Option<T>>,
) -> Result<Option<T>> {
    loop {
        if let Some(r) = receive()? {
            return Ok(Some(r));
        }
        if Instant::now() >= deadline {
            return Ok(None);
        }
        core::hint::spin_loop();
    }
}

impl IoxClient {
    /// Sends step `step` and waits for its reply; also returns when the clock started (before
    /// the fill, or after it for [`Work::Bare`]) and when the request was sent.
    fn exchange(&self, step: u64, agents: usize) -> Result<(StepResponse, Instant, Instant)> {
        let start = Instant::now();
        let m = StepMotion::at(step);
        let base = &self.base[..agents];
        let no_reply = || anyhow!("no reply within {:?}", self.timeout);
        match &self.sender {
            Sender::Wire(client) => {
                let pending = client
                    .send_step(agents, |h, out| {
                        fill_header(h, step, agents);
                        for (a, b) in out.iter_mut().zip(base) {
                            *a = m.apply(b);
                        }
                    })
                    .context("send step")?;
                let sent = Instant::now();
                let deadline = sent + self.timeout;
                let reply = match self.wait {
                    ClientWait::Bridge => {
                        pending.wait_response(deadline).map_err(anyhow::Error::from)
                    }
                    ClientWait::Spin | ClientWait::SpinRaw => {
                        spin_for(deadline, || Ok(pending.try_receive()?))?.ok_or_else(no_reply)
                    }
                };
                if reply.is_err() && !pending.reached_a_server() {
                    bail!("the request reached no iceoryx2 server");
                }
                Ok((reply?, start, sent))
            }
            Sender::Raw { port, wake, .. } => {
                let mut req = port
                    .loan_slice_uninit(agents)
                    .map_err(|e| anyhow!("step loan: {e:?}"))?;
                // As `hilo_wire::client::Client::send_step`: the header is written in place.
                fill_header(req.user_header_mut(), step, agents);
                let req = req.write_from_fn(|i| m.apply(&base[i]));
                let start = match self.work {
                    Work::Exchange => start,
                    Work::Bare => Instant::now(),
                };
                let pending = req.send().map_err(|e| anyhow!("step send: {e:?}"))?;
                if self.notify {
                    let _ = wake.notify();
                }
                let sent = Instant::now();
                let deadline = sent + self.timeout;
                let reply = spin_for(deadline, || {
                    pending
                        .receive()
                        .map_err(|e| anyhow!("step receive: {e:?}"))
                })?;
                if reply.is_none() && pending.number_of_server_connections() == 0 {
                    bail!("the request reached no iceoryx2 server");
                }
                Ok((reply.ok_or_else(no_reply)?, start, sent))
            }
        }
    }
}

impl ClientEnd for IoxClient {
    fn round_trip(
        &mut self,
        step: u64,
        agents: usize,
        check: &mut ReplyCheck<'_>,
    ) -> Result<Timing> {
        let (reply, t0, sent) = self.exchange(step, agents)?;
        if self.work == Work::Exchange {
            std::hint::black_box(touch(reply.payload()));
        }
        let rtt = t0.elapsed();
        check(reply.user_header(), reply.payload())?;
        Ok(Timing {
            rtt,
            send: sent - t0,
        })
    }
}

/// Runs `spec` over iceoryx2 with the server waiting `server`, the client `client`.
pub(super) fn run(
    server: ServerWait,
    client: ClientWait,
    spec: &RunSpec,
    check: &mut StepCheck<'_>,
) -> Result<RunSamples> {
    let prefix = spec.prefix.clone();
    let agents = spec.agents;
    let cfg = ClientConfig::new(&spec.prefix, "hilo-bench-client", agents);
    let timeout = spec.timeout;
    let work = spec.work;
    let name = format!("iceoryx2 {}", server.name());
    run_pair(
        &name,
        spec,
        move |_stop: &AtomicBool| IoxServer::create(&prefix, agents, server),
        || {
            Ok(IoxClient {
                sender: Sender::connect(&cfg, client)?,
                base: scene(agents),
                wait: client,
                timeout,
                work,
                notify: server != ServerWait::BusyPoll,
            })
        },
        check,
    )
}
