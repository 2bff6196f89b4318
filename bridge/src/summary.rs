//! What a run leaves behind: `summary.json` (read by other tools: the keys of [`Summary`] are a
//! contract; new keys may be added, none renamed), the per-step CSV, the collision list, and the
//! metrics table printed at the end.

use crate::control::SourceCounts;
use crate::map::MapStats;
use crate::metrics::{Collision, Totals};
use hilo_wire::quantile;
use serde::Serialize;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Failure to write a result file.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {path}: {source}")]
pub struct SummaryError {
    /// The file.
    pub path: PathBuf,
    /// Why.
    pub source: std::io::Error,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SummaryError + '_ {
    move |source| SummaryError {
        path: path.to_path_buf(),
        source,
    }
}

/// Nearest-rank percentiles of a latency series, ms. All zero for an empty series.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
}

impl Percentiles {
    /// Percentiles of `samples` (sorted in place), by [`quantile::nearest_rank`].
    pub fn of(samples: &mut [f64]) -> Self {
        quantile::sort(samples);
        let q = |q: f64| quantile::nearest_rank(samples, q).unwrap_or_default();
        Self {
            p50: q(0.5),
            p99: q(0.99),
            p999: q(0.999),
            max: q(1.0),
        }
    }
}

/// Median daemon stage times from the reply headers, µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageMedians {
    /// Arrival to start of work.
    pub queue_us: f64,
    /// Ingest and validation.
    pub ingest_us: f64,
    /// Model input tensors.
    pub featurize_us: f64,
    /// Ordering and command policy.
    pub planner_us: f64,
    /// Motion model or its fallback.
    pub motion_us: f64,
    /// Arrival to response sent.
    pub total_us: f64,
}

/// The daemon's side of a run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DaemonSummary {
    /// The per-step budget in force, ms.
    pub budget_ms: f64,
    /// Steps answered in time.
    pub answered: u64,
    /// Steps without an answer within budget + grace (SUMO drove hilo's vehicles then).
    pub late_responses: u64,
    /// Share of controlled vehicle-steps whose control was not this step's model output
    /// (shifted plan, expert, or SUMO when there was no usable answer), as hilod counts it; with
    /// the expert as controller (no model) only the SUMO-driven steps count.
    pub fallback_fraction: f64,
    /// Round trip send → answer of the answered steps, as the bridge measures it, ms.
    pub step_ms: Percentiles,
    /// Of the late steps: answers that arrived by the next step.
    pub late_arrived: u64,
    /// Of the late steps: answers that never arrived.
    pub missed_responses: u64,
    /// Steps refused as a whole.
    pub refused: u64,
    /// Steps not sent because no session was open.
    pub offline_steps: u64,
    /// Answers in time whose daemon-side total exceeded the budget.
    pub over_budget: u64,
    /// Sessions opened again after the daemon went away.
    pub reconnects: u64,
    /// Restarts of a daemon the bridge started, after it exited.
    pub restarts: u64,
    /// Controlled vehicle-steps by source of the control.
    pub sources: SourceCounts,
    /// Median stage times reported by the daemon.
    pub stages_p50: StageMedians,
    /// Motion model id of the session (empty without a daemon).
    pub motion_model: String,
    /// Command policy id of the session.
    pub policy_model: String,
}

/// Per-step bridge time, split by phase, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct BridgeSplit {
    /// Reading every vehicle (libsumo → Rust).
    pub read: Percentiles,
    /// Signals, routes of vehicles that changed lane, scene update.
    pub scene: Percentiles,
    /// Building and sending the request and waiting for the answer.
    pub daemon: Percentiles,
    /// Bicycle model and `moveToXY` / `setSpeed`.
    pub apply: Percentiles,
    /// Metrics (footprints, TTC).
    pub metrics: Percentiles,
    /// `simulationStep` and collision reports.
    pub sumo_step: Percentiles,
}

