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

/// Steps the daemon on `prefix` has answered (`hiloctl status --json`), if it answers.
fn answered_steps(prefix: &str) -> Option<u64> {
    let o = hiloctl(prefix, &["status", "--json", "--timeout-s", "2"]);
    serde_json::from_slice::<serde_json::Value>(&o.stdout)
        .ok()
        .and_then(|st| st["steps"].as_u64())
}

/// Waits until the daemon on `prefix` has answered at least `steps` steps; returns how many.
fn wait_for_steps(prefix: &str, steps: u64, limit: Duration) -> u64 {
    let until = Instant::now() + limit;
    loop {
        let answered = answered_steps(prefix);
        if let Some(n) = answered.filter(|&n| n >= steps) {
            return n;
        }
        assert!(
            Instant::now() < until,
            "watchdog: {answered:?} of {steps} steps answered after {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Steps a daemon answers between two faults of the chaos runs: each fault lands on a daemon
/// that serves.
const SERVED_BETWEEN_FAULTS: u64 = 50;

/// The pid in the first `{marker}N)` of `text`.
fn pid_after(text: &str, marker: &str) -> u32 {
    text.split(marker)
        .nth(1)
        .and_then(|rest| rest.split([')', ',']).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no `{marker}` pid in the bridge's log:\n{text}"))
}

/// Where iceoryx2 (default configuration) keeps a folder per node.
const NODES: &str = "/tmp/iceoryx2/nodes";

/// The iceoryx2 node folders of process `pid` (their details name the process).
fn node_dirs_of(pid: u32) -> Vec<std::path::PathBuf> {
    let Ok(entries) = std::fs::read_dir(NODES) else {
        return Vec::new();
    };
    let line = format!("process = {pid}\n");
    entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|d| {
            std::fs::read_to_string(d.join("iox2_node.details")).is_ok_and(|t| t.contains(&line))
        })
        .collect()
}

/// Sends `signal` (e.g. `-KILL`) to `pid`.
fn signal(pid: u32, signal: &str) {
    let ok = std::process::Command::new("kill")
        .arg(signal)
        .arg(pid.to_string())
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {signal} {pid} failed");
}

#[test]
fn a_daemon_the_bridge_started_is_restarted_when_it_is_killed() {
    let _serial = one_at_a_time();
    let out = out_dir("faults-respawn");
    let p = prefix("respawn");
    let log = out.join("bridge.log");
    let run = out.join("run");
    let mut bridge = bridge(&p, &default_scenario(), 800, &run)
        .arg("--model")
        .arg(shipped_model("wayformer-command.onnx"))
        .arg("--budget-ms")
        .arg("1000")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let text = wait_for_text(&log, "hilod answers", Duration::from_secs(120));
    let first = pid_after(&text, "started hilod (pid ");
    std::thread::sleep(Duration::from_secs(3));
    signal(first, "-KILL");
    let text = wait_for_text(&log, "restarted hilod (pid ", Duration::from_secs(60));
    let second = pid_after(&text, "restarted hilod (pid ");
    assert_ne!(first, second);
    // Reaped: no zombie of the killed daemon is left.
    assert!(
        !std::path::Path::new(&format!("/proc/{first}")).exists(),
        "the killed hilod {first} was not reaped"
    );
    let status = wait_with_watchdog(&mut bridge, Duration::from_secs(600));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "the bridge failed:\n{text}");
    assert!(
        exited(second),
        "the restarted hilod {second} outlived its bridge"
    );
    let s = summary(&run);
    let d = &s["daemon"];
    assert_eq!(s["steps"], 800, "every step was simulated: {s}");
    assert_eq!(d["restarts"], 1, "{s}");
    assert!(d["reconnects"].as_u64().unwrap() >= 1, "{s}");
    assert!(d["sources"]["sumo"].as_u64().unwrap() > 0, "{s}");
    // The model drove before the kill and drives again within 10 steps of the first answer
    // of the new daemon.
    let (h, rows) = csv_rows(&run.join("steps.csv"));
    let answered = numbers(&h, &rows, "answered");
    let model = numbers(&h, &rows, "model");
    let controlled = numbers(&h, &rows, "controlled");
    let gap = answered
        .iter()
        .position(|a| *a == 0.0)
        .expect("a step without an answer");
    assert!(
        model[..gap].iter().sum::<f64>() > 0.0,
        "the model drove before the kill"
    );
    assert_model_back_within_10_steps(&answered, &model, &controlled);
}

#[test]
fn a_daemon_the_bridge_started_exits_when_the_bridge_is_killed() {
    let _serial = one_at_a_time();
    let out = out_dir("faults-orphan");
    let p = prefix("orphan");
    let log = out.join("bridge.log");
    let mut bridge = bridge(&p, &default_scenario(), 3000, &out.join("run"))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let text = wait_for_text(&log, "hilod answers", Duration::from_secs(120));
    let pid = pid_after(&text, "started hilod (pid ");
    let bridge_pid = bridge.id();
    std::thread::sleep(Duration::from_secs(1));
    assert!(!exited(pid), "hilod {pid} ended while its bridge ran");
    assert!(
        !node_dirs_of(bridge_pid).is_empty(),
        "no iceoryx2 node of the running bridge found under {NODES}"
    );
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
    // On its way out the daemon removed what the killed bridge left in shared memory.
    let left = node_dirs_of(bridge_pid);
    assert!(
        left.is_empty(),
        "the killed bridge's iceoryx2 node is still there: {left:?}"
    );
}

/// Faults of the same test binary run one at a time: each measures the daemon's recovery, which
/// a neighbour's load would blur.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A fault done to a running daemon.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Fault {
    /// kill -9.
    Kill,
    /// SIGSTOP, then SIGCONT after this long.
    Stop(Duration),
}

/// `n` faults, each after a pause of 1.5–3 s, kill or stop (0.3–1.5 s) drawn from `seed`.
fn schedule(seed: u64, n: usize) -> Vec<(Duration, Fault)> {
    let mut rng = hilo_wire::rng::SplitMix64::new(seed);
    (0..n)
        .map(|_| {
            let pause = Duration::from_secs_f32(rng.range(1.5, 3.0));
            let fault = if rng.below(2) == 0 {
                Fault::Kill
            } else {
                Fault::Stop(Duration::from_secs_f32(rng.range(0.3, 1.5)))
            };
            (pause, fault)
        })
        .collect()
}

/// The state letter (`R` running, `S` sleeping, …) of thread `tid` of `pid`.
fn thread_state(pid: u32, tid: &str) -> Option<char> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/stat")).ok()?;
    // "tid (comm) S …": the state follows the command's closing parenthesis.
    stat.rsplit_once(") ")?.1.chars().next()
}

