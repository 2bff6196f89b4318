//! The serving loop: control requests (open, close, status), step requests batched across the
//! sessions that are waiting, the planner and motion stages, the budget guard with its fallback
//! ladder, and the responses.
//!
//! One thread owns all session state; the motion model runs on its own thread
//! ([`MotionWorker`]) so that a late model never delays a response past the budget.

use crate::budget::Deadlines;
use crate::config::Config;
use crate::cost::{Gate, ModelGate, RunEnd, StageCost};
use crate::dataset::{Dataset, Label, Perturbed};
use crate::expert::{self, CarFollowing};
use crate::ladder;
use crate::motion::MotionModel;
use crate::motion::mailbox::Mailbox;
use crate::motion::onnx::{ModelError, OnnxMotion, OrtSettings, init_runtime};
use crate::motion::worker::{Job, MotionWorker, Wait};
use crate::npy;
use crate::parent::{Parent, ParentGone};
use crate::planner::hindsight::FutureState;
use crate::planner::rollout::{self, Rollout};
use crate::planner::rules::RulePolicy;
use crate::planner::situation::{self, Situation};
use crate::planner::{Command, CommandPolicy, Planner};
use crate::priority::{self, RtBudget, RtChange, Serving};
use crate::queue::{BatchWindow, Pending, StepQueue};
use crate::scene::featurizer::{FeatureBatch, Featurizer, SessionView};
use crate::scene::map::MapIndex;
use crate::scene::neighbors::AgentGrid;
use crate::scene::session::{Plan, Refusal, Session};
use crate::schema::T_F;
use crate::stats::Stats;
use hilo_wire::service::{self, Ipc, ServiceNames};
use hilo_wire::types::*;
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::server::Server as IoxServer;
use iceoryx2::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};
use tracing::{debug, info, warn};

mod control;
mod intake;
mod motion;
mod plan;
mod respond;

use control::{PendingSwap, modified};

type StepRequest = ActiveRequest<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>;
type ControlRequest = ActiveRequest<Ipc, [MapElement], ControlHeader, [u8], ControlReplyHeader>;

/// Why the server could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// iceoryx2 refused a service or port.
    #[error("shared memory: {0}")]
    Ipc(String),
    /// The model could not be loaded.
    #[error(transparent)]
    Model(#[from] crate::motion::onnx::ModelError),
    /// ONNX Runtime's library was not found.
    #[error(
        "no libonnxruntime.so found: pass --ort-lib or set ORT_DYLIB_PATH (the pinned onnxruntime wheel ships it under onnxruntime/capi/)"
    )]
    NoRuntime,
    /// `--exit-with-parent`: the parent was gone before hilod started serving.
    #[error(transparent)]
    ParentGone(#[from] ParentGone),
}

fn ipc<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> ServeError + '_ {
    move |e| ServeError::Ipc(format!("{what}: {e:?}"))
}

/// A session and its per-step working buffers.
struct Slot {
    session: Session,
    tracks: situation::Tracks,
    situations: Vec<Situation>,
    commands: Vec<Command>,
    grid: AgentGrid,
    controls: Vec<AgentControl>,
    refusal: Option<Refusal>,
    times: StageTimes,
    /// Where the planner's time went this step (for the warning on a late step).
    planner_split: PlannerSplit,
    /// Agents whose situation was not assessed this step: the planner ran out of budget before
    /// it reached them (they brake, see [`Server::serve_batch`]).
    unassessed: Vec<bool>,
}

/// The planner's stage of one step, split, µs.
#[derive(Debug, Clone, Copy, Default)]
struct PlannerSplit {
    /// Neighbour grid, every agent's path and samples.
    paths_us: u32,
    /// Situation assessment (up to the cutoff).
    assess_us: u32,
    /// Ordering, levels and the command policy.
    commands_us: u32,
    /// Every agent's control from the expert.
    controls_us: u32,
}

/// Warns of late steps with where their time went, at most once a second (the others counted).
#[derive(Debug, Default)]
struct LateLog {
    last: Option<Instant>,
    unlogged: u64,
}

/// A session just opened, as its open reply tells it.
struct Opened {
    session: u64,
    max_agents: u32,
    /// "session open", with the map's repairs when there were any.
    message: String,
}

