//! `hilo-sumo run`: the stepping loop.
//!
//! A run is a [`Run`] with one method per phase of a step: read every vehicle and signal from
//! SUMO, update the scene, ask the daemon for the controls (one request, waited for until budget +
//! grace), apply them (each controlled vehicle placed through the bicycle model, or left to SUMO
//! when there is no usable answer), observe the metrics, step SUMO. The daemon is connected to,
//! or started (and restarted when it exits) when none answers, and stopped at the end.

use crate::cli::{RecordDriver, RunArgs};
use crate::client::{ClientError, StepAnswer};
use crate::control::{self, Actuation, SourceCounts};
use crate::daemon::{Daemon, DaemonError, interrupted};
use crate::map::{MapError, RoadMap};
use crate::metrics::{Metrics, Sample, StepMetrics};
use crate::python::{self, PythonError};
use crate::scenario::ScenarioError;
use crate::scene::{Scene, sumo_angle};
use crate::selection::{SelectionError, Selector};
use crate::summary::{
    BridgeSplit, CollisionParty, DaemonSummary, Percentiles, StepCsv, StepRow, Summary,
    SummaryError, VehicleCounts, write_collisions,
};
use crate::sumo::{Placement, Sumo, SumoError, SumoOptions, TlsSlots, VehicleRead};
use hilo_wire::service::Ipc;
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
/// Warnings of one kind logged per run; the rest are counted.
const WARNINGS_PER_KIND: u32 = 5;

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
    /// No session with a daemon: none answered and none could be started, or none can be used.
    #[error(transparent)]
    Daemon(#[from] DaemonError),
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
    let summary = Python::attach(|py| Run::start(py, args, &out_dir, selector, node)?.drive())?;
    Ok(RunReport { summary, out_dir })
}

/// Latency series of one run, ms (the daemon's stages in µs).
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

impl Series {
    fn push(&mut self, row: &StepRow) {
        self.step.push(row.step_ms);
        self.read.push(row.read_ms);
        self.scene.push(row.scene_ms);
        self.daemon.push(row.daemon_ms);
        self.apply.push(row.apply_ms);
        self.metrics.push(row.metrics_ms);
        self.sumo.push(row.sumo_ms);
    }

