//! One benchmark run: a fresh `hilod`, S sessions of N synthetic agents each, stepped in lockstep
//! (one thread per session, a barrier per step, as S simulators stepping together), every reply
//! timed by the client and by the daemon's own stage times.

use crate::scene::SyntheticScene;
use anyhow::{Context, Result, bail};
use hilo_bridge::map::{LaneRaw, RoadMap};
use hilo_bridge::spawn::{DaemonProcess, SpawnConfig};
use hilo_bridge::summary::Percentiles;
use hilo_daemon::priority::{Serving, make_current_thread_realtime};
use hilo_wire::client::{Client, ClientConfig};
use hilo_wire::types::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

/// How long a client waits past the budget before it counts a reply as missing.
const MISSING_AFTER: Duration = Duration::from_millis(200);

/// What to run.
#[derive(Debug, Clone)]
pub struct RunSpec {
    /// Agents per session.
    pub agents: usize,
    /// Sessions stepping at once.
    pub sessions: usize,
    /// Timed steps (after the warm-up).
    pub steps: usize,
    /// Untimed steps first (history fills, ORT settles).
    pub warmup: usize,
    /// Motion model (none: the rule-based expert drives).
    pub model: Option<PathBuf>,
    /// Threads that spin beside the run at normal priority (a starved CPU).
    pub load_threads: usize,
    /// A label for the JSON (e.g. "shipped", "slow").
    pub label: String,
    /// SCHED_FIFO priority of the session threads (0: normal), so that a starved CPU delays the
    /// daemon's answers and not the client's reading of them.
    pub client_rt_priority: i32,
    /// Models to swap to during the run (`hiloctl swap` over the control service), evenly spaced
    /// over the timed steps, sent by the first session between two of its steps.
    pub swaps: Vec<PathBuf>,
}

/// One swap during a run, as the daemon answered it.
#[derive(Debug, Clone, Serialize)]
pub struct SwapOutcome {
    /// The model asked for.
    pub model: String,
    /// Step the request was sent after.
    pub sent_after_step: u64,
    /// Step whose reply header first named the new model (none if refused or never).
    pub serving_from_step: Option<u64>,
    /// The daemon's answer: "ok: …" or the refusal.
    pub reply: String,
}

/// How to start the daemon.
#[derive(Debug, Clone)]
pub struct DaemonSpec {
    /// The hilod binary.
    pub hilod: PathBuf,
    /// Budget, ms.
    pub budget_ms: u64,
    /// Folder for the daemon's logs.
    pub log_dir: PathBuf,
    /// More hilod arguments.
    pub extra_args: Vec<String>,
}

/// p50/p99/p99.9/max of one series, ms.
pub type Millis = Percentiles;

/// The figures of one run (the `runs` entries of the JSON).
#[derive(Debug, Clone, Serialize)]
pub struct RunResult {
    /// Label of the run.
    pub label: String,
    /// Map / scenario the scene is on.
    pub scenario: String,
    /// Motion model id the daemon reported.
    pub model: String,
    /// Agents per session.
    pub agents: usize,
    /// Sessions at once.
    pub sessions: usize,
    /// Timed steps per session.
    pub steps: usize,
    /// Spinning threads beside the run.
    pub load_threads: usize,
    /// SCHED_FIFO priority the session threads got (0: normal scheduling).
    pub client_rt_priority: i32,
    /// The daemon's step: request received to response sent (its own clock), ms.
    pub step_ms: Millis,
    /// The client's round trip: request written to reply read, ms.
    pub round_trip_ms: Millis,
    /// Replies later than budget + 1 ms at the client, or missing.
    pub late_responses: u64,
    /// Replies that never came (counted in `late_responses` too).
    pub missing_responses: u64,
    /// Budget, ms.
    pub budget_ms: u64,
    /// Share of agent-steps not answered by this step's model output (shifted plan or expert).
    pub fallback_fraction: f64,
    /// Agent-steps by source.
    pub sources: BTreeMap<String, u64>,
    /// Median per stage, ms: request write, wake-up (round trip minus the daemon's step, minus
    /// writing and reading), the daemon's queue/ingest/featurize/planner/motion, response read.
    pub stages_ms: BTreeMap<String, f64>,
    /// Steps the daemon batched more than one session into.
    pub multi_session_batches: u64,
    /// The daemon's stage times of its slowest step, ms (where an overrun came from).
    pub slowest_step_ms: BTreeMap<String, f64>,
    /// Model swaps during the run.
    pub swaps: Vec<SwapOutcome>,
    /// Distinct model ids the reply headers named over the run.
    pub models_seen: Vec<String>,
    /// Time the host took from this machine's vCPUs over the run (all vCPUs together, 10 ms
    /// ticks: `/proc/stat`'s steal); absent where the kernel does not tell.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steal_ms: Option<f64>,
    /// The late replies (the first [`LATE_STEPS_KEPT`]): which step, how long, and how much
    /// the host stole from the vCPUs meanwhile.
    pub late_steps: Vec<LateStep>,
}

