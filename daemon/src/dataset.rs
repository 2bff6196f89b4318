//! Record mode (`--record-dataset DIR`): training data written by the daemon itself, so that the
//! model inputs are exactly the ones it feeds the model at run time. Every `every`-th step of a
//! session the whole scene's features are kept; over the next `T_F` steps the logged poses of its
//! agents are collected; then each row gets its future targets (poses in the agent frame, the
//! controls that reproduce them through the bicycle model) and its hindsight command, and the scene
//! joins the session's current shard. Format: `docs/dataset.md` (`hilo.dataset.v1`).

use crate::npy::{npy_bytes, write_file};
use crate::planner::hindsight::{self, FutureState};
use crate::scene::featurizer::{FeatureBatch, Frame};
use crate::scene::map::MapIndex;
use crate::scene::path::Path;
use crate::scene::session::{History, Session};
use crate::schema::{INPUTS, SCHEMA_ID, T_F, W};
use hilo_wire::kinematics::{self, Pose, wrap_angle};
use hilo_wire::rng::SplitMix64;
use hilo_wire::types::{AgentState, ErrorCode, Maneuver};
use nalgebra::Vector2;
use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use tracing::{info, warn};

/// Format id of the dataset.
pub const FORMAT: &str = "hilo.dataset.v1";

/// Where and how often to record.
#[derive(Debug, Clone)]
pub struct DatasetConfig {
    /// Output folder (`shards/` is created in it).
    pub dir: PathBuf,
    /// Record every N-th step of a session (N ≥ 1).
    pub every: u64,
    /// Scenes per shard.
    pub scenes_per_shard: usize,
    /// Perturb every other recorded scene (see [`perturbation`]).
    pub perturb: bool,
    /// Where each row's future comes from.
    pub label: Label,
}

/// Where the future targets of recorded rows come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Label {
    /// What the agents really did over the next `T_F` steps (the drivers of the run).
    #[default]
    Logged,
    /// The recovery expert's rollout from the recorded state, each agent realising its command
    /// of that step (`planner::rollout`): the target of co-training on states the learned driver
    /// visited.
    Expert,
}

/// Largest lateral offset of a perturbed agent, m.
pub const PERTURB_LATERAL: f32 = 1.2;
/// Largest heading offset of a perturbed agent, rad.
pub const PERTURB_HEADING: f32 = 0.12;
/// Agents slower than this are not perturbed (they could not drive back), m/s.
pub const PERTURB_MIN_SPEED: f32 = 1.0;

/// The perturbation of agent `id` in the scene of `step`: (lateral offset m, heading offset rad),
/// uniform within ±[`PERTURB_LATERAL`], ±[`PERTURB_HEADING`], from a hash of both (deterministic).
///
/// SUMO's drivers are always on the lane centreline, so a model imitating them never sees how to
/// get back to it; in closed loop its small errors then grow. A perturbed row shows the agent
/// displaced (its whole history moved rigidly: the same motion on a parallel, slightly rotated
/// path) with its real logged future as the target, i.e. how to return (as in ChauffeurNet).
pub fn perturbation(step: u64, id: u64) -> (f32, f32) {
    let mut rng = SplitMix64::new(
        step.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(id.wrapping_mul(0xBF58_476D_1CE4_E5B9)),
    );
    let mut next = || rng.range(-1.0, 1.0);
    (next() * PERTURB_LATERAL, next() * PERTURB_HEADING)
}

/// The agents of one session displaced for a perturbed scene, and what to put back.
#[derive(Default)]
pub struct Perturbed {
    /// (lateral m, heading rad) per agent of the session (zeros: not moved); empty when none.
    pub offsets: Vec<[f32; 2]>,
    saved: Vec<(usize, AgentState, History)>,
}

