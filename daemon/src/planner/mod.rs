//! The high level: the ordering H over a session's controlled agents, its dependency levels, and
//! the command policy that picks each agent's command (manoeuvre + waypoints) level by level, each
//! level seeing the commands already chosen by the agents before it (Stackelberg order).

pub mod hindsight;
pub mod junction;
pub mod rollout;
pub mod rules;
pub mod situation;

use crate::scene::map::MapIndex;
use crate::scene::path::Path;
use crate::scene::session::Agent;
use crate::schema::W;
use hilo_wire::types::{ErrorCode, Maneuver};
use situation::Situation;

/// Most dependency levels; deeper chains join the last level (bounds the policy calls per step).
pub const MAX_LEVELS: usize = 8;

/// Distance within which a preceding agent is a dependency, m.
pub const DEPENDENCY_RADIUS: f32 = 25.0;

/// A high-level command.
#[derive(Debug, Clone, Copy)]
pub struct Command {
    /// Discrete manoeuvre.
    pub maneuver: Maneuver,
    /// Target speed, m/s.
    pub target_speed: f32,
    /// Path the waypoints follow (the target lane).
    pub path: Path,
    /// `W_ref`: waypoints in world coordinates, one per `W_DT` seconds.
    pub waypoints: [[f32; 2]; W],
    /// Whether a command was chosen (false for agents without one).
    pub valid: bool,
}

impl Command {
    /// An empty command (for agents not planned).
    pub fn none() -> Self {
        Self {
            maneuver: Maneuver::Keep,
            target_speed: 0.0,
            path: Path::on(0, 0.0),
            waypoints: [[0.0; 2]; W],
            valid: false,
        }
    }
}

/// What a policy sees when it chooses the commands of one level.
pub struct LevelContext<'a> {
    /// The session's map.
    pub map: &'a MapIndex,
    /// The session's agents this step.
    pub agents: &'a [Agent],
    /// Situations per agent (valid for planned agents).
    pub situations: &'a [Situation],
    /// Position of each agent in the order H (`u32::MAX` if not ordered).
    pub rank: &'a [u32],
}

/// Why a policy could not choose commands.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The policy's model failed.
    #[error("command policy failed: {0}")]
    Failed(String),
}

/// The seam between the planner and a command policy (rule-based now; the learned Stackelberg
/// policy later). `choose` is called once per dependency level with that level's agents; the
/// commands of earlier levels are already in `commands`.
pub trait CommandPolicy: Send {
    /// Identifier reported in responses.
    fn id(&self) -> &str;
    /// Writes `commands[i]` for each `i` in `level`.
    fn choose(
        &mut self,
        ctx: &LevelContext<'_>,
        level: &[u32],
        commands: &mut [Command],
    ) -> Result<(), PolicyError>;
}

/// Ordering and levels, with buffers kept across steps.
#[derive(Debug, Default)]
pub struct Planner {
    order: Vec<u32>,
    rank: Vec<u32>,
    level_of: Vec<u8>,
    levels: Vec<Vec<u32>>,
    near: Vec<(f32, u32)>,
}

impl Planner {
    /// Number of non-empty levels of the last plan.
    pub fn level_count(&self) -> usize {
        self.levels.iter().filter(|l| !l.is_empty()).count()
    }

    /// The order H of the last plan (agent indices).
    pub fn order(&self) -> &[u32] {
        &self.order
    }

    /// Orders the controlled agents, builds dependency levels and runs `policy` level by level.
    /// `commands` must have one entry per agent; unplanned agents get [`Command::none`].
    pub fn plan(
        &mut self,
        map: &MapIndex,
        agents: &[Agent],
        situations: &[Situation],
        grid: &crate::scene::neighbors::AgentGrid,
        policy: &mut dyn CommandPolicy,
        commands: &mut [Command],
    ) -> Result<(), PolicyError> {
        let n = agents.len();
        commands.iter_mut().for_each(|c| *c = Command::none());
        self.order.clear();
        self.order.extend((0..n as u32).filter(|&i| {
            agents[i as usize].controlled && agents[i as usize].error == ErrorCode::None
        }));
        // H: agents closer to the end of their lane decide first (a leader precedes its followers),
        // ties by id for determinism.
        let remaining = |i: u32| {
            let s = &situations[i as usize];
            s.path.end_of(map, 0)
        };
        self.order.sort_by(|&a, &b| {
            remaining(a).total_cmp(&remaining(b)).then(
                agents[a as usize]
                    .state
                    .id
                    .cmp(&agents[b as usize].state.id),
            )
        });
        self.rank.clear();
        self.rank.resize(n, u32::MAX);
        for (r, &i) in self.order.iter().enumerate() {
            self.rank[i as usize] = r as u32;
        }
        // Level of an agent: one more than the deepest earlier agent it depends on (its leader, and
        // earlier agents within the dependency radius).
        self.level_of.clear();
        self.level_of.resize(n, 0);
        for l in &mut self.levels {
            l.clear();
        }
        self.levels.resize_with(MAX_LEVELS, Vec::new);
        for idx in 0..self.order.len() {
            let i = self.order[idx] as usize;
            let mut level = 0u8;
            let me = self.rank[i];
            let deeper = |j: usize, level: &mut u8| {
                if self.rank[j] < me {
                    *level = (*level).max(self.level_of[j] + 1);
                }
            };
            if let Some(l) = situations[i].leader {
                deeper(l.agent as usize, &mut level);
            }
            self.near.clear();
            let p = nalgebra::Vector2::new(agents[i].state.x, agents[i].state.y);
            grid.near(p, DEPENDENCY_RADIUS, i as u32, &mut self.near);
            for k in 0..self.near.len() {
                let j = self.near[k].1 as usize;
                if self.rank[j] < me {
                    level = level.max(self.level_of[j] + 1);
                }
            }
            let level = level.min(MAX_LEVELS as u8 - 1);
            self.level_of[i] = level;
            self.levels[level as usize].push(i as u32);
        }
        let ctx = LevelContext {
            map,
            agents,
            situations,
            rank: &self.rank,
        };
        for level in &self.levels {
            if !level.is_empty() {
                policy.choose(&ctx, level, commands)?;
            }
        }
        Ok(())
    }
}
