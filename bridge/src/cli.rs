//! The command line: one documented configuration struct per subcommand.

use crate::scenario::Scenario;
use crate::selection::ControlSpec;
use crate::sumo::ReadPath;
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// hilo-sumo: steps a real SUMO simulation through libsumo and asks hilod, every step, for the
/// control of each vehicle it drives.
#[derive(Debug, Parser)]
#[command(name = "hilo-sumo", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
    /// Log filter (tracing `EnvFilter` syntax, e.g. `info`, `hilo_bridge=debug`).
    #[arg(long, env = "HILO_LOG", default_value = "info", global = true)]
    pub log: String,
}

/// Subcommands (`swap` is planned).
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run a scenario closed-loop and write summary.json, steps.csv and collisions.csv.
    Run(RunArgs),
    /// Record training data: SUMO's own drivers drive (or hilod, `--drive daemon`); a hilod
    /// started for the purpose writes the model inputs, the futures (logged, or the expert's,
    /// `--label expert`) and hindsight commands (docs/dataset.md).
    Record(RecordArgs),
}

/// `hilo-sumo record`.
#[derive(Debug, Clone, Args)]
pub struct RecordArgs {
    /// The scenario to record: a .sumocfg, a folder with one, or `resco:NAME` (a RESCO network
    /// of the sumo-rl package, e.g. `resco:cologne8`).
    #[arg(
        long,
        env = "HILO_SCENARIO",
        default_value = "build/scenarios/grid/grid.sumocfg"
    )]
    pub scenario: Scenario,
    /// Steps to run.
    #[arg(long, default_value_t = 3000)]
    pub steps: u64,
    /// Output folder: `manifest.json`, `shards/`, and the run's usual outputs.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of SUMO (driver imperfection, departure speeds, …).
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Record every N-th step.
    #[arg(long, default_value_t = 5)]
    pub every: u64,
    /// Scenes per shard.
    #[arg(long, default_value_t = 64)]
    pub scenes_per_shard: usize,
    /// Record every other scene with its agents displaced (hilod `--dataset-perturb`): training
    /// data on how to get back to the lane.
    #[arg(long)]
    pub perturb: bool,
    /// Who drives while recording: SUMO's drivers, or hilod (its motion model with `--model`,
    /// else the rule-based expert) — the states a learned driver visits, for co-training.
    #[arg(long, value_enum, default_value_t = RecordDriver::Sumo)]
    pub drive: RecordDriver,
    /// Motion model of the daemon when it drives (`--drive daemon`).
    #[arg(long, env = "HILO_MODEL")]
    pub model: Option<PathBuf>,
    /// ONNX Runtime library for the daemon (`--ort-lib`; else ORT_DYLIB_PATH is inherited).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// Where each recorded row's future comes from: what the vehicles did next (`logged`), or
    /// the recovery expert's rollout from the recorded state under each vehicle's command
    /// (`expert`).
    #[arg(long, value_enum, default_value_t = RecordLabel::Logged)]
    pub label: RecordLabel,
    /// Seconds per step.
    #[arg(long, default_value_t = 0.1)]
    pub dt: f64,
    /// Most agents per step request.
    #[arg(long, default_value_t = 1024)]
    pub max_agents: u32,
    /// The hilod executable (default: next to this executable).
    #[arg(long, env = "HILOD")]
    pub hilod: Option<PathBuf>,
    /// Python venv whose site-packages hold libsumo.
    #[arg(long, env = "HILO_PYTHON_VENV")]
    pub python_venv: Option<PathBuf>,
    /// Extra SUMO option, appended last (repeatable).
    #[arg(long = "sumo-arg", allow_hyphen_values = true)]
    pub sumo_args: Vec<String>,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

/// Who drives while recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RecordDriver {
    /// SUMO's own drivers.
    Sumo,
    /// hilod: its motion model, or the rule-based expert without one.
    Daemon,
}

/// Where recorded futures come from (hilod `--dataset-label`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RecordLabel {
    /// What the vehicles did next.
    Logged,
    /// The recovery expert's rollout from the recorded state.
    Expert,
}

impl RecordLabel {
    /// The value of hilod's `--dataset-label`.
    pub fn as_arg(self) -> &'static str {
        match self {
            RecordLabel::Logged => "logged",
            RecordLabel::Expert => "expert",
        }
    }
}

/// Record mode of a run: every vehicle is sent as controlled (so the daemon plans each one as
/// at run time); SUMO's drivers drive them all, or hilod does; the daemon started for the run
/// records.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordSpec {
    /// Output folder of the dataset.
    pub dir: PathBuf,
    /// Record every N-th step.
    pub every: u64,
    /// Scenes per shard.
    pub scenes_per_shard: usize,
    /// Perturb every other recorded scene.
    pub perturb: bool,
    /// Who drives.
    pub drive: RecordDriver,
    /// Where the futures come from.
    pub label: RecordLabel,
}

