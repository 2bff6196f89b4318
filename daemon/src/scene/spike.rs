//! Spikes at sharp corners: SUMO's junction geometry can let a lane run on past the point where
//! its only connection turns off, so that the internal lane after it begins by running back (a
//! lane ending in a tip that its successor leaves at 170°, for a corner of 90°). A vehicle that
//! follows such a centreline drives into the tip, turns late and swings wide, into the oncoming
//! lane. The tip is cut off: the lane ends where the successor has come back to, and the
//! successor starts there. The cuts are reported so that the daemon can say what it changed.

use super::map::Lane;
use super::repair::SAME_POINT_M;
use nalgebra::Vector2;
use std::fmt;

/// A successor whose first segment turns back by more than this from the lane's last one starts a
/// spike (cosine of 120°).
const SPIKE_COS: f32 = -0.5;

/// Deepest spike cut, m: anything longer is a road, not a drawing artefact.
const MAX_DEPTH_M: f32 = 3.0;

/// Least of the lane's last segment left after a cut, m.
const MIN_KEPT_M: f32 = 0.5;

/// A corner whose turn, once the spike is gone, is sharper than this is a U-turn: kept as it is
/// (cosine of 135°).
const UTURN_COS: f32 = -core::f32::consts::FRAC_1_SQRT_2;

/// One tip cut off.
#[derive(Debug, Clone, PartialEq)]
pub struct SpikeCut {
    /// The lane whose end was cut back.
    pub lane: String,
    /// Its successor, which now starts where the lane ends.
    pub next: String,
    /// How far the lane's end moved back, m.
    pub depth: f32,
}

impl fmt::Display for SpikeCut {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "lane {} ends in a spike that {} leaves backwards: its end cut back by {:.2} m",
            self.lane, self.next, self.depth
        )
    }
}

/// Cuts every spike off `lanes` (every lane with at least two points): a lane with one successor,
/// that successor's only predecessor, whose shape starts at the lane's end by turning back.
pub fn cut_spikes(lanes: &mut [Lane]) -> Vec<SpikeCut> {
    let mut preds = vec![0usize; lanes.len()];
    for lane in lanes.iter() {
        for l in &lane.succ {
            if let Some(p) = preds.get_mut(l.lane as usize) {
                *p += 1;
            }
        }
    }
    let mut cuts = Vec::new();
    for a in 0..lanes.len() {
        let [link] = lanes[a].succ.as_slice() else {
            continue;
        };
        let b = link.lane as usize;
        if b == a || preds[b] != 1 {
            continue;
        }
        // The way the corner leads on: the start of what follows it, else its own last segment.
        let after = match lanes[b].succ.as_slice() {
            [next] => lanes[next.lane as usize].pts.as_slice(),
            _ => &[],
        };
        let leave = direction(after.first(), after.get(1))
            .or_else(|| direction(lanes[b].pts.iter().rev().nth(1), lanes[b].pts.last()));
        let Some((corner, start)) = leave.and_then(|d| spike(&lanes[a].pts, &lanes[b].pts, d))
        else {
            continue;
        };
        let depth = (lanes[a].pts[lanes[a].pts.len() - 1] - corner).norm();
        *lanes[a].pts.last_mut().expect("checked by spike") = corner;
        let mut pts = vec![corner];
        pts.extend(
            lanes[b].pts[start..]
                .iter()
                .copied()
                .filter(|p| (p - corner).norm() > SAME_POINT_M),
        );
        lanes[b].pts = pts;
        cuts.push(SpikeCut {
            lane: lanes[a].name.clone(),
            next: lanes[b].name.clone(),
            depth,
        });
    }
    cuts
}

/// Unit direction from `p` to `q`, if both are there and distinct.
fn direction(p: Option<&Vector2<f32>>, q: Option<&Vector2<f32>>) -> Option<Vector2<f32>> {
    let d = q? - p?;
    (d.norm() > SAME_POINT_M).then(|| d.normalize())
}