impl Perturbed {
    /// Moves every agent of `session` faster than [`PERTURB_MIN_SPEED`] by its
    /// [`perturbation`]: its state and whole history rigidly (rotated about its front bumper now,
    /// then shifted sideways). [`Perturbed::restore`] undoes it.
    pub fn apply(session: &mut Session) -> Self {
        let mut p = Self {
            offsets: vec![[0.0; 2]; session.agents.len()],
            saved: Vec::new(),
        };
        for i in 0..session.agents.len() {
            let a = session.agents[i];
            if a.error != ErrorCode::None || a.state.speed < PERTURB_MIN_SPEED {
                continue;
            }
            let (lat, dh) = perturbation(session.step, a.state.id);
            p.offsets[i] = [lat, dh];
            p.saved.push((i, a.state, session.history(a.slot).clone()));
            let (x0, y0, h0) = (a.state.x, a.state.y, a.state.heading);
            let (nx, ny) = (-h0.sin(), h0.cos());
            let (c, s) = (dh.cos(), dh.sin());
            let moved = move |x: f32, y: f32| {
                let (dx, dy) = (x - x0, y - y0);
                (
                    x0 + lat * nx + c * dx - s * dy,
                    y0 + lat * ny + s * dx + c * dy,
                )
            };
            session.history_mut(a.slot).map_states(|snap| {
                (snap.x, snap.y) = moved(snap.x, snap.y);
                snap.heading += dh;
            });
            let st = &mut session.agents[i].state;
            (st.x, st.y) = moved(st.x, st.y);
            st.heading += dh;
        }
        p
    }

    /// Puts the moved agents back exactly as they were.
    pub fn restore(self, session: &mut Session) {
        for (i, state, history) in self.saved {
            session.agents[i].state = state;
            let slot = session.agents[i].slot;
            *session.history_mut(slot) = history;
        }
    }
}

/// The model inputs of some rows, one buffer per input of the schema (the unused one of the two
/// element types stays empty).
#[derive(Debug, Default)]
struct Inputs {
    f: Vec<Vec<f32>>,
    i: Vec<Vec<i64>>,
}

impl Inputs {
    fn new() -> Self {
        Self {
            f: vec![Vec::new(); INPUTS.len()],
            i: vec![Vec::new(); INPUTS.len()],
        }
    }

    /// Appends rows `rows` of `batch`, adding `shift` to neighbour indices.
    fn extend(&mut self, batch: &FeatureBatch, rows: std::ops::Range<usize>, shift: i64) {
        for (k, spec) in INPUTS.iter().enumerate() {
            let per = spec.row_len();
            let span = rows.start * per..rows.end * per;
            if spec.int64 {
                let src = &batch
                    .i64_input(spec.name)
                    .expect("schema names are batch inputs: this is a bug")[span];
                if spec.name == "nbr_idx" {
                    self.i[k].extend(src.iter().map(|&v| v + shift));
                } else {
                    self.i[k].extend_from_slice(src);
                }
            } else {
                self.f[k].extend_from_slice(
                    &batch
                        .f32_input(spec.name)
                        .expect("schema names are batch inputs: this is a bug")[span],
                );
            }
        }
    }

    /// Appends all rows of `other`, adding `shift` to neighbour indices.
    fn append(&mut self, other: &Inputs, shift: i64) {
        for (k, spec) in INPUTS.iter().enumerate() {
            if spec.int64 {
                if spec.name == "nbr_idx" {
                    self.i[k].extend(other.i[k].iter().map(|&v| v + shift));
                } else {
                    self.i[k].extend_from_slice(&other.i[k]);
                }
            } else {
                self.f[k].extend_from_slice(&other.f[k]);
            }
        }
    }
}

/// A scene waiting for its future.
struct PendingScene {
    step: u64,
    inputs: Inputs,
    now: Vec<AgentState>,
    paths: Vec<Path>,
    row_of: HashMap<u64, usize>,
    future: Vec<[Option<FutureState>; T_F]>,
    perturb: Vec<[f32; 2]>,
}