impl RecordArgs {
    /// The run that records: daemon controller, a private daemon, SUMO or the daemon driving.
    pub fn run_args(&self) -> RunArgs {
        // SUMO driving, the answer's timing does not matter, only that every step is recorded;
        // the daemon driving, it keeps its usual budget.
        let budget_ms = match self.drive {
            RecordDriver::Sumo => 1000,
            RecordDriver::Daemon => 40,
        };
        RunArgs {
            scenario: self.scenario.clone(),
            steps: self.steps,
            out: Some(self.out.clone()),
            controller: ControllerArg::Daemon,
            control: ControlSpec::All,
            seed: self.seed,
            dt: self.dt,
            service_prefix: format!("hilo-record-{}", std::process::id()),
            max_agents: self.max_agents,
            budget_ms,
            grace_ms: 1000,
            hilod: self.hilod.clone(),
            no_spawn: false,
            spawn_timeout_s: 20,
            model: self.model.clone(),
            ort_lib: self.ort_lib.clone(),
            python_venv: self.python_venv.clone(),
            read_path: ReadPath::Getters,
            sumo_args: self.sumo_args.clone(),
            no_progress: self.no_progress,
            record: Some(RecordSpec {
                dir: self.out.clone(),
                every: self.every,
                scenes_per_shard: self.scenes_per_shard,
                perturb: self.perturb,
                drive: self.drive,
                label: self.label,
            }),
        }
    }
}

/// Who drives the controlled vehicles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ControllerArg {
    /// hilod (connected to, or started when none answers).
    Daemon,
    /// SUMO's own drivers (no daemon); the metrics are still computed over the selection: the
    /// "SUMO drivers" baseline.
    Sumo,
}

/// `hilo-sumo run`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// The scenario to run: a .sumocfg (any runs unchanged; nothing is written next to it), a
    /// folder with one, or `resco:NAME` (a RESCO network of the sumo-rl package, e.g.
    /// `resco:cologne8`).
    #[arg(
        long,
        env = "HILO_SCENARIO",
        default_value = "build/scenarios/grid/grid.sumocfg"
    )]
    pub scenario: Scenario,
    /// Steps to run.
    #[arg(long, default_value_t = 3000)]
    pub steps: u64,
    /// Output folder (default `out/<scenario folder name>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Who drives the controlled vehicles.
    #[arg(long, value_enum, default_value_t = ControllerArg::Daemon)]
    pub controller: ControllerArg,
    /// Which vehicles hilo controls: `all`, `fraction:F` (by vehicle id and seed) or `ids:FILE`
    /// (one SUMO vehicle id per line). The rest stay SUMO-driven and are sent as context.
    #[arg(long, default_value = "all", value_parser = parse_control)]
    pub control: ControlSpec,
    /// Seed of SUMO, of the fraction selection and of the session.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Seconds per step.
    #[arg(long, default_value_t = 0.1)]
    pub dt: f64,
    /// Prefix of the daemon's service names.
    #[arg(long, env = "HILO_SERVICE_PREFIX", default_value = "hilo")]
    pub service_prefix: String,
    /// Most agents per step request.
    #[arg(long, default_value_t = 1024)]
    pub max_agents: u32,
    /// Per-step budget, ms: what a daemon started here gets, and the wait when the daemon does not
    /// state its own budget on open.
    #[arg(long, env = "HILO_BUDGET_MS", default_value_t = 40)]
    pub budget_ms: u64,
    /// Extra wait past the budget before SUMO drives the step, ms.
    #[arg(long, default_value_t = 10)]
    pub grace_ms: u64,
    /// The hilod executable to start when no daemon answers (default: next to this executable).
    #[arg(long, env = "HILOD")]
    pub hilod: Option<PathBuf>,
    /// Never start a daemon; fail when none answers.
    #[arg(long)]
    pub no_spawn: bool,
    /// How long a started daemon may take to answer, s.
    #[arg(long, default_value_t = 20)]
    pub spawn_timeout_s: u64,
    /// Motion model for a daemon started here (`--model`).
    #[arg(long, env = "HILO_MODEL")]
    pub model: Option<PathBuf>,
    /// ONNX Runtime library for a daemon started here (`--ort-lib`; else ORT_DYLIB_PATH is inherited).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// Python venv whose site-packages hold libsumo (default: the venv of the interpreter the
    /// bridge was built with, else VIRTUAL_ENV).
    #[arg(long, env = "HILO_PYTHON_VENV")]
    pub python_venv: Option<PathBuf>,
    /// How vehicles are read each step.
    #[arg(long, value_enum, default_value_t = ReadPath::Getters)]
    pub read_path: ReadPath,
    /// Extra SUMO option, appended last (repeat for several, e.g. `--sumo-arg=--scale --sumo-arg=2`).
    #[arg(long = "sumo-arg", allow_hyphen_values = true)]
    pub sumo_args: Vec<String>,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
    /// Record mode (set by `hilo-sumo record`).
    #[arg(skip)]
    pub record: Option<RecordSpec>,
}

