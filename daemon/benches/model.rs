//! One batched run of the shipped command-conditioned Wayformer
//! (`models/onnx/wayformer-command.onnx`) through the daemon's own ONNX motion model
//! ([`OnnxMotion`], validated and warmed up as hilod loads it, hilod's session options, one
//! intra-op thread), per batch size, on real features: the featurizer's rows of a 1000-agent step
//! on the default-scenario grid (`common`), the first B of them.
//!
//! Needs ONNX Runtime: `ORT_DYLIB_PATH` names the library (`source /tmp/env.sh`, or the venv's
//! `onnxruntime/capi/libonnxruntime.so.*`). Without it the bench says so and runs nothing.
//!
//! `HILO_ORT_SWEEP=1 cargo bench -p hilo-daemon --bench model` runs the ONNX Runtime tuning sweep of
//! `docs/ort-tuning.md` instead: p50 / p99 of a run per session setting at B = 300, B = 1000
//! and batch sizes varying step to step, printed as a Markdown table (`HILO_ORT_SWEEP_ROUNDS`,
//! default 2, repeats the whole sweep; `HILO_ORT_SWEEP_CONFIGS=0,7,8` runs only those
//! configurations of [`configs`]).

mod common;

use common::{BenchScene, GridMap, Rng, prefix};
use criterion::{BenchmarkId, Criterion, SamplingMode};
use hilo_daemon::motion::MotionModel;
use hilo_daemon::motion::onnx::{OnnxMotion, OptLevel, OrtSettings, OrtTuning, init_runtime};
use hilo_daemon::scene::featurizer::FeatureBatch;
use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The shipped command-conditioned model.
const MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../models/onnx/wayformer-command.onnx"
);

/// Batch sizes of the criterion bench.
const SIZES: [usize; 5] = [1, 10, 100, 300, 1000];

/// hilod's defaults (`--threads 1`, no spinning).
const HILOD: OrtSettings = OrtSettings {
    intra_threads: 1,
    spinning: false,
};

fn ort_lib() -> Option<PathBuf> {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => Some(PathBuf::from(p)),
        _ => None,
    }
}

/// The featurizer's rows of a 1000-agent step.
fn features() -> FeatureBatch {
    let scene = BenchScene::new(&GridMap::new(), 1000, 7);
    eprintln!("model: features of {}", scene.summary());
    scene.features()
}

fn load(lib: &Path, settings: OrtSettings, tuning: OrtTuning) -> OnnxMotion {
    let env = init_runtime(lib).unwrap_or_else(|e| panic!("{e}"));
    OnnxMotion::load_tuned(env, Path::new(MODEL), settings, tuning)
        .unwrap_or_else(|e| panic!("{e}"))
}

fn model_runs(c: &mut Criterion, lib: &Path) {
    let full = features();
    let mut model = load(lib, HILOD, OrtTuning::default());
    let mut group = c.benchmark_group("model_run");
    group.sampling_mode(SamplingMode::Flat);
    let mut out = Vec::new();
    for b in SIZES {
        let mut batch = FeatureBatch::default();
        prefix(&full, b, &mut batch);
        model.run(&batch, &mut out).expect("model run");
        group.bench_with_input(BenchmarkId::from_parameter(b), &b, |bench, _| {
            bench.iter(|| {
                model.run(black_box(&batch), &mut out).expect("model run");
                black_box(out.len());
            })
        });
    }
    group.finish();
}

/// One configuration of the sweep.
struct Config {
    name: &'static str,
    settings: OrtSettings,
    tuning: OrtTuning,
    preallocated: bool,
}

fn configs() -> Vec<Config> {
    let base = OrtTuning {
        optimization: OptLevel::All,
        memory_pattern: false,
        prepacking: true,
    };
    let one = HILOD;
    let two = OrtSettings {
        intra_threads: 2,
        spinning: false,
    };
    let two_spin = OrtSettings {
        intra_threads: 2,
        spinning: true,
    };
    let c = |name, settings, tuning, preallocated| Config {
        name,
        settings,
        tuning,
        preallocated,
    };
    vec![
        c(
            "baseline: 1 thread, no spin, opt all, no mem pattern, prepack",
            one,
            base,
            false,
        ),
        c("2 intra-op threads, no spin", two, base, false),
        c("2 intra-op threads, spinning", two_spin, base, false),
        c(
            "memory pattern on",
            one,
            OrtTuning {
                memory_pattern: true,
                ..base
            },
            false,
        ),
        c(
            "prepacking off",
            one,
            OrtTuning {
                prepacking: false,
                ..base
            },
            false,
        ),
        c(
            "opt level: disable",
            one,
            OrtTuning {
                optimization: OptLevel::Disable,
                ..base
            },
            false,
        ),
        c(
            "opt level: basic",
            one,
            OrtTuning {
                optimization: OptLevel::Basic,
                ..base
            },
            false,
        ),
        c(
            "opt level: extended",
            one,
            OrtTuning {
                optimization: OptLevel::Extended,
                ..base
            },
            false,
        ),
        c(
            "opt level: layout",
            one,
            OrtTuning {
                optimization: OptLevel::Layout,
                ..base
            },
            false,
        ),
        c("pre-allocated output", one, base, true),
        c(
            "baseline again (a second session: the noise floor)",
            one,
            base,
            false,
        ),
    ]
}

