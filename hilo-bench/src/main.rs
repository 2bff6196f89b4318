//! `hilo-bench`: hilod's latency over the real shared-memory protocol.
//!
//! In one run, written to one JSON file (`--json`) and one PNG (`--plot`):
//! - **scale**: synthetic scenes of N agents on the scenario's real map, one session, for each
//!   `--agents`; then `--sessions` sessions of `--session-agents` agents at once (batched across
//!   sessions by the daemon);
//! - **budget**: the same at `--session-agents` with a deliberately slow model (`--slow-model`)
//!   and with `--load-threads` threads spinning beside the run (a starved CPU);
//! - **sumo**: the real scenario through `hilo-sumo run --control all` (`--sumo-steps`);
//! - **transport**: the same step payloads and server loop over iceoryx2, a Unix socket and TCP;
//! - **baseline**: the Python loop a user would write instead (TraCI + numpy + onnxruntime,
//!   `scripts/baseline_traci.py`) against `hilo-sumo` on the same scenario, model and steps.

use anyhow::{Context, Result, bail};
use clap::Parser;
use hilo_bench::run::{DaemonSpec, RunResult, RunSpec};
use hilo_bench::{baseline, platform, sumo_run, transport};
use hilo_bridge::map::RoadMap;
use hilo_bridge::python;
use hilo_bridge::scenario::Scenario;
use hilo_bridge::sumo::{ReadPath, Sumo, SumoOptions};
use pyo3::Python;
use serde_json::json;
use std::path::{Path, PathBuf};

