//! A per-step spatial hash of a session's agents, for neighbour and leader search.

use super::session::Agent;
use hilo_wire::types::ErrorCode;
use nalgebra::Vector2;
use std::collections::HashMap;

const CELL: f32 = 25.0;

/// Agents of one step bucketed by grid cell. Buckets are cleared, not freed, between steps.
#[derive(Debug, Default)]
pub struct AgentGrid {
    cells: HashMap<(i32, i32), Vec<u32>>,
    pos: Vec<Vector2<f32>>,
}

fn cell_of(p: Vector2<f32>) -> (i32, i32) {
    ((p.x / CELL).floor() as i32, (p.y / CELL).floor() as i32)
}

impl AgentGrid {
    /// Rebuilds the grid from agent positions; `None` entries (refused agents) are left out.
    pub fn rebuild(&mut self, positions: impl Iterator<Item = Option<Vector2<f32>>>) {
        for v in self.cells.values_mut() {
            v.clear();
        }
        self.pos.clear();
        for (i, p) in positions.enumerate() {
            match p {
                Some(p) => {
                    self.cells.entry(cell_of(p)).or_default().push(i as u32);
                    self.pos.push(p);
                }
                None => self.pos.push(Vector2::new(f32::NAN, f32::NAN)),
            }
        }
    }

    /// Rebuilds the grid from a step's agents, leaving the refused ones out.
    pub fn rebuild_from(&mut self, agents: &[Agent]) {
        self.rebuild(
            agents
                .iter()
                .map(|a| (a.error == ErrorCode::None).then(|| Vector2::new(a.state.x, a.state.y))),
        );
    }

    /// Appends to `out` (distance, agent) of every agent other than `me` within `radius` of `p`.
    pub fn near(&self, p: Vector2<f32>, radius: f32, me: u32, out: &mut Vec<(f32, u32)>) {
        let (cx, cy) = cell_of(p);
        let r = (radius / CELL).ceil() as i32;
        for dx in -r..=r {
            for dy in -r..=r {
                if let Some(cell) = self
                    .cells
                    .get(&(cx.saturating_add(dx), cy.saturating_add(dy)))
                {
                    for &j in cell {
                        if j != me {
                            let d = (self.pos[j as usize] - p).norm();
                            if d <= radius {
                                out.push((d, j));
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_agents_within_the_radius_across_cells_but_not_itself() {
        let mut g = AgentGrid::default();
        let pts = [
            Vector2::new(0.0, 0.0),
            Vector2::new(24.0, 1.0),
            Vector2::new(26.0, 0.0),
            Vector2::new(90.0, 0.0),
        ];
        g.rebuild(pts.iter().map(|p| Some(*p)));
        let mut out = Vec::new();
        g.near(pts[0], 30.0, 0, &mut out);
        out.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert_eq!(out.iter().map(|x| x.1).collect::<Vec<_>>(), vec![1, 2]);
    }
}
