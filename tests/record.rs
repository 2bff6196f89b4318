//! Record mode end to end: `hilo-sumo record` on the default scenario with a real hilod, real
//! SUMO and real shared memory; the shards are read back here the way numpy reads them.
//! The dataset it writes (`HILO_DATASET_DIR`, default `build/dataset-ci`) is the one the Python
//! tests train the tiny model on and check parity with (`HILO_DATASET`).

mod common;

use common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Duration;

fn record(out: &Path, steps: u64, seed: u64) -> std::process::Output {
    let _ = std::fs::remove_dir_all(out);
    run_with_watchdog(
        std::process::Command::new(bin("hilo-sumo"))
            .arg("record")
            .arg("--scenario")
            .arg(default_scenario())
            .arg("--steps")
            .arg(steps.to_string())
            .arg("--seed")
            .arg(seed.to_string())
            .arg("--out")
            .arg(out)
            .arg("--scenes-per-shard")
            .arg("16")
            .arg("--perturb")
            .arg("--hilod")
            .arg(bin("hilod"))
            .arg("--no-progress"),
        Duration::from_secs(300),
    )
}

fn manifest(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap()
}

const INPUTS: [(&str, &[usize]); 9] = [
    ("agent_hist", &[10, 8]),
    ("agent_attr", &[4]),
    ("nbr_idx", &[8]),
    ("nbr_feat", &[8, 8]),
    ("map_pts", &[16, 8, 4]),
    ("map_attr", &[16, 8]),
    ("cmd_maneuver", &[]),
    ("cmd_waypoints", &[10, 2]),
    ("cmd_attr", &[2]),
];
const TARGETS: [(&str, &[usize]); 10] = [
    ("perturb", &[2]),
    ("hs_maneuver", &[]),
    ("hs_waypoints", &[10, 2]),
    ("hs_attr", &[2]),
    ("fut_pose", &[20, 4]),
    ("fut_valid", &[20]),
    ("fut_controls", &[20, 2]),
    ("origin", &[3]),
    ("agent_id", &[]),
    ("step", &[]),
];