/// hilo-bench: latency of hilod over iceoryx2 — scale, sessions, budget under load, real SUMO,
/// transports, and the Python TraCI baseline — as JSON and a PNG plot.
#[derive(Debug, Parser)]
#[command(name = "hilo-bench", version, about)]
struct Args {
    /// SUMO scenario whose map the synthetic scenes use (and that the sumo and baseline parts
    /// run), as `hilo-sumo --scenario` takes it: a .sumocfg, a folder with one, or `resco:NAME`.
    #[arg(long, default_value = "build/scenarios/grid/grid.sumocfg")]
    scenario: Scenario,
    /// Agents per synthetic scene, one session each (comma separated).
    #[arg(long, value_delimiter = ',', default_value = "100,300,1000,3000")]
    agents: Vec<usize>,
    /// Sessions at once for the multi-session runs (comma separated; 1 is covered by --agents).
    #[arg(long, value_delimiter = ',', default_value = "2,4")]
    sessions: Vec<usize>,
    /// Agents per session in the multi-session and budget runs.
    #[arg(long, default_value_t = 300)]
    session_agents: usize,
    /// Timed steps per run.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Untimed steps before them (histories fill, the model warms up).
    #[arg(long, default_value_t = 50)]
    warmup: usize,
    /// Motion model served (default: the shipped command-conditioned Wayformer).
    #[arg(long, default_value = "models/onnx/wayformer-command.onnx")]
    model: PathBuf,
    /// A deliberately slow model for the budget runs (`make models` exports one ~10x slower);
    /// skipped when the file is missing.
    #[arg(long, default_value = "build/models/wayformer-slow.onnx")]
    slow_model: PathBuf,
    /// A model to swap to and back during a run of --session-agents agents (hot swap under load:
    /// late responses and lost steps are counted as in every run).
    #[arg(long)]
    swap_model: Option<PathBuf>,
    /// Spinning threads beside the budget runs under load (0 skips them).
    #[arg(long, default_value_t = 2)]
    load_threads: usize,
    /// hilod's budget per step, ms.
    #[arg(long, default_value_t = 40)]
    budget_ms: u64,
    /// More arguments for hilod (e.g. `--hilod-arg=--rt-priority=0`).
    #[arg(long = "hilod-arg", allow_hyphen_values = true)]
    hilod_args: Vec<String>,
    /// SCHED_FIFO priority of the benchmark's session threads (0: normal scheduling). With it, a
    /// late reply is the daemon's; without it, part of a starved CPU's delay is the client's own.
    #[arg(long, default_value_t = 0)]
    client_rt_priority: i32,
    /// Steps of the real SUMO scenario through hilo-sumo (0 skips it).
    #[arg(long, default_value_t = 1000)]
    sumo_steps: u64,
    /// Round trips per payload in the transport comparison (0 skips it).
    #[arg(long, default_value_t = 20000)]
    transport_round_trips: usize,
    /// Steps of the Python baseline and of hilo-sumo beside it (0 skips it).
    #[arg(long, default_value_t = 500)]
    baseline_steps: u64,
    /// Python interpreter of the project venv (for the baseline and the plot).
    #[arg(long, default_value = ".venv/bin/python3")]
    python: PathBuf,
    /// Folder of the binaries (hilod, hilo-sumo); default: this executable's.
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Output folder (daemon logs, runs of hilo-sumo, the baseline's output).
    #[arg(long, default_value = "out/bench")]
    out: PathBuf,
    /// The figures, as JSON.
    #[arg(long, default_value = "out/bench/bench.json")]
    json: PathBuf,
    /// Latency against N, as PNG (needs the venv's matplotlib); the tables go beside the JSON as .md.
    #[arg(long, default_value = "out/bench/bench.png")]
    plot: PathBuf,
    /// Log filter.
    #[arg(long, env = "HILO_LOG", default_value = "warn")]
    log: String,
}

fn main() -> Result<()> {
    let args = Args::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(&args.log))
        .with_writer(std::io::stderr)
        .init();
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("the executable has no folder")?
            .to_path_buf(),
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    if !args.model.is_file() {
        bail!("no model at {}", args.model.display());
    }
    let scenario_name = args.scenario.name();
    eprintln!("[bench] map of {}", args.scenario);
    let (scenario, lanes, map) = load_map(&args.scenario, &args.out.join("map-sumo"))?;
    eprintln!(
        "[bench] {} lanes ({} internal), {} signal slots",
        map.stats.lanes, map.stats.internal_lanes, map.stats.signal_slots
    );
    if args.client_rt_priority >= 10 {
        bail!(
            "--client-rt-priority {} must stay below hilod's serving thread (SCHED_FIFO 10), or the \
             clients' polling preempts the daemon they wait for",
            args.client_rt_priority
        );
    }
    let daemon = DaemonSpec {
        hilod: bin_dir.join("hilod"),
        budget_ms: args.budget_ms,
        log_dir: args.out.join("logs"),
        extra_args: args.hilod_args.clone(),
    };
    let mut specs = Vec::new();
    let spec = |agents, sessions, model: &Path, load_threads, label: &str| RunSpec {
        agents,
        sessions,
        steps: args.steps,
        warmup: args.warmup,
        model: Some(model.to_path_buf()),
        load_threads,
        label: label.to_string(),
        client_rt_priority: args.client_rt_priority,
        swaps: Vec::new(),
    };
    for &n in &args.agents {
        specs.push(spec(n, 1, &args.model, 0, "scale"));
    }
    for &s in args.sessions.iter().filter(|&&s| s > 1) {
        specs.push(spec(args.session_agents, s, &args.model, 0, "sessions"));
    }
    if args.load_threads > 0 {
        specs.push(spec(
            args.session_agents,
            1,
            &args.model,
            args.load_threads,
            "loaded",
        ));
    }
    if let Some(other) = &args.swap_model {
        // Swap to the other model and back while the session runs.
        let mut s = spec(args.session_agents, 1, &args.model, 0, "swap");
        s.swaps = vec![other.clone(), args.model.clone()];
        specs.push(s);
    }
    if args.slow_model.is_file() {
        specs.push(spec(args.session_agents, 1, &args.slow_model, 0, "slow"));
        if args.load_threads > 0 {
            specs.push(spec(
                args.session_agents,
                1,
                &args.slow_model,
                args.load_threads,
                "slow-loaded",
            ));
        }
    } else {
        eprintln!(
            "[bench] no slow model at {} (make models exports it): budget runs with it skipped",
            args.slow_model.display()
        );
    }
    let jitter_idle = platform::wake_jitter(
        std::time::Duration::from_secs(3),
        std::time::Duration::from_micros(500),
    );
    eprintln!(
        "[bench] wake-up lateness of a {} thread (0.5 ms sleeps, 3 s): p99.9 {:.3} ms, max {:.3} ms",
        jitter_idle.policy, jitter_idle.late_ms.p999, jitter_idle.late_ms.max
    );
    let mut runs: Vec<RunResult> = Vec::new();
    for (i, spec) in specs.iter().enumerate() {
        let prefix = format!("hilo-bench-{}-{i}", std::process::id());
        eprintln!(
            "[bench] run {}/{}: {} — {} agents × {} sessions, {} steps, model {}, {} load threads",
            i + 1,
            specs.len(),
            spec.label,
            spec.agents,
            spec.sessions,
            spec.steps,
            spec.model
                .as_ref()
                .map(|m| m.display().to_string())
                .unwrap_or_default(),
            spec.load_threads
        );
        let r = hilo_bench::run::run(spec, &daemon, &scenario_name, &lanes, &map, &prefix)?;
        eprintln!(
            "[bench]   daemon step p50/p99/p99.9/max {:.2}/{:.2}/{:.2}/{:.2} ms, round trip p50/max {:.2}/{:.2} ms, late {}, fallback {:.2e}",
            r.step_ms.p50,
            r.step_ms.p99,
            r.step_ms.p999,
            r.step_ms.max,
            r.round_trip_ms.p50,
            r.round_trip_ms.max,
            r.late_responses,
            r.fallback_fraction
        );
        runs.push(r);
    }
    let hilo_sumo = bin_dir.join("hilo-sumo");
    if args.sumo_steps > 0 {
        eprintln!(
            "[bench] real SUMO: {} steps through hilo-sumo",
            args.sumo_steps
        );
        let r = sumo_run::run(&sumo_run::SumoRun {
            hilo_sumo: hilo_sumo.clone(),
            hilod: daemon.hilod.clone(),
            scenario: scenario.clone(),
            model: args.model.clone(),
            steps: args.sumo_steps,
            budget_ms: args.budget_ms,
            out: args.out.join("sumo"),
            prefix: format!("hilo-bench-{}-sumo", std::process::id()),
        })?;
        eprintln!(
            "[bench]   {} agents (mean), daemon step p50/p99/max {:.2}/{:.2}/{:.2} ms, late {}",
            r.run.agents,
            r.run.step_ms.p50,
            r.run.step_ms.p99,
            r.run.step_ms.max,
            r.run.late_responses
        );
        runs.push(r.run);
    }
    let transport = if args.transport_round_trips > 0 {
        eprintln!("[bench] transports: iceoryx2, Unix socket, TCP");
        let opts = transport::TransportOptions {
            round_trips: args.transport_round_trips,
            service_prefix: format!("hilo-bench-{}-transport", std::process::id()),
            ..transport::TransportOptions::default()
        };
        Some(serde_json::to_value(transport::compare(&opts)?)?)
    } else {
        None
    };
    let baseline = if args.baseline_steps > 0 {
        eprintln!(
            "[bench] baseline: Python TraCI + numpy + onnxruntime vs hilo-sumo, {} steps",
            args.baseline_steps
        );
        Some(serde_json::to_value(baseline::compare(
            &baseline::Baseline {
                python: args.python.clone(),
                hilo: sumo_run::SumoRun {
                    hilo_sumo,
                    hilod: daemon.hilod.clone(),
                    scenario: scenario.clone(),
                    model: args.model.clone(),
                    steps: args.baseline_steps,
                    budget_ms: args.budget_ms,
                    out: args.out.join("baseline"),
                    prefix: format!("hilo-bench-{}-baseline", std::process::id()),
                },
            },
        )?)?)
    } else {
        None
    };
    let report = json!({
        "scenario": scenario,
        "budget_ms": args.budget_ms,
        "machine": machine(),
        "wake_jitter": jitter_idle,
        "runs": runs,
        "transport": transport,
        "baseline": baseline,
    });
    if let Some(dir) = args.json.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&args.json, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", args.json.display()))?;
    eprintln!("[bench] wrote {}", args.json.display());
    plot(&args.python, &args.json, &args.plot);
    Ok(())
}

