//! The scene of each session: map, agents, histories, and the features built from them.

pub mod featurizer;
pub mod map;
pub mod neighbors;
pub mod path;
pub mod repair;
pub mod session;

/// The 2-D vector of the scene's APIs (positions and directions, m), re-exported so that users of
/// the library (the benches) can call them without depending on `nalgebra` themselves.
pub use nalgebra::Vector2;
