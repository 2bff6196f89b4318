//! A network far from (0, 0): the default scenario moved by (+450 km, +5600 km), where UTM
//! coordinates lie and f32 world coordinates resolve only 0.5 m, drives exactly as the original.
//! Both run closed loop with the shipped model through real hilod, SUMO and shared memory; the
//! daemon dumps its model inputs and outputs, which must match, and so must the metrics.

mod common;

use common::*;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// The offset, m: whole metres, as `scripts/translate_net.py` takes them.
const DX: i64 = 450_000;
const DY: i64 = 5_600_000;
const STEPS: u64 = 300;
const DUMP_EVERY: u64 = 25;
/// The summary's closed-loop metrics, which must agree.
const METRICS: [&str; 6] = [
    "km_driven",
    "avg_speed_mps",
    "hard_accel_per_km",
    "sharp_turn_per_km",
    "safety_flag_per_km",
    "collision_per_km",
];
/// Largest difference allowed, relative to max(|value|, 1).
const TOLERANCE: f32 = 1e-4;

/// The project's Python (the venv `make` sets up).
fn python() -> PathBuf {
    std::env::var_os("HILO_PYTHON").map_or_else(|| root().join(".venv/bin/python3"), PathBuf::from)
}

/// The daemon's budget, ms: far more than a step takes, so that which rung of the fallback ladder
/// answers never depends on the machine's speed and both runs see the model answer alike.
const BUDGET_MS: &str = "1000";

/// Runs `scenario` closed loop with its own hilod dumping its inputs under `out/inputs`.
fn drive(test: &str, scenario: &Path, out: &Path) -> serde_json::Value {
    let p = prefix(test);
    std::fs::create_dir_all(out).unwrap();
    let inputs = out.join("inputs");
    let _daemon = Daemon::dumping_inputs(
        &p,
        &shipped_model("wayformer-command.onnx"),
        &inputs,
        DUMP_EVERY,
        &["--budget-ms", BUDGET_MS],
        &out.join("hilod.log"),
    );
    let run = run_with_watchdog(
        bridge(&p, scenario, STEPS, &out.join("run"))
            .arg("--no-spawn")
            .args(["--budget-ms", BUDGET_MS])
            .args(["--log", "warn"]),
        Duration::from_secs(300),
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    summary(&out.join("run"))
}

/// The dumped step folders under `dir`.
fn steps(dir: &Path) -> BTreeSet<String> {
    std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect()
}

/// Largest |a − b| / max(|a|, 1) over two f32 arrays of one shape.
fn worst(a: &Npy, b: &Npy) -> f32 {
    assert_eq!(a.shape, b.shape);
    a.f32s()
        .iter()
        .zip(b.f32s())
        .map(|(x, y)| (x - y).abs() / x.abs().max(1.0))
        .fold(0.0, f32::max)
}

#[test]
fn a_network_moved_to_utm_coordinates_gives_the_same_features_controls_and_metrics() {
    let out = out_dir("translated");
    let moved = out.join("scenario");
    let made = Command::new(python())
        .arg(root().join("scripts/translate_net.py"))
        .arg("--scenario")
        .arg(default_scenario())
        .args(["--dx", &DX.to_string(), "--dy", &DY.to_string()])
        .arg("--out")
        .arg(&moved)
        .output()
        .expect("cannot run the project's python");
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let moved_cfg = moved.join(default_scenario().file_name().unwrap());

    let home = drive("translated-home", &default_scenario(), &out.join("home"));
    let far = drive("translated-far", &moved_cfg, &out.join("far"));

    // The far run really is far: its collisions.csv and the daemon's log carry world coordinates.
    let log = std::fs::read_to_string(out.join("far/hilod.log")).unwrap();
    assert!(
        log.contains("origin_x=450450") && log.contains("origin_y=5600450"),
        "{log}"
    );

    let dumped = steps(&out.join("home/inputs"));
    assert!(dumped.len() >= 10, "only {} steps dumped", dumped.len());
    assert_eq!(dumped, steps(&out.join("far/inputs")));
    let (mut features, mut controls) = (0.0f32, 0.0f32);
    for step in &dumped {
        let (a, b) = (
            out.join("home/inputs").join(step),
            out.join("far/inputs").join(step),
        );
        for entry in std::fs::read_dir(&a).unwrap() {
            let name = entry.unwrap().file_name();
            let (x, y) = (Npy::read(&a.join(&name)), Npy::read(&b.join(&name)));
            if x.descr == "<i8" {
                assert_eq!(x.i64s(), y.i64s(), "{step}/{name:?}");
            } else if name == "controls.npy" {
                controls = controls.max(worst(&x, &y));
            } else {
                features = features.max(worst(&x, &y));
            }
        }
    }
    assert!(
        features <= TOLERANCE,
        "features differ by {features} (relative)"
    );
    assert!(
        controls <= TOLERANCE,
        "controls differ by {controls} (relative)"
    );

    for key in METRICS {
        let (a, b) = (home[key].as_f64().unwrap(), far[key].as_f64().unwrap());
        assert!(
            (a - b).abs() <= 1e-6 * a.abs().max(1.0),
            "{key}: {a} at home, {b} far"
        );
    }
    assert_eq!(home["collisions"], far["collisions"]);
    assert_eq!(home["vehicles"], far["vehicles"]);
    assert_eq!(home["daemon"]["sources"], far["daemon"]["sources"]);
    assert_eq!(home["daemon"]["late_responses"], 0);
    assert_eq!(far["daemon"]["late_responses"], 0);
}