impl LateLog {
    fn late(&mut self, total: Duration, t: &StageTimes, p: &PlannerSplit) {
        if self
            .last
            .is_some_and(|l| l.elapsed() < Duration::from_secs(1))
        {
            self.unlogged += 1;
            return;
        }
        let ms = |us: u32| f64::from(us) / 1e3;
        warn!(
            total_ms = total.as_secs_f64() * 1e3,
            agents = t.batch_agents,
            sessions = t.batch_sessions,
            queue_ms = ms(t.queue_us),
            ingest_ms = ms(t.ingest_us),
            paths_ms = ms(p.paths_us),
            assess_ms = ms(p.assess_us),
            commands_ms = ms(p.commands_us),
            controls_ms = ms(p.controls_us),
            featurize_ms = ms(t.featurize_us),
            motion_ms = ms(t.motion_us),
            late_since_last_warning = self.unlogged,
            "a response went out after the budget"
        );
        self.last = Some(Instant::now());
        self.unlogged = 0;
    }
}

impl Slot {
    /// A just opened session with its buffers sized for `n` agents.
    fn new(session: Session, n: usize) -> Self {
        Self {
            session,
            tracks: situation::Tracks::default(),
            situations: Vec::with_capacity(n),
            commands: vec![Command::none(); n],
            grid: AgentGrid::default(),
            controls: Vec::with_capacity(n),
            refusal: None,
            times: StageTimes::default(),
            planner_split: PlannerSplit::default(),
            unassessed: Vec::with_capacity(n),
        }
    }

    /// This session's part of a feature batch.
    fn view(&self) -> SessionView<'_> {
        SessionView {
            session: &self.session,
            situations: &self.situations,
            commands: &self.commands,
            grid: &self.grid,
        }
    }
}

/// The daemon.
pub struct Server {
    cfg: Config,
    node: Node<Ipc>,
    control: IoxServer<Ipc, [MapElement], ControlHeader, [u8], ControlReplyHeader>,
    step: IoxServer<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>,
    listener: Listener<Ipc>,
    slots: Vec<Slot>,
    next_session: u64,
    planner: Planner,
    policy: Box<dyn CommandPolicy>,
    follow: CarFollowing,
    /// The expert's rollouts for expert-labelled recording.
    rollout: Rollout,
    featurizer: Featurizer,
    worker: Option<MotionWorker>,
    spare: Option<Job>,
    motion_id: [u8; MODEL_ID_LEN],
    policy_id: [u8; MODEL_ID_LEN],
    stats: Stats,
    scratch: situation::Scratch,
    batch_order: Vec<usize>,
    dataset: Option<Dataset>,
    dataset_batch: FeatureBatch,
    shield: Option<CarFollowing>,
    swap: Option<PendingSwap>,
    late_log: LateLog,
    /// Keeps the real-time serving thread clear of the kernel's throttle (`None`: not real
    /// time, or no throttle).
    rt_budget: Option<RtBudget>,
    active: Option<(PathBuf, Option<SystemTime>)>,
    /// Niceness of model threads (see [`crate::priority`]).
    model_nice: i32,
    /// Every session's pending step, and the requests that came while a batch was served.
    queue: StepQueue<StepRequest>,
    /// How long a batch waits for the sessions that step together.
    window: BatchWindow,
    /// What the planner's work after the situations (command policy, controls) costs per agent
    /// lately: reserved before the planner's cutoff.
    post_cost: StageCost,
    /// Whether the model run can end before the deadline (featurizing and a model run per agent
    /// lately).
    model_gate: ModelGate,
    /// `--exit-with-parent`: the process whose end ends hilod.
    parent: Option<Parent>,
}

/// How often the serving thread looks for the model's result, and takes in new requests, while it
/// waits for the model.
const STASH_EVERY: Duration = Duration::from_micros(200);

/// `apply_model` looks at the response deadline every this many rows.
const APPLY_DEADLINE_EVERY: usize = 32;

/// What the planner's work after the situations costs per agent before it was measured, µs.
const POST_PRIOR_US: f64 = 5.0;
/// What featurizing costs per agent before it was measured, µs.
const FEATURIZE_PRIOR_US: f64 = 3.0;
/// What a model run costs per agent before it was measured, µs.
const MODEL_PRIOR_US: f64 = 15.0;