/// Vehicles on the road.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct VehicleCounts {
    /// Mean over steps.
    pub mean: f64,
    /// Largest.
    pub peak: usize,
    /// Mean over steps of controlled vehicles.
    pub controlled_mean: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Summary {
    /// The scenario's `.sumocfg`.
    pub scenario: String,
    /// Steps run.
    pub steps: u64,
    /// Seconds per step.
    pub dt: f64,
    /// `sumo` (SUMO's drivers), `expert` (the daemon without a model) or the motion model id.
    pub controller: String,
    /// Most controlled vehicles at once.
    pub vehicles_controlled_peak: usize,
    /// Kilometres driven by controlled vehicles.
    pub km_driven: f64,
    /// Mean speed over controlled vehicle-steps, m/s.
    pub avg_speed_mps: f64,
    /// Hard-acceleration events per km.
    pub hard_accel_per_km: f64,
    /// Sharp-turn events per km.
    pub sharp_turn_per_km: f64,
    /// Safety-flag events per km.
    pub safety_flag_per_km: f64,
    /// Collision events per km.
    pub collision_per_km: f64,
    /// Collision events.
    pub collisions: u64,
    /// The daemon's side.
    pub daemon: DaemonSummary,
    /// Wall time of a whole bridge step (read, request and wait, apply, metrics, SUMO step), ms.
    pub bridge_step_ms: Percentiles,
    /// `bridge_step_ms` split by phase.
    pub bridge_split_ms: BridgeSplit,
    /// Collision events SUMO reported (a subset of `collisions`).
    pub sumo_collisions: u64,
    /// Event counts behind the rates.
    pub events: Totals,
    /// Vehicles on the road.
    pub vehicles: VehicleCounts,
    /// The `--control` selection.
    pub control: String,
    /// The run's seed.
    pub seed: u64,
    /// How vehicles were read (`getters` or `subscriptions`).
    pub read_path: String,
    /// What the uploaded map holds.
    pub map: MapStats,
    /// Whether the run was stopped early (Ctrl-C, or the simulation ran out of vehicles).
    pub stopped_early: Option<String>,
    /// Wall time of the stepping loop, s.
    pub wall_s: f64,
    /// Placements (`moveToXY`) SUMO refused; SUMO drove those vehicles that step.
    pub place_failures: u64,
    /// Controlled vehicle-steps on no lane (placed off the network).
    pub off_lane_vehicle_steps: u64,
    /// Controlled vehicles whose trip the bridge ended at the end of their route (SUMO does not
    /// end the trip of a vehicle placed with `moveToXY`).
    pub arrivals_by_bridge: u64,
    /// Placements onto any lane (not only the vehicle's route: it missed its turn), each followed
    /// by a new route to its destination; tried again every few steps while a vehicle stays off
    /// the road network.
    pub remaps: u64,
}

impl Summary {
    /// Writes `summary.json` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<PathBuf, SummaryError> {
        let path = dir.join("summary.json");
        let f = File::create(&path).map_err(io_err(&path))?;
        let mut w = BufWriter::new(f);
        serde_json::to_writer_pretty(&mut w, self).map_err(|e| SummaryError {
            path: path.clone(),
            source: e.into(),
        })?;
        w.write_all(b"\n").map_err(io_err(&path))?;
        w.flush().map_err(io_err(&path))?;
        Ok(path)
    }

    /// The metrics table printed at the end of a run.
    pub fn table(&self) -> String {
        let d = &self.daemon;
        let rows: Vec<(&str, String)> = vec![
            ("scenario", self.scenario.clone()),
            ("controller", self.controller.clone()),
            ("steps × dt", format!("{} × {} s", self.steps, self.dt)),
            (
                "vehicles (mean / peak / controlled peak)",
                format!(
                    "{:.0} / {} / {}",
                    self.vehicles.mean, self.vehicles.peak, self.vehicles_controlled_peak
                ),
            ),
            ("km driven (controlled)", format!("{:.2}", self.km_driven)),
            ("average speed", format!("{:.2} m/s", self.avg_speed_mps)),
            (
                "hard accel / km",
                format!(
                    "{:.4}  ({} events)",
                    self.hard_accel_per_km, self.events.hard_accel
                ),
            ),
            (
                "sharp turn / km",
                format!(
                    "{:.4}  ({} events)",
                    self.sharp_turn_per_km, self.events.sharp_turn
                ),
            ),
            (
                "safety flag / km",
                format!(
                    "{:.4}  ({} events)",
                    self.safety_flag_per_km, self.events.safety_flag
                ),
            ),
            (
                "collision / km",
                format!(
                    "{:.4}  ({} events, {} reported by SUMO, {} by SUMO alone)",
                    self.collision_per_km,
                    self.collisions,
                    self.sumo_collisions,
                    self.events.sumo_only_collisions
                ),
            ),
            (
                "daemon round trip p50/p99/max",
                format!(
                    "{:.2} / {:.2} / {:.2} ms",
                    d.step_ms.p50, d.step_ms.p99, d.step_ms.max
                ),
            ),
            (
                "late / missed / reconnects / restarts",
                format!(
                    "{} / {} / {} / {}",
                    d.late_responses, d.missed_responses, d.reconnects, d.restarts
                ),
            ),
            ("fallback fraction", format!("{:.4}", d.fallback_fraction)),
            (
                "model steps capped by the shield",
                if d.sources.model > 0 {
                    format!(
                        "{:.4}  ({} of {})",
                        d.sources.shielded as f64 / d.sources.model as f64,
                        d.sources.shielded,
                        d.sources.model
                    )
                } else {
                    "—".to_string()
                },
            ),
            (
                "bridge step p50/p99/max",
                format!(
                    "{:.2} / {:.2} / {:.2} ms",
                    self.bridge_step_ms.p50, self.bridge_step_ms.p99, self.bridge_step_ms.max
                ),
            ),
        ];
        let w = rows
            .iter()
            .map(|(k, _)| k.chars().count())
            .max()
            .unwrap_or(0);
        let mut s = String::new();
        for (k, v) in rows {
            s.push_str(&format!("  {k:<w$}  {v}\n"));
        }
        s
    }
}

