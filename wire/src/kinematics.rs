//! The kinematic bicycle model that turns a control (acceleration, steering) into the next pose.
//!
//! It is part of the contract: the bridge applies controls with it, the daemon's expert and
//! shifted plans assume it, and training targets are inverted through it. The reference point is
//! the front bumper centre (SUMO's vehicle position), and the model is the front-axle form:
//! `ẋ = v·cos(θ+δ)`, `ẏ = v·sin(θ+δ)`, `θ̇ = v·sin(δ)/L`, `v̇ = a`.

/// Limits applied to every control before integration.
pub const MAX_ACCEL: f32 = 4.0;
/// Strongest braking, m/s² (negative).
pub const MIN_ACCEL: f32 = -9.0;
/// Largest front-wheel angle, rad.
pub const MAX_STEER: f32 = 0.6;

/// A vehicle pose and speed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// x of the front bumper centre, m.
    pub x: f32,
    /// y of the front bumper centre, m.
    pub y: f32,
    /// Heading, rad counter-clockwise from +x.
    pub heading: f32,
    /// Speed, m/s (never negative: vehicles do not reverse).
    pub speed: f32,
}

/// Wheelbase used for a vehicle of `length` metres.
pub fn wheelbase(length: f32) -> f32 {
    (0.6 * length).max(1.0)
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let mut a = a % core::f32::consts::TAU;
    if a > core::f32::consts::PI {
        a -= core::f32::consts::TAU;
    } else if a <= -core::f32::consts::PI {
        a += core::f32::consts::TAU;
    }
    a
}

/// Clamps a control to the physical limits.
pub fn clamp_control(accel: f32, steer: f32) -> (f32, f32) {
    (
        accel.clamp(MIN_ACCEL, MAX_ACCEL),
        steer.clamp(-MAX_STEER, MAX_STEER),
    )
}

/// Advances `pose` by `dt` seconds under (`accel`, `steer`) for a vehicle with `wheelbase`.
///
/// Speed is integrated first and clipped at zero (a braking vehicle stops, it does not reverse);
/// the pose then moves with the mean speed of the interval.
pub fn step(pose: Pose, accel: f32, steer: f32, wheelbase: f32, dt: f32) -> Pose {
    let (accel, steer) = clamp_control(accel, steer);
    let v1 = (pose.speed + accel * dt).max(0.0);
    let v_mean = 0.5 * (pose.speed + v1);
    let heading_mid = pose.heading + 0.5 * v_mean * steer.sin() / wheelbase * dt;
    let dir = heading_mid + steer;
    Pose {
        x: pose.x + v_mean * dir.cos() * dt,
        y: pose.y + v_mean * dir.sin() * dt,
        heading: wrap_angle(pose.heading + v_mean * steer.sin() / wheelbase * dt),
        speed: v1,
    }
}

/// The control that takes `from` to `to` in one step of `dt` (inverse of [`step`]).
///
/// Acceleration comes from the speed change; steering from the heading change at the mean speed.
/// Near standstill steering is unobservable and returned as zero.
pub fn inverse(from: Pose, to: Pose, wheelbase: f32, dt: f32) -> (f32, f32) {
    let accel = (to.speed - from.speed) / dt;
    let v_mean = 0.5 * (from.speed + to.speed);
    if v_mean < 0.1 {
        return clamp_control(accel, 0.0);
    }
    let dh = wrap_angle(to.heading - from.heading);
    let s = (dh * wheelbase / (v_mean * dt)).clamp(-1.0, 1.0);
    clamp_control(accel, s.asin())
}