/// The configurations of `HILO_ORT_SWEEP_CONFIGS` (indices into [`configs`], comma-separated;
/// the baseline, 0, always comes first), or all of them.
fn selected() -> Vec<Config> {
    let all = configs();
    let Ok(list) = std::env::var("HILO_ORT_SWEEP_CONFIGS") else {
        return all;
    };
    let mut keep: Vec<usize> = vec![0];
    for k in list
        .split(',')
        .filter_map(|k| k.trim().parse::<usize>().ok())
    {
        if k < all.len() && !keep.contains(&k) {
            keep.push(k);
        }
    }
    all.into_iter()
        .enumerate()
        .filter(|(k, _)| keep.contains(k))
        .map(|(_, c)| c)
        .collect()
}

/// CPU time of every thread of this process so far (`/proc/self/task/*/schedstat`), ns.
fn process_cpu_ns() -> u64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0;
    };
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum()
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    hilo_wire::quantile::nearest_rank(sorted, q).unwrap_or(f64::NAN)
}

/// Run times (ms) and process CPU time (ns, every thread, ONNX Runtime's pool included) of one
/// configuration over a workload.
#[derive(Default)]
struct Samples {
    times: Vec<f64>,
    cpu_ns: u64,
}

impl Samples {
    /// (p50, p99) in ms.
    fn quantiles(&self) -> (f64, f64) {
        let mut t = self.times.clone();
        hilo_wire::quantile::sort(&mut t);
        (percentile(&t, 0.5), percentile(&t, 0.99))
    }
    /// CPU time per run, ms.
    fn cpu_per_run(&self) -> f64 {
        self.cpu_ns as f64 / 1e6 / self.times.len().max(1) as f64
    }
}

/// Runs per block of [`interleaved`].
const BLOCK: usize = 10;

/// Pause before each block of [`interleaved`].
const SETTLE: Duration = Duration::from_millis(20);

fn run_one(cfg: &Config, model: &mut OnnxMotion, batch: &FeatureBatch, out: &mut Vec<f32>) {
    if cfg.preallocated {
        model.run_preallocated(batch, out)
    } else {
        model.run(batch, out)
    }
    .expect("model run");
}

/// Runs `seq` (indices into `batches`) on every model, in blocks of [`BLOCK`] runs cycling
/// through the models, so that whatever else the machine does falls on all of them alike;
/// `gap` after each run (the model thread is idle between steps in hilod).
fn interleaved(
    models: &mut [(Config, OnnxMotion)],
    batches: &[FeatureBatch],
    seq: &[usize],
    gap: Duration,
    out: &mut Vec<f32>,
) -> Vec<Samples> {
    let mut samples: Vec<Samples> = models.iter().map(|_| Samples::default()).collect();
    let n = models.len();
    for (cycle, block) in seq.chunks(BLOCK).enumerate() {
        // Each cycle starts one configuration later, so none always follows the same one.
        for m in (0..n).map(|m| (m + cycle) % n) {
            let (cfg, model) = &mut models[m];
            let s = &mut samples[m];
            // Let a spinning pool of the previous block go idle before this one starts.
            std::thread::sleep(SETTLE);
            let cpu0 = process_cpu_ns();
            for &k in block {
                let t = Instant::now();
                run_one(cfg, model, &batches[k], out);
                s.times.push(t.elapsed().as_secs_f64() * 1e3);
                if !gap.is_zero() {
                    std::thread::sleep(gap);
                }
            }
            s.cpu_ns += process_cpu_ns().saturating_sub(cpu0);
        }
    }
    samples
}

