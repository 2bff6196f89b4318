//! Feature schema `hilo.features.v1` (see `docs/features.md`): the constants the featurizer and
//! every motion model agree on. A model whose `hilo.schema` differs is refused.

/// Schema id written into models' metadata.
pub const SCHEMA_ID: &str = "hilo.features.v1";
/// History steps (oldest first, last = now).
pub const T_H: usize = 10;
/// Future control steps.
pub const T_F: usize = 20;
/// Neighbours per agent.
pub const K: usize = 8;
/// Lane polylines per agent.
pub const M: usize = 16;
/// Points per polyline.
pub const L: usize = 8;
/// Spacing of polyline points, m.
pub const L_SPACING: f32 = 2.0;
/// Command waypoints.
pub const W: usize = 10;
/// Time between command waypoints, s.
pub const W_DT: f32 = 0.2;
/// Per-step history features.
pub const D_HIST: usize = 8;
/// Agent attributes.
pub const D_ATTR: usize = 4;
/// Neighbour features.
pub const D_NBR: usize = 8;
/// Point features.
pub const D_PT: usize = 4;
/// Polyline attributes.
pub const D_MAP: usize = 8;
/// Seconds per step the schema assumes.
pub const DT: f32 = 0.1;
/// Neighbour search radius, m.
pub const NBR_RADIUS: f32 = 50.0;
/// Lane search radius, m.
pub const MAP_RADIUS: f32 = 40.0;

/// An input tensor of the schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputSpec {
    /// Tensor name.
    pub name: &'static str,
    /// Element type is `i64` (else `f32`).
    pub int64: bool,
    /// Shape after the batch axis.
    pub dims: &'static [usize],
}

/// Inputs of the command-conditioned model, in order; the passive model takes the first six.
pub const INPUTS: [InputSpec; 9] = [
    InputSpec {
        name: "agent_hist",
        int64: false,
        dims: &[T_H, D_HIST],
    },
    InputSpec {
        name: "agent_attr",
        int64: false,
        dims: &[D_ATTR],
    },
    InputSpec {
        name: "nbr_idx",
        int64: true,
        dims: &[K],
    },
    InputSpec {
        name: "nbr_feat",
        int64: false,
        dims: &[K, D_NBR],
    },
    InputSpec {
        name: "map_pts",
        int64: false,
        dims: &[M, L, D_PT],
    },
    InputSpec {
        name: "map_attr",
        int64: false,
        dims: &[M, D_MAP],
    },
    InputSpec {
        name: "cmd_maneuver",
        int64: true,
        dims: &[],
    },
    InputSpec {
        name: "cmd_waypoints",
        int64: false,
        dims: &[W, 2],
    },
    InputSpec {
        name: "cmd_attr",
        int64: false,
        dims: &[2],
    },
];

/// Number of inputs of the passive model.
pub const PASSIVE_INPUTS: usize = 6;

/// Name of the output.
pub const OUTPUT: &str = "controls";

impl InputSpec {
    /// Elements per batch row.
    pub fn row_len(&self) -> usize {
        self.dims.iter().product()
    }
}
