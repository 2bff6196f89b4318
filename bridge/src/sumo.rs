//! libsumo through the embedded interpreter: start, step, read every vehicle and signal, place
//! the vehicles hilo drives.
//!
//! Every hot call goes straight to the SWIG functions of `libsumo._libsumo` (one Python call per
//! value, no Python-level loop); Python objects are converted to Rust numbers at once. Vehicle
//! ids are Python strings that are kept (one per vehicle) and passed back on every call, so no
//! string is built on the way back. libsumo allows one simulation per process.
//!
//! Positions leave and enter this module in the session's local frame: world coordinates minus
//! the network's [`Origin`] (the centre of its bounding box), taken in f64, so that nothing
//! downstream loses precision on a georeferenced network far from (0, 0).

use crate::map::{LaneLink, LaneRaw, RoadMap, TlsRaw, lane_number};
use hilo_wire::{NONE_U32, Origin, ROUTE_LANES};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString, PyTuple};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Default SUMO speed mode (all checks on).
const SPEED_MODE_DEFAULT: i32 = 31;
/// Speed mode of a vehicle just handed back to SUMO: all checks but the one on the maximum
/// deceleration (bit 2), so that its driver may brake as hard as it must to keep a safe speed
/// behind what hilo's driver left it close to.
const SPEED_MODE_HANDOVER: i32 = SPEED_MODE_DEFAULT & !4;
/// Steps a vehicle handed back to SUMO keeps [`SPEED_MODE_HANDOVER`].
pub const HANDOVER_STEPS: u32 = 20;
/// `moveToXY` keepRoute: bit 0 only = onto the vehicle's own route, on a lane's centreline.
const KEEP_ROUTE_ON_LANE: i32 = 1;
/// Default SUMO lane-change mode.
const LANE_CHANGE_MODE_DEFAULT: i32 = 1621;
/// `moveToXY` keepRoute: bit 1 = exact position, bit 0 = map onto the vehicle's own route (so the
/// route is kept; with bit 0 clear an off-route position replaces the route by one edge).
pub const KEEP_ROUTE_EXACT_ON_ROUTE: i32 = 3;
/// `moveToXY` keepRoute: bit 1 only = exact position, mapped onto any lane (an edge off the route
/// replaces the route; see [`Sumo::reroute_remapped`]).
pub const KEEP_ROUTE_EXACT_ANYWHERE: i32 = 2;
/// `vehicle.remove` reason: the vehicle arrived.
const REMOVE_ARRIVED: i32 = 2;
/// How far (m) `moveToXY` looks for a lane of the route to map the vehicle onto.
const MATCH_THRESHOLD_M: f64 = 100.0;

/// Failure of a libsumo call.
#[derive(Debug, thiserror::Error)]
pub enum SumoError {
    /// `import libsumo` failed.
    #[error(
        "cannot import libsumo (is the venv with eclipse-sumo/libsumo found? see --python-venv): {0}"
    )]
    Import(PyErr),
    /// SUMO refused to start: its own reason (the `Error:` lines it printed), else libsumo's
    /// exception.
    #[error("SUMO could not start: {reason}")]
    Start {
        /// Why, in SUMO's words.
        reason: String,
    },
    /// A simulation step failed: SUMO's own reason, else libsumo's exception.
    #[error("SUMO stopped at time {time} s: {reason}")]
    Step {
        /// Simulation time of the step that failed, s.
        time: f64,
        /// Why, in SUMO's words.
        reason: String,
    },
    /// A libsumo call raised an exception.
    #[error("libsumo {call}: {source}")]
    Call {
        /// The call that failed.
        call: &'static str,
        /// What libsumo said.
        source: PyErr,
    },
    /// A libsumo call returned a value of an unexpected type.
    #[error("libsumo {call} returned {what}")]
    Unexpected {
        /// The call.
        call: &'static str,
        /// What was wrong.
        what: String,
    },
}

/// A libsumo domain (`lane`, `trafficlight`, …) and the ids of its objects.
fn domain_ids<'py>(
    py: Python<'py>,
    domain: &'static str,
) -> Result<(Bound<'py, PyAny>, Vec<String>), SumoError> {
    let d = py
        .import("libsumo")
        .map_err(SumoError::Import)?
        .getattr(domain)
        .ctx(domain)?;
    let ids = d
        .call_method0("getIDList")
        .and_then(|v| v.extract())
        .ctx("getIDList")?;
    Ok((d, ids))
}

/// Calls a per-vehicle getter (`getX(vehID)`) and converts its result.
fn call_getter<T: for<'a, 'py> FromPyObject<'a, 'py>>(
    py: Python<'_>,
    getter: &Py<PyAny>,
    id: &Bound<'_, PyString>,
    call: &'static str,
) -> Result<T, SumoError> {
    getter
        .bind(py)
        .call1((id,))
        .and_then(|v| v.extract().map_err(Into::into))
        .ctx(call)
}

trait Ctx<T> {
    fn ctx(self, call: &'static str) -> Result<T, SumoError>;
}

impl<T, E: Into<PyErr>> Ctx<T> for Result<T, E> {
    fn ctx(self, call: &'static str) -> Result<T, SumoError> {
        self.map_err(|e| SumoError::Call {
            call,
            source: e.into(),
        })
    }
}

/// How vehicle states are read every step (both give the same values; they differ in speed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReadPath {
    /// One getter call per vehicle and value (`getPosition`, `getAngle`, …).
    Getters,
    /// One variable subscription per vehicle; one `getAllSubscriptionResults` per step.
    Subscriptions,
}

/// What SUMO is started with.
#[derive(Debug, Clone)]
pub struct SumoOptions {
    /// The `.sumocfg` file.
    pub config: PathBuf,
    /// Step length, s.
    pub dt: f64,
    /// SUMO's random seed.
    pub seed: u64,
    /// Folder every SUMO output is redirected into (absolute or relative to the working dir).
    pub output_dir: PathBuf,
    /// More SUMO options, appended last.
    pub extra_args: Vec<String>,
}

