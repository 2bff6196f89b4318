//! ONNX models in a real `hilod`: an exported model answers steps through ONNX Runtime and its
//! inputs can be dumped; a model with the wrong schema is refused with a message that names
//! the mismatch.

mod common;

use common::*;
use hilo_wire::client::{Client, ClientConfig};
use hilo_wire::types::*;
use std::process::Command;
use std::time::{Duration, Instant};

fn road() -> Vec<MapElement> {
    vec![
        MapElement::lane(0, "e_0", 13.9, 3.2, 300.0, 0),
        MapElement::point(0.0, 0.0),
        MapElement::point(300.0, 0.0),
    ]
}

#[test]
fn an_exported_model_answers_every_controlled_agent_and_dumps_its_inputs() {
    let p = prefix("model");
    let dir = out_dir("models-answer");
    let rec = dir.join("dumped");
    let model = model("wayformer-untrained.onnx");
    let _d = Daemon::dumping_inputs(
        &p,
        &model,
        &rec,
        2,
        &["--budget-ms", "1000"],
        &dir.join("hilod.log"),
    );
    let client = Client::connect(&ClientConfig::new(&p, "t-model", 8)).unwrap();
    let open = client
        .open(
            SessionConfig {
                max_agents: 8,
                signal_slots: 0,
                dt: 0.1,
                seed: 1,
                ..SessionConfig::default()
            },
            &road(),
            Duration::from_secs(5),
        )
        .unwrap();
    assert!(read_str(&open.motion_model).starts_with("wayformer-untrained@"));
    let mut controls = Vec::new();
    for n in 1..=6u64 {
        let pending = client
            .send_step(3, |h, out| {
                h.session = open.session;
                h.step = n;
                for (i, o) in out.iter_mut().enumerate() {
                    *o = AgentState {
                        id: i as u64 + 1,
                        // The third agent is context only: it gets no control.
                        flags: if i < 2 { AGENT_CONTROLLED } else { 0 },
                        lane: 0,
                        x: 20.0 * i as f32 + n as f32,
                        speed: 10.0,
                        ..AgentState::default()
                    };
                }
            })
            .unwrap();
        let r = pending
            .wait(Instant::now() + Duration::from_secs(5), &mut controls)
            .unwrap();
        assert_eq!(r.status, Status::Ok as u32, "{}", read_str(&r.message));
        assert_eq!(
            r.from_model, 2,
            "step {n}: both controlled agents answered by the model"
        );
        assert_eq!(controls[0].source, Source::Model as u32);
        assert_eq!(
            controls[2].source,
            Source::None as u32,
            "context agents get no control"
        );
        assert!(
            controls
                .iter()
                .all(|c| c.accel.is_finite() && c.steer.is_finite())
        );
        assert!(r.times.motion_us > 0 && r.times.featurize_us > 0);
    }
    // Steps 2, 4, 6 dumped with every schema input and the model's output.
    let mut steps: Vec<_> = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    steps.sort();
    assert_eq!(steps.len(), 3, "{steps:?}");
    let one = rec.join(&steps[0]);
    for name in [
        "agent_hist",
        "agent_attr",
        "nbr_idx",
        "nbr_feat",
        "map_pts",
        "map_attr",
        "cmd_maneuver",
        "cmd_waypoints",
        "cmd_attr",
        "controls",
    ] {
        assert!(
            one.join(format!("{name}.npy")).is_file(),
            "{name}.npy missing in {}",
            one.display()
        );
    }
}

#[test]
fn a_model_with_the_wrong_schema_is_refused_with_the_mismatch_named() {
    let bad = model("bad-schema.onnx");
    let out = run_with_watchdog(
        Command::new(bin("hilod"))
            .args(["--service-prefix", &prefix("badmodel"), "--model"])
            .arg(&bad),
        Duration::from_secs(60),
    );
    assert!(
        !out.status.success(),
        "hilod must not start with a mismatched model"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("hilo.schema") && err.contains("hilo.features.v1"),
        "the message must name the mismatch: {err}"
    );
}