/// The thread id of `pid`'s thread named `name`.
fn thread_named(pid: u32, name: &str) -> Option<String> {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .ok()?
        .flatten()
        .map(|t| t.file_name().to_string_lossy().into_owned())
        .find(|tid| {
            std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/comm"))
                .is_ok_and(|c| c.trim() == name)
        })
}

/// Stops `pid` for `d` while its model thread is running a model: the stall falls inside a
/// model run, whose time then includes it (the case that must not count as the model's cost).
/// Panics if no model run is caught within 30 s.
fn stall_inside_a_model_run(pid: u32, d: Duration) {
    let tid = thread_named(pid, "hilod-motion").expect("hilod has no model thread");
    let limit = Instant::now() + Duration::from_secs(30);
    while thread_state(pid, &tid) != Some('R') {
        assert!(
            Instant::now() < limit,
            "the model thread never ran within 30 s"
        );
        std::hint::spin_loop();
    }
    // SAFETY: kill(2) with a valid signal; the pid is hilod's, a child of the bridge under test.
    let stopped = unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    assert_eq!(stopped, 0, "SIGSTOP {pid} failed");
    std::thread::sleep(d);
    signal(pid, "-CONT");
}

/// Stops `pid` for `d`.
fn stall(pid: u32, d: Duration) {
    signal(pid, "-STOP");
    std::thread::sleep(d);
    signal(pid, "-CONT");
}

/// Steps where the bridge got an answer again after at least one step without one.
fn recoveries(answered: &[f64]) -> Vec<usize> {
    (1..answered.len())
        .filter(|&k| answered[k] == 1.0 && answered[k - 1] == 0.0)
        .collect()
}

/// After each recovery (see [`recoveries`]; there must be one) the model drives every
/// controlled vehicle on some step within 10 steps.
fn assert_model_back_within_10_steps(answered: &[f64], model: &[f64], controlled: &[f64]) {
    let back = recoveries(answered);
    assert!(!back.is_empty(), "no step went unanswered");
    for &k in &back {
        let window = k..(k + 10).min(answered.len());
        assert!(
            window
                .clone()
                .any(|j| controlled[j] > 0.0 && model[j] == controlled[j]),
            "the model did not drive every controlled vehicle within 10 steps of step {k}: model {:?} of {:?}",
            &model[window.clone()],
            &controlled[window]
        );
    }
}

