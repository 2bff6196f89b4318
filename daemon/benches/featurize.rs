//! The featurizer (`hilo.features.v1`): one session's step of N agents on the default-scenario
//! grid (`common`), every agent a row, into buffers kept across steps as hilod keeps them.

mod common;

use common::{BenchScene, GridMap};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use hilo_daemon::scene::featurizer::{FeatureBatch, Featurizer};
use std::hint::black_box;

fn featurize(c: &mut Criterion) {
    let map = GridMap::new();
    let mut group = c.benchmark_group("featurize");
    for n in [100usize, 300, 1000] {
        let scene = BenchScene::new(&map, n, 7);
        eprintln!("featurize/{n}: {}", scene.summary());
        let mut featurizer = Featurizer::default();
        let mut batch = FeatureBatch::default();
        let views = [scene.view()];
        featurizer.build(&views, &mut batch); // warm-up: buffers sized
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| {
                featurizer.build(black_box(&views), &mut batch);
                black_box(batch.rows);
            })
        });
    }
    group.finish();
}

criterion_group!(benches, featurize);
criterion_main!(benches);