impl SumoOptions {
    /// The argument vector for `libsumo.start`.
    ///
    /// Outputs: SUMO prepends `--output-prefix` to the *last path component* of each output path,
    /// after resolving it against the folder of the file that declares it (config, additional
    /// file). A prefix made of `../` up to the root followed by the absolute output folder therefore
    /// lands every output — those of the config, of additional files (detectors) and our own log —
    /// in `output_dir`, and nothing is written next to a (possibly read-only) scenario.
    pub fn args(&self) -> Result<Vec<String>, std::io::Error> {
        let out = std::path::absolute(&self.output_dir)?;
        let config = std::path::absolute(&self.config)?;
        let prefix = output_prefix(&out);
        let mut args = vec![
            "sumo".to_string(),
            "-c".to_string(),
            config.to_string_lossy().into_owned(),
            "--step-length".to_string(),
            format!("{}", self.dt),
            "--seed".to_string(),
            self.seed.to_string(),
            "--collision.action".to_string(),
            "warn".to_string(),
            "--collision.check-junctions".to_string(),
            // SUMO's default reports a "collision" whenever a gap falls below the follower's
            // minGap (2.5 m): a check of its own car-following models. The metric counts contacts
            // (docs/architecture.md), so only bumpers that meet or overlap are reported.
            "--collision.mingap-factor".to_string(),
            "0".to_string(),
            "--no-step-log".to_string(),
            "--log".to_string(),
            "sumo.log".to_string(),
            "--output-prefix".to_string(),
            prefix,
        ];
        args.extend(self.extra_args.iter().cloned());
        Ok(args)
    }
}

/// The `--output-prefix` that redirects every output path into `out` (absolute).
pub fn output_prefix(out: &Path) -> String {
    let rel = out.to_string_lossy();
    let rel = rel.trim_start_matches('/');
    let mut p = "../".repeat(64);
    p.push_str(rel);
    if !p.ends_with('/') {
        p.push('/');
    }
    p
}

/// Where to put a vehicle hilo drives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement<'a> {
    /// Front bumper centre x, m (local frame).
    pub x: f64,
    /// Front bumper centre y, m (local frame).
    pub y: f64,
    /// SUMO angle, degrees clockwise from north.
    pub angle_deg: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// Map onto whatever lane is there (the vehicle left its route): the route is replaced and
    /// recomputed to the old destination after the step. Otherwise the vehicle is mapped onto its
    /// own route, which is kept.
    pub remap: bool,
    /// When remapping: the lane (SUMO's edge id and index) to prefer, the nearest one running the
    /// vehicle's way. Left to itself, SUMO ranks distance above direction and may map a vehicle
    /// that swung wide onto the opposite lane, where it would drive against the traffic. SUMO
    /// heeds the hint only while the vehicle is within half the lane's width of it.
    pub lane_hint: Option<(&'a str, i32)>,
}

/// One vehicle as read from SUMO this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleRead {
    /// hilo's id of the vehicle (stable while it is in the simulation).
    pub agent: u64,
    /// Front bumper centre x, m (local frame).
    pub x: f64,
    /// Front bumper centre y, m (local frame).
    pub y: f64,
    /// SUMO angle: degrees clockwise from north.
    pub angle_deg: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// SUMO's acceleration, m/s², read on a vehicle's first step only (NaN afterwards with the getters).
    pub accel: f64,
    /// Map index of the lane, or [`NONE_U32`].
    pub lane: u32,
    /// Position along the lane, m.
    pub lane_pos: f64,
}

/// What is known about a vehicle for as long as it is in the simulation.
#[derive(Debug)]
pub struct VehicleInfo {
    /// SUMO's vehicle id.
    pub sumo_id: String,
    /// Length, m.
    pub length: f32,
    /// Width, m.
    pub width: f32,
    /// SUMO's id as a Python string, passed back on every call.
    handle: Py<PyString>,
    /// Step generation in which the vehicle was last seen.
    seen: u64,
    /// Whether a variable subscription is active for it.
    subscribed: bool,
    /// Whether hilo currently overrides its speed (speed mode 0).
    remote: bool,
    /// Steps since hilo last drove it, up to [`HANDOVER_STEPS`] (then 0: SUMO's for good).
    handover: u32,
    /// Destination edge to route to after a placement off the route.
    reroute_to: Option<String>,
}

/// Python function handles (unbound, so they can live in a struct).
struct Funcs {
    step: Py<PyAny>,
    close: Py<PyAny>,
    get_time: Py<PyAny>,
    id_list: Py<PyAny>,
    position: Py<PyAny>,
    angle: Py<PyAny>,
    speed: Py<PyAny>,
    accel: Py<PyAny>,
    lane_id: Py<PyAny>,
    lane_pos: Py<PyAny>,
    length: Py<PyAny>,
    width: Py<PyAny>,
    subscribe: Py<PyAny>,
    all_subscriptions: Py<PyAny>,
    next_links: Py<PyAny>,
    best_lanes: Py<PyAny>,
    move_to_xy: Py<PyAny>,
    remove: Py<PyAny>,
    route: Py<PyAny>,
    change_target: Py<PyAny>,
    set_speed: Py<PyAny>,
    speed_mode: Py<PyAny>,
    lane_change_mode: Py<PyAny>,
    tls_state: Py<PyAny>,
    collisions: Py<PyAny>,
    min_expected: Py<PyAny>,
}

/// Subscription variable ids, as Python ints (keys of the result dicts).
struct Vars {
    list: Py<PyTuple>,
    position: Py<PyAny>,
    angle: Py<PyAny>,
    speed: Py<PyAny>,
    accel: Py<PyAny>,
    lane_id: Py<PyAny>,
    lane_pos: Py<PyAny>,
}

