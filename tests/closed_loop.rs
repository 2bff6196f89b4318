//! The closed loop with real parts: `hilod`, `hilo-sumo` driving libsumo in its embedded CPython,
//! and iceoryx2 shared memory between them, on the shared scenarios and the default one.

mod common;

use common::*;
use hilo_wire::client::{Client, ClientConfig};
use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const SUMMARY_KEYS: [&str; 14] = [
    "scenario",
    "steps",
    "dt",
    "controller",
    "vehicles_controlled_peak",
    "km_driven",
    "avg_speed_mps",
    "hard_accel_per_km",
    "sharp_turn_per_km",
    "safety_flag_per_km",
    "collision_per_km",
    "collisions",
    "daemon",
    "bridge_step_ms",
];

fn files_in(dir: &Path) -> BTreeSet<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect()
}

#[test]
fn bologna_runs_closed_loop_through_a_daemon_the_bridge_starts_itself() {
    let out = out_dir("closed-loop-bologna");
    let scenario = vendored_scenario("bologna_acosta/run.sumocfg");
    let folder = scenario.parent().unwrap().to_path_buf();
    let before = files_in(&folder);
    let p = prefix("bologna");
    let run = run_with_watchdog(
        &mut bridge(&p, &scenario, 600, &out),
        Duration::from_secs(600),
    );
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "hilo-sumo failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let s = summary(&out);
    for key in SUMMARY_KEYS {
        assert!(s.get(key).is_some(), "summary.json lacks `{key}`: {s}");
    }
    for key in ["p50", "p99", "p999", "max"] {
        assert!(
            s["daemon"]["step_ms"][key].as_f64().is_some(),
            "daemon.step_ms.{key}"
        );
        assert!(
            s["bridge_step_ms"][key].as_f64().is_some(),
            "bridge_step_ms.{key}"
        );
    }
    assert_eq!(s["steps"], 600);
    assert_eq!(
        s["controller"], "expert",
        "no --model: the expert drives, and the summary says so"
    );
    assert!(s["vehicles_controlled_peak"].as_u64().unwrap() > 10, "{s}");
    assert!(s["km_driven"].as_f64().unwrap() > 1.0, "{s}");
    assert!(
        s["daemon"]["sources"]["expert"].as_u64().unwrap() > 1000,
        "the daemon answered: {s}"
    );
    assert!(
        stdout.contains("collision / km"),
        "the metrics table is printed: {stdout}"
    );
    // The per-step CSV has one row per step.
    let (_, rows) = csv_rows(&out.join("steps.csv"));
    assert_eq!(rows.len(), 600);
    // Nothing was written into the scenario's folder.
    assert_eq!(
        files_in(&folder),
        before,
        "the run wrote into {}",
        folder.display()
    );
}

