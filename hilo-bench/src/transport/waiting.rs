//! The cost of waiting: CPU-bound "inference" threads run beside an iceoryx2 server that waits by
//! events, by spinning or by a hybrid, while a client sends steps at a steady pace (as a
//! simulation would between its own steps). The threads' throughput against the same threads
//! with no server at all is what each way of waiting takes from the cores; the round trips under
//! that load are what it buys.

use super::{
    ClientWait, Length, Quantiles, RunSamples, RunSpec, ServerWait, Transport, TransportOptions,
    Work, cpu_share, iox, quantiles, rt_priority_for, scene, verify_reply,
};
use anyhow::{Context, Result, anyhow};
use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Settings of the cost-of-waiting measurement.
#[derive(Debug, Clone)]
pub struct WaitingOptions {
    /// How long each way of waiting is measured in each round.
    pub per_mode: Duration,
    /// Rounds: the ways of waiting take turns, `per_mode` each, this many times.
    pub rounds: usize,
    /// CPU-bound threads; 0 means one per core (what inference would use).
    pub inference_threads: usize,
    /// Side of the square `f32` matrices of one work item (one multiply).
    pub work_size: usize,
    /// Agents per step of the client.
    pub agents: usize,
    /// The client's pause between two steps.
    pub pause: Duration,
}

impl Default for WaitingOptions {
    fn default() -> Self {
        Self {
            per_mode: Duration::from_millis(300),
            rounds: 5,
            inference_threads: 0,
            work_size: 128,
            agents: 300,
            pause: Duration::from_millis(1),
        }
    }
}

/// One way of waiting, measured beside the CPU-bound threads.
#[derive(Debug, Clone, Serialize)]
pub struct WaitingMode {
    /// Work items per second, all threads together.
    pub items_per_s: f64,
    /// Throughput relative to the threads alone (1 = no cost): the median over the rounds of
    /// this round's throughput over the same round's threads-alone throughput.
    pub relative_throughput: f64,
    /// Time of one work item, µs.
    pub item_us: Quantiles,
    /// Round trips of the client meanwhile, µs (absent for the threads alone).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rtt_us: Option<Quantiles>,
    /// Round trips done.
    pub round_trips: usize,
    /// CPU time of the server thread over its wall time, waiting included (1 = a whole core).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server_cpu_share: Option<f64>,
    /// The server thread's scheduling (absent for the threads alone).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server_policy: Option<String>,
    /// How the server waited.
    pub wait: String,
}

/// The cost of each way of waiting.
#[derive(Debug, Clone, Serialize)]
pub struct WaitingReport {
    /// Cores this process may run on.
    pub cores: usize,
    /// CPU-bound threads.
    pub inference_threads: usize,
    /// What one work item is.
    pub work_item: String,
    /// Agents per step of the client.
    pub agents: usize,
    /// The client's pause between steps, µs.
    pub pause_us: f64,
    /// Seconds per way of waiting, all rounds together.
    pub seconds_per_mode: f64,
    /// The threads with no server and no client.
    pub none: WaitingMode,
    /// Server sleeping on the wake event (hilod).
    pub events: WaitingMode,
    /// Server spinning.
    #[serde(rename = "busy-poll")]
    pub busy_poll: WaitingMode,
    /// Server spinning a while after each request, then sleeping on the event.
    pub hybrid: WaitingMode,
}

/// `c = a · b` for `n`×`n` row-major matrices (i-k-j order, so the inner loop vectorises).
fn matmul(a: &[f32], b: &[f32], c: &mut [f32], n: usize) {
    c.fill(0.0);
    for i in 0..n {
        let out = &mut c[i * n..(i + 1) * n];
        for k in 0..n {
            let aik = a[i * n + k];
            for (o, &bv) in out.iter_mut().zip(&b[k * n..(k + 1) * n]) {
                *o += aik * bv;
            }
        }
    }
}

/// Work items until `stop`: each item's time, and the thread's whole time.
fn work(stop: &AtomicBool, n: usize) -> (Vec<Duration>, Duration) {
    let a: Vec<f32> = (0..n * n).map(|i| (i % 17) as f32 * 0.01).collect();
    let b: Vec<f32> = (0..n * n).map(|i| (i % 13) as f32 * 0.02).collect();
    let mut c = vec![0.0f32; n * n];
    let mut items = Vec::with_capacity(1 << 14);
    let start = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let t = Instant::now();
        matmul(&a, &b, &mut c, n);
        std::hint::black_box(&mut c);
        items.push(t.elapsed());
    }
    (items, start.elapsed())
}

/// What one window of one way of waiting gave.
#[derive(Default)]
struct Window {
    /// Every work item's time.
    items: Vec<Duration>,
    /// Seconds the work threads ran, summed over the threads.
    thread_seconds: f64,
    /// The client's round trips and the server's times.
    run: RunSamples,
}