/// A running SUMO simulation.
pub struct Sumo {
    f: Funcs,
    vars: Vars,
    read_path: ReadPath,
    vehicles: HashMap<u64, VehicleInfo>,
    by_name: HashMap<String, u64>,
    next_agent: u64,
    generation: u64,
    gone: Vec<u64>,
    open: bool,
    console: Console,
    origin: Origin,
}

fn get<'py>(m: &Bound<'py, PyAny>, name: &'static str) -> Result<Py<PyAny>, SumoError> {
    m.getattr(name).map(Bound::unbind).ctx(name)
}

impl Sumo {
    /// Imports libsumo and starts the simulation.
    pub fn start(
        py: Python<'_>,
        opts: &SumoOptions,
        read_path: ReadPath,
    ) -> Result<Self, SumoError> {
        let libsumo = py.import("libsumo").map_err(SumoError::Import)?;
        let l = libsumo.getattr("_libsumo").map_err(SumoError::Import)?;
        let tc = libsumo.getattr("constants").map_err(SumoError::Import)?;
        let args = opts.args().map_err(|e| SumoError::Unexpected {
            call: "start",
            what: format!("bad path: {e}"),
        })?;
        std::fs::create_dir_all(&opts.output_dir).map_err(|e| SumoError::Unexpected {
            call: "start",
            what: format!("cannot create {}: {e}", opts.output_dir.display()),
        })?;
        let console = Console::redirect(py, &opts.output_dir.join("console.log"))?;
        let mark = console.mark();
        let started = console.quiet(py, || {
            libsumo.getattr("start").and_then(|s| s.call1((args,)))
        });
        started.map_err(|e| SumoError::Start {
            reason: console.reason_since(mark, &e),
        })?;
        let origin = net_origin(&libsumo)?;
        let var = |name: &'static str| -> Result<Py<PyAny>, SumoError> { get(&tc, name) };
        let position = var("VAR_POSITION")?;
        let angle = var("VAR_ANGLE")?;
        let speed = var("VAR_SPEED")?;
        let accel = var("VAR_ACCELERATION")?;
        let lane_id = var("VAR_LANE_ID")?;
        let lane_pos = var("VAR_LANEPOSITION")?;
        let list = PyTuple::new(py, [&position, &angle, &speed, &accel, &lane_id, &lane_pos])
            .ctx("subscription variables")?
            .unbind();
        Ok(Self {
            f: Funcs {
                step: get(&l, "simulation_step")?,
                close: get(&libsumo, "close")?,
                get_time: get(&l, "simulation_getTime")?,
                id_list: get(&l, "vehicle_getIDList")?,
                position: get(&l, "vehicle_getPosition")?,
                angle: get(&l, "vehicle_getAngle")?,
                speed: get(&l, "vehicle_getSpeed")?,
                accel: get(&l, "vehicle_getAcceleration")?,
                lane_id: get(&l, "vehicle_getLaneID")?,
                lane_pos: get(&l, "vehicle_getLanePosition")?,
                length: get(&l, "vehicle_getLength")?,
                width: get(&l, "vehicle_getWidth")?,
                subscribe: get(&l, "vehicle_subscribe")?,
                all_subscriptions: get(&l, "vehicle_getAllSubscriptionResults")?,
                next_links: get(&l, "vehicle_getNextLinks")?,
                best_lanes: get(&l, "vehicle_getBestLanes")?,
                move_to_xy: get(&l, "vehicle_moveToXY")?,
                remove: get(&l, "vehicle_remove")?,
                route: get(&l, "vehicle_getRoute")?,
                change_target: get(&l, "vehicle_changeTarget")?,
                set_speed: get(&l, "vehicle_setSpeed")?,
                speed_mode: get(&l, "vehicle_setSpeedMode")?,
                lane_change_mode: get(&l, "vehicle_setLaneChangeMode")?,
                tls_state: get(&l, "trafficlight_getRedYellowGreenState")?,
                collisions: get(&l, "simulation_getCollisions")?,
                min_expected: get(&l, "simulation_getMinExpectedNumber")?,
            },
            vars: Vars {
                list,
                position,
                angle,
                speed,
                accel,
                lane_id,
                lane_pos,
            },
            read_path,
            vehicles: HashMap::new(),
            by_name: HashMap::new(),
            next_agent: 1,
            generation: 0,
            gone: Vec::new(),
            open: true,
            console,
            origin,
        })
    }

    /// The world coordinates of the local frame's (0, 0).
    pub fn origin(&self) -> Origin {
        self.origin
    }

    /// Advances the simulation by one step.
    pub fn step(&self, py: Python<'_>) -> Result<(), SumoError> {
        let mark = self.console.mark();
        match self
            .console
            .quiet(py, || self.f.step.bind(py).call1((0.0f64,)))
        {
            Ok(_) => Ok(()),
            Err(e) => Err(SumoError::Step {
                time: self.time(py).unwrap_or(f64::NAN),
                reason: self.console.reason_since(mark, &e),
            }),
        }
    }

    /// Simulation time, s.
    pub fn time(&self, py: Python<'_>) -> Result<f64, SumoError> {
        self.f
            .get_time
            .bind(py)
            .call0()
            .and_then(|t| t.extract())
            .ctx("getTime")
    }

    /// Vehicles that are loaded but not yet arrived (in the network or waiting to depart).
    pub fn expected_vehicles(&self, py: Python<'_>) -> Result<i64, SumoError> {
        self.f
            .min_expected
            .bind(py)
            .call0()
            .and_then(|t| t.extract())
            .ctx("getMinExpectedNumber")
    }

    /// Information about a vehicle currently in the simulation.
    pub fn info(&self, agent: u64) -> Option<&VehicleInfo> {
        self.vehicles.get(&agent)
    }

    /// hilo's id for SUMO's vehicle id, if that vehicle is in the simulation.
    pub fn agent_of(&self, sumo_id: &str) -> Option<u64> {
        self.by_name.get(sumo_id).copied()
    }