/// The control that takes `from` as close as the model allows to the position (`x`, `y`) in one
/// step of `dt`: speed from the distance (the pose moves with the interval's mean speed), steering
/// so that the direction of motion points at the target.
///
/// Run in closed loop from the integrated pose (not the logged one), it yields controls whose
/// rollout follows a logged trajectory, lane changes and all: training targets use it, since
/// [`inverse`] from logged pose to logged pose drifts when the log is not a bicycle-model path.
pub fn track(from: Pose, x: f32, y: f32, wheelbase: f32, dt: f32) -> (f32, f32) {
    let (dx, dy) = (x - from.x, y - from.y);
    let ahead = dx * from.heading.cos() + dy * from.heading.sin();
    let dist = (dx * dx + dy * dy).sqrt();
    if ahead < 0.02 && dist < 0.3 {
        // Reached or just passed (vehicles do not reverse): stop here, wheels straight. A target
        // farther off to the side (a turn tighter than the model can drive) is still steered at.
        return clamp_control(-from.speed / dt, 0.0);
    }
    let v1 = (2.0 * dist / dt - from.speed).max(0.0);
    let (accel, _) = clamp_control((v1 - from.speed) / dt, 0.0);
    let v1 = (from.speed + accel * dt).max(0.0);
    let v_mean = 0.5 * (from.speed + v1);
    if dist < 1e-3 || v_mean < 0.05 {
        return (accel, 0.0);
    }
    let dir = dy.atan2(dx);
    // dir = heading + ½·v̄·sin(δ)/L·dt + δ: a few fixed-point steps (the middle term is small).
    let mut steer = wrap_angle(dir - from.heading).clamp(-MAX_STEER, MAX_STEER);
    for _ in 0..4 {
        let turn = 0.5 * v_mean * steer.sin() / wheelbase * dt;
        steer = wrap_angle(dir - from.heading - turn).clamp(-MAX_STEER, MAX_STEER);
    }
    (accel, steer)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracking_reaches_the_target_position_including_a_sideways_jump() {
        let mut p = Pose {
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            speed: 10.0,
        };
        // A logged path that moves 3.2 m to the left over 2 s (a lane change) at 10 m/s.
        for k in 1..=20 {
            let t = k as f32 * 0.1;
            let (tx, ty) = (10.0 * t, 1.6 * t);
            let (a, d) = track(p, tx, ty, 2.7, 0.1);
            p = step(p, a, d, 2.7, 0.1);
            assert!(
                ((p.x - tx).powi(2) + (p.y - ty).powi(2)).sqrt() < 1e-3,
                "step {k}: {p:?} vs ({tx}, {ty})"
            );
        }
        // Standing still stays still.
        let q = Pose { speed: 0.0, ..p };
        let (a, d) = track(q, q.x, q.y, 2.7, 0.1);
        assert_eq!((a, d), (0.0, 0.0));
        // A target already passed (SUMO's speed says moving, its position does not): stop, no steering.
        let r = Pose { speed: 0.4, ..p };
        let (a, d) = track(r, r.x - 0.01 * r.heading.cos(), r.y, 2.7, 0.1);
        assert!((a + 4.0).abs() < 1e-4 && d == 0.0, "{a} {d}");
    }

    #[test]
    fn straight_acceleration_moves_along_the_heading() {
        let p = Pose {
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            speed: 10.0,
        };
        let q = step(p, 2.0, 0.0, 2.7, 0.1);
        assert!((q.speed - 10.2).abs() < 1e-5);
        assert!((q.x - 1.01).abs() < 1e-5);
        assert_eq!(q.y, 0.0);
    }

    #[test]
    fn braking_stops_and_never_reverses() {
        let p = Pose {
            x: 0.0,
            y: 0.0,
            heading: 1.0,
            speed: 0.3,
        };
        let q = step(p, -9.0, 0.0, 2.7, 0.1);
        assert_eq!(q.speed, 0.0);
        assert!(q.x >= 0.0 && q.y >= 0.0);
    }

    #[test]
    fn left_steer_turns_left() {
        let p = Pose {
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            speed: 8.0,
        };
        let q = step(p, 0.0, 0.2, 2.7, 0.1);
        assert!(q.heading > 0.0 && q.y > 0.0);
    }

    #[test]
    fn inverse_recovers_the_control() {
        let p = Pose {
            x: 3.0,
            y: -1.0,
            heading: 0.4,
            speed: 7.0,
        };
        for &(a, d) in &[(1.5f32, 0.1f32), (-3.0, -0.25), (0.0, 0.0)] {
            let q = step(p, a, d, 2.9, 0.1);
            let (a2, d2) = inverse(p, q, 2.9, 0.1);
            assert!((a - a2).abs() < 1e-3, "accel {a} vs {a2}");
            assert!((d - d2).abs() < 1e-3, "steer {d} vs {d2}");
        }
    }

    #[test]
    fn angles_wrap_into_the_half_open_interval() {
        assert!((wrap_angle(3.0 * core::f32::consts::PI) - core::f32::consts::PI).abs() < 1e-5);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-6);
    }
}
