//! `hilo-soak`: a long closed-loop run with the model (one simulated hour by default), the memory
//! and open files of the bridge and of its daemon sampled as it goes; `soak.json` and `soak.csv`.

use anyhow::{Context, Result};
use clap::Parser;
use hilo_bench::soak::{self, Soak};
use serde_json::json;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// hilo-soak: RSS and open files of hilo-sumo and hilod over a long run with the model.
#[derive(Debug, Parser)]
#[command(name = "hilo-soak", version, about)]
struct Args {
    /// Scenario, as `hilo-sumo --scenario` takes it.
    #[arg(long, default_value = "build/scenarios/grid/grid.sumocfg")]
    scenario: PathBuf,
    /// Motion model hilod serves.
    #[arg(long, default_value = "models/onnx/wayformer-command.onnx")]
    model: PathBuf,
    /// Which vehicles the model drives (`all`, `fraction:F`, `ids:FILE`); SUMO's drivers drive
    /// the rest.
    #[arg(long, default_value = "all")]
    control: String,
    /// Steps (0.1 s each: 36,000 is an hour).
    #[arg(long, default_value_t = 36_000)]
    steps: u64,
    /// Seconds of wall time between samples.
    #[arg(long, default_value_t = 5.0)]
    every_s: f64,
    /// Simulated seconds before growth is counted (buffers fill, the network fills up).
    #[arg(long, default_value_t = 300.0)]
    warmup_s: f64,
    /// Output folder.
    #[arg(long, default_value = "out/soak")]
    out: PathBuf,
    /// hilo-sumo and hilod (default: next to this executable).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let bin_dir = match args.bin_dir {
        Some(d) => d,
        None => std::env::current_exe()?
            .parent()
            .context("no folder of this executable")?
            .to_path_buf(),
    };
    std::fs::create_dir_all(&args.out)?;
    let run = Soak {
        hilo_sumo: bin_dir.join("hilo-sumo"),
        hilod: bin_dir.join("hilod"),
        scenario: args.scenario.clone(),
        model: args.model.clone(),
        control: args.control.clone(),
        steps: args.steps,
        every: Duration::from_secs_f64(args.every_s),
        out: args.out.clone(),
        prefix: format!("hilo-soak-{}", std::process::id()),
    };
    let started = Instant::now();
    let samples = run.run()?;
    let wall_s = started.elapsed().as_secs_f64();
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(args.out.join("run/summary.json"))
            .context("the run wrote no summary.json")?,
    )?;
    let d = &summary["daemon"];
    let bridge = soak::growth(&samples.bridge, args.warmup_s);
    let daemon = soak::growth(&samples.daemon, args.warmup_s);
    let report = json!({
        "format": "hilo.soak.v1",
        "scenario": args.scenario,
        "model": args.model,
        "control": args.control,
        "steps": summary["steps"],
        "wall_s": wall_s,
        "warmup_s": args.warmup_s,
        "samples": {"bridge": samples.bridge.len(), "daemon": samples.daemon.len()},
        "bridge": bridge,
        "daemon": daemon,
        "late_responses": d["late_responses"],
        "missed_responses": d["missed_responses"],
        "fallback_fraction": d["fallback_fraction"],
        "restarts": d["restarts"],
        "vehicles_peak": summary["vehicles"]["peak"],
    });
    std::fs::write(
        args.out.join("soak.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    println!(
        "soak: {} steps in {wall_s:.0} s; late {}, fallback {:.4}, restarts {}",
        summary["steps"],
        d["late_responses"],
        d["fallback_fraction"].as_f64().unwrap_or(f64::NAN),
        d["restarts"]
    );
    for (name, g) in [("hilo-sumo", bridge), ("hilod", daemon)] {
        match g {
            Some(g) => println!(
                "  {name:9}  RSS {} → {} KiB (peak {}, {:+.0} KiB per simulated hour), open files {} → {} (peak {})",
                g.start.rss_kib,
                g.end.rss_kib,
                g.peak.rss_kib,
                g.rss_kib_per_hour,
                g.start.fds,
                g.end.fds,
                g.peak.fds
            ),
            None => println!("  {name:9}  no samples"),
        }
    }
    println!("  {}/soak.json, soak.csv", args.out.display());
    Ok(())
}