impl Server {
    /// Loads the model (if any), cleans up after dead peers and opens the services.
    pub fn start(cfg: Config) -> Result<Self, ServeError> {
        let parent = cfg.exit_with_parent.map(Parent::watch).transpose()?;
        // Before any thread is started: those started later are normal ones (reset on fork).
        let scheduling = Scheduling::set_up(&cfg);
        let worker = load_motion_worker(&cfg, scheduling.model_nice)?;
        let active = cfg.model.clone().map(|p| {
            let m = modified(&p);
            (p, m)
        });
        let dataset = match &cfg.dataset {
            Some(d) => Some(Dataset::new(d.clone()).map_err(|e| {
                ServeError::Ipc(format!("cannot record under {}: {e}", d.dir.display()))
            })?),
            None => None,
        };
        let ports = Ports::open(&cfg)?;
        let policy: Box<dyn CommandPolicy> = Box::new(RulePolicy);
        let mut motion_id = [0u8; MODEL_ID_LEN];
        write_str(&mut motion_id, worker.as_ref().map_or("expert", |w| w.id()));
        let mut policy_id = [0u8; MODEL_ID_LEN];
        write_str(&mut policy_id, policy.id());
        info!(prefix = %cfg.prefix, budget_ms = cfg.budget.as_secs_f64() * 1e3, "hilod serving");
        Ok(Self {
            stats: Stats::new(cfg.budget),
            shield: cfg.shield.then(CarFollowing::shield),
            window: BatchWindow::new(cfg.batch_window),
            cfg,
            node: ports.node,
            control: ports.control,
            step: ports.step,
            listener: ports.listener,
            slots: Vec::new(),
            next_session: 1,
            planner: Planner::default(),
            policy,
            follow: CarFollowing::default(),
            rollout: Rollout::default(),
            featurizer: Featurizer::default(),
            worker,
            spare: Some(Job::new()),
            motion_id,
            policy_id,
            scratch: situation::Scratch::default(),
            batch_order: Vec::new(),
            dataset,
            dataset_batch: FeatureBatch::default(),
            swap: None,
            late_log: LateLog::default(),
            rt_budget: scheduling.rt_budget,
            active,
            model_nice: scheduling.model_nice,
            queue: StepQueue::default(),
            post_cost: StageCost::new(POST_PRIOR_US),
            model_gate: ModelGate::new(FEATURIZE_PRIOR_US, MODEL_PRIOR_US),
            parent,
        })
    }

    /// Removes what dead processes (a killed bridge) left in shared memory. A parent whose death
    /// ends hilod may still be dying when its signal arrives: its node is cleaned once it has
    /// ended.
    fn clean_up_after_the_dead(&self) {
        if let Some(p) = self.parent {
            p.wait_until_it_has_ended(Duration::from_secs(2));
        }
        let cleaned = self.node.try_cleanup_dead_nodes();
        debug!(?cleaned, "cleaned up dead nodes");
    }

    /// Serves until SIGINT/SIGTERM.
    pub fn run(&mut self) -> Result<(), ServeError> {
        let mut last_housekeeping = Instant::now();
        loop {
            if self.node.wait(Duration::ZERO).is_err() {
                info!("termination requested: shutting down");
                self.clean_up_after_the_dead();
                return Ok(());
            }
            // Sleep until a client notifies (or briefly, for housekeeping).
            let _ = self.listener.timed_wait(|_| {}, Duration::from_millis(5));
            self.serve_control();
            self.receive_steps();
            if !self.queue.is_empty() {
                self.wait_for_the_rest_of_the_batch();
                self.serve_batch();
                self.keep_clear_of_the_rt_throttle();
            }
            if let Some(w) = self.worker.as_mut()
                && let Some(job) = w.collect()
            {
                self.spare = Some(job);
            }
            // Between two steps: a model loaded off the serving path takes over here.
            self.finish_swap();
            if last_housekeeping.elapsed() > Duration::from_secs(1) {
                if let Some(p) = self.parent
                    && !p.alive()
                {
                    info!(
                        "the process that started hilod (pid {}) is gone: shutting down",
                        p.pid()
                    );
                    self.clean_up_after_the_dead();
                    return Ok(());
                }
                self.housekeeping();
                last_housekeeping = Instant::now();
            }
        }
    }

