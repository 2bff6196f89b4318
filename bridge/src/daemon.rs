//! The run's daemon: the session with a `hilod` that answers on the service prefix, or with one
//! the bridge starts itself (and supervises: restarted when it exits, stopped at the end).

use crate::cli::RunArgs;
use crate::client::{ClientConfig, ClientError, DaemonClient};
use crate::control::SourceCounts;
use crate::map::RoadMap;
use crate::spawn::{DaemonProcess, SpawnConfig, SpawnError, default_hilod};
use crate::summary::{DaemonSummary, Percentiles, StageMedians};
use crate::supervisor::{Event, Supervisor};
use hilo_wire::Origin;
use hilo_wire::service::{Ipc, ServiceNames};
use iceoryx2::prelude::*;
use std::path::Path;
use std::time::{Duration, Instant};

/// Why no session with a daemon could be had.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The connection failed.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The daemon could not be started.
    #[error(transparent)]
    Spawn(#[from] SpawnError),
    /// No daemon answered and starting one is disabled, or none can be used.
    #[error("{0}")]
    NoDaemon(String),
}

/// The daemon of a run and the session with it.
pub struct Daemon {
    client: DaemonClient,
    supervisor: Option<Supervisor>,
    /// Who drives: `expert` (hilod without a model) or the motion model's id.
    controller: String,
}

/// Whether Ctrl-C (or SIGTERM) was received.
pub fn interrupted(node: &Node<Ipc>) -> bool {
    node.wait(Duration::ZERO).is_err()
}

impl Daemon {
    /// Connects to the daemon on `args.service_prefix`, or starts one (unless `--no-spawn`), and
    /// opens a session with `map`.
    pub fn connect(
        args: &RunArgs,
        map: &RoadMap,
        origin: Origin,
        node: Node<Ipc>,
        out_dir: &Path,
    ) -> Result<Self, DaemonError> {
        let cfg = ClientConfig {
            name: format!("hilo-sumo {} pid {}", args.scenario, std::process::id()),
            max_agents: args.max_agents,
            signal_slots: map.slots.total(),
            map_len: map.elements.len(),
            dt: args.dt as f32,
            seed: args.seed as u32,
            origin,
            budget: Duration::from_millis(args.budget_ms),
            grace: Duration::from_millis(args.grace_ms),
            probe_interval: Duration::from_millis(500),
            probe_timeout: Duration::from_millis(300),
            open_timeout: Duration::from_secs(10),
        };
        let mut client = DaemonClient::new(node, ServiceNames::new(&args.service_prefix), cfg)?;
        let mut supervisor = None;
        if client.status(Duration::from_millis(300))?.is_none() {
            if args.no_spawn {
                return Err(DaemonError::NoDaemon(format!(
                    "no hilod answers on service prefix {:?} (and --no-spawn is set)",
                    args.service_prefix
                )));
            }
            supervisor = Some(Self::start(args, &mut client, out_dir)?);
        } else if args.model.is_some() {
            tracing::warn!(
                "a hilod already answers on {:?}: --model is not used (stop that daemon to run another model)",
                args.service_prefix
            );
        }
        let s = client.open(&map.elements)?;
        if s.message != "session open" {
            tracing::warn!("hilod: {}", s.message);
        }
        tracing::info!(
            "session {} open: motion model {:?}, budget {} µs, max agents {}",
            s.session,
            s.motion_model,
            s.budget_us,
            s.max_agents
        );
        let controller = if s.motion_model.is_empty() || s.motion_model == "expert" {
            tracing::info!(
                "controller: the rule-based expert (safe-speed car following + Stanley steering along the route, stops at red); \
                 hilod has no motion model (pass --model PATH.onnx to drive with one)"
            );
            "expert".to_string()
        } else {
            s.motion_model.clone()
        };
        Ok(Self {
            client,
            supervisor,
            controller,
        })
    }

    /// Starts a daemon and waits until it answers.
    fn start(
        args: &RunArgs,
        client: &mut DaemonClient,
        out_dir: &Path,
    ) -> Result<Supervisor, DaemonError> {
        let spawn = spawn_config(args, out_dir);
        // A recording is one daemon's: its dataset is not to be started over by another.
        let restart = args.record.is_none();
        let mut supervisor = Supervisor::new(spawn.clone(), DaemonProcess::spawn(&spawn)?, restart);
        let start = Instant::now();
        loop {
            supervisor.check_started()?;
            if client.status(Duration::from_millis(200))?.is_some() {
                break;
            }
            if interrupted(client.node()) {
                return Err(DaemonError::NoDaemon(
                    "interrupted while waiting for hilod".into(),
                ));
            }
            if start.elapsed() > Duration::from_secs(args.spawn_timeout_s) {
                return Err(SpawnError::Timeout {
                    secs: args.spawn_timeout_s,
                    log: spawn.log,
                }
                .into());
            }
        }
        tracing::info!("hilod answers after {:.1} s", start.elapsed().as_secs_f64());
        Ok(supervisor)
    }