/// Labelled rows, accumulated until a shard is written.
#[derive(Default)]
struct Shard {
    scenes: usize,
    rows: usize,
    first_step: u64,
    last_step: u64,
    inputs: Option<Inputs>,
    hs_maneuver: Vec<i64>,
    hs_waypoints: Vec<f32>,
    hs_attr: Vec<f32>,
    fut_pose: Vec<f32>,
    fut_valid: Vec<f32>,
    fut_controls: Vec<f32>,
    origin: Vec<f64>,
    agent_id: Vec<i64>,
    step: Vec<i64>,
    offsets: Vec<i64>,
    perturb: Vec<f32>,
}

#[derive(Default)]
struct SessionData {
    pending: VecDeque<PendingScene>,
    shard: Shard,
}

/// The recorder.
pub struct Dataset {
    cfg: DatasetConfig,
    sessions: HashMap<u64, SessionData>,
    writer: ShardWriter,
}

/// Writes shards under `<dir>/shards`, numbering them, and counts what it wrote.
struct ShardWriter {
    dir: PathBuf,
    next: usize,
    rows: usize,
    scenes: usize,
}

impl Dataset {
    /// A recorder writing under `cfg.dir`.
    pub fn new(cfg: DatasetConfig) -> std::io::Result<Self> {
        std::fs::create_dir_all(cfg.dir.join("shards"))?;
        // Continue the numbering of shards already there (a restarted daemon appends).
        let next_shard = std::fs::read_dir(cfg.dir.join("shards"))?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                e.file_name()
                    .to_str()?
                    .strip_prefix("shard_")?
                    .parse::<usize>()
                    .ok()
            })
            .map(|n| n + 1)
            .max()
            .unwrap_or(0);
        info!(dir = %cfg.dir.display(), every = cfg.every, "recording training data");
        Ok(Self {
            writer: ShardWriter {
                dir: cfg.dir.join("shards"),
                next: next_shard,
                rows: 0,
                scenes: 0,
            },
            cfg,
            sessions: HashMap::new(),
        })
    }

    /// Whether the current step of `session` is one to record.
    pub fn wants(&self, session: &Session) -> bool {
        session.step.is_multiple_of(self.cfg.every)
    }

    /// Whether the scene of the current step is recorded perturbed (every other recorded one).
    pub fn perturbs(&self, session: &Session) -> bool {
        self.cfg.perturb && (session.step / self.cfg.every) % 2 == 1
    }

    /// Keeps the scene of `session`'s current step: rows `rows` of `batch` (the session's, as
    /// featurized this step), each agent's path, and each agent's perturbation (indexed like the
    /// session's agents; empty when none).
    pub fn capture(
        &mut self,
        session: &Session,
        paths: &[Path],
        perturb: &[[f32; 2]],
        expert: Option<&[[Option<FutureState>; T_F]]>,
        batch: &FeatureBatch,
        rows: std::ops::Range<usize>,
    ) {
        let mut inputs = Inputs::new();
        inputs.extend(batch, rows.clone(), -(rows.start as i64));
        let mut now = Vec::with_capacity(rows.len());
        let mut scene_paths = Vec::with_capacity(rows.len());
        let mut row_of = HashMap::with_capacity(rows.len());
        let mut offsets = Vec::with_capacity(rows.len());
        for (r, &(_, i)) in batch.owner[rows.clone()].iter().enumerate() {
            let a = &session.agents[i as usize];
            now.push(a.state);
            scene_paths.push(paths[i as usize]);
            row_of.insert(a.state.id, r);
            offsets.push(perturb.get(i as usize).copied().unwrap_or([0.0; 2]));
        }
        let n = now.len();
        let mut scene = PendingScene {
            step: session.step,
            inputs,
            now,
            paths: scene_paths,
            row_of,
            future: vec![[None; T_F]; n],
            perturb: offsets,
        };
        let data = self.sessions.entry(session.id).or_default();
        let Some(expert) = expert else {
            data.pending.push_back(scene);
            return;
        };
        // The expert's rollout is the future: the scene is complete now.
        for (r, &(_, i)) in batch.owner[rows].iter().enumerate() {
            scene.future[r] = expert[i as usize];
        }
        label_into(&session.map, session.dt, &scene, &mut data.shard);
        if data.shard.scenes >= self.cfg.scenes_per_shard {
            self.writer
                .write(session.id, std::mem::take(&mut data.shard), self.cfg.label);
        }
    }

    /// Where the recorded rows' futures come from.
    pub fn label(&self) -> Label {
        self.cfg.label
    }

    /// Collects this step's poses into the futures of `session`'s pending scenes and labels the
    /// scenes whose future is complete. Call after ingest, every step.
    pub fn observe(&mut self, session: &Session) {
        let Some(data) = self.sessions.get_mut(&session.id) else {
            return;
        };
        for scene in data.pending.iter_mut() {
            let Some(k) = session.step.checked_sub(scene.step + 1) else {
                continue;
            };
            let k = k as usize;
            if k >= T_F {
                continue;
            }
            for a in &session.agents {
                if a.error != ErrorCode::None {
                    continue;
                }
                if let Some(&r) = scene.row_of.get(&a.state.id) {
                    scene.future[r][k] = Some(FutureState::of(&a.state));
                }
            }
        }
        while data
            .pending
            .front()
            .is_some_and(|s| session.step >= s.step + T_F as u64)
        {
            let scene = data
                .pending
                .pop_front()
                .expect("front checked above: this is a bug");
            label_into(&session.map, session.dt, &scene, &mut data.shard);
            if data.shard.scenes >= self.cfg.scenes_per_shard {
                self.writer
                    .write(session.id, std::mem::take(&mut data.shard), self.cfg.label);
            }
        }
    }

    /// The session ended: scenes still waiting for their future are dropped, the rest written.
    pub fn close(&mut self, session: u64) {
        if let Some(data) = self.sessions.remove(&session) {
            self.writer.write(session, data.shard, self.cfg.label);
            info!(
                session,
                rows = self.writer.rows,
                scenes = self.writer.scenes,
                "training data written so far"
            );
        }
    }
}