    /// Between two steps: steps the serving thread down to normal scheduling when it has used
    /// most of the real-time runtime the kernel allows per period, and back up when it can
    /// (see [`RtBudget`]).
    fn keep_clear_of_the_rt_throttle(&mut self) {
        let Some(budget) = self.rt_budget.as_mut() else {
            return;
        };
        let Some(change) = budget.observe(Instant::now(), priority::thread_cpu_time()) else {
            return;
        };
        let done = match change {
            RtChange::Demote => priority::make_current_thread_normal()
                .map(|()| {
                    // Best effort: a thread that was granted real time may raise its weight.
                    let _ = priority::set_current_thread_nice(priority::DEMOTED_NICE);
                })
                .map_err(|e| e.to_string()),
            RtChange::Promote => {
                let _ = priority::set_current_thread_nice(0);
                match priority::make_current_thread_realtime(self.cfg.rt_priority) {
                    Serving::Realtime(_) => Ok(()),
                    Serving::Normal => Err("real time not asked for".into()),
                    Serving::Refused(why) => Err(why),
                }
            }
        };
        match done {
            Ok(()) => {
                budget.changed(change);
                if change == RtChange::Demote {
                    if self.stats.counters.rt_demotions == 0 {
                        warn!(
                            "the serving thread was busy most of the last second: normal \
                             scheduling at nice -10 until it is less so (the kernel's real-time \
                             throttle would stop it mid-step); counted as rt_demotions"
                        );
                    }
                    self.stats.counters.rt_demotions += 1;
                }
            }
            Err(e) => warn!("cannot change the serving thread's policy ({change:?}): {e}"),
        }
    }

    fn housekeeping(&mut self) {
        let timeout = self.cfg.session_timeout;
        let before = self.slots.len();
        let queue = &self.queue;
        self.slots.retain(|s| {
            let keep = queue.is_waiting(s.session.id) || s.session.last_seen.elapsed() < timeout;
            if !keep {
                warn!(session = s.session.id, name = %s.session.name, "session timed out: peer gone, resources freed");
                if let Some(d) = self.dataset.as_mut() {
                    d.close(s.session.id);
                }
            }
            keep
        });
        if self.slots.len() != before {
            let _ = self.node.try_cleanup_dead_nodes();
        }
        self.stats.log_if_due();
        self.watch_model();
    }

    /// Serves every session with a pending step in one batch.
    fn serve_batch(&mut self) {
        self.batch_order.clear();
        self.batch_order.extend(
            (0..self.slots.len()).filter(|&k| self.queue.is_waiting(self.slots[k].session.id)),
        );
        let first_arrival = self
            .queue
            .first_arrival()
            .expect("serve_batch is called with at least one pending step: this is a bug");
        let batch_agents: u32 = self
            .batch_order
            .iter()
            .filter_map(|&k| self.queue.get(self.slots[k].session.id))
            .map(|p| p.req.payload().len() as u32)
            .sum();
        let batch_sessions = self.batch_order.len() as u32;
        let deadlines = Deadlines::of_batch(
            first_arrival,
            self.cfg.budget,
            self.cfg.margin,
            self.post_cost.predict(batch_agents as usize),
        );
        let planner_cutoff = deadlines.planner_cutoff;
        self.stats.count_batch(batch_sessions);

        // Ingest, situations, commands and the expert's controls, per session.
        for idx in 0..self.batch_order.len() {
            let k = self.batch_order[idx];
            self.plan_session(k, batch_sessions, batch_agents, planner_cutoff);
        }

        // Motion: one batched model run for every session in the batch, within the deadline.
        self.run_motion(deadlines.model, deadlines.respond_by, batch_agents as usize);

        // Responses.
        for idx in 0..self.batch_order.len() {
            let k = self.batch_order[idx];
            self.respond(k);
        }

        // Record mode, off the response path: this step's scenes with the features they had.
        self.capture_dataset();
    }
}

/// The serving thread's scheduling and what follows from it.
struct Scheduling {
    /// Keeps a real-time serving thread clear of the kernel's throttle.
    rt_budget: Option<RtBudget>,
    /// Niceness of model threads.
    model_nice: i32,
}

