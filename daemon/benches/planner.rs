//! The planner on one session's step of N agents on the default-scenario grid (`common`):
//! situations (tracks, leaders, stop lines, crossings, lane changes), the ordering H with its
//! dependency levels alone (a policy that chooses nothing), and ordering, levels and the rule
//! policy together, as hilod runs them every step.

mod common;

use common::{BenchScene, GridMap};
use criterion::{BenchmarkId, Criterion, SamplingMode, criterion_group, criterion_main};
use hilo_daemon::planner::rules::RulePolicy;
use hilo_daemon::planner::{Command, CommandPolicy, LevelContext, Planner, PolicyError};
use std::hint::black_box;

/// A policy that chooses nothing: what is left is the ordering and the levels.
struct NoPolicy;

impl CommandPolicy for NoPolicy {
    fn id(&self) -> &str {
        "none"
    }
    fn choose(
        &mut self,
        _: &LevelContext<'_>,
        level: &[u32],
        _: &mut [Command],
    ) -> Result<(), PolicyError> {
        black_box(level);
        Ok(())
    }
}

fn planner(c: &mut Criterion) {
    let map = GridMap::new();
    let sizes = [100usize, 300, 1000];
    let mut scenes: Vec<BenchScene> = sizes.iter().map(|&n| BenchScene::new(&map, n, 7)).collect();
    for (n, scene) in sizes.iter().zip(scenes.iter_mut()) {
        let mut p = Planner::default();
        scene.plan(&mut p, &mut RulePolicy);
        eprintln!(
            "planner/{n}: {}; {} levels",
            scene.summary(),
            p.level_count()
        );
    }

    let mut group = c.benchmark_group("situations");
    group.sampling_mode(SamplingMode::Flat);
    for (n, scene) in sizes.iter().zip(scenes.iter_mut()) {
        group.bench_with_input(BenchmarkId::from_parameter(n), n, |b, _| {
            b.iter(|| {
                scene.assess();
                black_box(scene.situations.len());
            })
        });
    }
    group.finish();

    let mut group = c.benchmark_group("order_and_levels");
    for (n, scene) in sizes.iter().zip(scenes.iter_mut()) {
        let mut planner = Planner::default();
        group.bench_with_input(BenchmarkId::from_parameter(n), n, |b, _| {
            b.iter(|| {
                scene.plan(&mut planner, &mut NoPolicy);
                black_box(planner.level_count());
            })
        });
    }
    group.finish();

    let mut group = c.benchmark_group("plan_rules");
    for (n, scene) in sizes.iter().zip(scenes.iter_mut()) {
        let mut planner = Planner::default();
        group.bench_with_input(BenchmarkId::from_parameter(n), n, |b, _| {
            b.iter(|| {
                scene.plan(&mut planner, &mut RulePolicy);
                black_box(scene.commands.len());
            })
        });
    }
    group.finish();
}

criterion_group!(benches, planner);
criterion_main!(benches);