/// Late replies kept per run in [`RunResult::late_steps`].
pub const LATE_STEPS_KEPT: usize = 100;

/// One late reply.
#[derive(Debug, Clone, Serialize)]
pub struct LateStep {
    /// Session (0-based).
    pub session: usize,
    /// Step of that session (warm-up included).
    pub step: u64,
    /// The daemon's step, ms (request received to response sent); absent for a missing reply.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub daemon_ms: Option<f64>,
    /// The client's round trip, ms.
    pub round_trip_ms: f64,
    /// Steal over the machine's vCPUs from the request to the reply (10 ms ticks), ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steal_ms: Option<f64>,
}

/// Per-session samples, merged after the run.
#[derive(Debug, Default)]
struct Samples {
    step: Vec<f64>,
    rtt: Vec<f64>,
    write: Vec<f64>,
    read: Vec<f64>,
    wake: Vec<f64>,
    queue: Vec<f64>,
    ingest: Vec<f64>,
    featurize: Vec<f64>,
    planner: Vec<f64>,
    motion: Vec<f64>,
    late: u64,
    missing: u64,
    model: u64,
    shifted: u64,
    expert: u64,
    shielded: u64,
    none: u64,
    multi: u64,
    model_id: String,
    client_rt: i32,
    slowest: Option<StageTimes>,
    swaps: Vec<SwapOutcome>,
    models_seen: Vec<String>,
    late_steps: Vec<LateStep>,
}

