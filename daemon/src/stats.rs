//! Serving counters and a window of recent step times, for the status reply and periodic logs.

use hilo_wire::quantile;
use hilo_wire::types::DaemonCounters;
use std::time::{Duration, Instant};
use tracing::info;

/// Controlled agents of one step by the source of their control.
#[derive(Debug, Default, Clone, Copy)]
pub struct Tally {
    /// From this step's model output.
    pub model: u32,
    /// From the shifted previous rollout.
    pub shifted: u32,
    /// From the expert.
    pub expert: u32,
    /// Agents with an error.
    pub errors: u32,
    /// Of `model`: those whose acceleration the safety shield capped.
    pub shielded: u32,
}

/// Steps kept for percentiles.
const WINDOW: usize = 1 << 16;

/// Counters since start, and the recent step times.
#[derive(Debug)]
pub struct Stats {
    budget: Duration,
    /// The counters as a status reply carries them (`sessions` and the step-time percentiles
    /// are filled in by [`Stats::counters`]).
    pub counters: DaemonCounters,
    recent_us: Vec<u32>,
    next: usize,
    last_log: Instant,
}

impl Stats {
    /// Empty counters for a daemon with `budget`.
    pub fn new(budget: Duration) -> Self {
        Self {
            budget,
            counters: DaemonCounters::default(),
            recent_us: Vec::with_capacity(WINDOW),
            next: 0,
            last_log: Instant::now(),
        }
    }

    /// Counts one answered step that took `total` from arrival to send.
    pub fn count_step(&mut self, total: Duration, tally: &Tally, has_model: bool) {
        let c = &mut self.counters;
        c.steps += 1;
        c.has_model = has_model as u32;
        if total > self.budget {
            c.late += 1;
        }
        c.from_model += tally.model as u64;
        c.from_shifted += tally.shifted as u64;
        c.shielded += tally.shielded as u64;
        c.from_expert += tally.expert as u64;
        let us = total.as_micros().min(u32::MAX as u128) as u32;
        if self.recent_us.len() < WINDOW {
            self.recent_us.push(us);
        } else {
            self.recent_us[self.next] = us;
        }
        self.next = (self.next + 1) % WINDOW;
    }

    /// Counts one batch of `sessions` sessions.
    pub fn count_batch(&mut self, sessions: u32) {
        let c = &mut self.counters;
        if sessions > 1 {
            c.multi_session_batches += 1;
        }
        c.max_batch_sessions = c.max_batch_sessions.max(sessions);
    }

    /// Percentiles `qs` (ascending, each 0..=1) of the recent step times, µs (0 before any
    /// step), by [`quantile::select`]: linear in the window, no sort.
    pub fn percentiles_us<const N: usize>(&self, qs: [f64; N]) -> [u32; N] {
        let mut v = self.recent_us.clone();
        quantile::select(&mut v, qs).unwrap_or([0; N])
    }

    /// The counters as a status reply carries them.
    pub fn counters(&self, sessions: usize) -> DaemonCounters {
        let [p50_us, p99_us, max_us] = self.percentiles_us([0.5, 0.99, 1.0]);
        DaemonCounters {
            sessions: sessions as u32,
            p50_us,
            p99_us,
            max_us,
            ..self.counters
        }
    }

    /// One-line status: every counter as `name=value`.
    pub fn summary(&self, sessions: usize) -> String {
        let fields = self.counters(sessions).fields();
        let parts: Vec<String> = fields.iter().map(|(k, v)| format!("{k}={v}")).collect();
        parts.join(" ")
    }

    /// Logs the summary every 10 s while serving.
    pub fn log_if_due(&mut self) {
        if self.last_log.elapsed() > Duration::from_secs(10) && self.counters.steps > 0 {
            info!("{}", self.summary(0));
            self.last_log = Instant::now();
        }
    }
}