    /// Agents that left the simulation during the last [`Sumo::read_vehicles`].
    pub fn gone(&self) -> &[u64] {
        &self.gone
    }

    /// Reads every vehicle in the simulation into `out` (cleared first), in SUMO's order.
    ///
    /// `lanes` maps SUMO lane ids to map indices. Vehicles seen for the first time get a new agent
    /// id (and their length and width are read once); vehicles no longer present are listed by
    /// [`Sumo::gone`].
    pub fn read_vehicles(
        &mut self,
        py: Python<'_>,
        lanes: &HashMap<String, u32>,
        out: &mut Vec<VehicleRead>,
    ) -> Result<(), SumoError> {
        out.clear();
        self.generation += 1;
        let ids = self.f.id_list.bind(py).call0().ctx("vehicle.getIDList")?;
        let ids = ids
            .cast_into::<PyTuple>()
            .map_err(|e| SumoError::Unexpected {
                call: "vehicle.getIDList",
                what: e.to_string(),
            })?;
        match self.read_path {
            ReadPath::Getters => {
                for id in ids.iter() {
                    let id = id
                        .cast_into::<PyString>()
                        .map_err(|e| SumoError::Unexpected {
                            call: "vehicle.getIDList",
                            what: e.to_string(),
                        })?;
                    let (agent, new) = self.see(py, &id)?;
                    out.push(self.read_one(py, agent, &id, lanes, new)?);
                }
            }
            ReadPath::Subscriptions => {
                let results = self
                    .f
                    .all_subscriptions
                    .bind(py)
                    .call0()
                    .ctx("getAllSubscriptionResults")?;
                let results = results
                    .cast_into::<PyDict>()
                    .map_err(|e| SumoError::Unexpected {
                        call: "getAllSubscriptionResults",
                        what: e.to_string(),
                    })?;
                for id in ids.iter() {
                    let id = id
                        .cast_into::<PyString>()
                        .map_err(|e| SumoError::Unexpected {
                            call: "vehicle.getIDList",
                            what: e.to_string(),
                        })?;
                    let (agent, _) = self.see(py, &id)?;
                    let row = match results.get_item(&id).ctx("subscription results")? {
                        Some(d) => self.read_subscribed(py, agent, &d, lanes)?,
                        None => self.read_one(py, agent, &id, lanes, true)?,
                    };
                    out.push(row);
                    let info = self
                        .vehicles
                        .get_mut(&agent)
                        .expect("seen vehicle is registered: this is a bug");
                    if !info.subscribed {
                        self.f
                            .subscribe
                            .bind(py)
                            .call1((&id, self.vars.list.bind(py)))
                            .ctx("vehicle.subscribe")?;
                        info.subscribed = true;
                    }
                }
            }
        }
        self.gone.clear();
        let generation = self.generation;
        self.gone.extend(
            self.vehicles
                .iter()
                .filter(|(_, v)| v.seen != generation)
                .map(|(a, _)| *a),
        );
        self.gone.sort_unstable();
        for agent in &self.gone {
            if let Some(v) = self.vehicles.remove(agent) {
                self.by_name.remove(&v.sumo_id);
            }
        }
        Ok(())
    }

    /// Registers `id` as seen this step; returns its agent id and whether it is new.
    fn see(&mut self, py: Python<'_>, id: &Bound<'_, PyString>) -> Result<(u64, bool), SumoError> {
        let name = id.to_str().ctx("vehicle id")?;
        if let Some(&agent) = self.by_name.get(name) {
            if let Some(v) = self.vehicles.get_mut(&agent) {
                v.seen = self.generation;
            }
            return Ok((agent, false));
        }
        let agent = self.next_agent;
        self.next_agent += 1;
        let length: f64 = call_getter(py, &self.f.length, id, "getLength")?;
        let width: f64 = call_getter(py, &self.f.width, id, "getWidth")?;
        self.by_name.insert(name.to_string(), agent);
        self.vehicles.insert(
            agent,
            VehicleInfo {
                sumo_id: name.to_string(),
                length: length as f32,
                width: width as f32,
                handle: id.clone().unbind(),
                seen: self.generation,
                subscribed: false,
                remote: false,
                handover: 0,
                reroute_to: None,
            },
        );
        Ok((agent, true))
    }

    fn read_one(
        &self,
        py: Python<'_>,
        agent: u64,
        id: &Bound<'_, PyString>,
        lanes: &HashMap<String, u32>,
        with_accel: bool,
    ) -> Result<VehicleRead, SumoError> {
        let f = &self.f;
        let (x, y): (f64, f64) = call_getter(py, &f.position, id, "getPosition")?;
        let (x, y) = self.origin.local(x, y);
        let angle_deg: f64 = call_getter(py, &f.angle, id, "getAngle")?;
        let speed: f64 = call_getter(py, &f.speed, id, "getSpeed")?;
        // The scene differences speeds once a vehicle has been seen; SUMO's own value is only
        // needed on its first step (one call fewer per vehicle and step).
        let accel: f64 = if with_accel {
            call_getter(py, &f.accel, id, "getAcceleration")?
        } else {
            f64::NAN
        };
        let lane = f.lane_id.bind(py).call1((id,)).ctx("getLaneID")?;
        let lane = lane_index(&lane, lanes)?;
        let lane_pos: f64 = call_getter(py, &f.lane_pos, id, "getLanePosition")?;
        Ok(VehicleRead {
            agent,
            x,
            y,
            angle_deg,
            speed,
            accel,
            lane,
            lane_pos,
        })
    }

