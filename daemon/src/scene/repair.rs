//! Degenerate lanes: a lane whose centreline has fewer than two distinct points (real networks
//! have them, e.g. a 0.1 m internal lane whose two shape points coincide) carries no direction,
//! yet vehicles drive on it. Rather than refuse the whole map, such a lane is kept as a straight
//! segment of its stated length, pointing toward its successor (else away from its predecessor),
//! and the repair is reported so that the daemon can say what it did.

use super::map::Lane;
use nalgebra::Vector2;
use std::fmt;

/// Points closer than this (m) are one point.
pub const SAME_POINT_M: f32 = 1e-3;

/// Shortest segment a repaired lane gets, m (a stated length of 0 still needs a direction).
const MIN_SEGMENT_M: f32 = 0.01;

/// What the direction of a repaired lane was taken from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Toward {
    /// The start of a successor lane.
    Successor,
    /// The end of a predecessor lane.
    Predecessor,
    /// Neither gave one: the lane points along +x.
    Nothing,
}

/// One lane kept as a segment.
#[derive(Debug, Clone, PartialEq)]
pub struct LaneRepair {
    /// Lane name.
    pub lane: String,
    /// Distinct centreline points it came with.
    pub points: usize,
    /// The segment's length, m.
    pub length: f32,
    /// Where its direction came from.
    pub toward: Toward,
    /// Name of the lane the direction came from (empty for [`Toward::Nothing`]).
    pub neighbour: String,
}

impl fmt::Display for LaneRepair {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "lane {} has {} distinct centreline point(s): kept as a straight {:.2} m segment",
            self.lane, self.points, self.length
        )?;
        match self.toward {
            Toward::Successor => write!(f, " toward its successor {}", self.neighbour),
            Toward::Predecessor => write!(f, " continuing its predecessor {}", self.neighbour),
            Toward::Nothing => write!(f, " along +x (it has no connected lane with a shape)"),
        }
    }
}

/// Gives every lane with fewer than two points a segment of `stated[i]` metres. A lane with no
/// point at all is anchored at its successor's start (else its predecessor's end); the lanes for
/// which even that fails are returned by index in the error.
pub fn repair_degenerate(lanes: &mut [Lane], stated: &[f32]) -> Result<Vec<LaneRepair>, usize> {
    let broken: Vec<usize> = (0..lanes.len())
        .filter(|&i| lanes[i].pts.len() < 2)
        .collect();
    if broken.is_empty() {
        return Ok(Vec::new());
    }
    let mut preds: Vec<Vec<usize>> = vec![Vec::new(); lanes.len()];
    for (i, lane) in lanes.iter().enumerate() {
        for l in &lane.succ {
            if let Some(p) = preds.get_mut(l.lane as usize) {
                p.push(i);
            }
        }
    }
    let mut repairs = Vec::with_capacity(broken.len());
    for i in broken {
        let succ_starts: Vec<(usize, Vector2<f32>)> = lanes[i]
            .succ
            .iter()
            .filter_map(|l| {
                let j = l.lane as usize;
                lanes.get(j)?.pts.first().map(|&p| (j, p))
            })
            .collect();
        let pred_ends: Vec<(usize, Vector2<f32>)> = preds[i]
            .iter()
            .filter_map(|&j| lanes[j].pts.last().map(|&p| (j, p)))
            .collect();
        let anchor = match lanes[i].pts.first() {
            Some(&p) => p,
            None => match succ_starts.first().or(pred_ends.first()) {
                Some(&(_, p)) => p,
                None => return Err(i),
            },
        };
        let far = |q: Vector2<f32>| (q - anchor).norm() > SAME_POINT_M;
        let (toward, from, dir) = if let Some(&(j, q)) = succ_starts.iter().find(|(_, q)| far(*q)) {
            (Toward::Successor, j, (q - anchor).normalize())
        } else if let Some(&(j, q)) = pred_ends.iter().find(|(_, q)| far(*q)) {
            (Toward::Predecessor, j, (anchor - q).normalize())
        } else if let Some((j, d)) = preds[i]
            .iter()
            .find_map(|&j| end_direction(&lanes[j]).map(|d| (j, d)))
        {
            (Toward::Predecessor, j, d)
        } else {
            (Toward::Nothing, usize::MAX, Vector2::new(1.0, 0.0))
        };
        let length = stated.get(i).copied().unwrap_or(0.0).max(MIN_SEGMENT_M);
        let neighbour = lanes.get(from).map_or_else(String::new, |l| l.name.clone());
        let lane = &mut lanes[i];
        repairs.push(LaneRepair {
            lane: lane.name.clone(),
            points: lane.pts.len(),
            length,
            toward,
            neighbour,
        });
        lane.pts = vec![anchor, anchor + dir * length];
    }
    Ok(repairs)
}

/// Direction of a lane's last segment, if it has one.
fn end_direction(lane: &Lane) -> Option<Vector2<f32>> {
    let n = lane.pts.len();
    (n >= 2)
        .then(|| lane.pts[n - 1] - lane.pts[n - 2])
        .filter(|d| d.norm() > SAME_POINT_M)
        .map(|d| d.normalize())
}
