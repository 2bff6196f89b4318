//! The real scenario: `hilo-sumo run --control all` with the model, its figures read back from
//! the run's `summary.json` and `steps.csv` into a [`RunResult`] like the synthetic runs'.

use crate::run::{LateStep, RunResult};
use anyhow::{Context, Result, bail};
use hilo_bridge::summary::Percentiles;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// One hilo-sumo run.
#[derive(Debug, Clone)]
pub struct SumoRun {
    /// The hilo-sumo binary.
    pub hilo_sumo: PathBuf,
    /// The hilod binary it starts.
    pub hilod: PathBuf,
    /// The scenario.
    pub scenario: PathBuf,
    /// The model hilod serves.
    pub model: PathBuf,
    /// Steps.
    pub steps: u64,
    /// hilod's budget, ms.
    pub budget_ms: u64,
    /// Output folder of the run.
    pub out: PathBuf,
    /// Service prefix of the private daemon.
    pub prefix: String,
}

/// What a hilo-sumo run measured.
#[derive(Debug, Clone)]
pub struct SumoFigures {
    /// The daemon's figures, as a run entry.
    pub run: RunResult,
    /// The bridge's whole step (read SUMO, build the request, daemon, apply, SUMO step), ms.
    pub bridge_step_ms: Percentiles,
}

/// Runs hilo-sumo and reads its outputs back.
pub fn run(r: &SumoRun) -> Result<SumoFigures> {
    let steal0 = crate::platform::steal_ticks();
    let status = Command::new(&r.hilo_sumo)
        .arg("run")
        .arg("--scenario")
        .arg(&r.scenario)
        .arg("--steps")
        .arg(r.steps.to_string())
        .arg("--control")
        .arg("all")
        .arg("--model")
        .arg(&r.model)
        .arg("--out")
        .arg(&r.out)
        .arg("--no-progress")
        .arg("--hilod")
        .arg(&r.hilod)
        .arg("--service-prefix")
        .arg(&r.prefix)
        .arg("--budget-ms")
        .arg(r.budget_ms.to_string())
        .arg("--log")
        .arg("warn")
        .status()
        .with_context(|| format!("starting {}", r.hilo_sumo.display()))?;
    if !status.success() {
        bail!("hilo-sumo failed ({status}); see {}", r.out.display());
    }
    let steal = crate::platform::steal_ms_since(steal0);
    let mut figures = read(&r.out, r.budget_ms, &r.scenario)?;
    figures.run.steal_ms = steal;
    Ok(figures)
}

fn column(header: &[&str], name: &str) -> Result<usize> {
    header
        .iter()
        .position(|h| *h == name)
        .with_context(|| format!("steps.csv has no column {name}"))
}

/// Reads a finished run's folder.
pub fn read(out: &Path, budget_ms: u64, scenario: &Path) -> Result<SumoFigures> {
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("summary.json"))
            .with_context(|| format!("reading {}/summary.json", out.display()))?,
    )?;
    let csv = std::fs::read_to_string(out.join("steps.csv"))
        .with_context(|| format!("reading {}/steps.csv", out.display()))?;
    let mut lines = csv.lines();
    let header: Vec<&str> = lines
        .next()
        .context("empty steps.csv")?
        .split(',')
        .collect();
    let (c_ctrl, c_rtt, c_total, c_step) = (
        column(&header, "controlled")?,
        column(&header, "daemon_ms")?,
        column(&header, "daemon_total_us")?,
        column(&header, "step_ms")?,
    );
    let (mut rtt, mut total, mut bridge, mut agents) = (vec![], vec![], vec![], vec![]);
    let mut late = 0u64;
    let mut missing = 0u64;
    let mut late_steps = Vec::new();
    for (step, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let num = |c: usize| f.get(c).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        bridge.push(num(c_step));
        let controlled = num(c_ctrl);
        if controlled == 0.0 {
            continue;
        }
        agents.push(controlled);
        let late_step = |daemon_ms| LateStep {
            session: 0,
            step: step as u64,
            daemon_ms,
            round_trip_ms: num(c_rtt),
            steal_ms: None,
        };
        if num(c_total) == 0.0 {
            missing += 1;
            late += 1;
            late_steps.push(late_step(None));
            continue;
        }
        rtt.push(num(c_rtt));
        total.push(num(c_total) / 1e3);
        if num(c_rtt) > budget_ms as f64 + 1.0 {
            late += 1;
            late_steps.push(late_step(Some(num(c_total) / 1e3)));
        }
    }
    let d = &summary["daemon"];
    let mut sources = BTreeMap::new();
    if let Some(m) = d["sources"].as_object() {
        for (k, v) in m {
            sources.insert(k.clone(), v.as_u64().unwrap_or(0));
        }
    }
    let mut stages = BTreeMap::new();
    if let Some(m) = d["stages_p50"].as_object() {
        for (k, v) in m {
            let name = k.trim_end_matches("_us").to_string();
            stages.insert(name, v.as_f64().unwrap_or(0.0) / 1e3);
        }
    }
    let mean_agents = agents.iter().sum::<f64>() / agents.len().max(1) as f64;
    let run = RunResult {
        label: "sumo".into(),
        scenario: scenario.display().to_string(),
        model: d["motion_model"].as_str().unwrap_or_default().to_string(),
        agents: mean_agents.round() as usize,
        sessions: 1,
        steps: summary["steps"].as_u64().unwrap_or(0) as usize,
        load_threads: 0,
        client_rt_priority: 0,
        step_ms: Percentiles::of(&mut total),
        round_trip_ms: Percentiles::of(&mut rtt),
        late_responses: late,
        missing_responses: missing,
        budget_ms,
        fallback_fraction: d["fallback_fraction"].as_f64().unwrap_or(0.0),
        sources,
        stages_ms: stages,
        multi_session_batches: 0,
        slowest_step_ms: BTreeMap::new(),
        swaps: Vec::new(),
        models_seen: vec![d["motion_model"].as_str().unwrap_or_default().to_string()],
        steal_ms: None,
        late_steps: {
            late_steps.truncate(crate::run::LATE_STEPS_KEPT);
            late_steps
        },
    };
    Ok(SumoFigures {
        run,
        bridge_step_ms: Percentiles::of(&mut bridge),
    })
}