    fn read_subscribed(
        &self,
        py: Python<'_>,
        agent: u64,
        d: &Bound<'_, PyAny>,
        lanes: &HashMap<String, u32>,
    ) -> Result<VehicleRead, SumoError> {
        let d = d.cast::<PyDict>().map_err(|e| SumoError::Unexpected {
            call: "subscription results",
            what: e.to_string(),
        })?;
        let item = |k: &Py<PyAny>| -> Result<Bound<'_, PyAny>, SumoError> {
            d.get_item(k.bind(py))
                .ctx("subscription results")?
                .ok_or_else(|| SumoError::Unexpected {
                    call: "subscription results",
                    what: "a missing variable".into(),
                })
        };
        let (x, y): (f64, f64) = item(&self.vars.position)?.extract().ctx("position")?;
        let (x, y) = self.origin.local(x, y);
        Ok(VehicleRead {
            agent,
            x,
            y,
            angle_deg: item(&self.vars.angle)?.extract().ctx("angle")?,
            speed: item(&self.vars.speed)?.extract().ctx("speed")?,
            accel: item(&self.vars.accel)?.extract().ctx("acceleration")?,
            lane: lane_index(&item(&self.vars.lane_id)?, lanes)?,
            lane_pos: item(&self.vars.lane_pos)?.extract().ctx("lane position")?,
        })
    }

    /// The next lanes ahead of `agent` on its route (for each upcoming link: the internal `via`
    /// lane, then the approached lane), as map indices, at most [`ROUTE_LANES`]. Returns how many
    /// entries of `out` are valid.
    ///
    /// They continue SUMO's best lane of the vehicle's edge (`getBestLanes`: the lane from which
    /// the route goes on furthest without a lane change). When that is not the vehicle's own lane
    /// `lane`, the route starts from another lane of the edge and the daemon sees the lane change
    /// the route needs as soon as the vehicle is on the edge, not where the lane ends.
    pub fn route_ahead(
        &self,
        py: Python<'_>,
        agent: u64,
        lane: u32,
        map: &RoadMap,
        out: &mut [u32; ROUTE_LANES],
    ) -> Result<u32, SumoError> {
        out.fill(NONE_U32);
        let Some(v) = self.vehicles.get(&agent) else {
            return Ok(0);
        };
        if let Some(n) = self.best_lane_route(py, v, lane, map, out)? {
            return Ok(n);
        }
        let links = self
            .f
            .next_links
            .bind(py)
            .call1((v.handle.bind(py),))
            .ctx("getNextLinks")?;
        let mut n = 0usize;
        for link in links.try_iter().ctx("getNextLinks")? {
            let link = link.ctx("getNextLinks")?;
            // (approachedLane, hasPrio, isOpen, hasFoe, approachedInternal, state, direction, length)
            let approached: String = link
                .get_item(0)
                .and_then(|v| v.extract())
                .ctx("getNextLinks")?;
            let via: String = link
                .get_item(4)
                .and_then(|v| v.extract())
                .ctx("getNextLinks")?;
            for lane in [via, approached] {
                if n == ROUTE_LANES {
                    return Ok(n as u32);
                }
                if let Some(&i) = map.index.get(&lane) {
                    out[n] = i;
                    n += 1;
                }
            }
        }
        Ok(n as u32)
    }

    /// The route ahead from the best lane of the vehicle's edge, when that is another lane than
    /// its own `lane`; `None` when it is its own lane (or SUMO has no best lanes for it).
    fn best_lane_route(
        &self,
        py: Python<'_>,
        v: &VehicleInfo,
        lane: u32,
        map: &RoadMap,
        out: &mut [u32; ROUTE_LANES],
    ) -> Result<Option<u32>, SumoError> {
        let Some(own) = map.names.get(lane as usize) else {
            return Ok(None);
        };
        let best = self
            .f
            .best_lanes
            .bind(py)
            .call1((v.handle.bind(py),))
            .ctx("getBestLanes")?;
        // (laneID, length, occupation, offset, allowsContinuation, nextLanes)
        let best: Vec<(String, f64, f64, i32, bool, Vec<String>)> =
            best.extract().ctx("getBestLanes")?;
        let Some(mine) = best.iter().find(|b| &b.0 == own) else {
            return Ok(None);
        };
        if mine.3 == 0 {
            return Ok(None);
        }
        // The lane `offset` lanes over (SUMO numbers lanes from the right, offset > 0 is left).
        let Some(target) = lane_number(own)
            .and_then(|k| k.checked_add_signed(mine.3))
            .and_then(|k| best.iter().find(|b| lane_number(&b.0) == Some(k)))
        else {
            return Ok(None);
        };
        let mut n = 0usize;
        let lanes: Vec<u32> = target
            .5
            .iter()
            .filter_map(|l| map.index.get(l).copied())
            .collect();
        for w in lanes.windows(2) {
            for l in map.via(w[0], w[1]).into_iter().chain([w[1]]) {
                if n == ROUTE_LANES {
                    return Ok(Some(n as u32));
                }
                out[n] = l;
                n += 1;
            }
        }
        Ok((n > 0).then_some(n as u32))
    }

    /// Places `agent` at the exact pose and sets its speed (see [`Placement`]).
    pub fn place(
        &mut self,
        py: Python<'_>,
        agent: u64,
        p: &Placement<'_>,
    ) -> Result<(), SumoError> {
        let Some(v) = self.vehicles.get_mut(&agent) else {
            return Ok(());
        };
        let id = v.handle.bind(py);
        if !v.remote {
            self.f
                .speed_mode
                .bind(py)
                .call1((id, 0))
                .ctx("setSpeedMode")?;
            self.f
                .lane_change_mode
                .bind(py)
                .call1((id, 0))
                .ctx("setLaneChangeMode")?;
            v.remote = true;
        }
        let keep_route = if p.remap {
            // Remember where the trip ends: mapping off the route replaces the route by one edge.
            let route = self.f.route.bind(py).call1((id,)).ctx("getRoute")?;
            let route = route
                .cast_into::<PyTuple>()
                .map_err(|e| SumoError::Unexpected {
                    call: "getRoute",
                    what: e.to_string(),
                })?;
            if let Some(last) = route.iter().last() {
                v.reroute_to = Some(last.extract().ctx("getRoute")?);
            }
            KEEP_ROUTE_EXACT_ANYWHERE
        } else {
            KEEP_ROUTE_EXACT_ON_ROUTE
        };
        let (x, y) = self.origin.world(p.x, p.y);
        let (edge, lane) = p.lane_hint.filter(|_| p.remap).unwrap_or(("", -1));
        self.f
            .move_to_xy
            .bind(py)
            .call1((
                id,
                edge,
                lane,
                x,
                y,
                p.angle_deg,
                keep_route,
                MATCH_THRESHOLD_M,
            ))
            .ctx("moveToXY")?;
        self.f
            .set_speed
            .bind(py)
            .call1((id, p.speed))
            .ctx("setSpeed")?;
        Ok(())
    }

    /// After a step: vehicles placed with [`Placement::remap`] get a new route from the edge they
    /// are now on to their old destination (`changeTarget`). Returns how many were rerouted;
    /// a vehicle that cannot be routed keeps its one-edge route and ends its trip there.
    pub fn reroute_remapped(&mut self, py: Python<'_>) -> u32 {
        if self.vehicles.values().all(|v| v.reroute_to.is_none()) {
            return 0;
        }
        self.console.mute(py);
        let mut n = 0;
        for v in self.vehicles.values_mut() {
            let Some(dest) = v.reroute_to.take() else {
                continue;
            };
            match self
                .f
                .change_target
                .bind(py)
                .call1((v.handle.bind(py), &dest))
            {
                Ok(_) => n += 1,
                Err(e) => tracing::debug!("rerouting {} to {dest} failed: {e}", v.sumo_id),
            }
        }
        self.console.unmute(py);
        n
    }

    /// Runs `f` (a batch of calls that may make SUMO print warnings, such as placements) with
    /// SUMO's console output going to the console log. Do not log from `f`: it would go there too.
    pub fn muted<R>(&mut self, py: Python<'_>, f: impl FnOnce(&mut Self) -> R) -> R {
        self.console.mute(py);
        let r = f(self);
        self.console.unmute(py);
        r
    }

    /// Removes `agent` from the simulation as arrived (its trip ends; tripinfo is written).
    pub fn remove_arrived(&mut self, py: Python<'_>, agent: u64) -> Result<(), SumoError> {
        let Some(v) = self.vehicles.remove(&agent) else {
            return Ok(());
        };
        self.by_name.remove(&v.sumo_id);
        self.f
            .remove
            .bind(py)
            .call1((v.handle.bind(py), REMOVE_ARRIVED))
            .ctx("vehicle.remove")?;
        Ok(())
    }

    /// Hands `agent` back to SUMO's own driver model (for this step, or for good).
    ///
    /// SUMO keeps the lateral offset a vehicle was placed with, and its own driver never steers
    /// back to the lane's centre: a vehicle hilo left between two lanes would drive on there,
    /// into the next lane's traffic. So the first step of a handover places the vehicle where
    /// `onward` is (one step ahead at its speed and heading) on the centreline of its lane, at that
    /// speed; from the next step SUMO's driver chooses the speed. For [`HANDOVER_STEPS`] it may
    /// brake beyond its deceleration limit ([`SPEED_MODE_HANDOVER`]), behind what hilo's driver
    /// left it close to; then every check of SUMO's default applies again. Without `onward` (a
    /// placement SUMO refused) the vehicle is left where it is.
    pub fn release(
        &mut self,
        py: Python<'_>,
        agent: u64,
        onward: Option<&Placement<'_>>,
    ) -> Result<(), SumoError> {
        let Some(v) = self.vehicles.get_mut(&agent) else {
            return Ok(());
        };
        let id = v.handle.bind(py);
        let first = v.remote;
        if first {
            v.remote = false;
            v.handover = 1;
            self.f
                .lane_change_mode
                .bind(py)
                .call1((id, LANE_CHANGE_MODE_DEFAULT))
                .ctx("setLaneChangeMode")?;
            self.f
                .speed_mode
                .bind(py)
                .call1((id, SPEED_MODE_HANDOVER))
                .ctx("setSpeedMode")?;
        } else if v.handover > 0 {
            v.handover += 1;
        }
        let centred = match onward.filter(|_| first) {
            Some(p) => {
                let (x, y) = self.origin.world(p.x, p.y);
                // Not found on a lane of its route nearby: SUMO's driver takes it where it is.
                self.f
                    .move_to_xy
                    .bind(py)
                    .call1((
                        id,
                        "",
                        -1,
                        x,
                        y,
                        p.angle_deg,
                        KEEP_ROUTE_ON_LANE,
                        MATCH_THRESHOLD_M,
                    ))
                    .is_ok()
                    && self.f.set_speed.bind(py).call1((id, p.speed)).is_ok()
            }
            None => false,
        };
        if (first && !centred) || v.handover == 2 {
            self.f
                .set_speed
                .bind(py)
                .call1((id, -1.0f64))
                .ctx("setSpeed")?;
        }
        if v.handover >= HANDOVER_STEPS {
            v.handover = 0;
            self.f
                .speed_mode
                .bind(py)
                .call1((id, SPEED_MODE_DEFAULT))
                .ctx("setSpeedMode")?;
        }
        Ok(())
    }

    /// Writes the `SIGNAL_*` code of every link of every traffic light into `out`, traffic light
    /// `tls[k]` starting at `bases[k]`.
    pub fn read_signals(
        &self,
        py: Python<'_>,
        tls: &[TlsSlots],
        out: &mut [u8],
    ) -> Result<(), SumoError> {
        for t in tls {
            let state = self
                .f
                .tls_state
                .bind(py)
                .call1((t.handle.bind(py),))
                .ctx("getRedYellowGreenState")?;
            let state = state
                .cast_into::<PyString>()
                .map_err(|e| SumoError::Unexpected {
                    call: "getRedYellowGreenState",
                    what: e.to_string(),
                })?;
            let s = state.to_str().ctx("getRedYellowGreenState")?;
            let base = t.base as usize;
            for (i, c) in s.bytes().take(t.count as usize).enumerate() {
                if let Some(slot) = out.get_mut(base + i) {
                    *slot = crate::signals::code(c);
                }
            }
        }
        Ok(())
    }

    /// Pairs of agents SUMO reported as colliding during the last step.
    pub fn collisions(&self, py: Python<'_>, out: &mut Vec<(u64, u64)>) -> Result<(), SumoError> {
        out.clear();
        let list = self.f.collisions.bind(py).call0().ctx("getCollisions")?;
        for c in list.try_iter().ctx("getCollisions")? {
            let c = c.ctx("getCollisions")?;
            let collider: String = c
                .getattr("collider")
                .and_then(|v| v.extract())
                .ctx("collision.collider")?;
            let victim: String = c
                .getattr("victim")
                .and_then(|v| v.extract())
                .ctx("collision.victim")?;
            if let (Some(a), Some(b)) = (self.agent_of(&collider), self.agent_of(&victim)) {
                out.push((a, b));
            }
        }
        Ok(())
    }

    /// Every lane of the network, internal lanes included, in SUMO's order (shapes in the local
    /// frame).
    pub fn lanes(&self, py: Python<'_>) -> Result<Vec<LaneRaw>, SumoError> {
        let (l, ids) = domain_ids(py, "lane")?;
        let mut lanes = Vec::with_capacity(ids.len());
        for id in ids {
            let call = |m: &'static str| l.call_method1(m, (&id,)).ctx(m);
            let shape: Vec<(f64, f64)> = call("getShape")?.extract().ctx("lane.getShape")?;
            let shape = shape
                .into_iter()
                .map(|(x, y)| self.origin.local(x, y))
                .collect();
            let mut links = Vec::new();
            for link in call("getLinks")?.try_iter().ctx("lane.getLinks")? {
                let link = link.ctx("lane.getLinks")?;
                let to: String = link
                    .get_item(0)
                    .and_then(|v| v.extract())
                    .ctx("lane.getLinks")?;
                let yields_to: Vec<String> = l
                    .call_method1("getFoes", (&id, &to))
                    .and_then(|v| v.extract())
                    .ctx("lane.getFoes")?;
                links.push(LaneLink {
                    yields_to,
                    to,
                    priority: link
                        .get_item(1)
                        .and_then(|v| v.extract())
                        .ctx("lane.getLinks")?,
                    via: link
                        .get_item(4)
                        .and_then(|v| v.extract())
                        .ctx("lane.getLinks")?,
                });
            }
            let internal_foes: Vec<String> = if id.starts_with(':') {
                call("getInternalFoes")?
                    .extract()
                    .ctx("lane.getInternalFoes")?
            } else {
                Vec::new()
            };
            lanes.push(LaneRaw {
                internal_foes,
                edge: call("getEdgeID")?.extract().ctx("lane.getEdgeID")?,
                speed_limit: call("getMaxSpeed")?.extract().ctx("lane.getMaxSpeed")?,
                width: call("getWidth")?.extract().ctx("lane.getWidth")?,
                length: call("getLength")?.extract().ctx("lane.getLength")?,
                id,
                shape,
                links,
            });
        }
        Ok(lanes)
    }

    /// Every traffic light with its controlled links (per link index: `(from, to, via)` lanes).
    pub fn traffic_lights(&self, py: Python<'_>) -> Result<Vec<TlsRaw>, SumoError> {
        let (t, ids) = domain_ids(py, "trafficlight")?;
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            let links: Vec<Vec<(String, String, String)>> = t
                .call_method1("getControlledLinks", (&id,))
                .and_then(|v| v.extract())
                .ctx("trafficlight.getControlledLinks")?;
            out.push(TlsRaw { id, links });
        }
        Ok(out)
    }

    /// Python handles for the traffic lights of `slots`, for [`Sumo::read_signals`].
    pub fn tls_handles(&self, py: Python<'_>, slots: &crate::map::SignalSlots) -> Vec<TlsSlots> {
        slots
            .lights()
            .iter()
            .map(|l| TlsSlots {
                handle: PyString::new(py, &l.id).unbind(),
                base: l.base,
                count: l.count,
            })
            .collect()
    }

    /// Ends the simulation (also done on drop).
    pub fn close(&mut self, py: Python<'_>) -> Result<(), SumoError> {
        if self.open {
            self.open = false;
            self.console
                .quiet(py, || self.f.close.bind(py).call0())
                .ctx("close")?;
            self.console.release(py);
        }
        Ok(())
    }
}

