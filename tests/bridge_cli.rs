//! `hilo-sumo run` on its own: SUMO drivers (no daemon), a third-party scenario's declared outputs, a
//! clear failure without a daemon, and the daemon the bridge starts and stops itself. The closed
//! loop through a daemon is in `closed_loop.rs`.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

/// [`bridge`] with only warnings logged.
fn quiet_bridge(test: &str, scenario: &Path, steps: u64, out: &Path) -> Command {
    let mut c = bridge(&prefix(test), scenario, steps, out);
    c.args(["--log", "warn"]);
    c
}

/// `hilo-sumo run --controller sumo` (no daemon) on `scenario` into a fresh folder named for
/// `test`; asserts that it succeeded and wrote nothing next to the scenario.
fn run_sumo_drivers(test: &str, scenario: &Path, steps: u64) -> (Output, PathBuf) {
    let before = listing(scenario.parent().unwrap());
    let out = out_dir(test);
    let o = run_with_watchdog(
        quiet_bridge(test, scenario, steps, &out).args(["--controller", "sumo"]),
        Duration::from_secs(120),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        listing(scenario.parent().unwrap()),
        before,
        "the scenario folder changed"
    );
    (o, out)
}

#[test]
fn sumo_drivers_run_writes_the_results_and_nothing_next_to_the_scenario() {
    let (o, out) = run_sumo_drivers("bridge-sumo-drivers", &default_scenario(), 300);
    assert!(String::from_utf8_lossy(&o.stdout).contains("hard accel / km"));
    let s = summary(&out);
    assert_eq!(s["controller"], "sumo");
    assert_eq!(s["steps"], 300);
    assert!(s["km_driven"].as_f64().unwrap() > 1.0);
    assert!(s["vehicles_controlled_peak"].as_u64().unwrap() > 50);
    let csv = std::fs::read_to_string(out.join("steps.csv")).unwrap();
    assert_eq!(csv.lines().count(), 301);
    assert!(out.join("sumo/sumo.log").exists());
}

#[test]
fn a_third_party_scenario_with_declared_outputs_writes_them_into_the_run_folder() {
    let sc = vendored_scenario("bologna_acosta/run.sumocfg");
    let (_, out) = run_sumo_drivers("bridge-bologna-outputs", &sc, 100);
    for f in ["tripinfos.xml", "e1_output.xml", "sumo.log"] {
        assert!(
            out.join("sumo").join(f).exists(),
            "{f} not in the run folder"
        );
    }
}

#[test]
fn without_a_daemon_and_with_no_spawn_the_run_fails_clearly() {
    let out = out_dir("bridge-no-daemon");
    let o = run_with_watchdog(
        quiet_bridge("none", &default_scenario(), 10, &out).arg("--no-spawn"),
        Duration::from_secs(60),
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no hilod answers"));
}

#[test]
fn the_bridge_starts_hilod_when_none_answers_and_stops_it_at_the_end() {
    let out = out_dir("bridge-spawn");
    let o = run_with_watchdog(
        &mut quiet_bridge("spawn", &default_scenario(), 200, &out),
        Duration::from_secs(120),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = summary(&out);
    assert_eq!(s["controller"], "expert");
    assert_eq!(s["daemon"]["late_responses"], 0);
    assert!(s["daemon"]["sources"]["expert"].as_u64().unwrap() > 0);
    let log = std::fs::read_to_string(out.join("hilod.log")).unwrap();
    assert!(log.contains("session closed"), "{log}");
    // stopped: nothing answers on the prefix any more
    let again = run_with_watchdog(
        quiet_bridge(
            "spawn",
            &default_scenario(),
            1,
            &out_dir("bridge-spawn-after"),
        )
        .arg("--no-spawn"),
        Duration::from_secs(60),
    );
    assert!(!again.status.success(), "a daemon still answers");
}

/// `hilo-sumo run --controller sumo` on a scenario SUMO must refuse; returns its stderr after
/// checking that it failed.
fn refused_run(test: &str, scenario: &Path, extra: &[&str]) -> String {
    let out = out_dir(test);
    let o = run_with_watchdog(
        quiet_bridge(test, scenario, 5, &out.join("run"))
            .args(["--controller", "sumo"])
            .args(extra),
        Duration::from_secs(60),
    );
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "SUMO accepted it: {stderr}");
    stderr
}

/// Asserts that `stderr` gives SUMO's own reason `reason` exactly once, not libsumo's bare
/// exception.
fn says_once(stderr: &str, reason: &str) {
    assert_eq!(stderr.matches(reason).count(), 1, "{stderr}");
    assert!(!stderr.contains("TraCIException"), "{stderr}");
    assert!(!stderr.contains("Process Error"), "{stderr}");
}

#[test]
fn a_malformed_configuration_fails_with_sumo_s_own_reason_once() {
    let dir = out_dir("bridge-malformed-cfg");
    let cfg = dir.join("broken.sumocfg");
    std::fs::write(
        &cfg,
        "<configuration>\n<input><net-file value=\"x.net.xml\"/>\n",
    )
    .unwrap();
    let stderr = refused_run("bridge-malformed", &cfg, &[]);
    says_once(&stderr, "last tag started is 'input' (At line/column 4/1)");
}

#[test]
fn a_missing_net_file_fails_with_sumo_s_own_reason_once() {
    let dir = out_dir("bridge-missing-net-cfg");
    let cfg = dir.join("missing.sumocfg");
    std::fs::write(
        &cfg,
        "<configuration><input><net-file value=\"nowhere.net.xml\"/></input></configuration>\n",
    )
    .unwrap();
    let stderr = refused_run("bridge-missing-net", &cfg, &[]);
    says_once(&stderr, "nowhere.net.xml' is not accessible");
}

#[test]
fn a_zero_step_length_fails_with_sumo_s_own_reason_once() {
    let stderr = refused_run("bridge-dt-zero", &default_scenario(), &["--dt", "0"]);
    says_once(&stderr, "the minimum step-length is 0.001");
}

#[test]
fn an_unknown_resco_name_is_refused_with_the_names_there_are() {
    let stderr = refused_run("bridge-resco-unknown", &resco("atlantis"), &[]);
    assert!(stderr.contains("no RESCO network \"atlantis\""), "{stderr}");
    assert!(
        stderr.contains("cologne8") && stderr.contains("ingolstadt21"),
        "{stderr}"
    );
}
