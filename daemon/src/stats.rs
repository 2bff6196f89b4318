//! Serving counters and a window of recent step times, for the status reply and periodic logs.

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
    /// Models refused for a swap.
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

    /// Fraction of controlled agent-steps not answered by this step's model (0 without a model:
    /// the expert is then the controller, not a fallback).
    pub fn fallback_fraction(&self) -> f64 {
        let total = self.from_model + self.from_shifted + self.from_expert;
        if !self.has_model || total == 0 {
            return 0.0;
        }
        (self.from_shifted + self.from_expert) as f64 / total as f64
    }

    /// One-line status for the status reply.
    pub fn summary(&self, sessions: usize) -> String {
        format!(
            "sessions={sessions} steps={} late={} model_late={} model_skipped={} featurize_cut={} apply_cut={} rt_demotions={} unassessed={} refused={} multi_session_batches={} max_batch_sessions={} p50_ms={:.3} p99_ms={:.3} max_ms={:.3} fallback={:.4} shielded={:.4} swaps={} swaps_refused={}",
            self.steps,
            self.late,
            self.model_late,
            self.model_skipped,
            self.featurize_cut,
            self.apply_cut,
            self.rt_demotions,
            self.unassessed,
            self.refused,
            self.multi_session_batches,
            self.max_batch_sessions,
            self.percentile_ms(0.5),
            self.percentile_ms(0.99),
            self.percentile_ms(1.0),
            self.fallback_fraction(),
            if self.from_model > 0 {
                self.shielded as f64 / self.from_model as f64
            } else {
                0.0
            },
            self.swaps,
            self.swaps_refused
        )
    }

    /// Logs the summary every 10 s while serving.
    pub fn log_if_due(&mut self) {
        if self.last_log.elapsed() > Duration::from_secs(10) && self.steps > 0 {
            info!("{}", self.summary(0));
            self.last_log = Instant::now();
        }
    }
}
