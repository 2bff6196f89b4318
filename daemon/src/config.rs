//! `hilod`'s command line, turned at once into a typed [`Config`].

use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;

/// hilod: serves batched command-conditioned Wayformer inference over iceoryx2 shared memory.
#[derive(Debug, Clone, Parser)]
#[command(name = "hilod", version, about)]
pub struct Args {
    /// Prefix of the iceoryx2 service names; clients must use the same one.
    #[arg(long, env = "HILO_SERVICE_PREFIX", default_value = "hilo")]
    pub service_prefix: String,
    /// Hard budget per step, from request received to response sent, in milliseconds.
    #[arg(long, env = "HILO_BUDGET_MS", default_value_t = 40.0)]
    pub budget_ms: f64,
    /// Time kept back from the budget for writing responses after the model deadline, in milliseconds.
    #[arg(long, default_value_t = 2.0)]
    pub guard_margin_ms: f64,
    /// ONNX motion model (command-conditioned or passive Wayformer). Without one, the rule-based
    /// expert drives.
    #[arg(long, env = "HILO_MODEL")]
    pub model: Option<PathBuf>,
    /// Where `swap NAME` looks for NAME (default: the folder of `--model`, else `models/onnx`).
    /// The active model's file is watched: rewritten (e.g. by `make train`), it is reloaded.
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// Path of libonnxruntime.so (default: the project venv's onnxruntime wheel).
    #[arg(long, env = "ORT_DYLIB_PATH")]
    pub ort_lib: Option<PathBuf>,
    /// ONNX Runtime intra-op threads. One is fastest on two cores (measured: 4.4 ms vs 5.2 ms at
    /// 300 agents) and leaves a core to the simulator.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Do not lock hilod's memory in RAM (by default it calls mlockall, so that no page fault
    /// on evicted code or data stalls the serving path).
    #[arg(long)]
    pub no_mlock: bool,
    /// Cross-session batching: how long, after the first request of a step, to wait for the
    /// other sessions stepping together (sessions seen in the last 200 ms), in milliseconds.
    #[arg(long, default_value_t = 0.5)]
    pub batch_window_ms: f64,
    /// SCHED_FIFO priority of the serving thread (1-99; 0 = normal scheduling). It sleeps between
    /// steps, so it only takes a core to answer on time. Without the privilege (CAP_SYS_NICE or
    /// an rtprio limit) hilod says so and makes the model's thread nicer instead.
    #[arg(long, default_value_t = 10)]
    pub rt_priority: i32,
    /// Largest `max_agents` a session may ask for.
    #[arg(long, default_value_t = 4096)]
    pub max_agents: u32,
    /// Most sessions served at once.
    #[arg(long, default_value_t = 32)]
    pub max_sessions: usize,
    /// Drop a session that sent nothing for this many seconds.
    #[arg(long, default_value_t = 30.0)]
    pub session_timeout_s: f64,
    /// Exit when the process PID, hilod's parent, is gone (a bridge that starts hilod for its
    /// own run passes its pid: no orphaned daemon outlives it).
    #[arg(long, value_name = "PID")]
    pub exit_with_parent: Option<u32>,
    /// Write model inputs of steps flagged `STEP_DUMP` under this folder (as .npy).
    #[arg(long)]
    pub dump_inputs: Option<PathBuf>,
    /// With `--dump-inputs`, also dump every N-th step of every session (0 = only flagged steps).
    #[arg(long, default_value_t = 0)]
    pub dump_every: u64,
    /// No safety shield over the motion model (by default its acceleration is capped where the
    /// vehicle is faster than it may be to still stop behind a leader, a red light or a give-way
    /// point; see `expert::shield`).
    #[arg(long)]
    pub no_shield: bool,
    /// Record mode: write training data (`docs/dataset.md`) under this folder: the features of
    /// every `--dataset-every`-th step of every session, with each agent's logged future and its
    /// hindsight command.
    #[arg(long)]
    pub record_dataset: Option<PathBuf>,
    /// With `--record-dataset`, record every N-th step.
    #[arg(long, default_value_t = 5)]
    pub dataset_every: u64,
    /// With `--record-dataset`, record every other scene with its agents displaced sideways and
    /// rotated a little (their logged future as the target: how to get back to the lane).
    #[arg(long)]
    pub dataset_perturb: bool,
    /// With `--record-dataset`, scenes per shard.
    #[arg(long, default_value_t = 64)]
    pub scenes_per_shard: usize,
    /// With `--record-dataset`, where each row's future comes from: what the agents did next
    /// (`logged`), or the recovery expert's rollout from the recorded state (`expert`).
    #[arg(long, value_enum, default_value_t = crate::dataset::Label::Logged)]
    pub dataset_label: crate::dataset::Label,
    /// Log filter (tracing `EnvFilter` syntax); ONNX Runtime logs under `ort`.
    #[arg(long, env = "HILO_LOG", default_value = "info,ort=warn")]
    pub log: String,
}

