//! hilod: serves batched, command-conditioned Wayformer inference over iceoryx2 shared memory.
//!
//! The stages of a step, each in its own module:
//! - [`scene`]: per-session map index, history rings and the featurizer (`hilo.features.v1`);
//! - [`planner`]: ordering H, dependency levels and the command policy (rule-based for now);
//! - [`motion`]: the ONNX motion model behind the [`motion::MotionModel`] seam, on its own thread;
//! - [`expert`]: the rule-based expert (car following + Stanley steering) and the safety shield, last rung of the fallback ladder;
//! - [`server`]: the serving loop, which wires the stages;
//! - [`queue`]: every session's pending step and the batch window;
//! - [`budget`]: a batch's deadlines; [`ladder`]: the fallback ladder;
//! - [`cost`]: what each stage costs per agent lately, robust to a stall, for the budget guard;
//! - [`dataset`]: record mode, the training data written by the daemon itself;
//! - [`parent`]: a daemon started by another process ends with it;
//! - [`priority`]: the serving thread's real-time policy, so that the guard gets a core on time.
#![warn(missing_docs)]

pub mod budget;
pub mod config;
pub mod cost;
pub mod dataset;
pub mod expert;
pub mod ladder;
pub mod motion;
pub mod npy;
pub mod parent;
pub mod planner;
pub mod priority;
#[cfg(test)]
mod proptests;
pub mod queue;
pub mod scene;
pub mod schema;
pub mod server;
pub mod stats;
