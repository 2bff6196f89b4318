//! Vehicle footprints (oriented boxes), their overlap, and the time to collision of two
//! footprints moving at constant velocity.
//!
//! Both use the separating-axis theorem over the four edge normals of the two boxes. For boxes
//! that translate without turning (constant velocity), the set of times at which they overlap is
//! the intersection over those axes of the times at which their projections overlap, which is an
//! interval per axis: the first contact time is exact, not sampled.

use nalgebra::Vector2;

/// A vehicle's footprint: a rectangle around the body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    /// Centre, m.
    pub centre: Vector2<f32>,
    /// Unit vector along the heading.
    pub along: Vector2<f32>,
    /// Half the length, m.
    pub half_length: f32,
    /// Half the width, m.
    pub half_width: f32,
}

impl Footprint {
    /// The footprint of a vehicle whose front bumper centre is at (`x`, `y`), heading `heading`
    /// (rad, counter-clockwise from +x).
    pub fn from_front(x: f32, y: f32, heading: f32, length: f32, width: f32) -> Self {
        let along = Vector2::new(heading.cos(), heading.sin());
        Self {
            centre: Vector2::new(x, y) - along * (0.5 * length),
            along,
            half_length: 0.5 * length,
            half_width: 0.5 * width,
        }
    }

    /// The unit vector to the left of the heading.
    fn across(&self) -> Vector2<f32> {
        Vector2::new(-self.along.y, self.along.x)
    }

    /// Radius of the circle around the centre that holds the box.
    pub fn radius(&self) -> f32 {
        self.half_length.hypot(self.half_width)
    }

    /// Half the extent of the box's projection on `axis` (unit vector).
    fn half_extent(&self, axis: Vector2<f32>) -> f32 {
        self.half_length * self.along.dot(&axis).abs()
            + self.half_width * self.across().dot(&axis).abs()
    }

    /// Whether the two footprints overlap (touching counts).
    pub fn overlaps(&self, other: &Footprint) -> bool {
        time_to_collision(self, Vector2::zeros(), other, Vector2::zeros(), 0.0) == Some(0.0)
    }
}

