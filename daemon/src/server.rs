//! The serving loop: control requests (open, close, status), step requests batched across the
//! sessions that are waiting, the planner and motion stages, the budget guard with its fallback
//! ladder, and the responses.
//!
//! One thread owns all session state; the motion model runs on its own thread
//! ([`MotionWorker`]) so that a late model never delays a response past the budget.

use crate::config::Config;
use crate::cost::{Gate, ModelGate, RunEnd, StageCost};
use crate::dataset::{Dataset, Label, Perturbed};
use crate::expert::{self, CarFollowing};
use crate::motion::MotionModel;
use crate::motion::mailbox::Mailbox;
use crate::motion::onnx::{ModelError, OnnxMotion, OrtSettings, init_runtime};
use crate::motion::worker::{Job, MotionWorker, Wait};
use crate::parent::{Parent, ParentGone};
use crate::planner::hindsight::FutureState;
use crate::planner::rollout::{self, Rollout};
use crate::planner::rules::RulePolicy;
use crate::planner::situation::{self, Situation};
use crate::planner::{Command, CommandPolicy, Planner};
use crate::priority::{self, RtBudget, RtChange, Serving};
use crate::record;
use crate::scene::featurizer::{FeatureBatch, Featurizer, SessionView};
use crate::scene::map::MapIndex;
use crate::scene::neighbors::AgentGrid;
use crate::scene::session::{Plan, Refusal, Session};
use crate::schema::T_F;
use crate::stats::{Stats, Tally};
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
    pending: Option<(StepRequest, Instant)>,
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
    /// Step requests that arrived while a batch was served, with their arrival.
    incoming: Vec<(StepRequest, Instant)>,
    /// What the planner's work after the situations (command policy, controls) costs per agent
    /// lately: reserved before the planner's cutoff.
    post_cost: StageCost,
    /// Whether the model run can end before the deadline (featurizing and a model run per agent
    /// lately).
    model_gate: ModelGate,
    /// `--exit-with-parent`: the process whose end ends hilod.
    parent: Option<Parent>,
}

/// Acceleration of a controlled agent the planner had no time to assess, m/s²: a firm, not an
/// emergency, brake.
const UNASSESSED_BRAKE: f32 = -2.0;

/// How often the serving thread looks for the model's result, and takes in new requests, while it
/// waits for the model.
const STASH_EVERY: Duration = Duration::from_micros(200);

/// `apply_model` looks at the response deadline every this many rows.
const APPLY_DEADLINE_EVERY: usize = 32;

/// A model being loaded off the serving path, and the request waiting for the outcome (none when
/// the watcher reloads the active file).
struct PendingSwap {
    req: Option<ControlRequest>,
    path: PathBuf,
    /// The loader's outcome, polled between steps without waiting (see [`Mailbox`]).
    loaded: Arc<Mailbox<Result<OnnxMotion, ModelError>>>,
    loader: std::thread::JoinHandle<()>,
}

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

impl Server {
    /// Loads the model (if any), cleans up after dead peers and opens the services.
    pub fn start(cfg: Config) -> Result<Self, ServeError> {
        let parent = cfg.exit_with_parent.map(Parent::watch).transpose()?;
        // Before any thread is started: those started later are normal ones (reset on fork).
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
        let model_nice = serving.model_nice();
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
        let worker = match &cfg.model {
            Some(path) => {
                let lib = cfg
                    .ort_lib
                    .clone()
                    .or_else(crate::config::find_ort_lib)
                    .ok_or(ServeError::NoRuntime)?;
                let env = init_runtime(&lib)?;
                let model = OnnxMotion::load(
                    env,
                    path,
                    OrtSettings {
                        intra_threads: cfg.threads,
                        spinning: false,
                    },
                )?;
                info!(model = model.id(), variant = ?model.variant(), "motion model loaded and warmed up");
                Some(MotionWorker::spawn(
                    Box::new(model) as Box<dyn MotionModel>,
                    model_nice,
                ))
            }
            None => {
                info!("no --model: the rule-based expert drives every controlled vehicle");
                None
            }
        };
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
        let policy: Box<dyn CommandPolicy> = Box::new(RulePolicy);
        let mut motion_id = [0u8; MODEL_ID_LEN];
        write_str(&mut motion_id, worker.as_ref().map_or("expert", |w| w.id()));
        let mut policy_id = [0u8; MODEL_ID_LEN];
        write_str(&mut policy_id, policy.id());
        info!(prefix = %cfg.prefix, budget_ms = cfg.budget.as_secs_f64() * 1e3, "hilod serving");
        Ok(Self {
            stats: Stats::new(cfg.budget),
            shield: cfg.shield.then(CarFollowing::shield),
            cfg,
            node,
            control,
            step,
            listener,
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
            rt_budget,
            active,
            model_nice,
            incoming: Vec::new(),
            post_cost: StageCost::new(5.0),
            model_gate: ModelGate::new(3.0, 15.0),
            parent,
        })
    }