/// Checks a finished run that met faults: every step accounted for, no vehicle lost, and the
/// model driving every controlled vehicle again within 10 steps of each recovery. Returns the
/// summary.
fn check_recovered_run(run: &std::path::Path, steps: u64) -> serde_json::Value {
    let s = summary(run);
    let d = &s["daemon"];
    assert_eq!(s["steps"], steps, "every step was simulated: {s}");
    let n = |k: &str| {
        d[k].as_u64()
            .unwrap_or_else(|| panic!("no daemon.{k}: {s}"))
    };
    assert_eq!(
        n("answered") + n("refused") + n("late_responses") + n("offline_steps"),
        steps,
        "each step answered, refused, late or offline: {d}"
    );
    assert_eq!(
        n("late_responses"),
        n("late_arrived") + n("missed_responses"),
        "each late step's answer arrived late or never: {d}"
    );
    let (h, rows) = csv_rows(&run.join("steps.csv"));
    let answered = numbers(&h, &rows, "answered");
    assert_eq!(answered.iter().sum::<f64>() as u64, n("answered"));
    // No vehicle lost: SUMO teleported none away (a jam, a contact or a lost lane would).
    let sumo_log = std::fs::read_to_string(run.join("sumo/sumo.log")).unwrap();
    let teleports: Vec<&str> = sumo_log
        .lines()
        .filter(|l| l.contains("Teleporting vehicle"))
        .collect();
    assert!(
        teleports.is_empty(),
        "SUMO teleported vehicles: {teleports:#?}"
    );
    let model = numbers(&h, &rows, "model");
    let controlled = numbers(&h, &rows, "controlled");
    assert_model_back_within_10_steps(&answered, &model, &controlled);
    s
}

/// The bridge with the shipped command model at the default budget.
fn faulted_bridge(p: &str, steps: u64, run: &std::path::Path) -> std::process::Command {
    let mut c = bridge(p, &default_scenario(), steps, run);
    c.arg("--model")
        .arg(shipped_model("wayformer-command.onnx"));
    c
}

#[test]
fn a_stalled_daemon_drives_with_the_model_again_within_10_steps() {
    let _serial = one_at_a_time();
    let out = out_dir("faults-stall");
    let p = prefix("stall");
    let log = out.join("bridge.log");
    let run = out.join("run");
    let steps = 800;
    let mut bridge = faulted_bridge(&p, steps, &run)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let text = wait_for_text(&log, "hilod answers", Duration::from_secs(120));
    let pid = pid_after(&text, "started hilod (pid ");
    std::thread::sleep(Duration::from_secs(4));
    assert!(
        bridge.try_wait().unwrap().is_none(),
        "the run ended before the stall"
    );
    stall_inside_a_model_run(pid, Duration::from_millis(1500));
    let status = wait_with_watchdog(&mut bridge, Duration::from_secs(600));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "the bridge failed:\n{text}");
    // The stall fell inside a model run: its late reply says the model stage took it.
    let daemon_log = std::fs::read_to_string(run.join("hilod.log")).unwrap();
    let stalled_run = daemon_log
        .lines()
        .filter(|l| l.contains("a response went out after the budget"))
        .filter_map(|l| {
            l.split("motion_ms=")
                .nth(1)?
                .split(' ')
                .next()?
                .parse::<f64>()
                .ok()
        })
        .any(|ms| ms >= 1000.0);
    assert!(
        stalled_run,
        "no late reply with the stall in its model stage:\n{daemon_log}"
    );
    let s = check_recovered_run(&run, steps);
    assert_eq!(
        s["daemon"]["restarts"], 0,
        "a stopped daemon is not restarted: {s}"
    );
}