#[test]
fn record_writes_labelled_shards_and_a_manifest() {
    let out = std::env::var_os("HILO_DATASET_DIR")
        .map_or_else(|| root().join("build/dataset-ci"), PathBuf::from);
    let run = record(&out, 400, 1);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let m = manifest(&out);
    assert_eq!(m["format"], "hilo.dataset.v1");
    assert_eq!(m["schema"], "hilo.features.v1");
    assert_eq!(m["scenario"], "grid");
    assert_eq!(
        (m["seed"].as_u64(), m["steps"].as_u64()),
        (Some(1), Some(400))
    );
    let shards = m["shards"].as_array().unwrap();
    assert!(shards.len() >= 2, "16 scenes per shard: {m}");
    let mut rows_total = 0;
    let mut maneuvers = [0usize; 6];
    let (mut hs_valid, mut moving_rows, mut followed) = (0usize, 0usize, 0usize);
    let mut perturbed = 0usize;
    for sh in shards {
        let dir = out.join(sh["path"].as_str().unwrap());
        let n = sh["rows"].as_u64().unwrap() as usize;
        rows_total += n;
        for (name, dims) in INPUTS.iter().chain(&TARGETS) {
            let a = Npy::read(&dir.join(format!("{name}.npy")));
            let mut want = vec![n];
            want.extend_from_slice(dims);
            assert_eq!(a.shape, want, "{name} in {}", dir.display());
        }
        // Scenes: offsets cover the rows, neighbours stay inside their own scene.
        let offsets = Npy::read(&dir.join("scene_offsets.npy")).i64s();
        assert_eq!(offsets.len() as u64, sh["scenes"].as_u64().unwrap() + 1);
        assert_eq!((offsets[0], *offsets.last().unwrap()), (0, n as i64));
        let nbr = Npy::read(&dir.join("nbr_idx.npy")).i64s();
        let step = Npy::read(&dir.join("step.npy")).i64s();
        for w in offsets.windows(2) {
            for r in w[0]..w[1] {
                assert_eq!(step[r as usize], step[w[0] as usize], "one step per scene");
                for &j in &nbr[r as usize * 8..(r as usize + 1) * 8] {
                    assert!(
                        j >= w[0] && j < w[1],
                        "row {r}: neighbour {j} outside its scene"
                    );
                }
            }
            assert_eq!(step[w[0] as usize] % 5, 0, "every 5th step is recorded");
        }
        // Futures: valid steps first, then absent; hindsight labels where the future is full.
        let valid = Npy::read(&dir.join("fut_valid.npy")).f32s();
        let hs_attr = Npy::read(&dir.join("hs_attr.npy")).f32s();
        let hs_m = Npy::read(&dir.join("hs_maneuver.npy")).i64s();
        let pose = Npy::read(&dir.join("fut_pose.npy")).f32s();
        let controls = Npy::read(&dir.join("fut_controls.npy")).f32s();
        let hist = Npy::read(&dir.join("agent_hist.npy")).f32s();
        let attr = Npy::read(&dir.join("agent_attr.npy")).f32s();
        // Every other recorded scene is perturbed: moving agents displaced within the bounds.
        let perturb = Npy::read(&dir.join("perturb.npy")).f32s();
        for r in 0..n {
            let (lat, dh) = (perturb[r * 2], perturb[r * 2 + 1]);
            let odd = (step[r] / 5) % 2 == 1;
            assert!(
                odd || (lat, dh) == (0.0, 0.0),
                "row {r} of step {}",
                step[r]
            );
            assert!(lat.abs() <= 1.2 && dh.abs() <= 0.12, "row {r}: {lat} {dh}");
            if lat != 0.0 {
                perturbed += 1;
            }
        }
        for r in 0..n {
            let v = &valid[r * 20..(r + 1) * 20];
            let k = v.iter().take_while(|&&x| x == 1.0).count();
            assert!(v[k..].iter().all(|&x| x == 0.0), "row {r}: {v:?}");
            assert_eq!(hs_attr[r * 2 + 1] == 1.0, k == 20, "row {r}");
            if k == 20 {
                hs_valid += 1;
                maneuvers[hs_m[r] as usize] += 1;
                // The tracking controls, integrated with the bicycle model, follow the log.
                let speed = hist[r * 80 + 9 * 8 + 4];
                if speed > 2.0 && perturb[r * 2] == 0.0 {
                    moving_rows += 1;
                    let wb = hilo_wire::kinematics::wheelbase(attr[r * 4]);
                    let mut p = hilo_wire::kinematics::Pose {
                        speed,
                        ..Default::default()
                    };
                    for t in 0..20 {
                        let c = &controls[(r * 20 + t) * 2..];
                        p = hilo_wire::kinematics::step(p, c[0], c[1], wb, 0.1);
                    }
                    let end = &pose[(r * 20 + 19) * 4..];
                    if (p.x - end[0]).hypot(p.y - end[1]) < 0.5 {
                        followed += 1;
                    }
                }
            }
        }
    }
    assert_eq!(rows_total as u64, m["rows"].as_u64().unwrap());
    assert_eq!(m["perturbed"], true);
    assert!(
        perturbed * 10 > rows_total,
        "{perturbed} of {rows_total} rows perturbed"
    );
    assert!(
        hs_valid * 10 > rows_total * 9,
        "{hs_valid} of {rows_total} labelled"
    );
    let kinds = maneuvers.iter().filter(|&&c| c > 0).count();
    assert!(kinds >= 4, "hindsight manoeuvres {maneuvers:?}");
    assert!(
        moving_rows > 100 && followed * 100 > moving_rows * 97,
        "{followed} of {moving_rows} moving rows followed within 0.5 m after 2 s"
    );
}

/// One shard's target of a recording, by (step, agent id): its `fut_pose` rows.
fn futures(out: &Path) -> std::collections::HashMap<(i64, i64), Vec<f32>> {
    let m = manifest(out);
    let mut rows = std::collections::HashMap::new();
    for sh in m["shards"].as_array().unwrap() {
        let dir = out.join(sh["path"].as_str().unwrap());
        let step = Npy::read(&dir.join("step.npy")).i64s();
        let id = Npy::read(&dir.join("agent_id.npy")).i64s();
        let pose = Npy::read(&dir.join("fut_pose.npy")).f32s();
        for (r, key) in step.into_iter().zip(id).enumerate() {
            rows.insert(key, pose[r * 80..(r + 1) * 80].to_vec());
        }
    }
    rows
}