/// Typed configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// Service prefix.
    pub prefix: String,
    /// Budget per step.
    pub budget: Duration,
    /// Margin kept for writing responses.
    pub margin: Duration,
    /// Motion model file.
    pub model: Option<PathBuf>,
    /// Folder of models to swap in by name.
    pub model_dir: PathBuf,
    /// ONNX Runtime library.
    pub ort_lib: Option<PathBuf>,
    /// Intra-op threads.
    pub threads: usize,
    /// SCHED_FIFO priority of the serving thread (0 = normal).
    pub rt_priority: i32,
    /// How long to wait for the other sessions of a step.
    pub batch_window: Duration,
    /// Lock the process's memory in RAM.
    pub lock_memory: bool,
    /// Largest session capacity.
    pub max_agents: u32,
    /// Most sessions.
    pub max_sessions: usize,
    /// Idle session timeout.
    pub session_timeout: Duration,
    /// Exit when this process, hilod's parent, is gone.
    pub exit_with_parent: Option<u32>,
    /// Where to dump model inputs.
    pub dump_inputs: Option<PathBuf>,
    /// Dump every N-th step too (0 = only flagged steps).
    pub dump_every: u64,
    /// Record mode.
    pub dataset: Option<crate::dataset::DatasetConfig>,
    /// Cap the model's acceleration with the safety shield.
    pub shield: bool,
}

impl Args {
    /// The typed configuration; refuses values that cannot work.
    pub fn config(&self) -> Result<Config, String> {
        if !(self.budget_ms > 0.0 && self.budget_ms < 10_000.0) {
            return Err(format!(
                "--budget-ms {} is not in (0, 10000)",
                self.budget_ms
            ));
        }
        if self.record_dataset.is_some() && (self.dataset_every == 0 || self.scenes_per_shard == 0)
        {
            return Err("--dataset-every and --scenes-per-shard must be at least 1".into());
        }
        if !(self.guard_margin_ms >= 0.0 && self.guard_margin_ms < self.budget_ms) {
            return Err(format!(
                "--guard-margin-ms {} must be in [0, budget {})",
                self.guard_margin_ms, self.budget_ms
            ));
        }
        if !(self.batch_window_ms >= 0.0 && self.batch_window_ms < self.budget_ms / 2.0) {
            return Err(format!(
                "--batch-window-ms {} must be in [0, half the budget {})",
                self.batch_window_ms, self.budget_ms
            ));
        }
        if self.threads == 0 {
            return Err("--threads must be at least 1".into());
        }
        Ok(Config {
            prefix: self.service_prefix.clone(),
            budget: Duration::from_secs_f64(self.budget_ms / 1000.0),
            margin: Duration::from_secs_f64(self.guard_margin_ms / 1000.0),
            model_dir: self.model_dir.clone().unwrap_or_else(|| {
                self.model
                    .as_ref()
                    .and_then(|m| m.parent())
                    .filter(|p| !p.as_os_str().is_empty())
                    .map_or_else(|| PathBuf::from("models/onnx"), PathBuf::from)
            }),
            model: self.model.clone(),
            ort_lib: self.ort_lib.clone(),
            threads: self.threads,
            rt_priority: self.rt_priority,
            batch_window: Duration::from_secs_f64(self.batch_window_ms / 1000.0),
            lock_memory: !self.no_mlock,
            max_agents: self.max_agents,
            max_sessions: self.max_sessions,
            session_timeout: Duration::from_secs_f64(self.session_timeout_s),
            exit_with_parent: self.exit_with_parent,
            dump_inputs: self.dump_inputs.clone(),
            dump_every: self.dump_every,
            shield: !self.no_shield,
            dataset: self
                .record_dataset
                .clone()
                .map(|dir| crate::dataset::DatasetConfig {
                    dir,
                    every: self.dataset_every,
                    scenes_per_shard: self.scenes_per_shard,
                    perturb: self.dataset_perturb,
                    label: self.dataset_label,
                }),
        })
    }
}

/// Finds `libonnxruntime.so*` of the project's venv: next to the executable's ancestors, or the
/// current directory's, under `.venv/lib/python*/site-packages/onnxruntime/capi/`.
pub fn find_ort_lib() -> Option<PathBuf> {
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(PathBuf::from));
    }
    if let Ok(cwd) = std::env::current_dir() {
        roots.extend(cwd.ancestors().map(PathBuf::from));
    }
    for root in roots {
        let lib = root.join(".venv/lib");
        let Ok(entries) = std::fs::read_dir(&lib) else {
            continue;
        };
        for e in entries.flatten() {
            let capi = e.path().join("site-packages/onnxruntime/capi");
            if let Ok(files) = std::fs::read_dir(&capi) {
                let mut libs: Vec<PathBuf> = files
                    .flatten()
                    .map(|f| f.path())
                    .filter(|p| {
                        p.file_name()
                            .and_then(|n| n.to_str())
                            .is_some_and(|n| n.starts_with("libonnxruntime.so"))
                    })
                    .collect();
                libs.sort();
                if let Some(l) = libs.pop() {
                    return Some(l);
                }
            }
        }
    }
    None
}