impl Drop for Sumo {
    fn drop(&mut self) {
        if self.open {
            Python::attach(|py| {
                let _ = self.close(py);
            });
        }
    }
}

/// SUMO prints its warnings (collisions, emergency braking, teleports) on stderr, where they
/// would break the progress bar, besides writing them into its `--log`. While SUMO works
/// (start, step, close) file descriptor 2 points at `console.log` in the SUMO output folder, and
/// is restored afterwards (two `dup2` per step, through Python's `os`).
struct Console {
    dup2: Py<PyAny>,
    close: Py<PyAny>,
    saved: i32,
    sink: i32,
    path: PathBuf,
}

impl Console {
    fn redirect(py: Python<'_>, path: &Path) -> Result<Self, SumoError> {
        let os = py.import("os").ctx("import os")?;
        let flags: i32 = ["O_WRONLY", "O_CREAT", "O_TRUNC", "O_APPEND"]
            .iter()
            .map(|f| os.getattr(*f).and_then(|v| v.extract::<i32>()))
            .sum::<PyResult<i32>>()
            .ctx("os flags")?;
        let sink: i32 = os
            .call_method1("open", (path.to_string_lossy().as_ref(), flags, 0o644))
            .and_then(|v| v.extract())
            .ctx("os.open")?;
        let saved: i32 = os
            .call_method1("dup", (2,))
            .and_then(|v| v.extract())
            .ctx("os.dup")?;
        Ok(Self {
            dup2: get(os.as_any(), "dup2")?,
            close: get(os.as_any(), "close")?,
            saved,
            sink,
            path: path.to_path_buf(),
        })
    }

