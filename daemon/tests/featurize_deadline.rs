//! The featurizer stops at its deadline (a starved CPU must not carry the serving thread past
//! the budget) and says so; without one, or with one it meets, it builds every row exactly as
//! `build` does.

#[path = "../benches/common/mod.rs"]
mod common;

use common::{BenchScene, GridMap};
use hilo_daemon::scene::featurizer::{FeatureBatch, Featurizer};
use std::time::{Duration, Instant};

#[test]
fn a_passed_deadline_stops_the_build_and_a_met_one_builds_every_row() {
    let map = GridMap::new();
    let scene = BenchScene::new(&map, 300, 11);
    let views = [scene.view()];
    let mut featurizer = Featurizer::default();

    let mut whole = FeatureBatch::default();
    featurizer.build(&views, &mut whole);
    assert!(whole.rows >= 250, "the scene has rows: {}", whole.rows);

    let mut late = FeatureBatch::default();
    let past = Instant::now() - Duration::from_millis(1);
    assert!(
        !featurizer.build_until(&views, &mut late, Some(past)),
        "a deadline already passed stops the build"
    );
    // It stopped at once: not one agent's history was written.
    assert!(late.agent_hist.iter().all(|&x| x == 0.0));

    let mut met = FeatureBatch::default();
    let far = Instant::now() + Duration::from_secs(60);
    assert!(featurizer.build_until(&views, &mut met, Some(far)));
    assert_eq!(met.rows, whole.rows);
    assert_eq!(met.owner, whole.owner);
    assert_eq!(met.agent_hist, whole.agent_hist);
    assert_eq!(met.map_pts, whole.map_pts);
    assert_eq!(met.nbr_feat, whole.nbr_feat);
    assert_eq!(met.cmd_waypoints, whole.cmd_waypoints);
}
