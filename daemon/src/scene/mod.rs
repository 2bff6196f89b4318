//! The scene of each session: map, agents, histories, and the features built from them.

pub mod featurizer;
pub mod map;
pub mod neighbors;
pub mod path;
pub mod session;