impl Samples {
    fn merge(&mut self, o: Samples) {
        for (a, b) in [
            (&mut self.step, o.step),
            (&mut self.rtt, o.rtt),
            (&mut self.write, o.write),
            (&mut self.read, o.read),
            (&mut self.wake, o.wake),
            (&mut self.queue, o.queue),
            (&mut self.ingest, o.ingest),
            (&mut self.featurize, o.featurize),
            (&mut self.planner, o.planner),
            (&mut self.motion, o.motion),
        ] {
            a.extend(b);
        }
        self.late += o.late;
        self.missing += o.missing;
        self.model += o.model;
        self.shifted += o.shifted;
        self.expert += o.expert;
        self.shielded += o.shielded;
        self.none += o.none;
        self.multi += o.multi;
        if self.model_id.is_empty() {
            self.model_id = o.model_id;
        }
        self.client_rt = self.client_rt.max(o.client_rt);
        self.swaps.extend(o.swaps);
        self.late_steps.extend(o.late_steps);
        for m in o.models_seen {
            if !self.models_seen.contains(&m) {
                self.models_seen.push(m);
            }
        }
        if let Some(t) = o.slowest
            && self.slowest.is_none_or(|s| t.total_us > s.total_us)
        {
            self.slowest = Some(t);
        }
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn median(v: &mut [f64]) -> f64 {
    Percentiles::of(v).p50
}

/// Spins `n` threads at normal priority until dropped.
struct Load {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Load {
    fn start(n: usize) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..n)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 1u64;
                    while !stop.load(Ordering::Relaxed) {
                        for _ in 0..10_000 {
                            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                        }
                        std::hint::black_box(x);
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Runs one spec against a daemon of its own.
pub fn run(
    spec: &RunSpec,
    daemon: &DaemonSpec,
    scenario: &str,
    lanes: &[LaneRaw],
    map: &RoadMap,
    prefix: &str,
) -> Result<RunResult> {
    std::fs::create_dir_all(&daemon.log_dir)
        .with_context(|| format!("creating {}", daemon.log_dir.display()))?;
    let log = daemon.log_dir.join(format!(
        "hilod-{}-n{}-s{}.log",
        spec.label, spec.agents, spec.sessions
    ));
    let mut process = DaemonProcess::spawn(&SpawnConfig {
        hilod: daemon.hilod.clone(),
        service_prefix: prefix.to_string(),
        budget_ms: daemon.budget_ms,
        model: spec.model.clone(),
        ort_lib: None,
        log: log.clone(),
        extra_args: daemon.extra_args.clone(),
    })
    .context("starting hilod")?;
    let result = drive(spec, daemon, scenario, lanes, map, prefix);
    process.stop(Duration::from_secs(5));
    result.with_context(|| format!("hilod's log: {}", log.display()))
}

fn drive(
    spec: &RunSpec,
    daemon: &DaemonSpec,
    scenario: &str,
    lanes: &[LaneRaw],
    map: &RoadMap,
    prefix: &str,
) -> Result<RunResult> {
    let budget = Duration::from_millis(daemon.budget_ms);
    let scenes: Vec<SyntheticScene> = (0..spec.sessions)
        .map(|s| SyntheticScene::new(lanes, map, spec.agents, 0.1, 1000 + s as u64))
        .collect::<Result<_, _>>()?;
    // Wait for the daemon to answer (model load and warm-up).
    let probe = Client::connect(&ClientConfig::new(prefix, "hilo-bench probe", 1))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let t0 = Instant::now();
    loop {
        match probe.status(Duration::from_millis(300)) {
            Ok(_) => break,
            Err(_) if t0.elapsed() < Duration::from_secs(60) => continue,
            Err(e) => bail!("hilod did not answer within 60 s: {e}"),
        }
    }
    drop(probe);
    let barrier = Arc::new(Barrier::new(spec.sessions));
    let load = Load::start(spec.load_threads);
    let steal0 = crate::platform::steal_ticks();
    let threads: Vec<_> = scenes
        .into_iter()
        .enumerate()
        .map(|(k, scene)| {
            let barrier = barrier.clone();
            let spec = spec.clone();
            let prefix = prefix.to_string();
            let elements = map.elements.clone();
            std::thread::spawn(move || {
                session(k, scene, &spec, &prefix, &elements, budget, &barrier)
            })
        })
        .collect();
    let mut all = Samples::default();
    let mut first_error = None;
    for t in threads {
        match t.join() {
            Ok(Ok(s)) => all.merge(s),
            Ok(Err(e)) => {
                first_error.get_or_insert(e);
            }
            Err(_) => {
                first_error.get_or_insert(anyhow::anyhow!("a session thread panicked"));
            }
        }
    }
    let steal_ms = crate::platform::steal_ms_since(steal0);
    drop(load);
    all.late_steps.sort_by_key(|l| (l.step, l.session));
    all.late_steps.truncate(LATE_STEPS_KEPT);
    if let Some(e) = first_error {
        return Err(e);
    }
    let answered = all.model + all.shifted + all.expert + all.shielded;
    // With a model, the shifted plans and the expert are fallbacks; without one the expert is
    // the controller and only the shifted plans are.
    let fallen_back = if spec.model.is_some() {
        all.shifted + all.expert
    } else {
        all.shifted
    };
    let fallback = if answered == 0 {
        0.0
    } else {
        fallen_back as f64 / answered as f64
    };
    let mut stages = BTreeMap::new();
    for (name, v) in [
        ("request_write", &mut all.write),
        ("wakeup", &mut all.wake),
        ("queue", &mut all.queue),
        ("ingest", &mut all.ingest),
        ("featurize", &mut all.featurize),
        ("planner", &mut all.planner),
        ("motion", &mut all.motion),
        ("response_read", &mut all.read),
    ] {
        stages.insert(name.to_string(), median(v));
    }
    let sources = BTreeMap::from([
        ("model".to_string(), all.model),
        ("shielded".to_string(), all.shielded),
        ("shifted".to_string(), all.shifted),
        ("expert".to_string(), all.expert),
        ("none".to_string(), all.none),
    ]);
    Ok(RunResult {
        label: spec.label.clone(),
        scenario: scenario.to_string(),
        model: all.model_id,
        agents: spec.agents,
        sessions: spec.sessions,
        steps: spec.steps,
        load_threads: spec.load_threads,
        client_rt_priority: all.client_rt,
        step_ms: Percentiles::of(&mut all.step),
        round_trip_ms: Percentiles::of(&mut all.rtt),
        late_responses: all.late,
        missing_responses: all.missing,
        budget_ms: daemon.budget_ms,
        fallback_fraction: fallback,
        sources,
        stages_ms: stages,
        multi_session_batches: all.multi,
        slowest_step_ms: all.slowest.map(stage_map).unwrap_or_default(),
        swaps: all.swaps,
        models_seen: all.models_seen,
        steal_ms,
        late_steps: all.late_steps,
    })
}

/// A reply's stage times by name, ms.
fn stage_map(t: StageTimes) -> BTreeMap<String, f64> {
    BTreeMap::from([
        ("queue".to_string(), t.queue_us as f64 / 1e3),
        ("ingest".to_string(), t.ingest_us as f64 / 1e3),
        ("featurize".to_string(), t.featurize_us as f64 / 1e3),
        ("planner".to_string(), t.planner_us as f64 / 1e3),
        ("motion".to_string(), t.motion_us as f64 / 1e3),
        ("total".to_string(), t.total_us as f64 / 1e3),
        ("batch_agents".to_string(), t.batch_agents as f64),
    ])
}

/// One session: opens, steps `warmup + steps` times in lockstep with the others, closes.
fn session(
    k: usize,
    mut scene: SyntheticScene,
    spec: &RunSpec,
    prefix: &str,
    elements: &[MapElement],
    budget: Duration,
    barrier: &Barrier,
) -> Result<Samples> {
    let client_rt = match make_current_thread_realtime(spec.client_rt_priority) {
        Serving::Realtime(p) => p,
        Serving::Normal => 0,
        Serving::Refused(why) => {
            tracing::warn!("session {k}: SCHED_FIFO refused ({why}); normal scheduling");
            0
        }
    };
    let n = scene.len();
    let mut cfg = ClientConfig::new(prefix, &format!("hilo-bench session {k}"), n.max(1));
    cfg.map_len = elements.len().max(1);
    let client = Client::connect(&cfg).map_err(|e| anyhow::anyhow!("{e}"))?;
    let reply = client
        .open(
            SessionConfig {
                max_agents: n.max(1) as u32,
                signal_slots: scene.signal_slots(),
                dt: 0.1,
                seed: k as u32,
                ..SessionConfig::default()
            },
            elements,
            Duration::from_secs(30),
        )
        .map_err(|e| anyhow::anyhow!("opening session {k}: {e}"))?;
    let id = reply.session;
    let mut s = Samples {
        client_rt,
        ..Samples::default()
    };
    let mut signals = Vec::new();
    let late_after = budget + Duration::from_millis(1);
    let mut controls: Vec<AgentControl> = Vec::with_capacity(n);
    // The first session sends the swaps: (step to send after, model).
    let schedule: Vec<(u64, &PathBuf)> = if k == 0 {
        let every = spec.steps as u64 / (spec.swaps.len() as u64 + 1);
        spec.swaps
            .iter()
            .enumerate()
            .map(|(i, m)| (spec.warmup as u64 + every * (i as u64 + 1), m))
            .collect()
    } else {
        Vec::new()
    };
    let mut next_swap = 0;
    let mut last_model: Option<String> = None;
    let mut in_flight: Option<(hilo_wire::client::PendingControl, usize)> = None;
    // A lone session goes on stepping, untimed, until its swaps are sent, answered and serving
    // (a short run may end before a model has loaded); sessions in lockstep stop together.
    let total = (spec.warmup + spec.steps) as u64;
    let drain_until = Instant::now() + Duration::from_secs(60);
    for step in 0.. {
        let swaps_done = next_swap == schedule.len()
            && in_flight.is_none()
            && s.swaps
                .iter()
                .all(|w| w.serving_from_step.is_some() || !w.reply.starts_with("ok"));
        if step >= total && (spec.sessions > 1 || swaps_done || Instant::now() > drain_until) {
            break;
        }
        if let Some((pending, i)) = &in_flight {
            let answer = match pending.try_take() {
                Ok(None) => None,
                Ok(Some(h)) => Some(format!("ok: {}", read_str(&h.message))),
                Err(e) => Some(format!("refused: {e}")),
            };
            if let Some(reply) = answer {
                s.swaps[*i].reply = reply;
                in_flight = None;
            }
        }
        if in_flight.is_none()
            && let Some(&(at, model)) = schedule.get(next_swap)
            && step >= at
        {
            let pending = client
                .send_swap(&model.display().to_string())
                .map_err(|e| anyhow::anyhow!("swap to {}: {e}", model.display()))?;
            s.swaps.push(SwapOutcome {
                model: model.display().to_string(),
                sent_after_step: step,
                serving_from_step: None,
                reply: "no answer before the run ended".into(),
            });
            in_flight = Some((pending, s.swaps.len() - 1));
            next_swap += 1;
        }
        // Read before the sessions start together: /proc/stat is not free.
        let steal_before = crate::platform::steal_ticks();
        barrier.wait();
        scene.signals(&mut signals);
        let t0 = Instant::now();
        let pending = client
            .send_step_each(
                n,
                |h| {
                    h.session = id;
                    h.step = step + 1;
                    h.sim_time = step as f64 * 0.1;
                    h.dt = 0.1;
                    h.seed = step as u32;
                    h.signal_count = signals.len() as u32;
                    h.signals[..signals.len()].copy_from_slice(&signals);
                },
                |i| scene.state(i),
            )
            .map_err(|e| anyhow::anyhow!("step {step}: {e}"))?;
        let written = pending.sent() - t0;
        let outcome = pending.wait_response(pending.sent() + budget + MISSING_AFTER);
        let timed = step >= spec.warmup as u64 && step < total;
        match outcome {
            Ok(r) => {
                let rtt = pending.sent().elapsed();
                let t1 = Instant::now();
                let h = *r.user_header();
                controls.clear();
                controls.extend_from_slice(r.payload());
                drop(r);
                let read = t1.elapsed();
                if h.status == Status::Error as u32 {
                    bail!(
                        "session {k} step {step}: hilod refused it: {}",
                        read_str(&h.message)
                    );
                }
                if timed {
                    let t = &h.times;
                    let total = t.total_us as f64 / 1e3;
                    s.step.push(total);
                    s.rtt.push(ms(rtt));
                    s.write.push(ms(written));
                    s.read.push(ms(read));
                    s.wake.push((ms(rtt) - total).max(0.0));
                    s.queue.push(t.queue_us as f64 / 1e3);
                    s.ingest.push(t.ingest_us as f64 / 1e3);
                    s.featurize.push(t.featurize_us as f64 / 1e3);
                    s.planner.push(t.planner_us as f64 / 1e3);
                    s.motion.push(t.motion_us as f64 / 1e3);
                    if rtt > late_after {
                        s.late += 1;
                        s.late_steps.push(LateStep {
                            session: k,
                            step,
                            daemon_ms: Some(total),
                            round_trip_ms: ms(rtt),
                            steal_ms: crate::platform::steal_ms_since(steal_before),
                        });
                    }
                    if s.slowest.is_none_or(|w| t.total_us > w.total_us) {
                        s.slowest = Some(*t);
                    }
                    if t.batch_sessions > 1 {
                        s.multi += 1;
                    }
                    for c in &controls {
                        match c.source {
                            x if x == Source::Model as u32 => s.model += 1,
                            x if x == Source::Shielded as u32 => s.shielded += 1,
                            x if x == Source::Shifted as u32 => s.shifted += 1,
                            x if x == Source::Expert as u32 => s.expert += 1,
                            _ => s.none += 1,
                        }
                    }
                    if s.model_id.is_empty() {
                        s.model_id = read_str(&h.motion_model);
                    }
                }
                // Which model answered, timed step or not (a swap may take over while draining).
                let id = read_str(&h.motion_model);
                if last_model.as_ref().is_some_and(|m| *m != id)
                    && let Some(w) = s.swaps.iter_mut().find(|w| w.serving_from_step.is_none())
                {
                    w.serving_from_step = Some(step);
                }
                if !s.models_seen.contains(&id) {
                    s.models_seen.push(id.clone());
                }
                last_model = Some(id);
            }
            Err(_) => {
                if timed {
                    s.late += 1;
                    s.missing += 1;
                    s.late_steps.push(LateStep {
                        session: k,
                        step,
                        daemon_ms: None,
                        round_trip_ms: ms(pending.sent().elapsed()),
                        steal_ms: crate::platform::steal_ms_since(steal_before),
                    });
                }
            }
        }
        scene.advance();
    }
    // A swap still unanswered (sessions in lockstep do not drain): its answer still counts.
    if let Some((pending, i)) = in_flight {
        s.swaps[i].reply = match pending.wait(Instant::now() + Duration::from_secs(30)) {
            Ok(h) => format!("ok: {}", read_str(&h.message)),
            Err(e) => format!("refused: {e}"),
        };
    }
    let _ = client.close(id, Duration::from_secs(2));
    Ok(s)
}
