//! What a stage of the step costs per agent lately, as the budget guard needs it to decide whether
//! a stage can still end before its deadline.
//!
//! The estimate is the median of the last [`WINDOW`] runs' per-agent costs. A stall inside one run
//! (the process stopped and continued, a page-in, a core taken away for a moment) is one sample
//! far off the others: the median does not move for it, where a moving average would take the
//! stall for the stage's cost and skip the stage for hundreds of steps. A machine that really got
//! slower, or faster, is followed within `WINDOW / 2 + 1` runs.

use hilo_wire::quantile;
use std::time::Duration;

/// Every this many skips in a row, the model is tried anyway (so that the estimate follows a
/// machine that got faster).
pub const PROBE_EVERY: u64 = 50;

/// Runs the estimate is the median of.
pub const WINDOW: usize = 9;

/// Runs of fewer agents than this say little about the cost per agent (fixed costs dominate):
/// they are not counted.
pub const MIN_AGENTS: usize = 50;

/// The recent per-agent cost of one stage.
#[derive(Debug, Clone)]
pub struct StageCost {
    /// The last [`WINDOW`] runs' costs per agent, µs (at first, the prior).
    samples: [f64; WINDOW],
    next: usize,
    median: f64,
}

impl StageCost {
    /// An estimate that starts as if [`WINDOW`] runs had cost `prior_us` per agent.
    pub fn new(prior_us: f64) -> Self {
        Self {
            samples: [prior_us; WINDOW],
            next: 0,
            median: prior_us,
        }
    }

    /// Counts a run of `agents` agents that took `total_us` µs (runs of fewer than
    /// [`MIN_AGENTS`] agents, and non-finite times, are not counted).
    pub fn observe(&mut self, total_us: f64, agents: usize) {
        let Some(per_agent) = per_agent(total_us, agents) else {
            return;
        };
        self.samples[self.next] = per_agent;
        self.next = (self.next + 1) % WINDOW;
        let mut sorted = self.samples;
        quantile::sort(&mut sorted);
        self.median = quantile::nearest_rank(&sorted, 0.5).unwrap_or(self.median);
    }

    /// Starts over from one run that is known to tell the stage's cost now (a run that was tried
    /// while the estimate called it hopeless, and ended in time): as if the last [`WINDOW`] runs
    /// had all cost what it did.
    pub fn restart_from(&mut self, total_us: f64, agents: usize) {
        if let Some(per_agent) = per_agent(total_us, agents) {
            self.samples = [per_agent; WINDOW];
            self.median = per_agent;
        }
    }

    /// The recent cost per agent, µs.
    pub fn per_agent_us(&self) -> f64 {
        self.median
    }

    /// What a run of `agents` agents is expected to take.
    pub fn predict(&self, agents: usize) -> Duration {
        Duration::from_secs_f64(1e-6 * self.median * agents as f64)
    }
}

/// What the guard decided for this step's model run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gate {
    /// Predicted to end before the deadline: run it.
    Run,
    /// Predicted not to, but tried anyway (every [`PROBE_EVERY`]-th skip in a row).
    Probe,
    /// Predicted not to: not started (the fallback ladder answers at once, and no doomed run
    /// takes a core).
    Skip,
}

/// How a model run ended, as far as its cost is concerned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RunEnd {
    /// It finished, taking this long, µs.
    Done(f64),
    /// The deadline came first, after this long, µs (it cost at least that).
    Late(f64),
}

/// The guard before the model run: featurizing and the model cost about this much per agent
/// lately; if they cannot end before the deadline, they are not started.
#[derive(Debug, Clone)]
pub struct ModelGate {
    /// Featurizing, per agent.
    pub featurize: StageCost,
    /// The model run, per agent.
    pub model: StageCost,
    skipped_in_a_row: u64,
}

impl ModelGate {
    /// A gate with the given priors, µs per agent.
    pub fn new(featurize_prior_us: f64, model_prior_us: f64) -> Self {
        Self {
            featurize: StageCost::new(featurize_prior_us),
            model: StageCost::new(model_prior_us),
            skipped_in_a_row: 0,
        }
    }

    /// Whether to featurize and run the model for `agents` agents with `time_left` before the
    /// deadline.
    pub fn decide(&mut self, agents: usize, time_left: Duration) -> Gate {
        let predicted = self.featurize.predict(agents) + self.model.predict(agents);
        if predicted < time_left {
            self.skipped_in_a_row = 0;
            return Gate::Run;
        }
        self.skipped_in_a_row += 1;
        if self.skipped_in_a_row.is_multiple_of(PROBE_EVERY) {
            Gate::Probe
        } else {
            Gate::Skip
        }
    }

    /// Counts a featurizing of `rows` agents that took `us` µs.
    pub fn featurized(&mut self, us: f64, rows: usize) {
        self.featurize.observe(us, rows);
    }

    /// Counts the model run that `gate` let start, for `rows` agents (`featurize_us`: its
    /// featurizing). A probe that ended in time tells what both cost now: the estimates start
    /// over from it.
    pub fn ran(&mut self, gate: Gate, end: RunEnd, featurize_us: f64, rows: usize) {
        match end {
            RunEnd::Done(us) if gate == Gate::Probe => {
                self.model.restart_from(us, rows);
                self.featurize.restart_from(featurize_us, rows);
            }
            RunEnd::Done(us) | RunEnd::Late(us) => self.model.observe(us, rows),
        }
    }
}

