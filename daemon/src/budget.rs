//! The deadlines of one batch, from the arrival of its first request. With `budget` B and guard
//! margin M (`--guard-margin-ms`):
//!
//! - the **responses** go out by B − M/[`RESPOND_SHARE`]: taking the model's output stops there;
//! - the **model** must have answered by B − M: featurizing and the run stop there, and a run
//!   predicted not to end by then is not started ([`crate::cost::ModelGate`]);
//! - the **planner** stops assessing situations a reserve before the model's deadline: one more
//!   margin and [`POST_RESERVE_FACTOR`] times what the rest of the planner (commands, every
//!   agent's control) took for this many agents lately, so that even a scene too large for the
//!   budget is answered in time (the agents not reached brake: the last rung of the ladder).

use std::time::{Duration, Instant};

/// The responses are due this share of the margin before the end of the budget (1/4).
pub const RESPOND_SHARE: u32 = 4;
/// The planner's reserve counts the rest of the planner's predicted time this many times.
pub const POST_RESERVE_FACTOR: f64 = 1.5;

/// When each stage of a batch must be done.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Deadlines {
    /// Situation assessment stops here.
    pub planner_cutoff: Instant,
    /// The model's run (featurizing included) must have ended here.
    pub model: Instant,
    /// The responses go out by here.
    pub respond_by: Instant,
}

impl Deadlines {
    /// The deadlines of a batch whose first request arrived at `first_arrival`, served with
    /// `budget` and `margin`, whose planner stages after the assessment are predicted to take
    /// `post_planner`.
    pub fn of_batch(
        first_arrival: Instant,
        budget: Duration,
        margin: Duration,
        post_planner: Duration,
    ) -> Self {
        let model = first_arrival + budget.saturating_sub(margin);
        let respond_by = first_arrival + budget.saturating_sub(margin / RESPOND_SHARE);
        let reserve = margin + post_planner.mul_f64(POST_RESERVE_FACTOR);
        let planner_cutoff = model
            .checked_sub(reserve)
            .unwrap_or(first_arrival)
            .max(first_arrival);
        Self {
            planner_cutoff,
            model,
            respond_by,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn the_stages_end_in_order_within_the_budget() {
        let t0 = Instant::now();
        let d = Deadlines::of_batch(t0, 40 * MS, 8 * MS, 4 * MS);
        assert_eq!(d.model, t0 + 32 * MS);
        assert_eq!(d.respond_by, t0 + 38 * MS);
        // one margin and 1.5 times the rest of the planner before the model's deadline
        assert_eq!(d.planner_cutoff, t0 + 18 * MS);
        assert!(d.planner_cutoff <= d.model && d.model <= d.respond_by);
        assert!(d.respond_by <= t0 + 40 * MS);
    }

    #[test]
    fn a_reserve_larger_than_the_budget_stops_the_planner_at_once() {
        let t0 = Instant::now();
        let d = Deadlines::of_batch(t0, 40 * MS, 8 * MS, 100 * MS);
        assert_eq!(d.planner_cutoff, t0);
        assert_eq!(d.model, t0 + 32 * MS);
    }

    #[test]
    fn a_margin_larger_than_the_budget_leaves_no_time_not_a_panic() {
        let t0 = Instant::now();
        let d = Deadlines::of_batch(t0, 5 * MS, 8 * MS, Duration::ZERO);
        assert_eq!(
            (d.planner_cutoff, d.model, d.respond_by),
            (t0, t0, t0 + 3 * MS)
        );
    }
}
