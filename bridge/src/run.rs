//! `hilo-sumo run`: the stepping loop.
//!
//! Each step: read every vehicle and signal from SUMO, send one request to the daemon and wait
//! for its answer (budget + grace), place each controlled vehicle through the bicycle model (or
//! let SUMO drive it when there is no usable answer), compute the metrics on the state, step
//! SUMO. A daemon is connected to, or started when none answers, and stopped at the end.

use crate::cli::{ControllerArg, RecordDriver, RunArgs};
use crate::client::{ClientConfig, ClientError, DaemonClient, StepAnswer};
use crate::control::{self, Actuation, SourceCounts};
use crate::map::{MapError, RoadMap};
use crate::metrics::{Metrics, Sample};
use crate::python::{self, PythonError};
use crate::scenario::ScenarioError;
use crate::scene::{Scene, sumo_angle};
use crate::selection::{SelectionError, Selector};
use crate::spawn::{DaemonProcess, SpawnConfig, SpawnError, default_hilod};
use crate::summary::{
    BridgeSplit, CollisionParty, DaemonSummary, Percentiles, StageMedians, StepCsv, StepRow,
    Summary, SummaryError, VehicleCounts, write_collisions,
};
use crate::sumo::{Placement, Sumo, SumoError, SumoOptions, VehicleRead};
use hilo_wire::service::{Ipc, ServiceNames};
use hilo_wire::{
    AGENT_CONTROLLED, AgentControl, ErrorCode, NONE_U32, ROUTE_LANES, SIGNAL_NONE, read_str,
};
use iceoryx2::prelude::*;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use pyo3::prelude::*;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A controlled vehicle this close (m) to the end of its last edge has arrived.
const ARRIVAL_SLACK_M: f32 = 1.0;
/// How far from a remapped vehicle a lane running its way is looked for, m.
const REMAP_HINT_RADIUS_M: f64 = 6.0;

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The output folder cannot be created.
    #[error("cannot create {path}: {source}")]
    Output {
        /// The folder.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The scenario could not be found.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// The embedded interpreter could not be prepared.
    #[error(transparent)]
    Python(#[from] PythonError),
    /// libsumo failed.
    #[error(transparent)]
    Sumo(#[from] SumoError),
    /// The map could not be built.
    #[error(transparent)]
    Map(#[from] MapError),
    /// The control selection is unusable.
    #[error(transparent)]
    Selection(#[from] SelectionError),
    /// The daemon connection failed.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The daemon could not be started.
    #[error(transparent)]
    Spawn(#[from] SpawnError),
    /// No daemon answered and starting one is disabled.
    #[error("no hilod answers on service prefix {0:?} (and --no-spawn is set)")]
    NoDaemon(String),
    /// The bridge's iceoryx2 node could not be created.
    #[error("cannot create the iceoryx2 node: {0}")]
    Node(String),
    /// A result file could not be written.
    #[error(transparent)]
    Summary(#[from] SummaryError),
}

/// What a finished run produced.
#[derive(Debug)]
pub struct RunReport {
    /// The summary (also in `summary.json`).
    pub summary: Summary,
    /// The output folder.
    pub out_dir: PathBuf,
}

/// Creates the bridge's node, with SIGINT/SIGTERM handling so that Ctrl-C ends the run cleanly.
fn bridge_node() -> Result<Node<Ipc>, RunError> {
    let name = format!("hilo-sumo-{}", std::process::id());
    let node_name = NodeName::new(&name).map_err(|e| RunError::Node(format!("{e:?}")))?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(|e| RunError::Node(format!("{e:?}")))
}

/// Whether Ctrl-C (or SIGTERM) was received.
fn interrupted(node: &Node<Ipc>) -> bool {
    node.wait(Duration::ZERO).is_err()
}

/// Runs the scenario as configured by `args`.
pub fn run(args: &RunArgs) -> Result<RunReport, RunError> {
    // A missing file is refused before anything is written.
    if let Some(path) = args.scenario.resolve_path() {
        path?;
    }
    let out_dir = args.out_dir();
    std::fs::create_dir_all(out_dir.join("sumo")).map_err(|source| RunError::Output {
        path: out_dir.clone(),
        source,
    })?;
    let selector = Selector::new(&args.control, args.seed)?;
    let node = bridge_node()?;
    let summary = Python::attach(|py| Loop::run(py, args, &out_dir, selector, node))?;
    Ok(RunReport { summary, out_dir })
}

/// Latency series of one run, ms.
#[derive(Default)]
struct Series {
    step: Vec<f64>,
    read: Vec<f64>,
    scene: Vec<f64>,
    daemon: Vec<f64>,
    apply: Vec<f64>,
    metrics: Vec<f64>,
    sumo: Vec<f64>,
    round_trip: Vec<f64>,
    stages: [Vec<f64>; 6],
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

struct Loop;

impl Loop {
    fn run(
        py: Python<'_>,
        args: &RunArgs,
        out_dir: &Path,
        selector: Selector,
        node: Node<Ipc>,
    ) -> Result<Summary, RunError> {
        // Recording, SUMO drives every vehicle unless the daemon is to; otherwise the selection
        // is hilo's.
        let drive = args
            .record
            .as_ref()
            .is_none_or(|r| r.drive == RecordDriver::Daemon);
        let venv = python::find_venv(args.python_venv.as_deref());
        let site = python::prepare(py, venv.as_deref())?;
        tracing::debug!("python site-packages: {site:?}");
        let config = args.scenario.resolve(py)?;
        let opts = SumoOptions {
            config,
            dt: args.dt,
            seed: args.seed,
            output_dir: out_dir.join("sumo"),
            extra_args: args.sumo_args.clone(),
        };
        let mut sumo = Sumo::start(py, &opts, args.read_path)?;
        let lanes = sumo.lanes(py)?;
        let tls = sumo.traffic_lights(py)?;
        let map = RoadMap::build(&lanes, &tls)?;
        drop(lanes);
        let tls_handles = sumo.tls_handles(py, &map.slots);
        tracing::info!(
            "map: {} lanes ({} internal, {} conflicts between them), {} traffic lights, {} signal slots, {} records",
            map.stats.lanes,
            map.stats.internal_lanes,
            map.stats.foes,
            map.stats.traffic_lights,
            map.stats.signal_slots,
            map.elements.len()
        );

        // The daemon: connect, or start one.
        let mut daemon_process = None;
        let mut client = None;
        let mut own_node = Some(node);
        let mut controller = "sumo".to_string();
        if args.controller == ControllerArg::Daemon {
            let cfg = ClientConfig {
                name: format!("hilo-sumo {} pid {}", args.scenario, std::process::id()),
                max_agents: args.max_agents,
                signal_slots: map.slots.total(),
                map_len: map.elements.len(),
                dt: args.dt as f32,
                seed: args.seed as u32,
                origin: sumo.origin(),
                budget: Duration::from_millis(args.budget_ms),
                grace: Duration::from_millis(args.grace_ms),
                probe_interval: Duration::from_millis(500),
                probe_timeout: Duration::from_millis(300),
                open_timeout: Duration::from_secs(10),
            };
            let node = own_node
                .take()
                .expect("the node is still ours here: this is a bug");
            let mut c = DaemonClient::new(node, ServiceNames::new(&args.service_prefix), cfg)?;
            if c.status(Duration::from_millis(300))?.is_none() {
                if args.no_spawn {
                    return Err(RunError::NoDaemon(args.service_prefix.clone()));
                }
                let spawn = SpawnConfig {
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
                };
                let mut p = DaemonProcess::spawn(&spawn)?;
                let start = Instant::now();
                loop {
                    p.check_alive()?;
                    if c.status(Duration::from_millis(200))?.is_some() {
                        break;
                    }
                    if interrupted(c.node()) {
                        return Err(RunError::NoDaemon(
                            "interrupted while waiting for hilod".into(),
                        ));
                    }
                    if start.elapsed() > Duration::from_secs(args.spawn_timeout_s) {
                        return Err(SpawnError::Timeout {
                            secs: args.spawn_timeout_s,
                            log: p.log().to_path_buf(),
                        }
                        .into());
                    }
                }
                tracing::info!("hilod answers after {:.1} s", start.elapsed().as_secs_f64());
                daemon_process = Some(p);
            }
            if daemon_process.is_none() && args.model.is_some() {
                tracing::warn!(
                    "a hilod already answers on {:?}: --model is not used (stop that daemon to run another model)",
                    args.service_prefix
                );
            }
            let s = c.open(&map.elements)?;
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
            controller = if s.motion_model.is_empty() || s.motion_model == "expert" {
                tracing::info!(
                    "controller: the rule-based expert (safe-speed car following + Stanley steering along the route, stops at red); \
                     hilod has no motion model (pass --model PATH.onnx to drive with one)"
                );
                "expert".to_string()
            } else {
                s.motion_model.clone()
            };
            client = Some(c);
        }
        if args.record.is_some() {
            if daemon_process.is_none() {
                return Err(RunError::NoDaemon(
                    "record mode needs a hilod of its own, but one already answers on its prefix"
                        .into(),
                ));
            }
            if drive {
                controller = format!("{controller} (recording)");
                tracing::info!("recording: {controller} drives; hilod writes the data");
            } else {
                controller = "sumo (recording)".to_string();
                tracing::info!(
                    "recording: SUMO's drivers drive every vehicle; hilod writes the data"
                );
            }
        }
        let dt = args.dt as f32;
        let mut scene = Scene::new(dt);
        let mut metrics = Metrics::new(args.dt);
        let mut reads: Vec<VehicleRead> = Vec::new();
        let mut samples: Vec<Sample> = Vec::new();
        let mut order: Vec<u64> = Vec::new();
        let mut acts: Vec<Actuation> = Vec::new();
        let mut sumo_collisions: Vec<(u64, u64)> = Vec::new();
        let mut collision_details = Vec::new();
        let mut signals = vec![SIGNAL_NONE; map.slots.total() as usize];
        let mut route = [NONE_U32; ROUTE_LANES];
        let mut sources = SourceCounts::default();
        let mut series = Series::default();
        let mut csv = StepCsv::create(&out_dir.join("steps.csv"))?;
        let mut controlled_peak = 0usize;
        let mut vehicles_sum = 0u64;
        let mut controlled_sum = 0u64;
        let mut vehicles_peak = 0usize;
        let mut place_failures = 0u64;
        let mut off_lane_steps = 0u64;
        let mut arrived: Vec<u64> = Vec::new();
        let mut arrivals = 0u64;
        let mut remaps = 0u64;
        let mut failed: Vec<(u64, String)> = Vec::new();
        let mut refusals_logged = 0u32;
        let mut partial_logged = 0u32;
        let mut stopped_early = None;
        let mut steps_done = 0u64;

        let bar = if args.no_progress {
            ProgressBar::hidden()
        } else {
            ProgressBar::with_draw_target(Some(args.steps), ProgressDrawTarget::stderr_with_hz(4))
        };
        bar.set_style(
            ProgressStyle::with_template("{elapsed} [{bar:20}] {pos}/{len} {msg}")
                .expect("the progress template is valid: this is a bug")
                .progress_chars("=> "),
        );

        let wall = Instant::now();
        for k in 0..args.steps {
            let interrupted_now = match (&client, &own_node) {
                (Some(c), _) => interrupted(c.node()),
                (None, Some(n)) => interrupted(n),
                (None, None) => false,
            };
            if interrupted_now {
                stopped_early = Some("interrupted".to_string());
                break;
            }
            let t0 = Instant::now();
            let sim_time = sumo.time(py)?;
            sumo.read_vehicles(py, &map.index, &mut reads)?;
            let t_read = Instant::now();
            for &g in sumo.gone() {
                metrics.forget(g);
            }
            scene.update(
                &reads,
                sumo.gone(),
                |agent| match sumo.info(agent) {
                    Some(i) => (drive && selector.controls(&i.sumo_id), i.length, i.width),
                    None => (false, 4.5, 1.8),
                },
                |a, b| map.fork(a, b),
            );
            for i in 0..scene.stale_routes().len() {
                let agent = scene.stale_routes()[i];
                let lane = scene.track(agent).map_or(NONE_U32, |t| t.state.lane);
                let n = sumo.route_ahead(py, agent, lane, &map, &mut route)?;
                let final_edge = n == 0 && map.internal.get(lane as usize) == Some(&false);
                scene.set_route(agent, &route, n, final_edge);
            }
            scene.arrivals(
                |l| map.lengths.get(l as usize).copied(),
                ARRIVAL_SLACK_M,
                &mut arrived,
            );
            if !arrived.is_empty() {
                // a bus removed before its last stop makes SUMO print warnings
                sumo.muted(py, |sumo| {
                    arrived
                        .iter()
                        .try_for_each(|&agent| sumo.remove_arrived(py, agent))
                })?;
            }
            for &agent in &arrived {
                scene.remove(agent);
                metrics.forget(agent);
                arrivals += 1;
            }
            sumo.read_signals(py, &tls_handles, &mut signals)?;
            let off_lane = scene.controlled_off_lane();
            off_lane_steps += off_lane as u64;
            let t_scene = Instant::now();

            // Ask the daemon.
            let mut answered = false;
            let mut daemon_total_us = 0u32;
            let mut batch = (0u32, 0u32);
            let step_sources = match client.as_mut() {
                None => SourceCounts::default(),
                Some(c) => {
                    let max = c
                        .session()
                        .map(|s| s.max_agents as usize)
                        .unwrap_or(args.max_agents as usize);
                    scene.request_order(max, &mut order);
                    let answer = c.step(k, sim_time, &signals, order.len(), |i| {
                        let mut s = scene
                            .track(order[i])
                            .map(|t| t.state)
                            .expect("request agents are in the scene: this is a bug");
                        if !drive {
                            // Record mode: the daemon plans every vehicle as if it drove it.
                            s.flags |= AGENT_CONTROLLED;
                        }
                        s
                    })?;
                    let controls: Option<&[AgentControl]>;
                    let response;
                    match answer {
                        StepAnswer::Answered(r) => {
                            response = r;
                            let h = response.user_header();
                            let t = &h.times;
                            daemon_total_us = t.total_us;
                            batch = (t.batch_sessions, t.batch_agents);
                            for (s, v) in series.stages.iter_mut().zip([
                                t.queue_us,
                                t.ingest_us,
                                t.featurize_us,
                                t.planner_us,
                                t.motion_us,
                                t.total_us,
                            ]) {
                                s.push(v as f64);
                            }
                            if h.errors > 0 && partial_logged < 5 {
                                partial_logged += 1;
                                tracing::warn!(
                                    "hilod refused {} agent(s) of step {k} ({:?}, agent #{}): {}; SUMO drives them",
                                    h.errors,
                                    ErrorCode::from_u32(h.error),
                                    h.error_agent,
                                    read_str(&h.message)
                                );
                            }
                            if let Some(rt) = c.last_round_trip() {
                                series.round_trip.push(ms(rt));
                            }
                            answered = true;
                            controls = Some(response.payload());
                        }
                        StepAnswer::Refused { code, message } => {
                            if refusals_logged < 5 {
                                tracing::warn!(
                                    "hilod refused step {k} ({code:?}): {message}; SUMO drives it"
                                );
                                refusals_logged += 1;
                            }
                            controls = None;
                        }
                        StepAnswer::Late | StepAnswer::Offline => controls = None,
                    }
                    control::plan(&mut scene, &order, controls, dt, &mut acts)
                }
            };
            sources.add(&step_sources);
            let t_daemon = Instant::now();

            // Apply (SUMO's warnings about placements go to its console log).
            failed.clear();
            sumo.muted(py, |sumo| -> Result<(), SumoError> {
                for act in &acts {
                    match *act {
                        Actuation::Place {
                            agent,
                            applied,
                            remap,
                        } => {
                            let p = applied.pose;
                            let lane_hint = remap
                                .then(|| {
                                    map.lane_going(
                                        p.x as f64,
                                        p.y as f64,
                                        p.heading as f64,
                                        REMAP_HINT_RADIUS_M,
                                    )
                                })
                                .flatten()
                                .and_then(|l| map.sumo_lane(l));
                            let placement = Placement {
                                x: p.x as f64,
                                y: p.y as f64,
                                angle_deg: sumo_angle(p.heading),
                                speed: p.speed as f64,
                                remap,
                                lane_hint,
                            };
                            remaps += remap as u64;
                            if let Err(e) = sumo.place(py, agent, &placement) {
                                failed.push((agent, e.to_string()));
                                sumo.release(py, agent)?;
                            }
                        }
                        Actuation::Release { agent } => sumo.release(py, agent)?,
                    }
                }
                Ok(())
            })?;
            for (agent, e) in &failed {
                if place_failures < 5 {
                    tracing::warn!("placing agent {agent} failed ({e}); SUMO drives it this step");
                }
                place_failures += 1;
                if let Some(t) = scene.track_mut(*agent) {
                    t.release();
                }
            }
            let t_apply = Instant::now();

            scene.samples(&mut samples);
            let m = metrics.observe(k, &samples, &sumo_collisions);
            for c in &metrics.collisions()[collision_details.len()..] {
                let party = |a: u64| {
                    let mut p = CollisionParty::default();
                    if let Some(t) = scene.track(a) {
                        let s = &t.state;
                        p.controlled = t.controlled;
                        (p.x, p.y) = sumo.origin().world(s.x as f64, s.y as f64);
                        (p.heading, p.speed, p.length) = (s.heading, s.speed, s.length);
                        p.lane = map.names.get(s.lane as usize).cloned().unwrap_or_default();
                    }
                    p.sumo_id = sumo.info(a).map(|i| i.sumo_id.clone()).unwrap_or_default();
                    p
                };
                collision_details.push((party(c.pair.0), party(c.pair.1)));
            }
            let t_metrics = Instant::now();

            sumo.step(py)?;
            sumo.reroute_remapped(py);
            sumo.collisions(py, &mut sumo_collisions)?;
            let t_end = Instant::now();
            steps_done = k + 1;

            let row = StepRow {
                step: k,
                sim_time,
                vehicles: scene.len(),
                controlled: m.controlled,
                answered,
                fallback: step_sources.sumo,
                off_lane,
                mean_speed: m.mean_speed,
                hard_accel: m.hard_accel,
                sharp_turn: m.sharp_turn,
                safety_flag: m.safety_flag,
                collisions: m.collisions,
                read_ms: ms(t_read - t0),
                scene_ms: ms(t_scene - t_read),
                daemon_ms: ms(t_daemon - t_scene),
                apply_ms: ms(t_apply - t_daemon),
                metrics_ms: ms(t_metrics - t_apply),
                sumo_ms: ms(t_end - t_metrics),
                step_ms: ms(t_end - t0),
                daemon_total_us,
                batch_sessions: batch.0,
                batch_agents: batch.1,
            };
            csv.push(&row)?;
            series.step.push(row.step_ms);
            series.read.push(row.read_ms);
            series.scene.push(row.scene_ms);
            series.daemon.push(row.daemon_ms);
            series.apply.push(row.apply_ms);
            series.metrics.push(row.metrics_ms);
            series.sumo.push(row.sumo_ms);
            controlled_peak = controlled_peak.max(m.controlled);
            vehicles_peak = vehicles_peak.max(scene.len());
            vehicles_sum += scene.len() as u64;
            controlled_sum += m.controlled as u64;

            bar.inc(1);
            if k % 5 == 0 {
                let fb = if sources.total() > 0 {
                    100.0 * sources.sumo as f64 / sources.total() as f64
                } else {
                    0.0
                };
                let daemon = match &client {
                    Some(_) => format!(" | daemon {:.1} ms | sumo-driven {fb:.1}%", row.daemon_ms),
                    None => String::new(),
                };
                bar.set_message(format!(
                    "| veh {} ctl {} | step {:.1} ms{daemon}",
                    scene.len(),
                    m.controlled,
                    row.step_ms,
                ));
            }
            if reads.is_empty() && k > 0 && sumo.expected_vehicles(py)? == 0 {
                stopped_early = Some("no vehicles left".to_string());
                break;
            }
        }
        let wall_s = wall.elapsed().as_secs_f64();
        bar.finish_and_clear();
        csv.finish()?;
        write_collisions(
            &out_dir.join("collisions.csv"),
            metrics.collisions(),
            &collision_details,
        )?;

        // Wind down: session, daemon, SUMO.
        let mut daemon = DaemonSummary::default();
        if let Some(mut c) = client {
            let st = c.stats().clone();
            daemon.budget_ms = ms(c.budget());
            if let Some(s) = c.last_session() {
                daemon.motion_model = s.motion_model.clone();
                daemon.policy_model = s.policy_model.clone();
            }
            c.close();
            daemon.late_responses = st.late;
            daemon.late_arrived = st.late_arrived;
            daemon.missed_responses = st.missed;
            daemon.refused = st.refused;
            daemon.offline_steps = st.offline;
            daemon.over_budget = st.over_budget;
            daemon.reconnects = st.reconnects;
            // As hilod counts it: not this step's model output; without a model the expert is the
            // controller and only SUMO's steps are fallbacks.
            let fallbacks = if controller == "expert" {
                sources.sumo
            } else {
                sources.total() - sources.model
            };
            daemon.fallback_fraction = if sources.total() > 0 {
                fallbacks as f64 / sources.total() as f64
            } else {
                0.0
            };
            daemon.sources = sources;
            daemon.step_ms = Percentiles::of(&mut series.round_trip);
            let [q, i, f, p, m, t] = &mut series.stages;
            daemon.stages_p50 = StageMedians {
                queue_us: Percentiles::of(q).p50,
                ingest_us: Percentiles::of(i).p50,
                featurize_us: Percentiles::of(f).p50,
                planner_us: Percentiles::of(p).p50,
                motion_us: Percentiles::of(m).p50,
                total_us: Percentiles::of(t).p50,
            };
        }
        if let Some(mut p) = daemon_process {
            p.stop(Duration::from_secs(3));
        }
        sumo.close(py)?;
        if place_failures > 0 {
            tracing::warn!(
                "{place_failures} placements failed (SUMO drove those vehicles that step)"
            );
        }

        let totals = metrics.totals();
        let n = steps_done.max(1) as f64;
        let summary = Summary {
            scenario: args.scenario.to_string(),
            steps: steps_done,
            dt: args.dt,
            controller,
            vehicles_controlled_peak: controlled_peak,
            km_driven: totals.km_driven,
            avg_speed_mps: totals.avg_speed_mps,
            hard_accel_per_km: totals.hard_accel_per_km,
            sharp_turn_per_km: totals.sharp_turn_per_km,
            safety_flag_per_km: totals.safety_flag_per_km,
            collision_per_km: totals.collision_per_km,
            collisions: totals.collisions,
            daemon,
            bridge_step_ms: Percentiles::of(&mut series.step),
            bridge_split_ms: BridgeSplit {
                read: Percentiles::of(&mut series.read),
                scene: Percentiles::of(&mut series.scene),
                daemon: Percentiles::of(&mut series.daemon),
                apply: Percentiles::of(&mut series.apply),
                metrics: Percentiles::of(&mut series.metrics),
                sumo_step: Percentiles::of(&mut series.sumo),
            },
            sumo_collisions: totals.sumo_collisions,
            events: totals,
            vehicles: VehicleCounts {
                mean: vehicles_sum as f64 / n,
                peak: vehicles_peak,
                controlled_mean: controlled_sum as f64 / n,
            },
            control: args.control.to_string(),
            seed: args.seed,
            read_path: format!("{:?}", args.read_path).to_lowercase(),
            map: map.stats,
            stopped_early,
            wall_s,
            place_failures,
            off_lane_vehicle_steps: off_lane_steps,
            arrivals_by_bridge: arrivals,
            remaps,
        };
        summary.write(out_dir)?;
        Ok(summary)
    }
}