/// A run's cost per agent, µs, if the run counts.
fn per_agent(total_us: f64, agents: usize) -> Option<f64> {
    (agents >= MIN_AGENTS && total_us.is_finite() && total_us >= 0.0)
        .then(|| total_us / agents as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steady(us_per_agent: f64, runs: usize) -> StageCost {
        let mut c = StageCost::new(15.0);
        for _ in 0..runs {
            c.observe(us_per_agent * 300.0, 300);
        }
        c
    }

    #[test]
    fn starts_at_the_prior() {
        let c = StageCost::new(15.0);
        assert_eq!(c.per_agent_us(), 15.0);
        assert_eq!(c.predict(200), Duration::from_micros(3000));
    }

    #[test]
    fn follows_steady_runs() {
        let c = steady(20.0, WINDOW / 2 + 1);
        assert!((c.per_agent_us() - 20.0).abs() < 1e-9);
    }

    #[test]
    fn a_stall_inside_one_run_does_not_move_the_estimate() {
        let mut c = steady(20.0, WINDOW);
        // The process stopped for 1.5 s during one run of 300 agents.
        c.observe(1.5e6 + 20.0 * 300.0, 300);
        assert!((c.per_agent_us() - 20.0).abs() < 1e-9);
        // Nor do a few of them in a row.
        for _ in 0..WINDOW / 2 - 1 {
            c.observe(1.5e6, 300);
        }
        assert!((c.per_agent_us() - 20.0).abs() < 1e-9);
    }

    #[test]
    fn a_machine_that_got_slower_is_followed_within_half_the_window() {
        let mut c = steady(20.0, WINDOW);
        for _ in 0..WINDOW / 2 + 1 {
            c.observe(60.0 * 300.0, 300);
        }
        assert!((c.per_agent_us() - 60.0).abs() < 1e-9);
    }

    #[test]
    fn small_and_broken_runs_are_not_counted() {
        let mut c = steady(20.0, WINDOW);
        c.observe(1e6, MIN_AGENTS - 1);
        c.observe(f64::NAN, 300);
        c.observe(f64::INFINITY, 300);
        c.observe(-5.0, 300);
        assert!((c.per_agent_us() - 20.0).abs() < 1e-9);
    }

    /// Steps of 300 agents with 30 ms before the deadline, the model taking `model_us` µs per
    /// agent: how many of them ran the model.
    fn served(gate: &mut ModelGate, steps: usize, model_us: f64) -> usize {
        let mut ran = 0;
        for _ in 0..steps {
            let g = gate.decide(300, Duration::from_millis(30));
            if g != Gate::Skip {
                ran += 1;
                gate.featurized(3.0 * 300.0, 300);
                gate.ran(g, RunEnd::Done(model_us * 300.0), 3.0 * 300.0, 300);
            }
        }
        ran
    }

    #[test]
    fn the_model_serves_every_step_right_after_a_stall() {
        let mut gate = ModelGate::new(3.0, 15.0);
        assert_eq!(served(&mut gate, 20, 25.0), 20);
        // hilod stopped for 1.5 s inside a model run: late, its wall time the stall.
        assert_eq!(gate.decide(300, Duration::from_millis(30)), Gate::Run);
        gate.featurized(900.0, 300);
        gate.ran(Gate::Run, RunEnd::Late(1.5e6), 900.0, 300);
        // And inside the next featurizing.
        assert_eq!(gate.decide(300, Duration::from_millis(30)), Gate::Run);
        gate.featurized(1.5e6, 300);
        gate.ran(Gate::Run, RunEnd::Done(25.0 * 300.0), 1.5e6, 300);
        assert_eq!(
            served(&mut gate, 10, 25.0),
            10,
            "every one of the next 10 steps"
        );
    }

    #[test]
    fn a_model_too_slow_for_the_budget_is_skipped_and_probed() {
        let mut gate = ModelGate::new(3.0, 15.0);
        // 200 µs per agent: 60 ms for 300 agents, beyond the 30 ms left.
        let ran = served(&mut gate, 500, 200.0);
        // The runs until the median turns, then one probe every PROBE_EVERY skips.
        let turn = WINDOW / 2 + 1;
        assert_eq!(ran, turn + (500 - turn) / PROBE_EVERY as usize);
    }

    #[test]
    fn a_probe_that_fits_brings_the_model_back_at_once() {
        let mut gate = ModelGate::new(3.0, 15.0);
        served(&mut gate, 200, 200.0);
        // The machine got faster: the next probe fits, and every step after it runs.
        let mut probes = 0;
        while gate.decide(300, Duration::from_millis(30)) != Gate::Probe {
            probes += 1;
            assert!(probes <= PROBE_EVERY, "a probe within PROBE_EVERY steps");
        }
        gate.featurized(900.0, 300);
        gate.ran(Gate::Probe, RunEnd::Done(20.0 * 300.0), 900.0, 300);
        assert_eq!(served(&mut gate, 10, 20.0), 10);
    }

    #[test]
    fn a_run_that_fits_again_restarts_the_estimate() {
        let mut c = steady(500.0, WINDOW);
        c.restart_from(20.0 * 300.0, 300);
        assert!((c.per_agent_us() - 20.0).abs() < 1e-9);
    }
}
