//! `hilo-bench` end to end, small: real hilod processes, synthetic scenes on the default
//! scenario's map, two sessions batched together, a slow model under a tight budget with load
//! beside it, a short real SUMO run and the three transports. Checks the JSON's contract and what
//! the figures must mean (every step answered, the slow model's overruns answered by the
//! fallback ladder and counted), not how fast anything is.

mod common;

use common::*;
use std::process::Command;
use std::time::Duration;

#[test]
fn hilo_bench_writes_the_documented_json_and_counts_the_fallbacks() {
    let out = out_dir("bench");
    let json = out.join("bench.json");
    let mut cmd = Command::new(bin("hilo-bench"));
    cmd.current_dir(root())
        .arg("--scenario")
        .arg(default_scenario())
        .args([
            "--agents",
            "20,60",
            "--sessions",
            "2",
            "--session-agents",
            "40",
        ])
        .args(["--steps", "40", "--warmup", "5", "--load-threads", "1"])
        .arg("--model")
        .arg(shipped_model("wayformer-command.onnx"))
        .arg("--slow-model")
        .arg(model("wayformer-slow.onnx"))
        // A budget the slow model cannot keep even at 40 agents: its runs overrun every step.
        .args(["--budget-ms", "6", "--sumo-steps", "30"])
        .args(["--transport-round-trips", "200", "--baseline-steps", "20"])
        .arg("--swap-model")
        .arg(shipped_model("wayformer-passive.onnx"))
        .arg("--bin-dir")
        .arg(bin("hilod").parent().unwrap())
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .arg("--plot")
        .arg(out.join("bench.png"));
    let o = run_with_watchdog(&mut cmd, Duration::from_secs(300));
    assert!(
        o.status.success(),
        "hilo-bench failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let runs = report["runs"].as_array().unwrap();
    let labels: Vec<&str> = runs.iter().map(|r| r["label"].as_str().unwrap()).collect();
    assert_eq!(
        labels,
        [
            "scale",
            "scale",
            "sessions",
            "loaded",
            "swap",
            "slow",
            "slow-loaded",
            "sumo"
        ]
    );
    for r in runs {
        for k in [
            "agents",
            "sessions",
            "steps",
            "late_responses",
            "fallback_fraction",
        ] {
            assert!(r[k].is_number(), "runs[].{k} missing in {r}");
        }
        for k in ["p50", "p99", "p999", "max"] {
            let v = r["step_ms"][k].as_f64().unwrap();
            assert!(v > 0.0 && v.is_finite(), "step_ms.{k} = {v}");
        }
        for stage in ["featurize", "planner", "motion"] {
            assert!(
                r["stages_ms"][stage].is_number(),
                "stages_ms.{stage} in {r}"
            );
        }
        assert_eq!(r["missing_responses"], 0, "a step went unanswered: {r}");
        // Every late reply is listed (up to 100), with its times.
        let late = r["late_steps"].as_array().expect("runs[].late_steps");
        assert_eq!(
            late.len() as u64,
            r["late_responses"].as_u64().unwrap().min(100),
            "{r}"
        );
        let budget = r["budget_ms"].as_f64().unwrap();
        for l in late {
            assert!(l["round_trip_ms"].as_f64().unwrap() > budget + 1.0, "{l}");
        }
    }
    let synthetic = &runs[..7];
    for r in synthetic {
        assert_eq!(r["steps"], 40);
        for stage in ["request_write", "wakeup", "response_read"] {
            assert!(
                r["stages_ms"][stage].is_number(),
                "stages_ms.{stage} in {r}"
            );
        }
        // Every agent of every timed step has a control, from one source or another.
        let answered: u64 = r["sources"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum();
        let expected = 40 * r["agents"].as_u64().unwrap() * r["sessions"].as_u64().unwrap();
        assert_eq!(answered, expected, "{r}");
    }
    assert_eq!(runs[0]["agents"], 20);
    assert_eq!(runs[1]["agents"], 60);
    // The two sessions stepped together were served in shared batches.
    assert!(runs[2]["multi_session_batches"].as_u64().unwrap() > 0);
    // The slow model overruns its deadline: the fallback ladder answers, and it is counted.
    for r in &runs[5..7] {
        assert!(r["fallback_fraction"].as_f64().unwrap() > 0.5, "{r}");
        let s = &r["sources"];
        assert!(s["expert"].as_u64().unwrap() + s["shifted"].as_u64().unwrap() > 0);
    }
    let t = &report["transport"];
    for n in ["agents_300", "agents_3000"] {
        for tr in ["iceoryx2", "uds", "tcp"] {
            let e = &t[n][tr];
            assert!(e["payload_bytes"].as_u64().unwrap() > 0, "{n}.{tr}");
            // The bare transport and the whole exchange, each with its round trip.
            for (what, x) in [("bare", e), ("exchange", &e["exchange"])] {
                for k in ["p50", "p99"] {
                    let v = x["rtt_us"][k].as_f64().unwrap();
                    assert!(v > 0.0 && v.is_finite(), "{n}.{tr} {what} rtt_us.{k} = {v}");
                }
            }
            let with_fill = e["rtt_with_fill_us"]["p50"].as_f64().unwrap();
            assert!(
                with_fill >= e["rtt_us"]["p50"].as_f64().unwrap(),
                "{n}.{tr}"
            );
        }
        assert!(t[n]["iceoryx2"]["p50_speedup_vs_uds"].as_f64().unwrap() > 0.0);
    }
    assert_eq!(
        t["agents_300"]["iceoryx2"]["payload_bytes"], t["agents_300"]["uds"]["payload_bytes"],
        "the same payload over every transport"
    );
    // The swap run: to the passive model and back, both done, each taking over after it was sent
    // (a lone session steps on, untimed, until its swaps serve).
    let swaps = runs[4]["swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 2, "{swaps:?}");
    for w in swaps {
        assert!(
            w["reply"].as_str().unwrap().starts_with("ok: swapped to"),
            "{w}"
        );
    }
    for w in swaps {
        assert!(
            w["serving_from_step"].as_u64().unwrap() > w["sent_after_step"].as_u64().unwrap(),
            "{w}"
        );
    }
    assert_eq!(runs[4]["models_seen"].as_array().unwrap().len(), 2);
    let b = &report["baseline"];
    for k in ["python_step_ms", "hilo_step_ms"] {
        for q in ["p50", "p99"] {
            assert!(b[k][q].as_f64().unwrap() > 0.0, "baseline.{k}.{q}");
        }
    }
    assert!(b["speedup"].as_f64().unwrap() > 0.0);
    assert!(b["scenario"].as_str().unwrap().ends_with("grid.sumocfg"));
    assert!(out.join("bench.png").is_file());
}

#[test]
fn hilo_soak_samples_both_processes_and_reports_their_growth() {
    let out = out_dir("soak");
    let mut cmd = Command::new(bin("hilo-soak"));
    cmd.current_dir(root())
        .arg("--scenario")
        .arg(default_scenario())
        .arg("--model")
        .arg(shipped_model("wayformer-command.onnx"))
        .args(["--steps", "300", "--every-s", "0.2", "--warmup-s", "5"])
        .arg("--out")
        .arg(&out)
        .arg("--bin-dir")
        .arg(bin("hilod").parent().unwrap());
    let output = run_with_watchdog(&mut cmd, Duration::from_secs(300));
    assert!(
        output.status.success(),
        "hilo-soak failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("soak.json")).unwrap()).unwrap();
    assert_eq!(report["format"], "hilo.soak.v1");
    assert_eq!(report["steps"], 300);
    for process in ["bridge", "daemon"] {
        let g = &report[process];
        assert!(
            report["samples"][process].as_u64().unwrap() >= 3,
            "{report}"
        );
        for at in ["start", "end", "peak"] {
            assert!(g[at]["rss_kib"].as_u64().unwrap() > 1000, "{process}: {g}");
            assert!(g[at]["fds"].as_u64().unwrap() >= 3, "{process}: {g}");
        }
        assert!(g["peak"]["rss_kib"].as_u64() >= g["end"]["rss_kib"].as_u64());
    }
    let csv = std::fs::read_to_string(out.join("soak.csv")).unwrap();
    assert!(csv.starts_with("process,sim_time_s,rss_kib,fds\n"));
    assert!(csv.lines().any(|l| l.starts_with("daemon,")), "{csv}");
    for k in ["late_responses", "missed_responses", "restarts"] {
        assert!(report[k].is_u64(), "no {k}: {report}");
    }
    assert!(report["fallback_fraction"].is_f64(), "{report}");
}