    fn split(&mut self) -> BridgeSplit {
        BridgeSplit {
            read: Percentiles::of(&mut self.read),
            scene: Percentiles::of(&mut self.scene),
            daemon: Percentiles::of(&mut self.daemon),
            apply: Percentiles::of(&mut self.apply),
            metrics: Percentiles::of(&mut self.metrics),
            sumo_step: Percentiles::of(&mut self.sumo),
        }
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Wall time between the phases of a step.
struct Laps {
    last: Instant,
}

impl Laps {
    fn start() -> Self {
        Self {
            last: Instant::now(),
        }
    }

    /// Milliseconds since the previous lap.
    fn lap(&mut self) -> f64 {
        let now = Instant::now();
        let d = ms(now - self.last);
        self.last = now;
        d
    }
}

/// The run's totals, summed step by step.
#[derive(Debug, Default)]
struct Totals {
    steps: u64,
    sources: SourceCounts,
    vehicles_sum: u64,
    vehicles_peak: usize,
    controlled_sum: u64,
    controlled_peak: usize,
    place_failures: u64,
    off_lane_steps: u64,
    arrivals: u64,
    remaps: u64,
    refusals_logged: u32,
    partial_logged: u32,
}

impl Totals {
    fn add_step(&mut self, row: &StepRow) {
        self.steps = row.step + 1;
        self.vehicles_sum += row.vehicles as u64;
        self.vehicles_peak = self.vehicles_peak.max(row.vehicles);
        self.controlled_sum += row.controlled as u64;
        self.controlled_peak = self.controlled_peak.max(row.controlled);
        self.off_lane_steps += row.off_lane as u64;
    }

    /// Share of the controlled vehicle-steps SUMO drove so far, %.
    fn sumo_driven_percent(&self) -> f64 {
        match self.sources.total() {
            0 => 0.0,
            n => 100.0 * self.sources.sumo as f64 / n as f64,
        }
    }
}

/// What the daemon answered this step.
#[derive(Debug, Default)]
struct Asked {
    answered: bool,
    daemon_total_us: u32,
    batch_sessions: u32,
    batch_agents: u32,
    sources: SourceCounts,
}

/// Buffers reused from step to step.
struct Buffers {
    reads: Vec<VehicleRead>,
    samples: Vec<Sample>,
    order: Vec<u64>,
    acts: Vec<Actuation>,
    sumo_collisions: Vec<(u64, u64)>,
    signals: Vec<u8>,
    route: [u32; ROUTE_LANES],
    arrived: Vec<u64>,
    failed: Vec<(u64, String)>,
}

/// One run: SUMO, the map, the daemon and everything a step reads and writes.
struct Run<'a, 'py> {
    py: Python<'py>,
    args: &'a RunArgs,
    out_dir: &'a Path,
    /// Whether the daemon drives the selected vehicles (not so when recording SUMO's drivers).
    drive: bool,
    dt: f32,
    sumo: Sumo,
    map: RoadMap,
    tls: Vec<TlsSlots>,
    selector: Selector,
    daemon: Option<Daemon>,
    /// The bridge's node while no daemon holds it.
    node: Option<Node<Ipc>>,
    controller: String,
    scene: Scene,
    metrics: Metrics,
    buf: Buffers,
    collision_details: Vec<(CollisionParty, CollisionParty)>,
    totals: Totals,
    series: Series,
    csv: StepCsv,
}

impl<'a, 'py> Run<'a, 'py> {
    /// Starts SUMO, builds the map and connects to (or starts) the daemon.
    fn start(
        py: Python<'py>,
        args: &'a RunArgs,
        out_dir: &'a Path,
        selector: Selector,
        node: Node<Ipc>,
    ) -> Result<Self, RunError> {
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
        let sumo = Sumo::start(py, &opts, args.read_path)?;
        let map = RoadMap::build(&sumo.lanes(py)?, &sumo.traffic_lights(py)?)?;
        let tls = sumo.tls_handles(py, &map.slots);
        tracing::info!(
            "map: {} lanes ({} internal, {} conflicts between them), {} traffic lights, {} signal slots, {} records",
            map.stats.lanes,
            map.stats.internal_lanes,
            map.stats.foes,
            map.stats.traffic_lights,
            map.stats.signal_slots,
            map.elements.len()
        );
        let (daemon, node) = if args.controller == crate::cli::ControllerArg::Daemon {
            let d = Daemon::connect(args, &map, sumo.origin(), node, out_dir)?;
            (Some(d), None)
        } else {
            (None, Some(node))
        };
        let controller = controller_name(args, daemon.as_ref(), drive)?;
        let buf = Buffers {
            reads: Vec::new(),
            samples: Vec::new(),
            order: Vec::new(),
            acts: Vec::new(),
            sumo_collisions: Vec::new(),
            signals: vec![SIGNAL_NONE; map.slots.total() as usize],
            route: [NONE_U32; ROUTE_LANES],
            arrived: Vec::new(),
            failed: Vec::new(),
        };
        Ok(Self {
            py,
            args,
            out_dir,
            drive,
            dt: args.dt as f32,
            sumo,
            map,
            tls,
            selector,
            daemon,
            node,
            controller,
            scene: Scene::new(args.dt as f32),
            metrics: Metrics::new(args.dt),
            buf,
            collision_details: Vec::new(),
            totals: Totals::default(),
            series: Series::default(),
            csv: StepCsv::create(&out_dir.join("steps.csv"))?,
        })
    }

    /// Steps the simulation to the end (or until it empties, or Ctrl-C) and sums it up.
    fn drive(mut self) -> Result<Summary, RunError> {
        let bar = progress_bar(self.args);
        let wall = Instant::now();
        let mut stopped_early = None;
        for k in 0..self.args.steps {
            if self.interrupted() {
                stopped_early = Some("interrupted".to_string());
                break;
            }
            let row = self.step(k)?;
            bar.inc(1);
            if k % 5 == 0 {
                bar.set_message(self.progress_message(&row));
            }
            if self.buf.reads.is_empty() && k > 0 && self.sumo.expected_vehicles(self.py)? == 0 {
                stopped_early = Some("no vehicles left".to_string());
                break;
            }
        }
        let wall_s = wall.elapsed().as_secs_f64();
        bar.finish_and_clear();
        self.finish(wall_s, stopped_early)
    }

    fn interrupted(&self) -> bool {
        match (&self.daemon, &self.node) {
            (Some(d), _) => interrupted(d.node()),
            (None, Some(n)) => interrupted(n),
            (None, None) => false,
        }
    }

    /// One step, phase by phase; its row is written to `steps.csv`.
    fn step(&mut self, k: u64) -> Result<StepRow, RunError> {
        let mut laps = Laps::start();
        let sim_time = self.read()?;
        let read_ms = laps.lap();
        let off_lane = self.update_scene()?;
        let scene_ms = laps.lap();
        let asked = self.ask(k, sim_time)?;
        let daemon_ms = laps.lap();
        self.apply()?;
        let apply_ms = laps.lap();
        let m = self.observe(k);
        let metrics_ms = laps.lap();
        self.advance()?;
        let sumo_ms = laps.lap();
        let row = StepRow {
            step: k,
            sim_time,
            vehicles: self.scene.len(),
            controlled: m.controlled,
            answered: asked.answered,
            fallback: asked.sources.sumo,
            model: asked.sources.model,
            off_lane,
            mean_speed: m.mean_speed,
            hard_accel: m.hard_accel,
            sharp_turn: m.sharp_turn,
            safety_flag: m.safety_flag,
            collisions: m.collisions,
            read_ms,
            scene_ms,
            daemon_ms,
            apply_ms,
            metrics_ms,
            sumo_ms,
            step_ms: read_ms + scene_ms + daemon_ms + apply_ms + metrics_ms + sumo_ms,
            daemon_total_us: asked.daemon_total_us,
            batch_sessions: asked.batch_sessions,
            batch_agents: asked.batch_agents,
        };
        self.csv.push(&row)?;
        self.series.push(&row);
        self.totals.add_step(&row);
        self.totals.sources.add(&asked.sources);
        Ok(row)
    }

    /// Reads every vehicle; returns the simulation time.
    fn read(&mut self) -> Result<f64, RunError> {
        let sim_time = self.sumo.time(self.py)?;
        self.sumo
            .read_vehicles(self.py, &self.map.index, &mut self.buf.reads)?;
        Ok(sim_time)
    }

    /// Updates the scene from the reads: vehicles gone, routes of those that changed lane,
    /// arrivals (removed), signals. Returns the controlled vehicles on no lane.
    fn update_scene(&mut self) -> Result<usize, RunError> {
        let py = self.py;
        for &g in self.sumo.gone() {
            self.metrics.forget(g);
        }
        let (sumo, selector, map, drive) = (&self.sumo, &self.selector, &self.map, self.drive);
        self.scene.update(
            &self.buf.reads,
            sumo.gone(),
            |agent| match sumo.info(agent) {
                Some(i) => (drive && selector.controls(&i.sumo_id), i.length, i.width),
                None => (false, 4.5, 1.8),
            },
            |a, b| map.fork(a, b),
        );
        for i in 0..self.scene.stale_routes().len() {
            let agent = self.scene.stale_routes()[i];
            let lane = self.scene.track(agent).map_or(NONE_U32, |t| t.state.lane);
            let route = &mut self.buf.route;
            let n = self.sumo.route_ahead(py, agent, lane, &self.map, route)?;
            let final_edge = n == 0 && self.map.internal.get(lane as usize) == Some(&false);
            self.scene.set_route(agent, route, n, final_edge);
        }
        let lengths = &self.map.lengths;
        self.scene.arrivals(
            |l| lengths.get(l as usize).copied(),
            ARRIVAL_SLACK_M,
            &mut self.buf.arrived,
        );
        if !self.buf.arrived.is_empty() {
            let arrived = &self.buf.arrived;
            // a bus removed before its last stop makes SUMO print warnings
            self.sumo.muted(py, |sumo| {
                arrived
                    .iter()
                    .try_for_each(|&agent| sumo.remove_arrived(py, agent))
            })?;
        }
        for &agent in &self.buf.arrived {
            self.scene.remove(agent);
            self.metrics.forget(agent);
            self.totals.arrivals += 1;
        }
        self.sumo
            .read_signals(py, &self.tls, &mut self.buf.signals)?;
        Ok(self.scene.controlled_off_lane())
    }

    /// Sends the step to the daemon and turns its answer (or its absence) into this step's
    /// actuations.
    fn ask(&mut self, k: u64, sim_time: f64) -> Result<Asked, RunError> {
        let Some(daemon) = self.daemon.as_mut() else {
            return Ok(Asked::default());
        };
        daemon.supervise();
        let c = daemon.client();
        let max = c
            .session()
            .map_or(self.args.max_agents as usize, |s| s.max_agents as usize);
        self.scene.request_order(max, &mut self.buf.order);
        let (scene, order, drive) = (&self.scene, &self.buf.order, self.drive);
        let answer = c.step(k, sim_time, &self.buf.signals, order.len(), |i| {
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
        let mut asked = Asked::default();
        let response;
        let controls: Option<&[AgentControl]> = match answer {
            StepAnswer::Answered(r) => {
                response = r;
                let h = response.user_header();
                let t = &h.times;
                asked.answered = true;
                asked.daemon_total_us = t.total_us;
                (asked.batch_sessions, asked.batch_agents) = (t.batch_sessions, t.batch_agents);
                for (s, v) in self.series.stages.iter_mut().zip([
                    t.queue_us,
                    t.ingest_us,
                    t.featurize_us,
                    t.planner_us,
                    t.motion_us,
                    t.total_us,
                ]) {
                    s.push(v as f64);
                }
                if h.errors > 0 && self.totals.partial_logged < WARNINGS_PER_KIND {
                    self.totals.partial_logged += 1;
                    tracing::warn!(
                        "hilod refused {} agent(s) of step {k} ({:?}, agent #{}): {}; SUMO drives them",
                        h.errors,
                        ErrorCode::from_u32(h.error),
                        h.error_agent,
                        read_str(&h.message)
                    );
                }
                if let Some(rt) = c.last_round_trip() {
                    self.series.round_trip.push(ms(rt));
                }
                Some(response.payload())
            }
            StepAnswer::Refused { code, message } => {
                if self.totals.refusals_logged < WARNINGS_PER_KIND {
                    self.totals.refusals_logged += 1;
                    tracing::warn!("hilod refused step {k} ({code:?}): {message}; SUMO drives it");
                }
                None
            }
            StepAnswer::Late | StepAnswer::Offline => None,
        };
        asked.sources = control::plan(
            &mut self.scene,
            &self.buf.order,
            controls,
            self.dt,
            &mut self.buf.acts,
        );
        Ok(asked)
    }

    /// Places each driven vehicle where its control leads and hands the rest to SUMO; a
    /// placement SUMO refuses hands that vehicle to SUMO for the step (logged).
    fn apply(&mut self) -> Result<(), RunError> {
        let py = self.py;
        let (acts, map, failed) = (&self.buf.acts, &self.map, &mut self.buf.failed);
        let remaps = &mut self.totals.remaps;
        failed.clear();
        // SUMO's warnings about placements go to its console log.
        self.sumo.muted(py, |sumo| -> Result<(), SumoError> {
            for act in acts {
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
                        *remaps += remap as u64;
                        if let Err(e) = sumo.place(py, agent, &placement) {
                            failed.push((agent, e.to_string()));
                            sumo.release(py, agent, None)?;
                        }
                    }
                    Actuation::Release { agent, onward } => {
                        let p = onward;
                        let placement = Placement {
                            x: p.x as f64,
                            y: p.y as f64,
                            angle_deg: sumo_angle(p.heading),
                            speed: p.speed as f64,
                            remap: false,
                            lane_hint: None,
                        };
                        sumo.release(py, agent, Some(&placement))?
                    }
                }
            }
            Ok(())
        })?;
        for (agent, e) in &self.buf.failed {
            if self.totals.place_failures < WARNINGS_PER_KIND as u64 {
                tracing::warn!("placing agent {agent} failed ({e}); SUMO drives it this step");
            }
            self.totals.place_failures += 1;
            if let Some(t) = self.scene.track_mut(*agent) {
                t.release();
            }
        }
        Ok(())
    }

    /// The closed-loop metrics of the step, with the parties of each new contact.
    fn observe(&mut self, k: u64) -> StepMetrics {
        self.scene.samples(&mut self.buf.samples);
        let m = self
            .metrics
            .observe(k, &self.buf.samples, &self.buf.sumo_collisions);
        for c in &self.metrics.collisions()[self.collision_details.len()..] {
            let party = |a: u64| {
                let mut p = CollisionParty::default();
                if let Some(t) = self.scene.track(a) {
                    let s = &t.state;
                    p.controlled = t.controlled;
                    (p.x, p.y) = self.sumo.origin().world(s.x as f64, s.y as f64);
                    (p.heading, p.speed, p.length) = (s.heading, s.speed, s.length);
                    p.lane = self
                        .map
                        .names
                        .get(s.lane as usize)
                        .cloned()
                        .unwrap_or_default();
                }
                p.sumo_id = self
                    .sumo
                    .info(a)
                    .map(|i| i.sumo_id.clone())
                    .unwrap_or_default();
                p
            };
            self.collision_details
                .push((party(c.pair.0), party(c.pair.1)));
        }
        m
    }

    /// Steps SUMO and reads its collision reports.
    fn advance(&mut self) -> Result<(), RunError> {
        self.sumo.step(self.py)?;
        self.sumo.reroute_remapped(self.py);
        self.sumo
            .collisions(self.py, &mut self.buf.sumo_collisions)?;
        Ok(())
    }

    fn progress_message(&self, row: &StepRow) -> String {
        let daemon = match &self.daemon {
            Some(_) => format!(
                " | daemon {:.1} ms | sumo-driven {:.1}%",
                row.daemon_ms,
                self.totals.sumo_driven_percent()
            ),
            None => String::new(),
        };
        format!(
            "| veh {} ctl {} | step {:.1} ms{daemon}",
            row.vehicles, row.controlled, row.step_ms,
        )
    }

    /// Winds down (session, daemon, SUMO) and writes the result files.
    fn finish(mut self, wall_s: f64, stopped_early: Option<String>) -> Result<Summary, RunError> {
        self.csv.finish()?;
        write_collisions(
            &self.out_dir.join("collisions.csv"),
            self.metrics.collisions(),
            &self.collision_details,
        )?;
        let daemon = match self.daemon.take() {
            Some(d) => d.finish(
                self.totals.sources,
                &mut self.series.round_trip,
                &mut self.series.stages,
            ),
            None => DaemonSummary::default(),
        };
        self.sumo.close(self.py)?;
        let t = &self.totals;
        if t.place_failures > 0 {
            tracing::warn!(
                "{} placements failed (SUMO drove those vehicles that step)",
                t.place_failures
            );
        }
        let events = self.metrics.totals();
        let n = t.steps.max(1) as f64;
        let args = self.args;
        let summary = Summary {
            scenario: args.scenario.to_string(),
            steps: t.steps,
            dt: args.dt,
            controller: self.controller.clone(),
            vehicles_controlled_peak: t.controlled_peak,
            km_driven: events.km_driven,
            avg_speed_mps: events.avg_speed_mps,
            hard_accel_per_km: events.hard_accel_per_km,
            sharp_turn_per_km: events.sharp_turn_per_km,
            safety_flag_per_km: events.safety_flag_per_km,
            collision_per_km: events.collision_per_km,
            collisions: events.collisions,
            daemon,
            bridge_step_ms: Percentiles::of(&mut self.series.step),
            bridge_split_ms: self.series.split(),
            sumo_collisions: events.sumo_collisions,
            events,
            vehicles: VehicleCounts {
                mean: t.vehicles_sum as f64 / n,
                peak: t.vehicles_peak,
                controlled_mean: t.controlled_sum as f64 / n,
            },
            control: args.control.to_string(),
            seed: args.seed,
            read_path: format!("{:?}", args.read_path).to_lowercase(),
            map: self.map.stats,
            stopped_early,
            wall_s,
            place_failures: t.place_failures,
            off_lane_vehicle_steps: t.off_lane_steps,
            arrivals_by_bridge: t.arrivals,
            remaps: t.remaps,
        };
        summary.write(self.out_dir)?;
        Ok(summary)
    }
}

/// Who drives the controlled vehicles, as the summary names it.
fn controller_name(
    args: &RunArgs,
    daemon: Option<&Daemon>,
    drive: bool,
) -> Result<String, RunError> {
    let controller = daemon.map_or("sumo", Daemon::controller).to_string();
    if args.record.is_none() {
        return Ok(controller);
    }
    if !daemon.is_some_and(Daemon::started_here) {
        return Err(DaemonError::NoDaemon(
            "record mode needs a hilod of its own, but one already answers on its prefix".into(),
        )
        .into());
    }
    Ok(if drive {
        tracing::info!("recording: {controller} drives; hilod writes the data");
        format!("{controller} (recording)")
    } else {
        tracing::info!("recording: SUMO's drivers drive every vehicle; hilod writes the data");
        "sumo (recording)".to_string()
    })
}

fn progress_bar(args: &RunArgs) -> ProgressBar {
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
    bar
}
