//! Serving counters and a window of recent step times, for the status reply and periodic logs.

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

/// Counters since start.
#[derive(Debug)]
pub struct Stats {
    budget: Duration,
    /// Steps answered.
    pub steps: u64,
    /// Steps whose response went out after the budget.
    pub late: u64,
    /// Model runs that missed the deadline.
    pub model_late: u64,
    /// Controlled agent-steps the planner had no time to assess (they braked).
    pub unassessed: u64,
    /// Steps whose model run was not started: predicted not to end before the deadline.
    pub model_skipped: u64,
    /// Steps whose featurizing was still going at the model deadline (stopped there; no run).
    pub featurize_cut: u64,
    /// Steps whose model output was taken for only part of the agents: the rest kept the
    /// fallback's control when the deadline for responding came.
    pub apply_cut: u64,
    /// Times the serving thread stepped down from real time to stay clear of the kernel's
    /// real-time throttle (it was busy most of a second).
    pub rt_demotions: u64,
    /// Requests refused whole.
    pub refused: u64,
    /// Controlled agent-steps by source.
    pub from_model: u64,
    /// Controlled agent-steps from shifted plans.
    pub from_shifted: u64,
    /// Controlled agent-steps from the expert.
    pub from_expert: u64,
    /// Of the model's agent-steps: those the safety shield capped.
    pub shielded: u64,
    /// Models swapped in.
    pub swaps: u64,
    /// Swap requests refused (the file missing or unusable, or a swap already in progress).
    pub swaps_refused: u64,
    /// Whether a model is configured (the expert is then a fallback).
    pub has_model: bool,
    /// Batches that served more than one session at once.
    pub multi_session_batches: u64,
    /// Most sessions served in one batch.
    pub max_batch_sessions: u32,
    recent_us: Vec<u32>,
    next: usize,
    last_log: Instant,
}

impl Stats {
    /// Empty counters for a daemon with `budget`.
    pub fn new(budget: Duration) -> Self {
        Self {
            budget,
            steps: 0,
            late: 0,
            model_late: 0,
            unassessed: 0,
            model_skipped: 0,
            featurize_cut: 0,
            apply_cut: 0,
            rt_demotions: 0,
            refused: 0,
            from_model: 0,
            from_shifted: 0,
            from_expert: 0,
            shielded: 0,
            swaps: 0,
            swaps_refused: 0,
            has_model: false,
            multi_session_batches: 0,
            max_batch_sessions: 0,
            recent_us: Vec::with_capacity(WINDOW),
            next: 0,
            last_log: Instant::now(),
        }
    }

    /// Counts one answered step that took `total` from arrival to send.
    pub fn record_step(&mut self, total: Duration, tally: &Tally, has_model: bool) {
        self.steps += 1;
        self.has_model = has_model;
        if total > self.budget {
            self.late += 1;
        }
        self.from_model += tally.model as u64;
        self.from_shifted += tally.shifted as u64;
        self.shielded += tally.shielded as u64;
        self.from_expert += tally.expert as u64;
        let us = total.as_micros().min(u32::MAX as u128) as u32;
        if self.recent_us.len() < WINDOW {
            self.recent_us.push(us);
        } else {
            self.recent_us[self.next] = us;
        }
        self.next = (self.next + 1) % WINDOW;
    }

    /// Counts one batch of `sessions` sessions.
    pub fn record_batch(&mut self, sessions: u32) {
        if sessions > 1 {
            self.multi_session_batches += 1;
        }
        self.max_batch_sessions = self.max_batch_sessions.max(sessions);
    }

    /// Percentile `q` (0..=1) of recent step times, ms.
    pub fn percentile_ms(&self, q: f64) -> f64 {
        if self.recent_us.is_empty() {
            return 0.0;
        }
        let mut v = self.recent_us.clone();
        v.sort_unstable();
        let i = ((v.len() - 1) as f64 * q).round() as usize;
        v[i] as f64 / 1000.0
    }

    /// The counters as a status reply carries them.
    pub fn counters(&self, sessions: usize) -> DaemonCounters {
        let us = |q: f64| (self.percentile_ms(q) * 1000.0).round() as u32;
        DaemonCounters {
            steps: self.steps,
            late: self.late,
            model_late: self.model_late,
            model_skipped: self.model_skipped,
            featurize_cut: self.featurize_cut,
            apply_cut: self.apply_cut,
            rt_demotions: self.rt_demotions,
            unassessed: self.unassessed,
            refused: self.refused,
            multi_session_batches: self.multi_session_batches,
            from_model: self.from_model,
            from_shifted: self.from_shifted,
            from_expert: self.from_expert,
            shielded: self.shielded,
            swaps: self.swaps,
            swaps_refused: self.swaps_refused,
            sessions: sessions as u32,
            max_batch_sessions: self.max_batch_sessions,
            has_model: self.has_model as u32,
            p50_us: us(0.5),
            p99_us: us(0.99),
            max_us: us(1.0),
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
        if self.last_log.elapsed() > Duration::from_secs(10) && self.steps > 0 {
            info!("{}", self.summary(0));
            self.last_log = Instant::now();
        }
    }
}