    /// Removes what dead processes (a killed bridge) left in shared memory.
    fn clean_up_after_the_dead(&self) {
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
            if self.slots.iter().any(|s| s.pending.is_some()) {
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

    /// Cross-session batching: sessions that step together (their last step came within the
    /// last 200 ms) are given `--batch-window-ms` after the first request of a step to send
    /// theirs, so that one model run serves them all. The wait counts against the budget of the
    /// request that came first.
    fn wait_for_the_rest_of_the_batch(&mut self) {
        if self.cfg.batch_window.is_zero() || self.slots.len() < 2 {
            return;
        }
        let Some(first) = self
            .slots
            .iter()
            .filter_map(|s| s.pending.as_ref().map(|p| p.1))
            .min()
        else {
            return;
        };
        let until = first + self.cfg.batch_window;
        loop {
            let expected = self.slots.iter().any(|s| {
                s.pending.is_none() && s.session.last_seen.elapsed() < Duration::from_millis(200)
            });
            let now = Instant::now();
            if !expected || now >= until {
                return;
            }
            let _ = self.listener.timed_wait(|_| {}, until - now);
            self.receive_steps();
        }
    }

    fn housekeeping(&mut self) {
        let timeout = self.cfg.session_timeout;
        let before = self.slots.len();
        self.slots.retain(|s| {
            let keep = s.pending.is_some() || s.session.last_seen.elapsed() < timeout;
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

    /// Reloads the active model when its file was replaced (an export writes atomically).
    fn watch_model(&mut self) {
        if self.swap.is_some() {
            return;
        }
        let Some((path, seen)) = &self.active else {
            return;
        };
        let now = modified(path);
        if now.is_some() && now != *seen {
            info!(path = %path.display(), "the active model's file changed: reloading it");
            let path = path.clone();
            self.active = Some((path.clone(), now));
            if let Err(e) = self.begin_swap(path) {
                warn!("reload refused: {e}");
            }
        }
    }

    /// Starts loading `path` on a thread of its own (validation and warm-up included).
    /// The request waiting for the outcome, if any, is attached by the caller.
    fn begin_swap(&mut self, path: PathBuf) -> Result<(), String> {
        if let Some(s) = &self.swap {
            return Err(format!(
                "a swap to {} is in progress; try again when it is done",
                s.path.display()
            ));
        }
        if !path.is_file() {
            return Err(format!("no model file at {}", path.display()));
        }
        let lib = self
            .cfg
            .ort_lib
            .clone()
            .or_else(crate::config::find_ort_lib)
            .ok_or("no ONNX Runtime library (pass --ort-lib or set ORT_DYLIB_PATH)")?;
        let env = init_runtime(&lib).map_err(|e| e.to_string())?;
        let settings = OrtSettings {
            intra_threads: self.cfg.threads,
            spinning: false,
        };
        let loaded = Arc::new(Mailbox::default());
        let theirs = loaded.clone();
        let load_path = path.clone();
        let loader = std::thread::Builder::new()
            .name("hilod-model-load".into())
            .spawn(move || {
                let _ = theirs.put(OnnxMotion::load(env, &load_path, settings));
            })
            .map_err(|e| format!("cannot start the loader thread: {e}"))?;
        info!(path = %path.display(), "loading a model to swap in");
        self.swap = Some(PendingSwap {
            req: None,
            path,
            loaded,
            loader,
        });
        Ok(())
    }

    /// Switches to a model that finished loading, or reports why it cannot serve.
    fn finish_swap(&mut self) {
        let Some(s) = &self.swap else {
            return;
        };
        let outcome = match s.loaded.take() {
            Some(r) => r.map_err(|e| e.to_string()),
            // Finished without a result: it panicked.
            None if s.loader.is_finished() && !s.loaded.is_full() => {
                Err("the loader thread died".to_string())
            }
            None => return,
        };
        let s = self.swap.take().expect("checked above: this is a bug");
        let old = read_str(&self.motion_id);
        match outcome {
            Ok(model) => {
                let worker =
                    MotionWorker::spawn(Box::new(model) as Box<dyn MotionModel>, self.model_nice);
                write_str(&mut self.motion_id, worker.id());
                if let Some(previous) = self.worker.replace(worker) {
                    // Its thread may still be finishing a late run: let it end off this thread.
                    std::thread::spawn(move || drop(previous));
                }
                if self.spare.is_none() {
                    self.spare = Some(Job::new());
                }
                self.stats.counters.swaps += 1;
                self.active = Some((s.path.clone(), modified(&s.path)));
                let new = read_str(&self.motion_id);
                info!(model = %new, previous = %old, "swapped the motion model");
                if let Some(req) = s.req {
                    let msg = format!("swapped to {new} (was {old})");
                    self.reply_control(req, |r| write_str(&mut r.message, &msg));
                }
            }
            Err(msg) => {
                self.stats.counters.swaps_refused += 1;
                warn!(path = %s.path.display(), "model refused, {old} keeps serving: {msg}");
                if let Some(req) = s.req {
                    let msg = format!("refused, {old} keeps serving: {msg}");
                    self.reply_control(req, |r| {
                        r.status = Status::Error as u32;
                        r.error = ErrorCode::BadModel as u32;
                        write_str(&mut r.message, &msg);
                    });
                }
            }
        }
    }

    fn reply_control(&self, req: ControlRequest, fill: impl FnOnce(&mut ControlReplyHeader)) {
        let mut h = ControlReplyHeader {
            sessions: self.slots.len() as u32,
            budget_us: self.cfg.budget.as_micros() as u32,
            motion_model: self.motion_id,
            policy_model: self.policy_id,
            ..ControlReplyHeader::default()
        };
        fill(&mut h);
        match req.loan_slice_uninit(0) {
            Ok(mut r) => {
                *r.user_header_mut() = h;
                let r = r.write_from_fn(|_| 0u8);
                if let Err(e) = r.send() {
                    warn!("control reply not delivered: {e:?}");
                }
            }
            Err(e) => warn!("cannot loan a control reply: {e:?}"),
        }
    }

    fn serve_control(&mut self) {
        loop {
            let req = match self.control.receive() {
                Ok(Some(r)) => r,
                Ok(None) => return,
                Err(e) => {
                    warn!("control receive failed: {e:?}");
                    return;
                }
            };
            let h = *req.user_header();
            let refuse = |h: &mut ControlReplyHeader, code: ErrorCode, msg: &str| {
                h.status = Status::Error as u32;
                h.error = code as u32;
                write_str(&mut h.message, msg);
            };
            if h.layout_version != LAYOUT_VERSION {
                let msg = format!(
                    "layout version {} does not match the daemon's {LAYOUT_VERSION}",
                    h.layout_version
                );
                warn!("{msg}");
                self.reply_control(req, |r| refuse(r, ErrorCode::WrongVersion, &msg));
                continue;
            }
            match ControlKind::from_u32(h.kind) {
                Some(ControlKind::Open) => {
                    let result = self.open_session(&h, req.payload());
                    match result {
                        Ok(opened) => self.reply_control(req, |r| {
                            r.session = opened.session;
                            r.max_agents = opened.max_agents;
                            r.sessions += 1;
                            write_str(&mut r.message, &opened.message);
                        }),
                        Err((code, msg)) => {
                            warn!(name = %read_str(&h.name), "session refused: {msg}");
                            self.reply_control(req, |r| refuse(r, code, &msg));
                        }
                    }
                }
                Some(ControlKind::Close) => {
                    let before = self.slots.len();
                    self.slots.retain(|s| s.session.id != h.session);
                    if let Some(d) = self.dataset.as_mut() {
                        d.close(h.session);
                    }
                    if self.slots.len() < before {
                        info!(session = h.session, "session closed");
                        self.reply_control(req, |r| write_str(&mut r.message, "session closed"));
                    } else {
                        let msg = format!("session {} is not open", h.session);
                        self.reply_control(req, |r| refuse(r, ErrorCode::UnknownSession, &msg));
                    }
                }
                Some(ControlKind::Status) => {
                    let counters = self.stats.counters(self.slots.len());
                    let msg = format!(
                        "model={} late={} fallback={:.4}",
                        read_str(&self.motion_id),
                        counters.late,
                        counters.fallback_fraction()
                    );
                    self.reply_control(req, |r| {
                        r.counters = counters;
                        write_str(&mut r.message, &msg);
                    });
                }
                Some(ControlKind::Swap) => {
                    let name = read_str(&h.name);
                    let path = if name.contains('/') {
                        PathBuf::from(&name)
                    } else {
                        self.cfg.model_dir.join(&name)
                    };
                    if name.is_empty() {
                        self.stats.counters.swaps_refused += 1;
                        let msg = "header field `name` is empty: name the model to swap in";
                        self.reply_control(req, |r| refuse(r, ErrorCode::BadModel, msg));
                    } else if let Err(msg) = self.begin_swap(path) {
                        self.stats.counters.swaps_refused += 1;
                        self.reply_control(req, |r| refuse(r, ErrorCode::BadModel, &msg));
                    } else if let Some(s) = self.swap.as_mut() {
                        s.req = Some(req);
                    }
                }
                None => {
                    let msg = format!("header field `kind` = {} is not a control request", h.kind);
                    self.reply_control(req, |r| refuse(r, ErrorCode::BadHeader, &msg));
                }
            }
        }
    }

    /// Opens a session: validates the configuration, builds the map (repairing degenerate lanes,
    /// each logged) and allocates the session's state.
    fn open_session(
        &mut self,
        h: &ControlHeader,
        map: &[MapElement],
    ) -> Result<Opened, (ErrorCode, String)> {
        let c = h.config;
        if self.slots.len() >= self.cfg.max_sessions {
            return Err((
                ErrorCode::NoCapacity,
                format!("{} sessions already open", self.slots.len()),
            ));
        }
        if c.max_agents == 0 || c.max_agents > self.cfg.max_agents {
            return Err((
                ErrorCode::BadHeader,
                format!(
                    "config field `max_agents` = {} is not in 1..={}",
                    c.max_agents, self.cfg.max_agents
                ),
            ));
        }
        if c.signal_slots as usize > MAX_SIGNAL_SLOTS {
            return Err((
                ErrorCode::BadHeader,
                format!(
                    "config field `signal_slots` = {} exceeds {MAX_SIGNAL_SLOTS}",
                    c.signal_slots
                ),
            ));
        }
        if !(c.dt.is_finite() && (c.dt - crate::schema::DT).abs() < 1e-4) {
            return Err((
                ErrorCode::BadHeader,
                format!(
                    "config field `dt` = {} s; the models are trained for {} s steps",
                    c.dt,
                    crate::schema::DT
                ),
            ));
        }
        for (field, v) in [("origin_x", c.origin_x), ("origin_y", c.origin_y)] {
            if !(v.is_finite() && v.abs() < 1e9) {
                return Err((
                    ErrorCode::BadHeader,
                    format!("config field `{field}` = {v} is not a world coordinate in metres"),
                ));
            }
        }
        let index =
            MapIndex::build(map, c.signal_slots).map_err(|e| (ErrorCode::BadMap, e.to_string()))?;
        let id = self.next_session;
        self.next_session += 1;
        let name = read_str(&h.name);
        for r in &index.repairs {
            warn!(session = id, %name, "map: {r}");
        }
        let message = match index.repairs.as_slice() {
            [] => "session open".to_string(),
            repairs => format!(
                "session open; {} degenerate lane(s) kept as short segments: {}",
                repairs.len(),
                repairs
                    .iter()
                    .map(|r| format!("{} ({:.2} m)", r.lane, r.length))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        info!(
            session = id,
            %name,
            lanes = index.len(),
            max_agents = c.max_agents,
            origin_x = c.origin_x,
            origin_y = c.origin_y,
            "session open"
        );
        let n = c.max_agents as usize;
        self.slots.push(Slot {
            session: Session::new(id, name, index, n, c.signal_slots as usize, c.dt),
            tracks: situation::Tracks::default(),
            situations: Vec::with_capacity(n),
            commands: vec![Command::none(); n],
            grid: AgentGrid::default(),
            controls: Vec::with_capacity(n),
            pending: None,
            refusal: None,
            times: StageTimes::default(),
            planner_split: PlannerSplit::default(),
            unassessed: Vec::with_capacity(n),
        });
        Ok(Opened {
            session: id,
            max_agents: c.max_agents,
            message,
        })
    }

    fn refuse_step(&self, req: StepRequest, code: ErrorCode, message: &str, arrival: Instant) {
        let h = req.user_header();
        let n = req.payload().len();
        let mut r = StepReplyHeader {
            status: Status::Error as u32,
            session: h.session,
            step: h.step,
            error: code as u32,
            errors: n as u32,
            motion_model: self.motion_id,
            policy_model: self.policy_id,
            ..StepReplyHeader::default()
        };
        write_str(&mut r.message, message);
        debug!(
            session = h.session,
            step = h.step,
            "step refused: {message}"
        );
        // A reply too large for the response pool carries no agents; the header says why.
        let n = if n <= self.cfg.max_agents as usize {
            n
        } else {
            0
        };
        match req.loan_slice_uninit(n) {
            Ok(mut resp) => {
                r.times.total_us = arrival.elapsed().as_micros() as u32;
                *resp.user_header_mut() = r;
                let ids: Vec<u64> = req.payload().iter().take(n).map(|a| a.id).collect();
                let resp = resp.write_from_fn(|i| AgentControl {
                    id: ids[i],
                    error: code as u32,
                    ..AgentControl::default()
                });
                if let Err(e) = resp.send() {
                    warn!("error reply not delivered: {e:?}");
                }
            }
            Err(e) => warn!("cannot loan an error reply: {e:?}"),
        }
    }

    fn receive_steps(&mut self) {
        // Requests that came while a batch was being served, stamped when they came.
        let mut stashed = std::mem::take(&mut self.incoming);
        for (req, arrival) in stashed.drain(..) {
            self.accept_step(req, arrival);
        }
        self.incoming = stashed;
        loop {
            match self.step.receive() {
                Ok(Some(req)) => self.accept_step(req, Instant::now()),
                Ok(None) => return,
                Err(e) => {
                    warn!("step receive failed: {e:?}");
                    return;
                }
            }
        }
    }

    /// Checks a step request's header and makes it its session's pending step.
    fn accept_step(&mut self, req: StepRequest, arrival: Instant) {
        let h = *req.user_header();
        if h.layout_version != LAYOUT_VERSION {
            let msg = format!(
                "header field `layout_version` = {} does not match the daemon's {LAYOUT_VERSION}",
                h.layout_version
            );
            self.refuse_step(req, ErrorCode::WrongVersion, &msg, arrival);
            self.stats.counters.refused += 1;
            return;
        }
        let Some(k) = self.slots.iter().position(|s| s.session.id == h.session) else {
            let msg = format!(
                "header field `session` = {} is not an open session",
                h.session
            );
            self.refuse_step(req, ErrorCode::UnknownSession, &msg, arrival);
            self.stats.counters.refused += 1;
            return;
        };
        if let Err(r) = self.slots[k].session.check_header(&h, req.payload().len()) {
            self.refuse_step(req, r.code, &r.message, arrival);
            self.stats.counters.refused += 1;
            return;
        }
        if let Some((old, old_arrival)) = self.slots[k].pending.take() {
            // A client sent a new step before this one was served: the newer one wins.
            self.refuse_step(
                old,
                ErrorCode::OutOfOrderStep,
                "superseded by a newer step of the session",
                old_arrival,
            );
        }
        self.slots[k].pending = Some((req, arrival));
    }

    /// Serves every session with a pending step in one batch.
    fn serve_batch(&mut self) {
        self.batch_order.clear();
        self.batch_order
            .extend((0..self.slots.len()).filter(|&k| self.slots[k].pending.is_some()));
        let first_arrival = self
            .batch_order
            .iter()
            .filter_map(|&k| self.slots[k].pending.as_ref().map(|p| p.1))
            .min()
            .expect("serve_batch is called with at least one pending step: this is a bug");
        let model_deadline = first_arrival + self.cfg.budget.saturating_sub(self.cfg.margin);
        // The responses must go out by then: taking the model's output stops there.
        let respond_by = first_arrival + self.cfg.budget.saturating_sub(self.cfg.margin / 4);
        let batch_agents: u32 = self
            .batch_order
            .iter()
            .filter_map(|&k| {
                self.slots[k]
                    .pending
                    .as_ref()
                    .map(|p| p.0.payload().len() as u32)
            })
            .sum();
        let batch_sessions = self.batch_order.len() as u32;
        // Past this, the planner stops assessing situations: the agents it has not reached brake
        // (the last rung of the ladder), so that even a scene too large for the budget is
        // answered on time. It keeps one more margin, and the time the rest of the planner (the
        // command policy, every agent's control) took per agent lately, with room to spare.
        let reserve = self.cfg.margin + self.post_cost.predict(batch_agents as usize).mul_f64(1.5);
        let planner_cutoff = model_deadline.checked_sub(reserve).unwrap_or(first_arrival);
        self.stats.record_batch(batch_sessions);

        // Ingest, situations, commands and the expert's controls, per session.
        for &k in &self.batch_order {
            let slot = &mut self.slots[k];
            let (req, arrival) = slot
                .pending
                .as_ref()
                .expect("pending checked above: this is a bug");
            let t0 = Instant::now();
            slot.times = StageTimes {
                queue_us: t0.duration_since(*arrival).as_micros() as u32,
                batch_sessions,
                batch_agents,
                ..StageTimes::default()
            };
            slot.refusal = slot.session.ingest(req.user_header(), req.payload(), t0);
            let t1 = Instant::now();
            slot.times.ingest_us = t1.duration_since(t0).as_micros() as u32;
            if let Some(d) = self.dataset.as_mut() {
                d.observe(&slot.session);
            }

            let sess = &slot.session;
            slot.grid.rebuild(sess.agents.iter().map(|a| {
                (a.error == ErrorCode::None).then(|| nalgebra::Vector2::new(a.state.x, a.state.y))
            }));
            // Under a learned driver, connections give way at their stop lines, as the driver
            // was taught.
            slot.tracks.build(
                &sess.map,
                &sess.agents,
                &sess.signals,
                self.worker.is_none(),
            );
            let t_paths = Instant::now();
            let n = sess.agents.len();
            slot.situations.clear();
            slot.situations.resize(n, Situation::none());
            slot.unassessed.clear();
            slot.unassessed.resize(n, false);
            let scene = situation::Scene {
                map: &sess.map,
                agents: &sess.agents,
                tracks: &slot.tracks,
                grid: &slot.grid,
                signals: &sess.signals,
                wait_until_left: self.worker.is_some(),
            };
            // Each step starts at another agent, so that when the budget cuts the pass short it
            // is not always the same agents that go unassessed.
            let start = if n == 0 {
                0
            } else {
                (sess.step as usize).wrapping_mul(7919) % n
            };
            let mut out_of_time = false;
            for (m, i) in (start..n).chain(0..start).enumerate() {
                if m % 32 == 0 && !out_of_time && Instant::now() >= planner_cutoff {
                    out_of_time = true;
                }
                let a = &sess.agents[i];
                // Context agents need only their path (for the features); leaders, stop lines
                // and crossings are assessed for the agents hilo drives.
                slot.situations[i] = if a.error != ErrorCode::None {
                    Situation::none()
                } else if a.controlled && !out_of_time {
                    situation::assess(&scene, i, &mut self.scratch)
                } else {
                    slot.unassessed[i] = a.controlled;
                    Situation::on_path(
                        slot.tracks.paths[i],
                        sess.map.lane(a.state.lane).speed_limit,
                    )
                };
            }
            let cut = slot.unassessed.iter().filter(|&&u| u).count() as u64;
            self.stats.counters.unassessed += cut;
            let t_post = Instant::now();
            let us = |a: Instant, b: Instant| b.duration_since(a).as_micros() as u32;
            slot.commands.resize(sess.agents.len(), Command::none());
            if let Err(e) = self.planner.plan(
                &sess.map,
                &sess.agents,
                &slot.situations,
                &slot.grid,
                self.policy.as_mut(),
                &mut slot.commands,
            ) {
                warn!(
                    session = sess.id,
                    "command policy failed, the expert plans alone: {e}"
                );
            }
            let t_commands = Instant::now();
            slot.controls.clear();
            for (i, a) in sess.agents.iter().enumerate() {
                let cmd = &slot.commands[i];
                let mut c = AgentControl {
                    id: a.state.id,
                    maneuver: cmd.maneuver as u32,
                    target_speed: cmd.target_speed,
                    error: a.error as u32,
                    ..AgentControl::default()
                };
                if a.error == ErrorCode::None && a.controlled {
                    let (acc, steer) = expert::control(
                        &sess.map,
                        &a.state,
                        &slot.situations[i],
                        cmd,
                        &self.follow,
                    );
                    // Unassessed: it steers along its path and brakes, leader or not.
                    c.accel = if slot.unassessed[i] {
                        acc.min(UNASSESSED_BRAKE)
                    } else {
                        acc
                    };
                    c.steer = steer;
                    c.source = Source::Expert as u32;
                }
                slot.controls.push(c);
            }
            slot.times.planner_us = t1.elapsed().as_micros() as u32;
            slot.planner_split = PlannerSplit {
                paths_us: us(t1, t_paths),
                assess_us: us(t_paths, t_post),
                commands_us: us(t_post, t_commands),
                controls_us: us(t_commands, Instant::now()),
            };
            self.post_cost
                .observe(t_post.elapsed().as_secs_f64() * 1e6, n);
        }

        // Motion: one batched model run for every session in the batch, within the deadline.
        self.run_motion(model_deadline, respond_by, batch_agents as usize);

        // Responses.
        for idx in 0..self.batch_order.len() {
            let k = self.batch_order[idx];
            self.respond(k);
        }

        // Record mode, off the response path: this step's scenes with the features they had.
        self.capture_dataset();
    }

    /// Record mode: featurizes the sessions of this batch whose step is recorded and keeps them.
    fn capture_dataset(&mut self) {
        let Some(dataset) = self.dataset.as_mut() else {
            return;
        };
        let recorded: Vec<usize> = self
            .batch_order
            .iter()
            .copied()
            .filter(|&k| dataset.wants(&self.slots[k].session))
            .collect();
        if recorded.is_empty() {
            return;
        }
        // Perturbed scenes are featurized with their agents displaced, then restored.
        let perturbed: Vec<Perturbed> = recorded
            .iter()
            .map(|&k| {
                let session = &mut self.slots[k].session;
                if dataset.perturbs(session) {
                    Perturbed::apply(session)
                } else {
                    Perturbed::default()
                }
            })
            .collect();
        // Expert labels: the rollout from the state as featurized (displaced, when perturbed).
        let expert: Vec<Vec<[Option<FutureState>; T_F]>> = recorded
            .iter()
            .map(|&k| {
                let mut out = Vec::new();
                if dataset.label() == Label::Expert {
                    let slot = &self.slots[k];
                    let from = rollout::Start {
                        map: &slot.session.map,
                        agents: &slot.session.agents,
                        signals: &slot.session.signals,
                        commands: &slot.commands,
                        // The expert's own driving, wait points inside junctions included,
                        // whoever drives: labels under the stop-line rule a learned driver is
                        // served with measured worse (docs/cotraining.md).
                        wait_points: true,
                    };
                    self.rollout
                        .run(&from, &self.follow, slot.session.dt, &mut out);
                }
                out
            })
            .collect();
        let views: Vec<SessionView<'_>> = recorded.iter().map(|&k| self.slots[k].view()).collect();
        self.featurizer.build(&views, &mut self.dataset_batch);
        for (v, rows) in self.dataset_batch.session_rows() {
            let slot = &self.slots[recorded[v]];
            dataset.capture(
                &slot.session,
                &slot.tracks.paths,
                &perturbed[v].offsets,
                (dataset.label() == Label::Expert).then_some(expert[v].as_slice()),
                &self.dataset_batch,
                rows,
            );
        }
        for (p, &k) in perturbed.into_iter().zip(&recorded) {
            p.restore(&mut self.slots[k].session);
        }
    }

    fn run_motion(&mut self, deadline: Instant, respond_by: Instant, agents: usize) {
        let Some(worker) = self.worker.as_mut() else {
            return;
        };
        let t0 = Instant::now();
        let order = &self.batch_order;
        let Some(mut job) = self.spare.take() else {
            // The last run is still in flight (late): shifted plans and the expert answer.
            self.fallback_shifted();
            return;
        };
        // A run that cannot end before the deadline is not started (`ModelGate`).
        let gate = self
            .model_gate
            .decide(agents, deadline.saturating_duration_since(t0));
        if gate == Gate::Skip {
            self.stats.counters.model_skipped += 1;
            self.spare = Some(job);
            self.fallback_shifted();
            return;
        }
        let whole = {
            let views: Vec<SessionView<'_>> = order.iter().map(|&k| self.slots[k].view()).collect();
            self.featurizer
                .build_until(&views, &mut job.batch, Some(deadline))
        };
        let featurize_us = t0.elapsed().as_micros() as u32;
        for &k in order {
            self.slots[k].times.featurize_us = featurize_us;
        }
        if !whole {
            // The deadline came first (a starved CPU): no run on a part-built batch.
            self.stats.counters.featurize_cut += 1;
            self.spare = Some(job);
            self.fallback_shifted();
            return;
        }
        self.model_gate
            .featurized(featurize_us as f64, job.batch.rows);
        if job.batch.rows == 0 || Instant::now() >= deadline {
            self.spare = Some(job);
            self.fallback_shifted();
            return;
        }
        let t1 = Instant::now();
        let rows = job.batch.rows;
        if let Err(job) = worker.submit(job) {
            self.spare = Some(job);
            self.fallback_shifted();
            return;
        }
        let (step, incoming) = (&self.step, &mut self.incoming);
        let outcome = worker.wait_until_with(deadline, STASH_EVERY, || {
            while let Ok(Some(req)) = step.receive() {
                incoming.push((req, Instant::now()));
            }
        });
        let motion_us = t1.elapsed().as_micros() as u32;
        for &k in order {
            self.slots[k].times.motion_us = motion_us;
        }
        // A late run counts as at least the time it was given.
        let end = match &outcome {
            Wait::Done(job) => Some(RunEnd::Done(job.elapsed.as_secs_f64() * 1e6)),
            Wait::Late => Some(RunEnd::Late(motion_us as f64)),
            Wait::Idle => None,
        };
        if let Some(end) = end {
            self.model_gate.ran(gate, end, featurize_us as f64, rows);
        }
        match outcome {
            Wait::Done(job) => {
                if let Err(e) = &job.result {
                    warn!("model run failed, falling back: {e}");
                    self.spare = Some(job);
                    self.fallback_shifted();
                    return;
                }
                self.apply_model(&job, respond_by);
                self.spare = Some(job);
            }
            Wait::Late => {
                self.stats.counters.model_late += 1;
                self.fallback_shifted();
            }
            Wait::Idle => self.fallback_shifted(),
        }
    }

    /// Takes the model's rollouts: U[t] is applied, the whole rollout kept for the shifted rung.
    fn apply_model(&mut self, job: &Job, respond_by: Instant) {
        let per = T_F * 2;
        let batch = &job.batch;
        for (row, &(v, i)) in batch.owner.iter().enumerate() {
            // Past this the responses must go out: the agents not reached keep the expert's
            // control (a CPU slowed enough to get here has no time for their shields).
            if row.is_multiple_of(APPLY_DEADLINE_EVERY) && Instant::now() >= respond_by {
                self.stats.counters.apply_cut += 1;
                break;
            }
            let k = self.batch_order[v as usize];
            let slot = &mut self.slots[k];
            let agent = slot.session.agents[i as usize];
            if !agent.controlled || slot.unassessed[i as usize] {
                continue; // unassessed agents keep braking: no shield could check the model
            }
            let r = &job.out[row * per..(row + 1) * per];
            if r.iter().any(|x| !x.is_finite()) {
                continue; // keep the expert's answer for this agent
            }
            let mut controls = [[0.0f32; 2]; T_F];
            for t in 0..T_F {
                controls[t] = [r[2 * t], r[2 * t + 1]];
            }
            let (mut acc, steer) =
                hilo_wire::kinematics::clamp_control(controls[0][0], controls[0][1]);
            let mut source = Source::Model;
            if let Some(shield) = &self.shield
                && let Some(cap) = expert::shield(
                    &slot.session.map,
                    &agent.state,
                    &slot.situations[i as usize],
                    shield,
                )
                && cap < acc
            {
                acc = cap;
                source = Source::Shielded;
            }
            let c = &mut slot.controls[i as usize];
            c.accel = acc;
            c.steer = steer;
            c.source = source as u32;
            let step = slot.session.step;
            slot.session
                .set_plan(agent.slot, Some(Plan { step, controls }));
        }
        if self.cfg.record_inputs.is_some() {
            self.record(job);
        }
    }

    /// The second rung: the previous rollout shifted by the steps since it was made.
    fn fallback_shifted(&mut self) {
        for &k in &self.batch_order {
            let slot = &mut self.slots[k];
            let step = slot.session.step;
            for (i, a) in slot.session.agents.iter().enumerate() {
                if !a.controlled || a.error != ErrorCode::None || slot.unassessed[i] {
                    continue;
                }
                if let Some(plan) = slot.session.plan(a.slot) {
                    let age = step.saturating_sub(plan.step) as usize;
                    if (1..T_F).contains(&age) {
                        let c = &mut slot.controls[i];
                        c.accel = plan.controls[age][0];
                        c.steer = plan.controls[age][1];
                        c.source = Source::Shifted as u32;
                    }
                }
            }
        }
    }

    fn record(&self, job: &Job) {
        let Some(dir) = &self.cfg.record_inputs else {
            return;
        };
        for (v, rows) in job.batch.session_rows() {
            let slot = &self.slots[self.batch_order[v]];
            let every = self.cfg.record_every;
            if slot.session.record || (every > 0 && slot.session.step.is_multiple_of(every)) {
                let d = dir.join(format!("step_{}_{}", slot.session.id, slot.session.step));
                if let Err(e) = record::write_session_rows(&d, &job.batch, rows, Some(&job.out)) {
                    warn!("recording to {} failed: {e}", d.display());
                }
            }
        }
    }

    fn respond(&mut self, k: usize) {
        let slot = &mut self.slots[k];
        let Some((req, arrival)) = slot.pending.take() else {
            return;
        };
        let mut tally = Tally::default();
        for (c, a) in slot.controls.iter().zip(&slot.session.agents) {
            if a.error != ErrorCode::None {
                tally.errors += 1;
            } else if a.controlled {
                match Source::from_u32(c.source) {
                    Some(Source::Model) => tally.model += 1,
                    Some(Source::Shielded) => {
                        tally.model += 1;
                        tally.shielded += 1;
                    }
                    Some(Source::Shifted) => tally.shifted += 1,
                    Some(Source::Expert) => tally.expert += 1,
                    _ => {}
                }
            }
        }
        let mut h = StepReplyHeader {
            status: Status::Ok as u32,
            session: slot.session.id,
            step: slot.session.step,
            from_model: tally.model,
            from_shifted: tally.shifted,
            from_expert: tally.expert,
            errors: tally.errors,
            times: slot.times,
            motion_model: self.motion_id,
            policy_model: self.policy_id,
            ..StepReplyHeader::default()
        };
        if let Some(r) = &slot.refusal {
            h.status = Status::Partial as u32;
            h.error = r.code as u32;
            h.error_agent = r.agent;
            write_str(&mut h.message, &r.message);
        }
        let n = slot.controls.len();
        match req.loan_slice_uninit(n) {
            Ok(mut resp) => {
                let controls = &slot.controls;
                let total = arrival.elapsed();
                h.times.total_us = total.as_micros() as u32;
                *resp.user_header_mut() = h;
                let resp = resp.write_from_fn(|i| controls[i]);
                if let Err(e) = resp.send() {
                    warn!(
                        session = slot.session.id,
                        "response not delivered (peer gone?): {e:?}"
                    );
                }
                let sent = arrival.elapsed();
                self.stats.record_step(sent, &tally, self.worker.is_some());
                if sent > self.cfg.budget {
                    self.late_log.late(sent, &slot.times, &slot.planner_split);
                }
            }
            Err(e) => warn!(session = slot.session.id, "cannot loan a response: {e:?}"),
        }
    }
}
