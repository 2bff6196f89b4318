//! The alternative a user would write instead: a Python loop stepping the same scenario through
//! TraCI, building the same features in numpy and calling the same ONNX model through
//! onnxruntime (`scripts/baseline_traci.py`), timed against hilo-sumo's whole step on the same
//! scenario, model and number of steps, in the same run.

use crate::sumo_run::{self, SumoRun};
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::PathBuf;
use std::process::Command;

/// What to compare: the Python loop runs `hilo`'s scenario, model and steps; its output goes to
/// `hilo.out/python`, hilo-sumo's to `hilo.out/hilo`.
#[derive(Debug, Clone)]
pub struct Baseline {
    /// The venv's Python.
    pub python: PathBuf,
    /// The hilo-sumo run beside it.
    pub hilo: SumoRun,
}

/// p50 and p99 of a step, ms.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct P50P99 {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
}

/// The `baseline` entry of the JSON.
#[derive(Debug, Clone, Serialize)]
pub struct BaselineReport {
    /// The scenario both ran.
    pub scenario: String,
    /// Steps each ran.
    pub steps: u64,
    /// The Python loop's whole step, ms.
    pub python_step_ms: P50P99,
    /// hilo-sumo's whole step (SUMO read, request, daemon, apply, SUMO step), ms.
    pub hilo_step_ms: P50P99,
    /// python_step_ms.p50 / hilo_step_ms.p50.
    pub speedup: f64,
    /// The Python loop's own report (stages, agents).
    pub python: serde_json::Value,
}

/// Runs both and compares.
pub fn compare(b: &Baseline) -> Result<BaselineReport> {
    let run = &b.hilo;
    std::fs::create_dir_all(&run.out)?;
    let json = run.out.join("python.json");
    let status = Command::new(&b.python)
        .arg("scripts/baseline_traci.py")
        .arg("--scenario")
        .arg(&run.scenario)
        .arg("--steps")
        .arg(run.steps.to_string())
        .arg("--model")
        .arg(&run.model)
        .arg("--seed")
        .arg("42")
        .arg("--out")
        .arg(run.out.join("python"))
        .arg("--json")
        .arg(&json)
        .status()
        .with_context(|| format!("starting {}", b.python.display()))?;
    if !status.success() {
        bail!("the Python baseline failed ({status})");
    }
    let python: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&json).with_context(|| format!("reading {}", json.display()))?,
    )?;
    let p = &python["python_step_ms"];
    let python_step = P50P99 {
        p50: p["p50"].as_f64().context("python_step_ms.p50")?,
        p99: p["p99"].as_f64().context("python_step_ms.p99")?,
    };
    let hilo = sumo_run::run(&SumoRun {
        out: run.out.join("hilo"),
        ..run.clone()
    })?;
    let hilo_step = P50P99 {
        p50: hilo.bridge_step_ms.p50,
        p99: hilo.bridge_step_ms.p99,
    };
    Ok(BaselineReport {
        scenario: run.scenario.display().to_string(),
        steps: run.steps,
        python_step_ms: python_step,
        hilo_step_ms: hilo_step,
        speedup: python_step.p50 / hilo_step.p50.max(1e-9),
        python,
    })
}
