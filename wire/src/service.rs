//! Service names and the one place where both sides build their iceoryx2 services, so that the
//! daemon, the bridge, the benchmark and any other Rust client agree on every setting.
//!
//! Non-Rust peers must use the same names and settings (see `docs/protocol.md`).

use crate::types::{
    AgentControl, AgentState, ControlHeader, ControlReplyHeader, MapElement, StepHeader,
    StepReplyHeader,
};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, request_response};

/// The iceoryx2 service flavour hilo uses: inter-process, shared memory.
pub type Ipc = ipc::Service;

/// Control service: `ControlHeader` + `[MapElement]` → `ControlReplyHeader` + `[u8]`.
pub type ControlService =
    request_response::PortFactory<Ipc, [MapElement], ControlHeader, [u8], ControlReplyHeader>;

/// Step service: `StepHeader` + `[AgentState]` → `StepReplyHeader` + `[AgentControl]`.
pub type StepService =
    request_response::PortFactory<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>;

/// Wake-up event service (clients notify the daemon after sending a request).
pub type WakeService = event::PortFactory<Ipc>;

/// Most clients (bridges, benchmarks, tools) one daemon accepts per service.
pub const MAX_CLIENTS: usize = 64;

/// Names of a daemon instance's services, derived from one prefix (default `hilo`), so that several
/// daemons (tests, benches) can run side by side on one host.
#[derive(Debug, Clone)]
pub struct ServiceNames {
    prefix: String,
}

impl ServiceNames {
    /// Names under `prefix` (e.g. `hilo` or `hilo-test-1234`).
    pub fn new(prefix: &str) -> Self {
        Self {
            prefix: prefix.to_string(),
        }
    }

    /// The prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn name(&self, leaf: &str) -> Result<ServiceName, ServiceError> {
        let s = format!("{}/v3/{}", self.prefix, leaf);
        ServiceName::new(&s).map_err(|e| ServiceError::Name(s, format!("{e:?}")))
    }
}

/// Failure to open or create one of hilo's services.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The service name is not a valid iceoryx2 name.
    #[error("invalid service name {0}: {1}")]
    Name(String, String),
    /// iceoryx2 refused to open or create the service.
    #[error("cannot open or create service {0}: {1}")]
    Open(String, String),
}

/// Opens (or creates) the control service.
pub fn control_service(
    node: &Node<Ipc>,
    names: &ServiceNames,
) -> Result<ControlService, ServiceError> {
    let name = names.name("control")?;
    node.service_builder(&name)
        .request_response::<[MapElement], [u8]>()
        .request_user_header::<ControlHeader>()
        .response_user_header::<ControlReplyHeader>()
        .max_clients(MAX_CLIENTS)
        .max_servers(1)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .max_loaned_requests(2)
        .enable_fire_and_forget_requests(false)
        .open_or_create()
        .map_err(|e| ServiceError::Open(name.to_string(), format!("{e:?}")))
}

/// Opens (or creates) the step service.
pub fn step_service(node: &Node<Ipc>, names: &ServiceNames) -> Result<StepService, ServiceError> {
    let name = names.name("step")?;
    node.service_builder(&name)
        .request_response::<[AgentState], [AgentControl]>()
        .request_user_header::<StepHeader>()
        .response_user_header::<StepReplyHeader>()
        .max_clients(MAX_CLIENTS)
        .max_servers(1)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .max_loaned_requests(2)
        .enable_fire_and_forget_requests(false)
        .open_or_create()
        .map_err(|e| ServiceError::Open(name.to_string(), format!("{e:?}")))
}

/// Opens (or creates) the wake-up event service: clients notify it after each request.
pub fn wake_service(node: &Node<Ipc>, names: &ServiceNames) -> Result<WakeService, ServiceError> {
    let name = names.name("wake")?;
    node.service_builder(&name)
        .event()
        .max_notifiers(2 * MAX_CLIENTS)
        .max_listeners(2)
        .open_or_create()
        .map_err(|e| ServiceError::Open(name.to_string(), format!("{e:?}")))
}

/// Creates a node named `name`. With `handle_signals`, iceoryx2 catches SIGINT/SIGTERM and
/// [`Node::wait`] reports them, so a server can shut down cleanly; without, the process keeps its
/// own signal handling.
pub fn node(name: &str, handle_signals: bool) -> Result<Node<Ipc>, ServiceError> {
    let node_name =
        NodeName::new(name).map_err(|e| ServiceError::Name(name.into(), format!("{e:?}")))?;
    let mode = if handle_signals {
        SignalHandlingMode::HandleTerminationRequests
    } else {
        SignalHandlingMode::Disabled
    };
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(mode)
        .create::<Ipc>()
        .map_err(|e| ServiceError::Open(name.into(), format!("{e:?}")))
}