/// Where the corner of lane `a` into its successor `b` really is, and the first point of `b` to
/// keep after it, if `b` starts with a spike; `leave` is the direction the corner leads on in.
fn spike(
    a: &[Vector2<f32>],
    b: &[Vector2<f32>],
    leave: Vector2<f32>,
) -> Option<(Vector2<f32>, usize)> {
    let (&tip, &before) = (a.last()?, a.get(a.len().checked_sub(2)?)?);
    let u = direction(Some(&before), Some(&tip))?;
    let first = direction(b.first(), b.get(1))?;
    if (b[0] - tip).norm() > 0.05 || u.dot(&first) >= SPIKE_COS || u.dot(&leave) < UTURN_COS {
        return None;
    }
    // The deepest point of `b` behind the tip, along the lane's last direction.
    let (k, depth) = b
        .iter()
        .enumerate()
        .map(|(i, p)| (i, -(p - tip).dot(&u)))
        .max_by(|x, y| x.1.total_cmp(&y.1))?;
    let keep = (tip - before).norm() - depth;
    let corner = tip - u * depth;
    // What is left of `b` must still be a segment.
    let rest = b[k..].iter().any(|p| (p - corner).norm() > SAME_POINT_M);
    (depth > SAME_POINT_M && depth <= MAX_DEPTH_M && keep >= MIN_KEPT_M && rest)
        .then_some((corner, k))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::map::Link;
    use hilo_wire::types::NONE_U32;

    fn lane(name: &str, pts: &[(f32, f32)], succ: &[u32]) -> Lane {
        Lane {
            name: name.to_string(),
            pts: pts.iter().map(|&(x, y)| Vector2::new(x, y)).collect(),
            cum: Vec::new(),
            speed_limit: 10.0,
            width: 3.2,
            internal: false,
            succ: succ
                .iter()
                .map(|&l| Link {
                    lane: l,
                    slot: NONE_U32,
                    priority: true,
                })
                .collect(),
            foes: Vec::new(),
            left: None,
            right: None,
            wait_into: None,
            wait_at: 0.0,
        }
    }

    /// A lane north to (0, 20) whose successor runs back 1.5 m and then off east: the corner of
    /// SUMO's drawing, as in a real network's hairpin.
    fn hairpin() -> Vec<Lane> {
        vec![
            lane("in", &[(0.0, 0.0), (0.0, 20.0)], &[1]),
            lane(
                "corner",
                &[(0.0, 20.0), (0.2, 19.4), (0.6, 18.9), (1.8, 18.5)],
                &[2],
            ),
            lane("out", &[(1.8, 18.5), (30.0, 18.5)], &[]),
        ]
    }

    #[test]
    fn a_tip_that_the_successor_leaves_backwards_is_cut_off() {
        let mut lanes = hairpin();
        let cuts = cut_spikes(&mut lanes);
        assert_eq!(cuts.len(), 1);
        assert_eq!(
            (cuts[0].lane.as_str(), cuts[0].next.as_str()),
            ("in", "corner")
        );
        assert!((cuts[0].depth - 1.5).abs() < 1e-4, "{}", cuts[0].depth);
        let corner = Vector2::new(0.0, 18.5);
        assert!((lanes[0].pts[1] - corner).norm() < 1e-4);
        assert_eq!(lanes[1].pts.len(), 2, "{:?}", lanes[1].pts);
        assert!((lanes[1].pts[0] - corner).norm() < 1e-4);
        assert!((lanes[1].pts[1] - Vector2::new(1.8, 18.5)).norm() < 1e-4);
        // The lane it leads to is untouched.
        assert_eq!(lanes[2].pts, hairpin()[2].pts);
    }

    #[test]
    fn a_plain_corner_and_a_lane_with_several_successors_are_kept() {
        let mut lanes = vec![
            lane("in", &[(0.0, 0.0), (0.0, 20.0)], &[1]),
            lane("right", &[(0.0, 20.0), (1.0, 21.0), (3.0, 21.5)], &[]),
        ];
        let before = lanes.clone();
        assert!(cut_spikes(&mut lanes).is_empty());
        assert_eq!(lanes[0].pts, before[0].pts);
        assert_eq!(lanes[1].pts, before[1].pts);

        let mut forked = hairpin();
        forked[0].succ.push(Link {
            lane: 2,
            slot: NONE_U32,
            priority: true,
        });
        assert!(cut_spikes(&mut forked).is_empty());
        assert_eq!(forked[0].pts, hairpin()[0].pts);
    }

    #[test]
    fn a_u_turn_is_not_a_spike() {
        // Back along the lane on the other side of the road: a turn of 180°, drawn tight.
        let mut lanes = vec![
            lane("in", &[(0.0, 0.0), (0.0, 20.0)], &[1]),
            lane(
                "uturn",
                &[(0.0, 20.0), (0.5, 19.0), (1.5, 18.8), (3.2, 18.0)],
                &[2],
            ),
            lane("back", &[(3.2, 18.0), (3.2, 0.0)], &[]),
        ];
        let before = lanes.clone();
        assert!(cut_spikes(&mut lanes).is_empty());
        assert_eq!(lanes[1].pts, before[1].pts);
    }

    #[test]
    fn a_spike_deeper_than_a_drawing_artefact_is_kept() {
        let mut lanes = vec![
            lane("in", &[(0.0, 0.0), (0.0, 20.0)], &[1]),
            lane("back", &[(0.0, 20.0), (0.5, 15.0), (2.0, 14.0)], &[]),
        ];
        assert!(cut_spikes(&mut lanes).is_empty());
    }
}
