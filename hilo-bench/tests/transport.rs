//! The transport comparison delivers the right replies on every transport and reports the
//! required keys with finite numbers. Behaviour only: nothing here asserts a speed.

use hilo_bench::transport::{
    ClientWait, ServerWait, SocketWait, Transport, TransportOptions, WaitingOptions, Work,
    bare_control, compare, control_for, round_trips, scene_agent,
};
use std::time::Duration;

fn options(test: &str) -> TransportOptions {
    TransportOptions {
        agents: vec![3, 17],
        round_trips: 20,
        warmup: 2,
        rounds: 2,
        service_prefix: format!("hilo-bench-test-{}-{test}", std::process::id()),
        pause: Duration::ZERO,
        waiting: None,
        ..TransportOptions::default()
    }
}

fn every_transport() -> Vec<Transport> {
    let mut all = Vec::new();
    for wait in [SocketWait::Blocking, SocketWait::Spin] {
        all.push(Transport::Uds(wait));
        all.push(Transport::Tcp(wait));
    }
    for server in [
        ServerWait::Events,
        ServerWait::BusyPoll,
        ServerWait::Hybrid(Duration::from_micros(20)),
    ] {
        for client in [ClientWait::Bridge, ClientWait::Spin, ClientWait::SpinRaw] {
            all.push(Transport::Iceoryx2 { server, client });
        }
    }
    all
}