fn sweep(lib: &Path) {
    let rounds: usize = std::env::var("HILO_ORT_SWEEP_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    let full = features();
    // Fixed sizes, then a walk of ±3 agents a step over 270..=330 (agents entering and
    // leaving), 5 ms between runs.
    let (lo, hi) = (270usize, 330usize);
    let mut batches: Vec<FeatureBatch> = Vec::new();
    for b in [300usize, 1000].into_iter().chain(lo..=hi) {
        let mut batch = FeatureBatch::default();
        prefix(&full, b, &mut batch);
        batches.push(batch);
    }
    let mut rng = Rng::new(11);
    let mut b = 300usize;
    let walk: Vec<usize> = (0..400)
        .map(|_| {
            b = (b as i64 + rng.below(7) as i64 - 3).clamp(lo as i64, hi as i64) as usize;
            2 + b - lo
        })
        .collect();
    let (warm, timed) = walk.split_at(100);
    let distinct = {
        let mut v = timed.to_vec();
        v.sort();
        v.dedup();
        v.len()
    };
    let (n300, n1000) = (200usize, 60usize);
    println!(
        "ONNX Runtime sweep, {}, run times in ms: B = 300 ({n300} runs back to back per \
         configuration, then {n300} runs 5 ms apart), B = 1000 ({n1000} runs), varying B ({} runs \
         over {distinct} sizes in {lo}..={hi}, ±3 a step, after 100 untimed, 5 ms apart); \
         configurations interleaved in blocks of {BLOCK} runs, in rotating order, 20 ms apart; \
         {} cores; {rounds} round(s)\n",
        Path::new(MODEL).file_name().unwrap().to_string_lossy(),
        timed.len(),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
    );
    println!(
        "| round | configuration | B=300 p50 / p99 | B=300 5 ms apart | varying B | B=1000 | CPU ms \
         / run (varying) | max abs diff vs baseline |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let mut out = Vec::new();
    for round in 1..=rounds {
        let mut models: Vec<(Config, OnnxMotion)> = selected()
            .into_iter()
            .map(|c| {
                let m = load(lib, c.settings, c.tuning);
                (c, m)
            })
            .collect();
        // Outputs at B = 300 against the baseline's.
        let mut reference = Vec::new();
        let mut diffs = Vec::new();
        for (k, (cfg, model)) in models.iter_mut().enumerate() {
            run_one(cfg, model, &batches[0], &mut out);
            if k == 0 {
                reference = out.clone();
            }
            diffs.push(
                out.iter()
                    .zip(&reference)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max),
            );
        }
        let load = || std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
        eprintln!("round {round}: load average before: {}", load().trim());
        let fixed300 = interleaved(
            &mut models,
            &batches,
            &vec![0; n300],
            Duration::ZERO,
            &mut out,
        );
        let fixed1000 = interleaved(
            &mut models,
            &batches,
            &vec![1; n1000],
            Duration::ZERO,
            &mut out,
        );
        let gap = Duration::from_millis(5);
        let paced300 = interleaved(&mut models, &batches, &vec![0; n300], gap, &mut out);
        interleaved(&mut models, &batches, warm, gap, &mut out);
        let varying = interleaved(&mut models, &batches, timed, gap, &mut out);
        eprintln!("round {round}: load average after: {}", load().trim());
        for (k, (cfg, _)) in models.iter().enumerate() {
            let (a50, a99) = fixed300[k].quantiles();
            let (b50, b99) = fixed1000[k].quantiles();
            let (c50, c99) = varying[k].quantiles();
            let (d50, d99) = paced300[k].quantiles();
            println!(
                "| {round} | {} | {a50:.2} / {a99:.2} | {d50:.2} / {d99:.2} | {c50:.2} / {c99:.2} \
                 | {b50:.2} / {b99:.2} | {:.2} | {:.1e} |",
                cfg.name,
                varying[k].cpu_per_run(),
                diffs[k],
            );
        }
    }
}

fn main() {
    let Some(lib) = ort_lib() else {
        eprintln!(
            "daemon/benches/model.rs: SKIPPED, nothing measured: ORT_DYLIB_PATH is not set. Point it at \
             ONNX Runtime's shared library (the venv's onnxruntime/capi/libonnxruntime.so.*, or \
             `source /tmp/env.sh`) to run the model bench."
        );
        return;
    };
    assert!(
        Path::new(MODEL).is_file(),
        "the shipped model {MODEL} is missing"
    );
    if std::env::var_os("HILO_ORT_SWEEP").is_some() {
        sweep(&lib);
        return;
    }
    let mut c = Criterion::default().configure_from_args();
    model_runs(&mut c, &lib);
    c.final_summary();
}