    /// Where the log ends now: what SUMO prints from here on is [`Console::reason_since`]'s.
    fn mark(&self) -> u64 {
        std::fs::metadata(&self.path).map_or(0, |m| m.len())
    }

    /// SUMO's own reason for a failure: the `Error:` lines it printed since `mark`, else the
    /// exception libsumo raised (which only says that something failed).
    fn reason_since(&self, mark: u64, e: &PyErr) -> String {
        let text = std::fs::read(&self.path).unwrap_or_default();
        let from = (mark as usize).min(text.len());
        sumo_errors(&String::from_utf8_lossy(&text[from..])).unwrap_or_else(|| e.to_string())
    }

    /// Runs `f` with stderr going to the console log.
    fn quiet<R>(&self, py: Python<'_>, f: impl FnOnce() -> R) -> R {
        self.mute(py);
        let r = f();
        self.unmute(py);
        r
    }

    fn mute(&self, py: Python<'_>) {
        let _ = self.dup2.bind(py).call1((self.sink, 2));
    }

    fn unmute(&self, py: Python<'_>) {
        let _ = self.dup2.bind(py).call1((self.saved, 2));
    }

    /// Closes the console log (stderr stays restored).
    fn release(&self, py: Python<'_>) {
        let close = self.close.bind(py);
        let _ = close.call1((self.sink,));
        let _ = close.call1((self.saved,));
    }
}