impl ShardWriter {
    /// Writes `shard` (atomically: a `.tmp` folder renamed) if it holds any scene.
    fn write(&mut self, session: u64, mut shard: Shard, label: Label) {
        if shard.scenes == 0 {
            return;
        }
        let Some(inputs) = shard.inputs.take() else {
            return;
        };
        let dir = self.dir.join(format!("shard_{:05}", self.next));
        self.next += 1;
        let n = shard.rows;
        let result = (|| -> std::io::Result<()> {
            let tmp = dir.with_extension("tmp");
            std::fs::create_dir_all(&tmp)?;
            for (k, spec) in INPUTS.iter().enumerate() {
                let mut shape = vec![n];
                shape.extend_from_slice(spec.dims);
                let bytes = if spec.int64 {
                    npy_bytes(&shape, &inputs.i[k])
                } else {
                    npy_bytes(&shape, &inputs.f[k])
                };
                write_file(&tmp.join(format!("{}.npy", spec.name)), &bytes)?;
            }
            let files: [(&str, Vec<u8>); 11] = [
                ("perturb", npy_bytes(&[n, 2], &shard.perturb)),
                ("hs_maneuver", npy_bytes(&[n], &shard.hs_maneuver)),
                ("hs_waypoints", npy_bytes(&[n, W, 2], &shard.hs_waypoints)),
                ("hs_attr", npy_bytes(&[n, 2], &shard.hs_attr)),
                ("fut_pose", npy_bytes(&[n, T_F, 4], &shard.fut_pose)),
                ("fut_valid", npy_bytes(&[n, T_F], &shard.fut_valid)),
                ("fut_controls", npy_bytes(&[n, T_F, 2], &shard.fut_controls)),
                ("origin", npy_bytes(&[n, 3], &shard.origin)),
                ("agent_id", npy_bytes(&[n], &shard.agent_id)),
                ("step", npy_bytes(&[n], &shard.step)),
                (
                    "scene_offsets",
                    npy_bytes(&[shard.offsets.len()], &shard.offsets),
                ),
            ];
            for (name, bytes) in &files {
                write_file(&tmp.join(format!("{name}.npy")), bytes)?;
            }
            let meta = serde_json::json!({
                "format": FORMAT,
                "schema": SCHEMA_ID,
                "session": session,
                "scenes": shard.scenes,
                "rows": n,
                "first_step": shard.first_step,
                "last_step": shard.last_step,
                "t_future": T_F,
                "dt": crate::schema::DT,
                "label": label,
            });
            write_file(
                &tmp.join("meta.json"),
                serde_json::to_string_pretty(&meta)
                    .expect("json of plain values: this is a bug")
                    .as_bytes(),
            )?;
            std::fs::rename(&tmp, &dir)
        })();
        match result {
            Ok(()) => {
                self.rows += n;
                self.scenes += shard.scenes;
            }
            Err(e) => warn!("writing {} failed: {e}", dir.display()),
        }
    }
}