fn parse_control(s: &str) -> Result<ControlSpec, String> {
    s.parse()
        .map_err(|e: crate::selection::SelectionError| e.to_string())
}

impl RunArgs {
    /// The output folder.
    pub fn out_dir(&self) -> PathBuf {
        if let Some(o) = &self.out {
            return o.clone();
        }
        PathBuf::from("out").join(self.scenario.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_readme_s_command_line_parses() {
        let cli = Cli::try_parse_from([
            "hilo-sumo",
            "run",
            "--scenario",
            "scenarios/third_party/bologna_acosta/run.sumocfg",
            "--steps",
            "3000",
            "--out",
            "out/acosta",
            "--control",
            "fraction:0.5",
            "--sumo-arg=--scale",
            "--sumo-arg=2",
        ])
        .unwrap();
        let Command::Run(r) = cli.command else {
            panic!("run parses as run")
        };
        assert_eq!(r.steps, 3000);
        assert_eq!(r.control, ControlSpec::Fraction(0.5));
        assert_eq!(r.sumo_args, ["--scale", "2"]);
        assert_eq!(r.out_dir(), PathBuf::from("out/acosta"));
    }

    #[test]
    fn the_default_output_folder_is_named_after_the_scenario_folder() {
        let cli =
            Cli::try_parse_from(["hilo-sumo", "run", "--scenario", "a/ingolstadt7/x.sumocfg"])
                .unwrap();
        let Command::Run(r) = cli.command else {
            panic!("run parses as run")
        };
        assert_eq!(r.out_dir(), PathBuf::from("out/ingolstadt7"));
    }

    #[test]
    fn record_runs_its_own_daemon_with_sumo_driving_and_records_under_out() {
        let cli = Cli::try_parse_from([
            "hilo-sumo",
            "record",
            "--scenario",
            "s/x.sumocfg",
            "--out",
            "data/x",
            "--every",
            "2",
        ])
        .unwrap();
        let Command::Record(r) = cli.command else {
            panic!("record parses as record")
        };
        let run = r.run_args();
        assert_eq!(run.controller, ControllerArg::Daemon);
        assert!(!run.no_spawn && run.model.is_none());
        assert!(run.service_prefix.starts_with("hilo-record-"));
        assert_eq!(run.out_dir(), PathBuf::from("data/x"));
        let spec = run.record.unwrap();
        assert_eq!((spec.every, spec.scenes_per_shard), (2, 64));
        assert_eq!(
            (spec.drive, spec.label),
            (RecordDriver::Sumo, RecordLabel::Logged)
        );
        assert_eq!(
            run.budget_ms, 1000,
            "SUMO drives: the answer's timing does not matter"
        );
        assert!(
            Cli::try_parse_from(["hilo-sumo", "record"]).is_err(),
            "--out is required"
        );
    }

    #[test]
    fn record_can_let_the_daemon_drive_with_a_model_and_label_with_the_expert() {
        let cli = Cli::try_parse_from([
            "hilo-sumo",
            "record",
            "--out",
            "data/x",
            "--drive",
            "daemon",
            "--model",
            "m.onnx",
            "--label",
            "expert",
        ])
        .unwrap();
        let Command::Record(r) = cli.command else {
            panic!("record parses as record")
        };
        let run = r.run_args();
        assert_eq!(run.model, Some(PathBuf::from("m.onnx")));
        assert_eq!(
            run.budget_ms, 40,
            "the daemon drives within its usual budget"
        );
        let spec = run.record.unwrap();
        assert_eq!(
            (spec.drive, spec.label),
            (RecordDriver::Daemon, RecordLabel::Expert)
        );
        assert_eq!(spec.label.as_arg(), "expert");
        assert!(
            Cli::try_parse_from(["hilo-sumo", "record", "--out", "d", "--label", "x"]).is_err()
        );
    }

    #[test]
    fn a_bad_control_value_is_refused_at_parse_time() {
        assert!(Cli::try_parse_from(["hilo-sumo", "run", "--control", "most"]).is_err());
    }
}