#[test]
fn the_bridge_rides_out_kills_and_stops_of_its_daemons() {
    let _serial = one_at_a_time();
    let faults = schedule(2027, 10);
    let kinds = |f: &[(Duration, Fault)]| {
        (
            f.iter().filter(|(_, x)| *x == Fault::Kill).count(),
            f.iter().filter(|(_, x)| *x != Fault::Kill).count(),
        )
    };
    let (own, by_hand) = faults.split_at(5);
    assert!(
        [kinds(own), kinds(by_hand)]
            .iter()
            .all(|&(k, s)| k > 0 && s > 0),
        "the seed must give each run both kinds of fault: {faults:?}"
    );
    // Long enough to outlast the schedule's pauses and the steps served between faults.
    let steps = 3000;

    // The daemon the bridge started: restarted by the bridge after each kill.
    let out = out_dir("faults-chaos");
    let p = prefix("chaos-own");
    let log = out.join("bridge-own.log");
    let run = out.join("own");
    let mut bridge = faulted_bridge(&p, steps, &run)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let text = wait_for_text(&log, "hilod answers", Duration::from_secs(120));
    let mut pid = pid_after(&text, "started hilod (pid ");
    let mut kills = 0;
    let mut served = 0;
    for &(pause, fault) in own {
        std::thread::sleep(pause);
        served = wait_for_steps(&p, served + SERVED_BETWEEN_FAULTS, Duration::from_secs(120));
        assert!(
            bridge.try_wait().unwrap().is_none(),
            "the run ended before {fault:?}"
        );
        match fault {
            Fault::Kill => {
                signal(pid, "-KILL");
                kills += 1;
                let marker = "restarted hilod (pid ";
                let until = Instant::now() + Duration::from_secs(60);
                let text = loop {
                    let text = std::fs::read_to_string(&log).unwrap_or_default();
                    if text.matches(marker).count() == kills {
                        break text;
                    }
                    assert!(
                        Instant::now() < until,
                        "watchdog: restart {kills} not logged:\n{text}"
                    );
                    std::thread::sleep(Duration::from_millis(20));
                };
                let (_, last) = text.rsplit_once(marker).expect("a restart was logged");
                pid = pid_after(&format!("{marker}{last}"), marker);
                served = 0;
            }
            Fault::Stop(d) => stall(pid, d),
        }
    }
    let status = wait_with_watchdog(&mut bridge, Duration::from_secs(600));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "the bridge failed:\n{text}");
    let s = check_recovered_run(&run, steps);
    assert_eq!(s["daemon"]["restarts"], kills as u64, "{s}");

    // A daemon started by hand: started again by hand after each kill.
    let p = prefix("chaos-hand");
    let model = shipped_model("wayformer-command.onnx");
    let start = |i: usize| {
        Daemon::start(
            &p,
            &["--model", model.to_str().unwrap()],
            &out.join(format!("hilod-{i}.log")),
        )
    };
    let mut daemon = start(0);
    let log = out.join("bridge-hand.log");
    let run = out.join("hand");
    let mut bridge = faulted_bridge(&p, steps, &run)
        .arg("--no-spawn")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    wait_for_text(&log, "session 1 open", Duration::from_secs(120));
    let mut served = 0;
    for (i, &(pause, fault)) in by_hand.iter().enumerate() {
        std::thread::sleep(pause);
        served = wait_for_steps(&p, served + SERVED_BETWEEN_FAULTS, Duration::from_secs(120));
        assert!(
            bridge.try_wait().unwrap().is_none(),
            "the run ended before {fault:?}"
        );
        match fault {
            Fault::Kill => {
                daemon.kill();
                std::thread::sleep(Duration::from_millis(500));
                daemon = start(i + 1);
                served = 0;
            }
            Fault::Stop(d) => stall(daemon.child.id(), d),
        }
    }
    let status = wait_with_watchdog(&mut bridge, Duration::from_secs(600));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "the bridge failed:\n{text}");
    let s = check_recovered_run(&run, steps);
    assert_eq!(s["daemon"]["restarts"], 0, "{s}");
}

#[test]
fn sumo_s_drivers_take_over_from_a_killed_daemon_without_contact() {
    let _serial = one_at_a_time();
    let out = out_dir("faults-handover");
    let p = prefix("handover");
    let mut daemon = Daemon::start(&p, &[], &out.join("hilod.log"));
    let run = out.join("run");
    let steps = 1200;
    let mut bridge = bridge(&p, &default_scenario(), steps, &run)
        .arg("--no-spawn")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(out.join("bridge.log")).unwrap())
        .spawn()
        .unwrap();
    // The expert drives every vehicle (hundreds by step 600), then SUMO's drivers do, from
    // wherever the expert left each one, for the rest of the run.
    wait_for_text(
        &out.join("bridge.log"),
        "session 1 open",
        Duration::from_secs(120),
    );
    wait_for_steps(&p, 600, Duration::from_secs(300));
    assert!(
        bridge.try_wait().unwrap().is_none(),
        "the run ended before the kill"
    );
    daemon.kill();
    let status = wait_with_watchdog(&mut bridge, Duration::from_secs(600));
    assert!(status.success(), "the bridge failed");
    let (h, rows) = csv_rows(&run.join("steps.csv"));
    let answered = numbers(&h, &rows, "answered");
    let kill = answered
        .iter()
        .position(|a| *a == 0.0)
        .expect("a step without an answer");
    assert!(
        answered[kill..].iter().all(|a| *a == 0.0),
        "nobody answered after the kill"
    );
    assert!(
        rows.len() - kill >= 300,
        "SUMO's drivers drove only {} steps",
        rows.len() - kill
    );
    let (ch, contacts) = csv_rows(&run.join("collisions.csv"));
    let step = numbers(&ch, &contacts, "step");
    let after: Vec<f64> = step
        .iter()
        .filter(|s| **s >= kill as f64)
        .copied()
        .collect();
    assert!(
        after.is_empty(),
        "contacts at steps {after:?} after the handover at step {kill}"
    );
}
