//! Every real network a user is likely to try first: the RESCO set that the `sumo-rl` package
//! ships, bologna_acosta and the default grid. Each runs 1000 steps with every vehicle controlled,
//! once by the rule-based expert and once by the shipped model, through real hilod, SUMO and
//! shared memory: the map is accepted (a degenerate lane is named in a warning, not a reason to
//! refuse it) and every step is answered on time.

mod common;

use common::*;
use std::path::Path;
use std::time::Duration;

const STEPS: u64 = 1000;

/// Runs `scenario` with `model` (or the expert) and checks what every network must give: the
/// run finishes all its steps, every vehicle is hilo's, no step is late, missed or refused.
/// Returns the summary and the bridge's log.
fn drive(test: &str, scenario: &Path, model: Option<&Path>) -> (serde_json::Value, String) {
    let out = out_dir(test);
    let mut cmd = bridge(&prefix(test), scenario, STEPS, &out);
    cmd.args(["--control", "all", "--log", "warn"]);
    if let Some(m) = model {
        cmd.arg("--model").arg(m);
    }
    let run = run_with_watchdog(&mut cmd, Duration::from_secs(300));
    let log = String::from_utf8_lossy(&run.stderr).into_owned();
    assert!(run.status.success(), "{test}: {log}");
    let s = summary(&out);
    assert_eq!(s["steps"], STEPS, "{test}: {s}");
    let peak = s["vehicles"]["peak"].as_u64().unwrap();
    assert!(peak > 0, "{test}: no vehicles");
    assert_eq!(
        s["vehicles_controlled_peak"], peak,
        "{test}: not all controlled"
    );
    let d = &s["daemon"];
    for key in [
        "late_responses",
        "missed_responses",
        "refused",
        "offline_steps",
    ] {
        assert_eq!(d[key], 0, "{test}: {key} in {d}");
    }
    match model {
        Some(_) => {
            assert!(
                s["controller"].as_str().unwrap().starts_with("wayformer"),
                "{test}: {s}"
            );
            assert!(d["sources"]["model"].as_u64().unwrap() > 0, "{test}: {d}");
        }
        None => assert_eq!(s["controller"], "expert", "{test}: {s}"),
    }
    (s, log)
}

/// Both controllers on `scenario`; the map's degenerate lanes, if it has any, are `degenerate`.
fn network(name: &str, scenario: &Path, degenerate: &[&str]) {
    let model = shipped_model("wayformer-command.onnx");
    for (controller, m) in [("expert", None), ("model", Some(model.as_path()))] {
        let (_, log) = drive(&format!("networks-{name}-{controller}"), scenario, m);
        for lane in degenerate {
            assert!(
                log.contains("WARN")
                    && log.contains("kept as short segments")
                    && log.contains(lane),
                "{name}: no warning names the degenerate lane {lane}: {log}"
            );
        }
        if degenerate.is_empty() {
            assert!(!log.contains("degenerate"), "{name}: {log}");
        }
    }
}

#[test]
fn resco_arterial4x4() {
    network("arterial4x4", &resco("arterial4x4"), &[]);
}

#[test]
fn resco_cologne1() {
    network("cologne1", &resco("cologne1"), &[]);
}

#[test]
fn resco_cologne3() {
    network("cologne3", &resco("cologne3"), &[]);
}

#[test]
fn resco_cologne8_with_a_lane_of_one_point() {
    network("cologne8", &resco("cologne8"), &[":256189976_0_0"]);
}

#[test]
fn resco_grid4x4() {
    network("grid4x4", &resco("grid4x4"), &[]);
}

#[test]
fn resco_ingolstadt1() {
    network("ingolstadt1", &resco("ingolstadt1"), &[]);
}

#[test]
fn resco_ingolstadt7() {
    network("ingolstadt7", &resco("ingolstadt7"), &[]);
}

#[test]
fn resco_ingolstadt21_with_six_lanes_of_one_point() {
    network(
        "ingolstadt21",
        &resco("ingolstadt21"),
        &[
            ":2272006408_0_0",
            ":2272006408_1_0",
            ":3214665943_0_0",
            ":3214665943_1_0",
            ":5320786662_0_0",
            ":5320786662_1_0",
        ],
    );
}

#[test]
fn bologna_acosta() {
    network(
        "bologna_acosta",
        &vendored_scenario("bologna_acosta/run.sumocfg"),
        &[],
    );
}

#[test]
fn the_default_grid() {
    network("grid", &default_scenario(), &[]);
}