#[test]
fn every_transport_answers_each_agent_with_the_control_computed_from_it() {
    let opts = options("replies");
    for t in every_transport() {
        let n = 7;
        let mut seen = Vec::new();
        let samples = round_trips(t, Work::Exchange, n, 5, &opts, |step, h, controls| {
            seen.push(step);
            assert_eq!(h.step, step, "{t:?}: reply to the wrong step");
            assert_eq!(h.session, hilo_bench::transport::BENCH_SESSION);
            assert_eq!(controls.len(), n, "{t:?}: one control per agent");
            for (i, c) in controls.iter().enumerate() {
                let agent = scene_agent(i, step);
                assert_eq!(c.id, agent.id, "{t:?}: step {step} agent {i}");
                assert_eq!(*c, control_for(&agent), "{t:?}: step {step} agent {i}");
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{t:?}: {e:#}"));
        assert_eq!(seen, vec![1, 2, 3, 4, 5], "{t:?}");
        assert_eq!(samples.rtt.len(), 5, "{t:?}");
        assert_eq!(samples.server.len(), 5, "{t:?}");
        assert_eq!(samples.send.len(), 5, "{t:?}");
        assert!(
            samples.send.iter().zip(&samples.rtt).all(|(s, r)| s <= r),
            "{t:?}"
        );
    }
}

#[test]
fn the_bare_round_trip_carries_every_control_without_reading_the_request() {
    let opts = options("bare");
    let bare = [
        Transport::Uds(SocketWait::Spin),
        Transport::Tcp(SocketWait::Spin),
        Transport::Uds(SocketWait::Blocking),
        Transport::ICEORYX2_BUSY_POLL,
        Transport::Iceoryx2 {
            server: ServerWait::Events,
            client: ClientWait::SpinRaw,
        },
    ];
    for t in bare {
        let n = 9;
        let mut seen = Vec::new();
        let samples = round_trips(t, Work::Bare, n, 4, &opts, |step, h, controls| {
            seen.push(step);
            assert_eq!(h.step, step, "{t:?}: reply to the wrong step");
            assert_eq!(controls.len(), n, "{t:?}: one control per agent");
            for (i, c) in controls.iter().enumerate() {
                assert_eq!(*c, bare_control(i), "{t:?}: step {step} control {i}");
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{t:?}: {e:#}"));
        assert_eq!(seen, vec![1, 2, 3, 4], "{t:?}");
        assert_eq!(samples.rtt.len(), 4, "{t:?}");
    }
    // The bare iceoryx2 round trip fills the request before the clock starts: only the raw
    // client can.
    let e = round_trips(Transport::ICEORYX2, Work::Bare, 3, 2, &opts, |_, _, _| {
        Ok(())
    })
    .expect_err("the project's client fills inside its send");
    assert!(format!("{e:#}").contains("raw client"), "{e:#}");
}

#[test]
fn controls_depend_on_the_request_so_a_stale_or_wrong_reply_would_show() {
    let a = scene_agent(5, 1);
    let b = scene_agent(5, 2);
    assert_ne!(control_for(&a), control_for(&b));
    assert_ne!(control_for(&a), control_for(&scene_agent(6, 1)));
}

#[test]
fn a_wrong_reply_fails_the_run() {
    let opts = options("wrong");
    let r = round_trips(
        Transport::Uds(SocketWait::Blocking),
        Work::Exchange,
        4,
        3,
        &opts,
        |step, _, _| {
            anyhow::ensure!(step < 2, "rejected step {step}");
            Ok(())
        },
    );
    let e = r.expect_err("the check's error ends the run");
    assert!(format!("{e:#}").contains("rejected step 2"), "{e:#}");
}

fn finite(v: &serde_json::Value, what: &str) -> f64 {
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{what} is not a number: {v}"));
    assert!(x.is_finite(), "{what} = {x}");
    x
}

#[test]
fn the_report_has_the_required_keys_and_finite_numbers() {
    let mut opts = options("report");
    opts.waiting = Some(WaitingOptions {
        per_mode: Duration::from_millis(50),
        rounds: 2,
        inference_threads: 1,
        work_size: 32,
        agents: 5,
        pause: Duration::from_micros(200),
    });
    let report = compare(&opts).expect("the comparison runs");
    let v = serde_json::to_value(&report).unwrap();
    let top = v.as_object().unwrap();
    let mut keys: Vec<&str> = top.keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(keys, ["agents_17", "agents_3", "waiting"]);
    for n in [3u64, 17] {
        let entry = &v[format!("agents_{n}")];
        let mut transports: Vec<&str> = entry
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        transports.sort_unstable();
        assert_eq!(transports, ["iceoryx2", "tcp", "uds"]);
        for t in ["iceoryx2", "uds", "tcp"] {
            let r = &entry[t];
            assert_eq!(
                r["payload_bytes"].as_u64(),
                Some(8240 + 80 * n),
                "{t} at {n}"
            );
            assert_eq!(
                r["round_trips"].as_u64(),
                Some(20),
                "{t} at {n}: every round counted"
            );
            assert!(r["server_policy"].is_string(), "{t} at {n}");
            for (what, r) in [("bare", r), ("exchange", &r["exchange"])] {
                let rtt = r["rtt_us"].as_object().unwrap();
                assert!(rtt.contains_key("p50") && rtt.contains_key("p99"));
                let p50 = finite(&r["rtt_us"]["p50"], "p50");
                let p99 = finite(&r["rtt_us"]["p99"], "p99");
                assert!(
                    p50 > 0.0 && p99 >= p50,
                    "{t} {what} at {n}: p50 {p50}, p99 {p99}"
                );
            }
            let sleeping = if t == "iceoryx2" {
                "events"
            } else {
                "blocking"
            };
            finite(&r["variants"][sleeping]["rtt_us"]["p50"], sleeping);
        }
        let what = "p50_speedup_vs_uds";
        finite(&entry["iceoryx2"][what], what);
        finite(&entry["iceoryx2"]["exchange"][what], what);
        let variants = entry["iceoryx2"]["exchange"]["variants"]
            .as_object()
            .unwrap();
        assert!(variants.contains_key("busy-poll") && variants.contains_key("hybrid"));
        for (name, r) in variants {
            finite(&r["rtt_us"]["p50"], name);
            finite(&r["rtt_us"]["p99"], name);
        }
    }
    for mode in ["none", "events", "busy-poll", "hybrid"] {
        let m = &v["waiting"][mode];
        assert!(finite(&m["items_per_s"], mode) > 0.0, "{mode}");
        finite(&m["relative_throughput"], mode);
        if mode != "none" {
            assert!(m["round_trips"].as_u64().unwrap() > 0, "{mode}");
            finite(&m["rtt_us"]["p50"], mode);
        }
    }
}

/// The full comparison with the default options (under a minute), printed as JSON:
/// `cargo test --release -p hilo-bench --test transport -- --ignored --nocapture`;
/// `HILO_TRANSPORT_RT_PRIORITY=0` runs every server under normal scheduling.
#[test]
#[ignore = "a measurement, not a test: run it by hand"]
fn full_comparison() {
    let mut opts = TransportOptions::default();
    if let Some(p) = std::env::var("HILO_TRANSPORT_RT_PRIORITY")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        opts.server_rt_priority = p;
    }
    let report = compare(&opts).expect("the comparison runs");
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