/// The first time in `[0, horizon]` s at which `a` (moving at `va`) and `b` (moving at `vb`) touch,
/// or `None` if they do not within the horizon. `Some(0.0)` when they already overlap.
pub fn time_to_collision(
    a: &Footprint,
    va: Vector2<f32>,
    b: &Footprint,
    vb: Vector2<f32>,
    horizon: f32,
) -> Option<f32> {
    let rel_v = vb - va; // b's motion as seen from a
    let d = b.centre - a.centre;
    let (mut t_enter, mut t_exit) = (0.0f32, horizon);
    for axis in [a.along, a.across(), b.along, b.across()] {
        let reach = a.half_extent(axis) + b.half_extent(axis);
        let gap = d.dot(&axis); // projected centre distance at t = 0
        let speed = rel_v.dot(&axis);
        // overlap on this axis while |gap + speed·t| <= reach
        if speed.abs() < 1e-9 {
            if gap.abs() > reach {
                return None;
            }
            continue;
        }
        let t0 = (-reach - gap) / speed;
        let t1 = (reach - gap) / speed;
        let (lo, hi) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
        t_enter = t_enter.max(lo);
        t_exit = t_exit.min(hi);
        if t_enter > t_exit {
            return None;
        }
    }
    Some(t_enter)
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f32::consts::FRAC_PI_2;

    fn car(x: f32, y: f32, heading: f32) -> Footprint {
        Footprint::from_front(x, y, heading, 5.0, 2.0)
    }

    #[test]
    fn the_centre_lies_half_a_length_behind_the_front_bumper() {
        let f = car(10.0, 0.0, 0.0);
        assert!((f.centre - Vector2::new(7.5, 0.0)).norm() < 1e-6);
        let g = car(0.0, 10.0, FRAC_PI_2);
        assert!((g.centre - Vector2::new(0.0, 7.5)).norm() < 1e-5);
    }

    #[test]
    fn boxes_a_metre_apart_do_not_overlap_and_nose_to_tail_contact_does() {
        let lead = car(10.0, 0.0, 0.0); // occupies x in [5, 10]
        assert!(!lead.overlaps(&car(4.0, 0.0, 0.0))); // [-1, 4]
        assert!(lead.overlaps(&car(5.5, 0.0, 0.0))); // [0.5, 5.5]
        assert!(!lead.overlaps(&car(7.5, 2.5, 0.0))); // side by side, 0.5 m lateral gap
        assert!(lead.overlaps(&car(7.5, 1.5, 0.0)));
    }

    #[test]
    fn a_rotated_box_is_tested_on_its_own_axes() {
        // A box at 45° next to an axis-aligned one.
        let a = car(2.5, 0.0, 0.0); // centre (0, 0), x in [-2.5, 2.5], y in [-1, 1]
        let h = core::f32::consts::FRAC_PI_4;
        // b centred at (4.5, 3.0): the bounding boxes overlap, but b's own axis separates them
        let b = Footprint {
            centre: Vector2::new(4.5, 3.0),
            ..Footprint::from_front(0.0, 0.0, h, 5.0, 2.0)
        };
        assert!(!a.overlaps(&b));
        let c = Footprint {
            centre: Vector2::new(2.5, 1.5),
            ..b
        };
        assert!(a.overlaps(&c));
    }

    #[test]
    fn closing_in_from_behind_gives_gap_over_closing_speed() {
        let lead = car(20.0, 0.0, 0.0); // rear at 15
        let follow = car(10.0, 0.0, 0.0); // front at 10: gap 5 m
        let t = time_to_collision(
            &follow,
            Vector2::new(10.0, 0.0),
            &lead,
            Vector2::new(5.0, 0.0),
            1.5,
        );
        assert!((t.unwrap() - 1.0).abs() < 1e-5); // 5 m at 5 m/s
        // with a horizon shorter than the time to contact there is none
        assert_eq!(
            time_to_collision(
                &follow,
                Vector2::new(10.0, 0.0),
                &lead,
                Vector2::new(5.0, 0.0),
                0.9
            ),
            None
        );
        // the same speeds never meet
        assert_eq!(
            time_to_collision(
                &follow,
                Vector2::new(5.0, 0.0),
                &lead,
                Vector2::new(5.0, 0.0),
                10.0
            ),
            None
        );
    }

    #[test]
    fn crossing_paths_meet_only_if_they_are_there_at_the_same_time() {
        // a drives east towards the origin, b drives north towards the origin.
        let a = car(-10.0, 0.0, 0.0);
        let b = car(0.0, -10.0, FRAC_PI_2);
        let t = time_to_collision(
            &a,
            Vector2::new(10.0, 0.0),
            &b,
            Vector2::new(0.0, 10.0),
            3.0,
        )
        .unwrap();
        // a's front reaches b's side (x = -1) at 0.9 s, when b's front is at y = -1: first contact
        assert!((t - 0.9).abs() < 1e-4, "{t}");
        // b is 4 s later: a has long passed
        let b_late = car(0.0, -50.0, FRAC_PI_2);
        assert_eq!(
            time_to_collision(
                &a,
                Vector2::new(10.0, 0.0),
                &b_late,
                Vector2::new(0.0, 10.0),
                3.0
            ),
            None
        );
    }

    #[test]
    fn overlapping_boxes_have_zero_time_to_collision() {
        let a = car(0.0, 0.0, 0.0);
        let b = car(1.0, 0.5, 0.2);
        assert_eq!(
            time_to_collision(&a, Vector2::zeros(), &b, Vector2::new(3.0, 0.0), 1.5),
            Some(0.0)
        );
    }
}