/// The errors in SUMO's console output, one sentence each: `Error: ` lines, with a line that
/// only gives the position (`Error:  (At line/column 4/1).`) joined to the error before it.
fn sumo_errors(console: &str) -> Option<String> {
    let mut errors: Vec<String> = Vec::new();
    for line in console.lines() {
        let Some(msg) = line.strip_prefix("Error:") else {
            continue;
        };
        let msg = msg.trim();
        match errors.last_mut() {
            Some(last) if msg.starts_with('(') => {
                last.push(' ');
                last.push_str(msg);
            }
            _ if !msg.is_empty() => errors.push(msg.to_string()),
            _ => {}
        }
    }
    (!errors.is_empty()).then(|| errors.join("; "))
}

/// The origin of the running network: the centre of SUMO's network boundary.
fn net_origin(libsumo: &Bound<'_, PyAny>) -> Result<Origin, SumoError> {
    let ((x0, y0), (x1, y1)): ((f64, f64), (f64, f64)) = libsumo
        .getattr("simulation")
        .and_then(|s| s.call_method0("getNetBoundary"))
        .and_then(|b| b.extract())
        .ctx("simulation.getNetBoundary")?;
    Ok(Origin::centre_of((x0, y0), (x1, y1)))
}

/// A traffic light's slots with its id as a Python string.
pub struct TlsSlots {
    handle: Py<PyString>,
    base: u32,
    count: u32,
}

fn lane_index(lane: &Bound<'_, PyAny>, lanes: &HashMap<String, u32>) -> Result<u32, SumoError> {
    let s = lane.cast::<PyString>().map_err(|e| SumoError::Unexpected {
        call: "getLaneID",
        what: e.to_string(),
    })?;
    let s = s.to_str().ctx("getLaneID")?;
    Ok(lanes.get(s).copied().unwrap_or(NONE_U32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sumo_reports_only_contacts_and_keeps_driving_after_them() {
        let opts = SumoOptions {
            config: PathBuf::from("/s/grid.sumocfg"),
            dt: 0.1,
            seed: 1,
            output_dir: PathBuf::from("/o"),
            extra_args: vec![],
        };
        let args = opts.args().unwrap();
        let value = |flag: &str| {
            let i = args.iter().position(|a| a == flag).expect(flag);
            args[i + 1].clone()
        };
        assert_eq!(value("--collision.mingap-factor"), "0");
        assert_eq!(value("--collision.action"), "warn");
        assert!(args.iter().any(|a| a == "--collision.check-junctions"));
    }

    #[test]
    fn sumo_s_error_lines_make_one_reason_each_with_their_position() {
        let console = "Warning: something harmless\n\
                       Error: input ended before all started tags were ended; last tag started is 'input'\n\
                       Error:  (At line/column 4/1).\n\
                       Quitting (on error).\n";
        assert_eq!(
            sumo_errors(console).as_deref(),
            Some(
                "input ended before all started tags were ended; last tag started is 'input' (At line/column 4/1)."
            )
        );
        assert_eq!(sumo_errors("Error: a\nError: b\n").as_deref(), Some("a; b"));
        assert_eq!(sumo_errors("Warning: only this\n"), None);
    }

    #[test]
    fn the_output_prefix_climbs_to_the_root_and_descends_into_the_run_folder() {
        let p = output_prefix(Path::new("/work/out/acosta/sumo"));
        assert!(p.starts_with("../../"));
        assert!(p.ends_with("work/out/acosta/sumo/"));
        // What SUMO does with it: prefix the last component of a path resolved next to the config.
        let resolved = format!("/work/repo/scenarios/third_party/bologna_acosta/{p}e1_output.xml");
        let normal = std::path::absolute(&resolved)
            .unwrap()
            .to_string_lossy()
            .into_owned();
        let mut parts: Vec<&str> = Vec::new();
        for c in normal.split('/') {
            match c {
                "" | "." => {}
                ".." => {
                    parts.pop();
                }
                c => parts.push(c),
            }
        }
        assert_eq!(parts.join("/"), "work/out/acosta/sumo/e1_output.xml");
    }
}