#[test]
fn expert_labels_are_the_experts_rollout_and_its_first_step_is_what_the_expert_then_did() {
    // The expert drives both runs; one records what the vehicles did, the other the expert's
    // rollout from each recorded state. Step one of the rollout must be exactly the next step of
    // the run (the same expert, state and bicycle model); later steps drift apart where the run's
    // signals change and SUMO's lane assignment differs from the rollout's own.
    let logged = out_dir("record-driven-logged");
    let expert = out_dir("record-driven-expert");
    for (d, label) in [(&logged, "logged"), (&expert, "expert")] {
        let _ = std::fs::remove_dir_all(d);
        let run = run_with_watchdog(
            std::process::Command::new(bin("hilo-sumo"))
                .args([
                    "record", "--steps", "200", "--every", "10", "--drive", "daemon",
                ])
                .arg("--label")
                .arg(label)
                .arg("--scenario")
                .arg(default_scenario())
                .arg("--out")
                .arg(d)
                .arg("--hilod")
                .arg(bin("hilod"))
                .arg("--no-progress"),
            Duration::from_secs(300),
        );
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let m = manifest(d);
        assert_eq!(m["label"], label);
        assert_eq!(m["driver"], "expert");
        let s = summary(d);
        assert_eq!(s["controller"], "expert (recording)", "{s}");
    }
    let (a, b) = (futures(&logged), futures(&expert));
    // The logged run drops the scenes whose future ran past the end; the expert's has them all.
    assert!(
        b.len() > a.len() && a.len() > 300,
        "{} / {}",
        a.len(),
        b.len()
    );
    let mut first = Vec::new();
    let mut fifth = Vec::new();
    for (key, la) in &a {
        let lb = &b[key];
        let d = |k: usize| {
            ((la[4 * k] - lb[4 * k]).powi(2) + (la[4 * k + 1] - lb[4 * k + 1]).powi(2)).sqrt()
        };
        first.push(d(0));
        fifth.push(d(4));
    }
    let worst = first.iter().cloned().fold(0.0f32, f32::max);
    assert!(worst < 1e-3, "step one differs by up to {worst} m");
    let same = fifth.iter().filter(|&&e| e < 1e-3).count() as f64 / fifth.len() as f64;
    assert!(same > 0.8, "only {same:.2} of step-five poses agree");
}

#[test]
fn recording_is_deterministic() {
    let a = out_dir("record-a");
    let b = out_dir("record-b");
    for d in [&a, &b] {
        let run = record(d, 120, 7);
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
    }
    let (ma, mb) = (manifest(&a), manifest(&b));
    assert_eq!(ma["rows"], mb["rows"]);
    assert!(ma["rows"].as_u64().unwrap() > 0);
    for sh in ma["shards"].as_array().unwrap() {
        let rel = sh["path"].as_str().unwrap();
        for (name, _) in INPUTS.iter().chain(&TARGETS) {
            let f = format!("{name}.npy");
            assert!(
                std::fs::read(a.join(rel).join(&f)).unwrap()
                    == std::fs::read(b.join(rel).join(&f)).unwrap(),
                "{rel}/{f} differs between two recordings with the same seed"
            );
        }
    }
}

#[test]
fn record_refuses_a_missing_scenario_and_writes_nothing() {
    let out = out_dir("record-missing");
    let run = run_with_watchdog(
        std::process::Command::new(bin("hilo-sumo"))
            .arg("record")
            .arg("--scenario")
            .arg("/nonexistent/x.sumocfg")
            .arg("--out")
            .arg(out.join("d"))
            .arg("--no-progress"),
        Duration::from_secs(60),
    );
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("no scenario at /nonexistent/x.sumocfg"),
        "{err}"
    );
    assert!(!out.join("d/manifest.json").exists());
}