/// One row of the per-step CSV.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepRow {
    /// Step number.
    pub step: u64,
    /// Simulation time, s.
    pub sim_time: f64,
    /// Vehicles on the road.
    pub vehicles: usize,
    /// Controlled vehicles.
    pub controlled: usize,
    /// Whether the daemon answered in time.
    pub answered: bool,
    /// Controlled vehicles SUMO drove this step.
    pub fallback: u64,
    /// Controlled vehicles driven by this step's model output (shielded or not).
    pub model: u64,
    /// Controlled vehicles on no lane (off the network).
    pub off_lane: usize,
    /// Mean speed of controlled vehicles, m/s.
    pub mean_speed: f32,
    /// Events started this step.
    pub hard_accel: u32,
    /// Events started this step.
    pub sharp_turn: u32,
    /// Events started this step.
    pub safety_flag: u32,
    /// Events started this step.
    pub collisions: u32,
    /// Phase times, ms.
    pub read_ms: f64,
    /// Phase times, ms.
    pub scene_ms: f64,
    /// Phase times, ms.
    pub daemon_ms: f64,
    /// Phase times, ms.
    pub apply_ms: f64,
    /// Phase times, ms.
    pub metrics_ms: f64,
    /// Phase times, ms.
    pub sumo_ms: f64,
    /// Whole step, ms.
    pub step_ms: f64,
    /// The daemon's own total, µs (0 without an answer).
    pub daemon_total_us: u32,
    /// Sessions in the daemon's batch this step ran in (0 without an answer).
    pub batch_sessions: u32,
    /// Agents in that batch.
    pub batch_agents: u32,
}

/// Writes the per-step CSV.
pub struct StepCsv {
    path: PathBuf,
    w: BufWriter<File>,
}

impl StepCsv {
    /// Creates the file with its header line.
    pub fn create(path: &Path) -> Result<Self, SummaryError> {
        let f = File::create(path).map_err(io_err(path))?;
        let mut w = BufWriter::new(f);
        writeln!(
            w,
            "step,sim_time,vehicles,controlled,answered,fallback,off_lane,mean_speed,hard_accel,sharp_turn,safety_flag,collisions,read_ms,scene_ms,daemon_ms,apply_ms,metrics_ms,sumo_ms,step_ms,daemon_total_us,batch_sessions,batch_agents,model"
        )
        .map_err(io_err(path))?;
        Ok(Self {
            path: path.to_path_buf(),
            w,
        })
    }

