//! ONNX hot swap while a real SUMO run is being served: `hiloctl swap` refuses a model with the
//! wrong schema (the old one keeps serving), swaps in another between two steps, the watcher
//! reloads the active file when it is replaced, and the run loses no step and gets no late answer.

mod common;

use common::*;
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn status_model(prefix: &str) -> String {
    let o = hiloctl(prefix, &["status"]);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    out.lines()
        .find_map(|l| l.strip_prefix("motion model: "))
        .unwrap_or_else(|| panic!("no motion model line in {out}"))
        .to_string()
}

fn copy(from: &Path, to: &Path) {
    std::fs::copy(from, to)
        .unwrap_or_else(|e| panic!("{} -> {}: {e}", from.display(), to.display()));
}

#[test]
fn swap_during_a_run_refuses_bad_models_and_loses_no_step() {
    let out = out_dir("swap");
    let dir = out.join("models");
    std::fs::create_dir_all(&dir).unwrap();
    copy(&model("wayformer-untrained.onnx"), &dir.join("first.onnx"));
    copy(&model("bad-schema.onnx"), &dir.join("bad-schema.onnx"));
    copy(&model("wayformer-untrained.onnx"), &dir.join("second.onnx"));
    let p = prefix("swap");
    let first = dir.join("first.onnx");
    let d = Daemon::start(
        &p,
        &["--model", first.to_str().unwrap(), "--threads", "1"],
        &out.join("hilod.log"),
    );
    assert!(status_model(&p).starts_with("first@"));

    let run_dir = out.join("run");
    let mut bridge = bridge(&p, &default_scenario(), 600, &run_dir)
        .arg("--no-spawn")
        .arg("--control")
        .arg("fraction:0.3")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Let the run get going (vehicles on the road, steps being served).
    let t = Instant::now();
    while !run_dir.join("steps.csv").exists() && t.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(2));

    // A model with the wrong schema: refused, named, and the old model keeps serving.
    let o = hiloctl(&p, &["swap", "bad-schema.onnx"]);
    assert!(!o.status.success(), "{}", text(&o));
    let t_bad = text(&o);
    assert!(
        t_bad.contains("schema") && t_bad.contains("keeps serving") && t_bad.contains("first@"),
        "{t_bad}"
    );
    let o = hiloctl(&p, &["swap", "missing.onnx"]);
    assert!(
        !o.status.success() && text(&o).contains("no model file"),
        "{}",
        text(&o)
    );
    assert!(status_model(&p).starts_with("first@"));

    // A good one: swapped between two steps while the run goes on.
    let o = hiloctl(&p, &["swap", "second.onnx"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("swapped to second@"), "{}", text(&o));
    assert!(status_model(&p).starts_with("second@"));

    // The watcher: the active file replaced (atomically, as an export writes) is reloaded.
    let before = status_model(&p);
    let tmp = dir.join("second.onnx.tmp");
    copy(&model("wayformer-untrained-seed1.onnx"), &tmp);
    std::fs::rename(&tmp, dir.join("second.onnx")).unwrap();
    let t = Instant::now();
    let mut now = before.clone();
    while now == before && t.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(250));
        now = status_model(&p);
    }
    assert!(
        now.starts_with("second@") && now != before,
        "not reloaded: {before} -> {now}\n{}",
        d.log_text()
    );

    let status = wait_with_watchdog(&mut bridge, Duration::from_secs(600));
    let mut err = String::new();
    use std::io::Read;
    bridge
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(status.success(), "{err}");
    let s = summary(&run_dir);
    let daemon = &s["daemon"];
    assert_eq!(s["steps"], 600);
    assert_eq!(daemon["late_responses"], 0, "{s}");
    assert_eq!(daemon["missed_responses"], 0, "{s}");
    assert_eq!(daemon["offline_steps"], 0, "{s}");
    // Every step answered (a step without an answer would have been SUMO-driven whole).
    let csv = std::fs::read_to_string(run_dir.join("steps.csv")).unwrap();
    let unanswered = csv
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(4) != Some("1"))
        .count();
    assert_eq!(unanswered, 0, "steps without an answer");
    let log = d.log_text();
    assert!(log.contains("swapped the motion model"), "{log}");

    // Every counter reaches `hiloctl status`, by name, as numbers in its JSON.
    let o = hiloctl(&p, &["status", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let st: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in [
        "sessions",
        "steps",
        "late",
        "model_late",
        "model_skipped",
        "featurize_cut",
        "apply_cut",
        "rt_demotions",
        "unassessed",
        "refused",
        "multi_session_batches",
        "max_batch_sessions",
        "from_model",
        "from_shifted",
        "from_expert",
        "shielded",
        "swaps",
        "swaps_refused",
        "p50_ms",
        "p99_ms",
        "max_ms",
        "fallback",
        "shielded_fraction",
    ] {
        assert!(st[key].is_number(), "`{key}` missing from {st}");
    }
    // The swap to second.onnx and the reload of its replaced file; the wrong schema and the
    // missing file refused.
    assert_eq!(st["swaps"], 2, "{st}");
    assert_eq!(st["swaps_refused"], 2, "{st}");
    assert!(st["steps"].as_u64().unwrap() >= 600, "{st}");
    assert!(st["from_model"].as_u64().unwrap() > 0, "{st}");
    assert!(
        st["motion_model"].as_str().unwrap().starts_with("second@"),
        "{st}"
    );
    // And the text form names each of them too.
    let o = hiloctl(&p, &["status"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("swaps_refused: 2") && out.contains("shielded_fraction: "),
        "{out}"
    );
}