/// A scenario's `.sumocfg`, lanes and map upload.
type LoadedMap = (PathBuf, Vec<hilo_bridge::map::LaneRaw>, RoadMap);

/// Resolves the scenario and reads its lanes and map upload through libsumo (SUMO is started and
/// closed).
fn load_map(scenario: &Scenario, out: &Path) -> Result<LoadedMap> {
    Python::initialize();
    Python::attach(|py| -> Result<_> {
        let venv = python::find_venv(None);
        python::prepare(py, venv.as_deref())?;
        let config = scenario.resolve(py)?;
        let mut sumo = Sumo::start(
            py,
            &SumoOptions {
                config: config.clone(),
                dt: 0.1,
                seed: 1,
                output_dir: out.to_path_buf(),
                extra_args: Vec::new(),
            },
            ReadPath::Getters,
        )?;
        let lanes = sumo.lanes(py)?;
        let tls = sumo.traffic_lights(py)?;
        sumo.close(py)?;
        let map = RoadMap::build(&lanes, &tls)?;
        Ok((config, lanes, map))
    })
}

/// CPU and core count, for the JSON.
fn machine() -> serde_json::Value {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_default();
    json!({
        "cpu": cpu,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
    })
}

/// Draws the PNG and writes the Markdown tables beside the JSON with the venv's matplotlib
/// (`scripts/plot_bench.py`); a failure is reported, not fatal (the JSON is written already).
fn plot(python: &Path, json: &Path, png: &Path) {
    let status = std::process::Command::new(python)
        .arg("scripts/plot_bench.py")
        .arg("--json")
        .arg(json)
        .arg("--out")
        .arg(png)
        .arg("--markdown")
        .arg(json.with_extension("md"))
        .status();
    match status {
        Ok(s) if s.success() => eprintln!(
            "[bench] wrote {} and {}",
            png.display(),
            json.with_extension("md").display()
        ),
        Ok(s) => eprintln!("[bench] plotting failed ({s}); the JSON is complete"),
        Err(e) => eprintln!(
            "[bench] cannot run {}: {e}; the JSON is complete",
            python.display()
        ),
    }
}
