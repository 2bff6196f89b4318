//! The fallback ladder, rung by rung, for one agent: the model's rollout (its first step applied,
//! capped by the safety shield), else the previous rollout shifted by the steps since it was
//! made, else the rule-based expert; an agent the planner had no time to assess brakes
//! ([`UNASSESSED_BRAKE`]) whatever the rung. The server picks the rung; what each rung gives is
//! here, with the count of a response's sources.

use crate::scene::session::Plan;
use crate::schema::T_F;
use crate::stats::Tally;
use hilo_wire::kinematics::clamp_control;
use hilo_wire::types::{AgentControl, ErrorCode, Source};

/// The acceleration an agent the planner did not assess brakes with at least, m/s².
pub const UNASSESSED_BRAKE: f32 = -2.0;

/// How far above the shield's cap the model's acceleration may be and still be applied, m/s².
/// The cap returns the agent to its safe speed within one control step, so this leaves it at most
/// `SHIELD_TOLERANCE · dt` above that speed after any step, never more: a vehicle standing at its
/// line that asks for a few hundredths of a m/s² is not corrected, one that drives on is.
pub const SHIELD_TOLERANCE: f32 = 0.05;

/// The expert's acceleration, for an agent assessed or not.
pub fn expert_accel(accel: f32, assessed: bool) -> f32 {
    if assessed {
        accel
    } else {
        accel.min(UNASSESSED_BRAKE)
    }
}

/// The first rung: a model rollout (accel, steer per step, `T_F` steps) as the control of this
/// step and the plan kept for the shifted rung. `None` when any value is not finite (the agent
/// keeps the expert's control). `shield_cap` is the safety shield's acceleration limit, if any.
pub fn model_rung(
    rollout: &[f32],
    shield_cap: impl FnOnce() -> Option<f32>,
) -> Option<(f32, f32, Source, [[f32; 2]; T_F])> {
    if rollout.len() != 2 * T_F || rollout.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let mut controls = [[0.0f32; 2]; T_F];
    for (t, c) in controls.iter_mut().enumerate() {
        *c = [rollout[2 * t], rollout[2 * t + 1]];
    }
    let (accel, steer) = clamp_control(controls[0][0], controls[0][1]);
    Some(match shield_cap() {
        Some(cap) if accel > cap + SHIELD_TOLERANCE => (cap, steer, Source::Shielded, controls),
        _ => (accel, steer, Source::Model, controls),
    })
}

/// The second rung: the step of `plan` that is due at `step` (1 to `T_F − 1` steps after it
/// was made), as (accel, steer).
pub fn shifted(plan: &Plan, step: u64) -> Option<[f32; 2]> {
    let age = step.saturating_sub(plan.step) as usize;
    (1..T_F).contains(&age).then(|| plan.controls[age])
}

