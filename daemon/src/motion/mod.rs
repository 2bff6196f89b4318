//! The low level: the seam between the server and a motion model, and the model that realises the
//! commands as control rollouts. [`onnx::OnnxMotion`] runs the command-conditioned (or passive)
//! Wayformer through ONNX Runtime; [`worker::MotionWorker`] runs it off the serving thread so the
//! budget guard can give up on it.

pub mod mailbox;
pub mod onnx;
pub mod worker;

use crate::scene::featurizer::FeatureBatch;

/// Whether a model takes commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// Command-conditioned: all nine inputs.
    Command,
    /// Passive: no command inputs.
    Passive,
}

/// Why a model run failed.
#[derive(Debug, thiserror::Error)]
pub enum MotionError {
    /// ONNX Runtime reported an error (including termination by the guard).
    #[error("model run failed: {0}")]
    Run(String),
    /// The output had an unexpected shape.
    #[error("model output has shape {0:?}, expected (B, T_F, 2)")]
    OutputShape(Vec<i64>),
}

/// A motion model: batch of features in, control rollouts out.
pub trait MotionModel: Send {
    /// Identifier reported in responses (file stem and a short hash).
    fn id(&self) -> &str;
    /// Whether it takes commands.
    fn variant(&self) -> Variant;
    /// Runs the model; `out` receives B × T_F × 2 floats.
    fn run(&mut self, batch: &FeatureBatch, out: &mut Vec<f32>) -> Result<(), MotionError>;
    /// A handle that makes a running [`MotionModel::run`] return early, if the model supports it.
    fn terminator(&self) -> Option<Box<dyn Terminator>>;
}

/// Cancels a run in progress from another thread.
pub trait Terminator: Send + Sync {
    /// Asks the running inference to stop.
    fn terminate(&self);
    /// Clears the request before the next run.
    fn reset(&self);
}