#[test]
fn ingolstadt_runs_closed_loop() {
    let out = out_dir("closed-loop-ingolstadt");
    let p = prefix("ingolstadt");
    let scenario = resco("ingolstadt7");
    let run = run_with_watchdog(
        &mut bridge(&p, &scenario, 300, &out),
        Duration::from_secs(600),
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let s = summary(&out);
    assert_eq!(s["steps"], 300);
    assert!(s["vehicles_controlled_peak"].as_u64().unwrap() > 10, "{s}");
    assert!(
        s["daemon"]["sources"]["expert"].as_u64().unwrap() > 0,
        "{s}"
    );
}

#[test]
fn two_bridges_are_served_by_one_daemon_at_once() {
    let out = out_dir("closed-loop-two");
    let p = prefix("two");
    let _d = Daemon::start(&p, &[], &out.join("hilod.log"));
    let a_out = out.join("a");
    let b_out = out.join("b");
    let mut a = bridge(&p, &default_scenario(), 400, &a_out);
    let mut b = bridge(
        &p,
        &vendored_scenario("bologna_acosta/run.sumocfg"),
        400,
        &b_out,
    );
    let spawn = |c: &mut Command| {
        c.arg("--no-spawn")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut ca = spawn(&mut a);
    let mut cb = spawn(&mut b);
    for child in [&mut ca, &mut cb] {
        let status = wait_with_watchdog(child, Duration::from_secs(600));
        assert!(status.success(), "a bridge failed");
    }
    for dir in [&a_out, &b_out] {
        let s = summary(dir);
        assert_eq!(s["steps"], 400);
        assert!(
            s["daemon"]["sources"]["expert"].as_u64().unwrap() > 0,
            "{s}"
        );
    }
    // The daemon served both sessions in one batch at least once.
    let probe = Client::connect(&ClientConfig::new(&p, "t-two-probe", 1)).unwrap();
    let counters = probe.status(Duration::from_secs(5)).unwrap().counters;
    assert!(
        counters.multi_session_batches > 0,
        "the daemon never ran the two sessions in one batch: {counters:?}"
    );
}

#[test]
fn the_bridge_keeps_stepping_when_the_daemon_dies_and_reconnects_when_it_is_back() {
    let out = out_dir("closed-loop-kill");
    let p = prefix("kill");
    let mut d = Daemon::start(&p, &[], &out.join("hilod-1.log"));
    let run_dir = out.join("run");
    let steps_csv = run_dir.join("steps.csv");
    let mut child = bridge(&p, &default_scenario(), 1500, &run_dir)
        .arg("--no-spawn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Let it run, kill the daemon hard, wait, start a new one on the same prefix.
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        child.try_wait().unwrap().is_none(),
        "the bridge ended before the daemon was killed"
    );
    d.kill();
    std::thread::sleep(Duration::from_secs(2));
    assert!(
        child.try_wait().unwrap().is_none(),
        "the bridge must keep stepping without a daemon"
    );
    let _d2 = Daemon::start(&p, &[], &out.join("hilod-2.log"));
    let status = wait_with_watchdog(&mut child, Duration::from_secs(600));
    assert!(status.success(), "the bridge failed");
    let s = summary(&run_dir);
    assert_eq!(s["steps"], 1500, "every step was simulated");
    let d = &s["daemon"];
    assert_eq!(d["motion_model"], "expert");
    assert!(d["reconnects"].as_u64().unwrap() >= 1, "{s}");
    assert!(d["late_responses"].as_u64().unwrap() >= 1, "{s}");
    assert!(d["missed_responses"].as_u64().unwrap() > 0, "{s}");
    // SUMO drove while the daemon was down, the expert before and after.
    assert!(d["sources"]["sumo"].as_u64().unwrap() > 0, "{s}");
    assert!(d["sources"]["expert"].as_u64().unwrap() > 0, "{s}");
    // Answered before the kill, unanswered while it was down, answered again at the end.
    let (h, rows) = csv_rows(&steps_csv);
    let k = column(&h, "answered");
    let answered: Vec<bool> = rows.iter().map(|r| r[k] == "1").collect();
    let first_gap = answered
        .iter()
        .position(|a| !a)
        .expect("some steps were not answered");
    assert!(answered[..first_gap].iter().filter(|a| **a).count() > 10);
    assert!(
        answered[answered.len() - 50..].iter().all(|a| *a),
        "answered again after the restart"
    );
}

#[test]
fn bad_requests_from_one_client_get_errors_while_a_real_bridge_goes_on() {
    use hilo_wire::types::*;
    let out = out_dir("closed-loop-bad");
    let p = prefix("badbridge");
    let _d = Daemon::start(&p, &[], &out.join("hilod.log"));
    let run_dir = out.join("run");
    let mut child = bridge(
        &p,
        &vendored_scenario("bologna_acosta/run.sumocfg"),
        600,
        &run_dir,
    )
    .arg("--no-spawn")
    .stdout(Stdio::null())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    // A second client opens its own session and sends a NaN pose and an unknown lane.
    let bad = Client::connect(&ClientConfig::new(&p, "t-bad-client", 4)).unwrap();
    let map = [
        MapElement::lane(0, "x_0", 13.9, 3.2, 100.0, 0),
        MapElement::point(0.0, 0.0),
        MapElement::point(100.0, 0.0),
    ];
    let cfg = SessionConfig {
        max_agents: 4,
        signal_slots: 0,
        dt: 0.1,
        seed: 3,
        ..SessionConfig::default()
    };
    let session = bad.open(cfg, &map, Duration::from_secs(5)).unwrap().session;
    let car = |id: u64, x: f32, lane: u32| AgentState {
        id,
        flags: AGENT_CONTROLLED,
        lane,
        x,
        speed: 5.0,
        ..AgentState::default()
    };
    let mut controls = Vec::new();
    for (n, agent, code, field) in [
        (1u64, car(1, f32::NAN, 0), ErrorCode::NotFinite, "`x`"),
        (2, car(2, 10.0, 77), ErrorCode::UnknownLane, "`lane` = 77"),
    ] {
        std::thread::sleep(Duration::from_millis(500));
        let pending = bad
            .send_step(1, |h, rows| {
                h.session = session;
                h.step = n;
                rows[0] = agent;
            })
            .unwrap();
        let r = pending
            .wait(Instant::now() + Duration::from_secs(5), &mut controls)
            .unwrap();
        let msg = read_str(&r.message);
        assert_eq!(r.error, code as u32, "{msg}");
        assert!(
            msg.contains(field) && msg.contains(&format!("id {}", agent.id)),
            "{msg}"
        );
        assert_eq!(controls[0].error, code as u32);
    }
    let status = wait_with_watchdog(&mut child, Duration::from_secs(600));
    assert!(status.success());
    let s = summary(&run_dir);
    assert_eq!(s["steps"], 600);
    assert_eq!(
        s["daemon"]["refused"], 0,
        "the bridge's own requests were never refused: {s}"
    );
    let (h, rows) = csv_rows(&run_dir.join("steps.csv"));
    let k = column(&h, "answered");
    assert!(
        rows.iter().filter(|r| r[k] == "1").count() > 500,
        "the bridge kept being served"
    );
}

#[test]
fn an_exported_model_drives_sumo_through_the_daemon_and_its_inputs_are_dumped() {
    let out = out_dir("closed-loop-model");
    let p = prefix("model-loop");
    // The dumped inputs are the real ones the Python parity test checks (HILO_DUMPED_INPUTS).
    let rec = std::env::var_os("HILO_DUMP_DIR").map_or_else(
        || root().join("build/dumped-inputs"),
        std::path::PathBuf::from,
    );
    let _ = std::fs::remove_dir_all(&rec);
    let model = model("wayformer-untrained.onnx");
    let _d = Daemon::dumping_inputs(&p, &model, &rec, 50, &[], &out.join("hilod.log"));
    let run_dir = out.join("run");
    let run = run_with_watchdog(
        bridge(&p, &default_scenario(), 300, &run_dir).arg("--no-spawn"),
        Duration::from_secs(600),
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let s = summary(&run_dir);
    assert!(
        s["controller"]
            .as_str()
            .unwrap()
            .starts_with("wayformer-untrained@"),
        "the summary names the model: {s}"
    );
    let model_answers = s["daemon"]["sources"]["model"].as_u64().unwrap();
    assert!(
        model_answers > 1000,
        "the model answered the controlled vehicles: {s}"
    );
    let dumped = std::fs::read_dir(&rec).unwrap().count();
    assert!(
        dumped >= 5,
        "expected a dump every 50 steps, found {dumped} in {}",
        rec.display()
    );
}

#[test]
fn the_session_of_a_bridge_killed_mid_run_is_dropped() {
    let out = out_dir("closed-loop-dead-peer");
    let p = prefix("deadpeer");
    let _d = Daemon::start(&p, &["--session-timeout-s", "1"], &out.join("hilod.log"));
    let mut child = bridge(&p, &default_scenario(), 3000, &out.join("run"))
        .arg("--no-spawn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let probe = Client::connect(&ClientConfig::new(&p, "t-dead-probe", 1)).unwrap();
    let sessions = || {
        probe
            .status(Duration::from_secs(5))
            .unwrap()
            .counters
            .sessions
    };
    let t = Instant::now();
    while sessions() == 0 {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the bridge never opened its session"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    child.kill().unwrap();
    let _ = child.wait();
    let t = Instant::now();
    while sessions() != 0 {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the dead bridge's session was never dropped"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}