impl Drop for Dataset {
    fn drop(&mut self) {
        let ids: Vec<u64> = self.sessions.keys().copied().collect();
        for id in ids {
            self.close(id);
        }
    }
}

/// Labels `scene` (its future is complete) and appends it to `shard`.
fn label_into(map: &MapIndex, dt: f32, scene: &PendingScene, shard: &mut Shard) {
    let n = scene.now.len();
    let base = shard.rows as i64;
    if shard.scenes == 0 {
        shard.first_step = scene.step;
        shard.offsets.push(0);
    }
    shard.last_step = scene.step;
    shard
        .inputs
        .get_or_insert_with(Inputs::new)
        .append(&scene.inputs, base);
    for r in 0..n {
        let a = &scene.now[r];
        // Once absent, absent for the rest of the horizon.
        let mut future = scene.future[r];
        if let Some(gap) = future.iter().position(|f| f.is_none()) {
            future[gap..].fill(None);
        }
        let frame = Frame::new(a.x, a.y, a.heading);
        let wb = kinematics::wheelbase(a.length);
        let mut prev = Pose {
            x: a.x,
            y: a.y,
            heading: a.heading,
            speed: a.speed,
        };
        for f in &future {
            match f {
                Some(f) => {
                    let [x, y] = frame.point(Vector2::new(f.x, f.y));
                    shard.fut_pose.extend_from_slice(&[
                        x,
                        y,
                        wrap_angle(f.heading - a.heading),
                        f.speed,
                    ]);
                    shard.fut_valid.push(1.0);
                    // Closed loop from the integrated pose: the rollout follows the log.
                    let (acc, steer) = kinematics::track(prev, f.x, f.y, wb, dt);
                    shard.fut_controls.extend_from_slice(&[acc, steer]);
                    prev = kinematics::step(prev, acc, steer, wb, dt);
                }
                None => {
                    shard.fut_pose.extend_from_slice(&[0.0; 4]);
                    shard.fut_valid.push(0.0);
                    shard.fut_controls.extend_from_slice(&[0.0; 2]);
                }
            }
        }
        match hindsight::label(map, a, &scene.paths[r], &future) {
            Some(l) => {
                shard.hs_maneuver.push(l.maneuver as i64);
                for w in &l.waypoints {
                    shard
                        .hs_waypoints
                        .extend_from_slice(&frame.point(Vector2::new(w[0], w[1])));
                }
                shard.hs_attr.extend_from_slice(&[l.target_speed, 1.0]);
            }
            None => {
                shard.hs_maneuver.push(Maneuver::Keep as i64);
                shard.hs_waypoints.extend_from_slice(&[0.0; W * 2]);
                shard.hs_attr.extend_from_slice(&[0.0, 0.0]);
            }
        }
        shard
            .origin
            .extend_from_slice(&[a.x as f64, a.y as f64, a.heading as f64]);
        shard.agent_id.push(a.id as i64);
        shard.step.push(scene.step as i64);
        shard.perturb.extend_from_slice(&scene.perturb[r]);
    }
    shard.rows += n;
    shard.scenes += 1;
    shard.offsets.push(shard.rows as i64);
    debug_assert_eq!(shard.fut_valid.len(), shard.rows * T_F);
}
