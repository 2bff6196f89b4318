//! Faults a user meets, survived: processes killed or stopped under a running simulation.

mod common;

use common::*;
use std::process::Stdio;
use std::time::{Duration, Instant};

/// Whether process `pid` has exited (gone, or a zombie nobody reaped yet).
fn exited(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        // The state follows the command name in parentheses.
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with(['Z', 'X'])),
    }
}

/// Waits until `text(path)` contains `what`; returns the text.
fn wait_for_text(path: &std::path::Path, what: &str, limit: Duration) -> String {
    let until = Instant::now() + limit;
    loop {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        if text.contains(what) {
            return text;
        }
        assert!(
            Instant::now() < until,
            "watchdog: no `{what}` in {} after {limit:?}:\n{text}",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_daemon_the_bridge_started_exits_when_the_bridge_is_killed() {
    let out = out_dir("faults-orphan");
    let p = prefix("orphan");
    let log = out.join("bridge.log");
    let mut bridge = bridge(&p, &default_scenario(), 3000, &out.join("run"))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let text = wait_for_text(&log, "hilod answers", Duration::from_secs(120));
    let pid: u32 = text
        .split("started hilod (pid ")
        .nth(1)
        .and_then(|rest| rest.split(')').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no hilod pid in the bridge's log:\n{text}"));
    std::thread::sleep(Duration::from_secs(1));
    assert!(!exited(pid), "hilod {pid} ended while its bridge ran");
    // kill -9: the bridge stops nothing on its way out.
    bridge.kill().unwrap();
    bridge.wait().unwrap();
    let killed = Instant::now();
    while !exited(pid) && killed.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let took = killed.elapsed();
    if !exited(pid) {
        // Do not leave it behind for the other tests.
        unsafe_sigterm(pid);
    }
    assert!(
        took < Duration::from_secs(2),
        "hilod {pid} outlived its killed bridge by {took:?}"
    );
}