impl Scheduling {
    /// Makes the calling thread the real-time serving thread (`--rt-priority`) and locks memory
    /// (`--mlock`), each logged; a refusal leaves normal scheduling and says how to grant it.
    fn set_up(cfg: &Config) -> Self {
        let serving = priority::make_current_thread_realtime(cfg.rt_priority);
        match &serving {
            Serving::Realtime(p) => info!("serving thread: SCHED_FIFO priority {p}"),
            Serving::Normal => info!("serving thread: normal scheduling (--rt-priority 0)"),
            Serving::Refused(why) => warn!(
                "serving thread: SCHED_FIFO refused ({why}); normal scheduling, the model thread \
                 runs at nice {}: grant CAP_SYS_NICE or an rtprio limit for a hard budget on a \
                 busy machine",
                priority::MODEL_NICE_WITHOUT_RT
            ),
        }
        let rt_budget = match (&serving, priority::rt_throttle()) {
            (Serving::Realtime(_), Some((runtime, period))) => {
                info!(
                    runtime_ms = runtime.as_secs_f64() * 1e3,
                    period_ms = period.as_secs_f64() * 1e3,
                    "the kernel throttles real-time threads: the serving thread steps down to \
                     normal scheduling before it reaches the throttle"
                );
                Some(RtBudget::new(runtime, period))
            }
            _ => None,
        };
        if cfg.lock_memory {
            match priority::lock_memory() {
                Ok(()) => info!("memory locked in RAM (mlockall)"),
                Err(e) => warn!(
                    "mlockall refused ({e}): pages evicted under I/O pressure can stall the \
                     serving path; grant CAP_IPC_LOCK or a memlock limit, or pass --no-mlock"
                ),
            }
        }
        Self {
            rt_budget,
            model_nice: serving.model_nice(),
        }
    }
}

/// Loads `--model` (validated and warmed up) onto its own thread; `None` without one: the expert
/// drives.
fn load_motion_worker(cfg: &Config, nice: i32) -> Result<Option<MotionWorker>, ServeError> {
    let Some(path) = &cfg.model else {
        info!("no --model: the rule-based expert drives every controlled vehicle");
        return Ok(None);
    };
    let lib = cfg
        .ort_lib
        .clone()
        .or_else(crate::config::find_ort_lib)
        .ok_or(ServeError::NoRuntime)?;
    let env = init_runtime(&lib)?;
    let settings = OrtSettings {
        intra_threads: cfg.threads,
        spinning: false,
    };
    let model = OnnxMotion::load(env, path, settings)?;
    info!(model = model.id(), variant = ?model.variant(), "motion model loaded and warmed up");
    Ok(Some(MotionWorker::spawn(
        Box::new(model) as Box<dyn MotionModel>,
        nice,
    )))
}

/// hilod's node and the ports of its three services.
struct Ports {
    node: Node<Ipc>,
    control: IoxServer<Ipc, [MapElement], ControlHeader, [u8], ControlReplyHeader>,
    step: IoxServer<Ipc, [AgentState], StepHeader, [AgentControl], StepReplyHeader>,
    listener: Listener<Ipc>,
}

impl Ports {
    /// Creates the node, cleans up after dead peers and opens the services of `--prefix`.
    fn open(cfg: &Config) -> Result<Self, ServeError> {
        let node = service::node("hilod", true).map_err(ipc("node"))?;
        let cleaned = node.try_cleanup_dead_nodes();
        debug!(?cleaned, "cleaned up dead nodes");
        let names = ServiceNames::new(&cfg.prefix);
        let control_svc =
            service::control_service(&node, &names).map_err(ipc("control service"))?;
        let step_svc = service::step_service(&node, &names).map_err(ipc("step service"))?;
        let wake_svc = service::wake_service(&node, &names).map_err(ipc("wake service"))?;
        let control = control_svc
            .server_builder()
            .initial_max_slice_len(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| {
                ServeError::Ipc(format!(
                    "cannot serve prefix `{}` (is another hilod serving it?): {e:?}",
                    cfg.prefix
                ))
            })?;
        let step = step_svc
            .server_builder()
            .initial_max_slice_len(cfg.max_agents as usize)
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(ipc("step server"))?;
        let listener = wake_svc
            .listener_builder()
            .create()
            .map_err(ipc("wake listener"))?;
        Ok(Self {
            node,
            control,
            step,
            listener,
        })
    }
}