impl Window {
    fn add(&mut self, other: Window) {
        self.items.extend(other.items);
        self.thread_seconds += other.thread_seconds;
        self.run.append(other.run);
    }

    fn items_per_s(&self, threads: usize) -> f64 {
        self.items.len() as f64 / (self.thread_seconds / threads.max(1) as f64)
    }
}

/// One window: the work threads beside a server waiting `wait` (or alone, for `None`).
fn window(
    wait: Option<ServerWait>,
    opts: &TransportOptions,
    w: &WaitingOptions,
    threads: usize,
) -> Result<Window> {
    let stop = Arc::new(AtomicBool::new(false));
    let workers: Vec<_> = (0..threads)
        .map(|k| {
            let stop = Arc::clone(&stop);
            let n = w.work_size;
            std::thread::Builder::new()
                .name(format!("inference-{k}"))
                .spawn(move || work(&stop, n))
                .context("cannot start a work thread")
        })
        .collect::<Result<_>>()?;
    let run = match wait {
        None => {
            std::thread::sleep(w.per_mode);
            Ok(RunSamples::default())
        }
        Some(server) => {
            let spec = RunSpec {
                pause: w.pause,
                server_rt_priority: rt_priority_for(
                    Transport::Iceoryx2 {
                        server,
                        client: ClientWait::Bridge,
                    },
                    opts,
                ),
                ..RunSpec::new(opts, w.agents, Length::For(w.per_mode))
            };
            let base = scene(w.agents);
            iox::run(server, ClientWait::Bridge, &spec, &mut |step, h, c| {
                verify_reply(step, &base, Work::Exchange, h, c)
            })
        }
    };
    stop.store(true, Ordering::Relaxed);
    let mut out = Window::default();
    for t in workers {
        let (i, e) = t.join().map_err(|_| anyhow!("a work thread panicked"))?;
        out.items.extend(i);
        out.thread_seconds += e.as_secs_f64();
    }
    out.run = run?;
    Ok(out)
}

/// Measures the threads alone and beside each way of waiting, the ways taking turns for
/// [`WaitingOptions::rounds`] rounds, so that a change of the machine's other load falls on
/// all of them alike.
pub(super) fn measure(opts: &TransportOptions, w: &WaitingOptions) -> Result<WaitingReport> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = if w.inference_threads == 0 {
        cores
    } else {
        w.inference_threads
    };
    let modes = [
        None,
        Some(ServerWait::Events),
        Some(ServerWait::BusyPoll),
        Some(ServerWait::Hybrid(opts.hybrid_spin)),
    ];
    let mut sums: Vec<Window> = modes.iter().map(|_| Window::default()).collect();
    // Per mode, each round's throughput over that round's threads-alone throughput.
    let mut ratios: Vec<Vec<f64>> = modes.iter().map(|_| Vec::new()).collect();
    for _ in 0..w.rounds.max(1) {
        let mut alone = f64::NAN;
        for ((mode, sum), ratio) in modes.iter().zip(&mut sums).zip(&mut ratios) {
            let got = window(*mode, opts, w, threads).with_context(|| {
                mode.map_or_else(|| "work threads alone".into(), ServerWait::describe)
            })?;
            let ips = got.items_per_s(threads);
            if mode.is_none() {
                alone = ips;
            }
            ratio.push(ips / alone);
            sum.add(got);
        }
    }
    let mut results = modes
        .iter()
        .zip(&sums)
        .zip(&mut ratios)
        .map(|((mode, sum), ratio)| {
            ratio.sort_by(f64::total_cmp);
            WaitingMode {
                items_per_s: sum.items_per_s(threads),
                relative_throughput: ratio[ratio.len() / 2],
                item_us: quantiles(&sum.items),
                rtt_us: mode.map(|_| quantiles(&sum.run.rtt)),
                round_trips: sum.run.rtt.len(),
                server_cpu_share: mode.and_then(|_| cpu_share(&sum.run)),
                server_policy: mode.map(|_| sum.run.server_policy.clone()),
                wait: mode.map_or_else(|| "no server".into(), ServerWait::describe),
            }
        });
    let mut next = || {
        results
            .next()
            .ok_or_else(|| anyhow!("a way of waiting was not measured"))
    };
    let (none, events, busy_poll, hybrid) = (next()?, next()?, next()?, next()?);
    Ok(WaitingReport {
        cores,
        inference_threads: threads,
        work_item: format!(
            "f32 matrix multiply {0}x{0} by {0}x{0} (naive, one thread)",
            w.work_size
        ),
        agents: w.agents,
        pause_us: w.pause.as_secs_f64() * 1e6,
        seconds_per_mode: w.per_mode.as_secs_f64() * w.rounds.max(1) as f64,
        none,
        events,
        busy_poll,
        hybrid,
    })
}