    /// Who drives the controlled vehicles: `expert` or the motion model's id.
    pub fn controller(&self) -> &str {
        &self.controller
    }

    /// Whether the bridge started this daemon.
    pub fn started_here(&self) -> bool {
        self.supervisor.is_some()
    }

    /// The session client.
    pub fn client(&mut self) -> &mut DaemonClient {
        &mut self.client
    }

    /// The node (for signal handling).
    pub fn node(&self) -> &Node<Ipc> {
        self.client.node()
    }

    /// Reaps a daemon the bridge started when it has exited, and restarts it when due (not in
    /// record mode).
    pub fn supervise(&mut self) {
        let Some(s) = self.supervisor.as_mut() else {
            return;
        };
        match s.poll(Instant::now()) {
            Event::Quiet => {}
            Event::Exited { .. } | Event::Gone => self.client.daemon_exited(),
            Event::Restarted(_) => self.client.probe_soon(),
        }
    }

    /// Closes the session, stops a daemon the bridge started, removes what dead daemons left in
    /// shared memory, and sums the run up from the daemon's side.
    pub fn finish(
        mut self,
        sources: SourceCounts,
        round_trip: &mut [f64],
        stages: &mut [Vec<f64>; 6],
    ) -> DaemonSummary {
        let st = self.client.stats().clone();
        let mut d = DaemonSummary {
            budget_ms: self.client.budget().as_secs_f64() * 1e3,
            ..DaemonSummary::default()
        };
        if let Some(s) = self.client.last_session() {
            d.motion_model = s.motion_model.clone();
            d.policy_model = s.policy_model.clone();
        }
        self.client.close();
        if let Some(s) = self.supervisor.as_mut() {
            s.stop(Duration::from_secs(3));
            d.restarts = s.restarts();
        }
        // A daemon killed during the run left its ports and services behind; they are ours to
        // remove now that nothing of it runs.
        let cleaned = self.client.node().try_cleanup_dead_nodes();
        tracing::debug!(?cleaned, "cleaned up dead nodes");
        d.answered = st.answered;
        d.late_responses = st.late;
        d.late_arrived = st.late_arrived;
        d.missed_responses = st.missed;
        d.refused = st.refused;
        d.offline_steps = st.offline;
        d.over_budget = st.over_budget;
        d.reconnects = st.reconnects;
        // As hilod counts it: not this step's model output; without a model the expert is the
        // controller and only SUMO's steps are fallbacks.
        let fallbacks = if self.controller == "expert" {
            sources.sumo
        } else {
            sources.total() - sources.model
        };
        d.fallback_fraction = if sources.total() > 0 {
            fallbacks as f64 / sources.total() as f64
        } else {
            0.0
        };
        d.sources = sources;
        d.step_ms = Percentiles::of(round_trip);
        let [q, i, f, p, m, t] = stages;
        d.stages_p50 = StageMedians {
            queue_us: Percentiles::of(q).p50,
            ingest_us: Percentiles::of(i).p50,
            featurize_us: Percentiles::of(f).p50,
            planner_us: Percentiles::of(p).p50,
            motion_us: Percentiles::of(m).p50,
            total_us: Percentiles::of(t).p50,
        };
        d
    }
}

/// How a daemon is started for `args`, its log in `out_dir`.
fn spawn_config(args: &RunArgs, out_dir: &Path) -> SpawnConfig {
    SpawnConfig {
        hilod: args.hilod.clone().unwrap_or_else(default_hilod),
        service_prefix: args.service_prefix.clone(),
        budget_ms: args.budget_ms,
        model: args.model.clone(),
        ort_lib: args.ort_lib.clone(),
        log: out_dir.join("hilod.log"),
        extra_args: match &args.record {
            Some(r) => {
                let mut a = vec![
                    "--record-dataset".into(),
                    r.dir.to_string_lossy().into_owned(),
                    "--dataset-every".into(),
                    r.every.to_string(),
                    "--scenes-per-shard".into(),
                    r.scenes_per_shard.to_string(),
                ];
                if r.perturb {
                    a.push("--dataset-perturb".into());
                }
                a.extend(["--dataset-label".into(), r.label.as_arg().into()]);
                a
            }
            None => Vec::new(),
        },
    }
}