    /// Appends a row.
    pub fn push(&mut self, r: &StepRow) -> Result<(), SummaryError> {
        writeln!(
            self.w,
            "{},{:.1},{},{},{},{},{},{:.3},{},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{},{},{}",
            r.step,
            r.sim_time,
            r.vehicles,
            r.controlled,
            r.answered as u8,
            r.fallback,
            r.off_lane,
            r.mean_speed,
            r.hard_accel,
            r.sharp_turn,
            r.safety_flag,
            r.collisions,
            r.read_ms,
            r.scene_ms,
            r.daemon_ms,
            r.apply_ms,
            r.metrics_ms,
            r.sumo_ms,
            r.step_ms,
            r.daemon_total_us,
            r.batch_sessions,
            r.batch_agents,
            r.model,
        )
        .map_err(io_err(&self.path))
    }

    /// Flushes the file.
    pub fn finish(mut self) -> Result<(), SummaryError> {
        self.w.flush().map_err(io_err(&self.path))
    }
}

/// One side of a collision, as it was when the contact started.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CollisionParty {
    /// SUMO vehicle id.
    pub sumo_id: String,
    /// SUMO lane id (empty when off the map).
    pub lane: String,
    /// Whether hilo controls it.
    pub controlled: bool,
    /// Front bumper x, m (world coordinates, as in the network file).
    pub x: f64,
    /// Front bumper y, m (world coordinates).
    pub y: f64,
    /// Heading, rad.
    pub heading: f32,
    /// Speed, m/s.
    pub speed: f32,
    /// Length, m.
    pub length: f32,
}

/// Writes the collision events as CSV, one row per event with both parties as they were when the
/// contact started (`details[i]` belongs to `collisions[i]`).
pub fn write_collisions(
    path: &Path,
    collisions: &[Collision],
    details: &[(CollisionParty, CollisionParty)],
) -> Result<(), SummaryError> {
    let f = File::create(path).map_err(io_err(path))?;
    let mut w = BufWriter::new(f);
    let side = |p: &str| {
        format!("{p}_id,{p}_lane,{p}_controlled,{p}_x,{p}_y,{p}_heading,{p}_speed,{p}_length")
    };
    writeln!(w, "step,a,b,{},{},footprints,sumo", side("a"), side("b")).map_err(io_err(path))?;
    let fmt = |p: &CollisionParty| {
        format!(
            "{},{},{},{:.2},{:.2},{:.3},{:.2},{:.2}",
            p.sumo_id, p.lane, p.controlled as u8, p.x, p.y, p.heading, p.speed, p.length
        )
    };
    let blank = CollisionParty::default();
    for (i, c) in collisions.iter().enumerate() {
        let (a, b) = details
            .get(i)
            .map(|(a, b)| (a, b))
            .unwrap_or((&blank, &blank));
        writeln!(
            w,
            "{},{},{},{},{},{},{}",
            c.step,
            c.pair.0,
            c.pair.1,
            fmt(a),
            fmt(b),
            c.footprints as u8,
            c.sumo as u8
        )
        .map_err(io_err(path))?;
    }
    w.flush().map_err(io_err(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_the_nearest_rank() {
        let mut v: Vec<f64> = (1..=1000).map(f64::from).collect();
        v.reverse();
        let p = Percentiles::of(&mut v);
        assert_eq!((p.p50, p.p99, p.p999, p.max), (500.0, 990.0, 999.0, 1000.0));
        assert_eq!(Percentiles::of(&mut []), Percentiles::default());
        assert_eq!(Percentiles::of(&mut [3.0]).p50, 3.0);
    }

    #[test]
    fn summary_json_has_exactly_the_contract_keys_at_least() {
        let s = Summary::default();
        let v: serde_json::Value = serde_json::to_value(&s).unwrap();
        for k in [
            "scenario",
            "steps",
            "dt",
            "controller",
            "vehicles_controlled_peak",
            "km_driven",
            "avg_speed_mps",
            "hard_accel_per_km",
            "sharp_turn_per_km",
            "safety_flag_per_km",
            "collision_per_km",
            "collisions",
            "daemon",
            "bridge_step_ms",
        ] {
            assert!(v.get(k).is_some(), "missing {k}");
        }
        for k in [
            "budget_ms",
            "late_responses",
            "fallback_fraction",
            "step_ms",
        ] {
            assert!(v["daemon"].get(k).is_some(), "missing daemon.{k}");
        }
        for k in ["p50", "p99", "p999", "max"] {
            assert!(v["daemon"]["step_ms"].get(k).is_some());
            assert!(v["bridge_step_ms"].get(k).is_some());
        }
        assert!(v["collisions"].is_u64());
    }
}