/// The count of a response's controls by source, and of its agents with an error.
pub fn tally<'a>(controls: impl IntoIterator<Item = (&'a AgentControl, bool, ErrorCode)>) -> Tally {
    let mut t = Tally::default();
    for (c, controlled, error) in controls {
        if error != ErrorCode::None {
            t.errors += 1;
        } else if controlled {
            match Source::from_u32(c.source) {
                Some(Source::Model) => t.model += 1,
                Some(Source::Shielded) => {
                    t.model += 1;
                    t.shielded += 1;
                }
                Some(Source::Shifted) => t.shifted += 1,
                Some(Source::Expert) => t.expert += 1,
                _ => {}
            }
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(accel: f32) -> Vec<f32> {
        (0..T_F)
            .flat_map(|t| [accel + t as f32 * 0.01, 0.0])
            .collect()
    }

    #[test]
    fn the_model_s_first_step_is_applied_and_the_rest_kept() {
        let (a, s, src, plan) = model_rung(&rollout(1.0), || None).unwrap();
        assert_eq!((a, s, src), (1.0, 0.0, Source::Model));
        assert!((plan[T_F - 1][0] - (1.0 + (T_F - 1) as f32 * 0.01)).abs() < 1e-6);
    }

    #[test]
    fn the_shield_caps_only_what_is_above_its_limit() {
        let (a, _, src, _) = model_rung(&rollout(1.5), || Some(0.5)).unwrap();
        assert_eq!((a, src), (0.5, Source::Shielded));
        let (a, _, src, _) = model_rung(&rollout(-1.0), || Some(0.5)).unwrap();
        assert_eq!((a, src), (-1.0, Source::Model));
    }

    #[test]
    fn the_shield_lets_through_what_is_within_its_tolerance_and_no_more() {
        // Creeping at a line (cap −0.1): up to the tolerance above the cap is applied, no more.
        let cap = -0.1;
        let (a, _, src, _) = model_rung(&rollout(cap + SHIELD_TOLERANCE), || Some(cap)).unwrap();
        assert_eq!((a, src), (cap + SHIELD_TOLERANCE, Source::Model));
        let (a, _, src, _) =
            model_rung(&rollout(cap + 2.0 * SHIELD_TOLERANCE), || Some(cap)).unwrap();
        assert_eq!((a, src), (cap, Source::Shielded));
        // Step after step at the most it lets through, the speed stays within `TOLERANCE · dt` of
        // the safe speed: the excess does not add up.
        let (dt, safe) = (0.1f32, 0.0f32);
        let mut v = 0.3f32;
        for _ in 0..100 {
            let cap = (safe - v) / dt;
            let (a, _, _, _) = model_rung(&rollout(cap + SHIELD_TOLERANCE), || Some(cap)).unwrap();
            v = (v + a * dt).max(0.0);
            assert!(v <= safe + SHIELD_TOLERANCE * dt + 1e-6, "{v}");
        }
    }

    #[test]
    fn a_rollout_with_a_nan_or_the_wrong_length_is_not_used() {
        let mut r = rollout(1.0);
        r[7] = f32::NAN;
        assert!(model_rung(&r, || None).is_none());
        assert!(model_rung(&r[..4], || None).is_none());
    }

    #[test]
    fn out_of_range_controls_are_clamped_to_the_vehicle_s_limits() {
        let (a, _, _, _) = model_rung(&rollout(1e6), || None).unwrap();
        assert!(a < 1e6 && a > 0.0);
    }

    #[test]
    fn a_shifted_plan_serves_only_the_steps_it_covers() {
        let mut controls = [[0.0; 2]; T_F];
        for (t, c) in controls.iter_mut().enumerate() {
            c[0] = t as f32;
        }
        let plan = Plan {
            step: 100,
            controls,
        };
        assert_eq!(shifted(&plan, 100), None); // made this step: the model answered
        assert_eq!(shifted(&plan, 103), Some([3.0, 0.0]));
        assert_eq!(
            shifted(&plan, 100 + T_F as u64 - 1).unwrap()[0],
            (T_F - 1) as f32
        );
        assert_eq!(shifted(&plan, 100 + T_F as u64), None); // too old
        assert_eq!(shifted(&plan, 50), None); // from the future (a new session)
    }

    #[test]
    fn an_unassessed_agent_brakes_whatever_the_expert_says() {
        assert_eq!(expert_accel(1.0, true), 1.0);
        assert_eq!(expert_accel(1.0, false), UNASSESSED_BRAKE);
        assert_eq!(expert_accel(-4.0, false), -4.0);
    }

    #[test]
    fn responses_count_their_sources() {
        let c = |s: Source| AgentControl {
            source: s as u32,
            ..AgentControl::default()
        };
        let rows = [
            (c(Source::Model), true, ErrorCode::None),
            (c(Source::Shielded), true, ErrorCode::None),
            (c(Source::Shifted), true, ErrorCode::None),
            (c(Source::Expert), true, ErrorCode::None),
            (c(Source::Expert), false, ErrorCode::None), // context: not counted
            (c(Source::Model), true, ErrorCode::UnknownLane),
        ];
        let t = tally(rows.iter().map(|(c, k, e)| (c, *k, *e)));
        assert_eq!(
            (t.model, t.shielded, t.shifted, t.expert, t.errors),
            (2, 1, 1, 1, 1)
        );
    }
}
