//! ONNX Runtime motion model: load, validate the metadata and signature against the feature
//! schema, warm up, and run batched inference from the featurizer's buffers without copying.

use super::{MotionError, MotionModel, Terminator, Variant};
use crate::scene::featurizer::FeatureBatch;
use crate::schema::{INPUTS, OUTPUT, PASSIVE_INPUTS, SCHEMA_ID, T_F, T_H};
use ort::session::{HasSelectedOutputs, OutputSelector, RunOptions, Session, SessionInputValue};
use ort::value::{Tensor, TensorElementType, TensorRef, ValueType};
use std::path::Path;
use std::sync::{Arc, OnceLock};

/// Why a model file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// ONNX Runtime could not be loaded.
    #[error("cannot load ONNX Runtime from {path}: {msg}")]
    Runtime {
        /// Library path.
        path: String,
        /// Detail.
        msg: String,
    },
    /// The file could not be read or parsed.
    #[error("cannot load model {path}: {msg}")]
    Load {
        /// Model path.
        path: String,
        /// Detail.
        msg: String,
    },
    /// A metadata key is missing or has the wrong value.
    #[error("model {path}: metadata `{key}` is {found}, expected {expected}")]
    Metadata {
        /// Model path.
        path: String,
        /// Key.
        key: &'static str,
        /// Value found.
        found: String,
        /// Value expected.
        expected: String,
    },
    /// The inputs or outputs do not match the schema.
    #[error("model {path}: signature mismatch: {msg}")]
    Signature {
        /// Model path.
        path: String,
        /// What differs.
        msg: String,
    },
    /// The warm-up run failed.
    #[error("model {path}: warm-up run failed: {msg}")]
    Warmup {
        /// Model path.
        path: String,
        /// Detail.
        msg: String,
    },
}

/// ONNX Runtime settings for motion sessions.
#[derive(Debug, Clone, Copy)]
pub struct OrtSettings {
    /// Intra-op threads.
    pub intra_threads: usize,
    /// Whether idle intra-op threads spin.
    pub spinning: bool,
}

/// ONNX Runtime's graph optimisation levels (`GraphOptimizationLevel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OptLevel {
    /// No graph optimisation.
    Disable,
    /// Level 1: constant folding, redundant node elimination, simple fusions.
    Basic,
    /// Level 2: also complex fusions (attention, GELU, layer norm, MatMul + Add …).
    Extended,
    /// Level 3: also layout optimisations (NCHWc).
    Layout,
    /// Every optimisation (ONNX Runtime's default).
    All,
}

impl From<OptLevel> for ort::session::builder::GraphOptimizationLevel {
    fn from(l: OptLevel) -> Self {
        use ort::session::builder::GraphOptimizationLevel as G;
        match l {
            OptLevel::Disable => G::Disable,
            OptLevel::Basic => G::Level1,
            OptLevel::Extended => G::Level2,
            OptLevel::Layout => G::Level3,
            OptLevel::All => G::All,
        }
    }
}

/// Session options beyond the thread settings. [`OrtTuning::default`] is what hilod runs with,
/// chosen by measurement (`docs/ort-tuning.md`, `HILO_ORT_SWEEP=1 cargo bench --bench model`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OrtTuning {
    /// Graph optimisation level.
    pub optimization: OptLevel,
    /// Memory pattern planning (re-planned, and so mostly lost, whenever the batch size changes).
    pub memory_pattern: bool,
    /// Pre-packed weights (`session.disable_prepacking` = 0).
    pub prepacking: bool,
}

impl Default for OrtTuning {
    fn default() -> Self {
        Self {
            optimization: OptLevel::All,
            memory_pattern: false,
            prepacking: true,
        }
    }
}

static ORT_ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();

/// Loads ONNX Runtime from `lib` once per process.
pub fn init_runtime(lib: &Path) -> Result<&'static ort::environment::Environment, ModelError> {
    let env = ORT_ENV.get_or_init(|| {
        ort::init_from(lib)
            .map_err(|e| e.to_string())?
            .with_name("hilod")
            .with_telemetry(false)
            .build()
            .map_err(|e| e.to_string())
    });
    env.as_ref().map_err(|msg| ModelError::Runtime {
        path: lib.display().to_string(),
        msg: msg.clone(),
    })
}

/// A validated, warmed-up ONNX motion model.
pub struct OnnxMotion {
    id: String,
    variant: Variant,
    session: Session,
    options: Arc<RunOptions>,
    names: Vec<&'static str>,
    preallocated: Option<(usize, RunOptions<HasSelectedOutputs>)>,
}

struct OrtTerminator(Arc<RunOptions>);

impl Terminator for OrtTerminator {
    fn terminate(&self) {
        let _ = self.0.terminate();
    }
    fn reset(&self) {
        let _ = self.0.unterminate();
    }
}

fn dims_of(t: &ValueType) -> Option<(TensorElementType, Vec<i64>)> {
    match t {
        ValueType::Tensor { ty, shape, .. } => Some((*ty, shape.iter().copied().collect())),
        _ => None,
    }
}

fn short_hash(bytes: &[u8]) -> String {
    // FNV-1a: enough to tell two model files apart in logs and headers.
    let mut h: u64 = 0xcbf29ce484222325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    format!("{:08x}", (h >> 32) as u32 ^ h as u32)
}

impl OnnxMotion {
    /// Loads `path`, checks it against the feature schema and warms it up, with hilod's session
    /// options ([`OrtTuning::default`]).
    pub fn load(
        env: &ort::environment::Environment,
        path: &Path,
        settings: OrtSettings,
    ) -> Result<Self, ModelError> {
        Self::load_tuned(env, path, settings, OrtTuning::default())
    }

    /// [`OnnxMotion::load`] with the given session options (to measure them).
    pub fn load_tuned(
        env: &ort::environment::Environment,
        path: &Path,
        settings: OrtSettings,
        tuning: OrtTuning,
    ) -> Result<Self, ModelError> {
        let p = path.display().to_string();
        let load = |msg: String| ModelError::Load {
            path: p.clone(),
            msg,
        };
        let bytes = std::fs::read(path).map_err(|e| load(e.to_string()))?;
        let session = Session::builder(env)
            .and_then(|b| {
                b.with_intra_threads(settings.intra_threads)
                    .map_err(Into::into)
            })
            .and_then(|b| b.with_inter_threads(1).map_err(Into::into))
            .and_then(|b| {
                b.with_intra_op_spinning(settings.spinning)
                    .map_err(Into::into)
            })
            .and_then(|b| {
                b.with_memory_pattern(tuning.memory_pattern)
                    .map_err(Into::into)
            })
            .and_then(|b| b.with_prepacking(tuning.prepacking).map_err(Into::into))
            .and_then(|b| {
                b.with_optimization_level(tuning.optimization.into())
                    .map_err(Into::into)
            })
            .map_err(|e: ort::Error| load(e.to_string()))?
            .commit_from_memory(&bytes)
            .map_err(|e| load(e.to_string()))?;
        let variant = validate(&session, &p)?;
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let id = format!("{}@{}", stem, short_hash(&bytes));
        let n_inputs = match variant {
            Variant::Command => INPUTS.len(),
            Variant::Passive => PASSIVE_INPUTS,
        };
        let options = Arc::new(RunOptions::new().map_err(|e| load(e.to_string()))?);
        let mut model = Self {
            id,
            variant,
            session,
            options,
            names: INPUTS[..n_inputs].iter().map(|i| i.name).collect(),
            preallocated: None,
        };
        model.warm_up().map_err(|e| ModelError::Warmup {
            path: p,
            msg: e.to_string(),
        })?;
        Ok(model)
    }

    fn warm_up(&mut self) -> Result<(), MotionError> {
        let mut out = Vec::new();
        for b in [1usize, 64, 300] {
            let batch = FeatureBatch::zeros(b);
            self.run(&batch, &mut out)?;
        }
        Ok(())
    }
}

/// Checks metadata and signature; returns the variant.
fn validate(session: &Session, path: &str) -> Result<Variant, ModelError> {
    let variant = check_metadata(session, path)?;
    check_signature(session, path, variant)?;
    Ok(variant)
}

/// Checks the `hilo.*` metadata against this build's schema; returns the variant.
fn check_metadata(session: &Session, path: &str) -> Result<Variant, ModelError> {
    let meta_err =
        |key: &'static str, found: Option<String>, expected: &str| ModelError::Metadata {
            path: path.to_string(),
            key,
            found: found.map_or("missing".into(), |f| format!("{f:?}")),
            expected: format!("{expected:?}"),
        };
    let meta = session.metadata().map_err(|e| ModelError::Load {
        path: path.into(),
        msg: e.to_string(),
    })?;
    let get = |k: &str| meta.custom(k);
    let expect = |key: &'static str, want: &str| match get(key) {
        Some(v) if v == want => Ok(()),
        found => Err(meta_err(key, found, want)),
    };
    expect("hilo.kind", "motion")?;
    expect("hilo.schema", SCHEMA_ID)?;
    expect("hilo.t_hist", &T_H.to_string())?;
    expect("hilo.t_future", &T_F.to_string())?;
    match get("hilo.dt").and_then(|v| v.parse::<f32>().ok()) {
        Some(dt) if (dt - crate::schema::DT).abs() < 1e-6 => {}
        _ => return Err(meta_err("hilo.dt", get("hilo.dt"), "0.1")),
    }
    let want_maneuvers = hilo_wire::types::Maneuver::NAMES.join(",");
    expect("hilo.maneuvers", &want_maneuvers)?;
    let variant = match get("hilo.variant").as_deref() {
        Some("command") => Variant::Command,
        Some("passive") => Variant::Passive,
        other => {
            return Err(meta_err(
                "hilo.variant",
                other.map(String::from),
                "command|passive",
            ));
        }
    };
    Ok(variant)
}

/// Checks the inputs and the output against the variant's schema: names, element types, shapes,
/// a dynamic batch axis.
fn check_signature(session: &Session, path: &str, variant: Variant) -> Result<(), ModelError> {
    let sig = |msg: String| ModelError::Signature {
        path: path.to_string(),
        msg,
    };
    let n = match variant {
        Variant::Command => INPUTS.len(),
        Variant::Passive => PASSIVE_INPUTS,
    };
    let inputs = session.inputs();
    if inputs.len() != n {
        let names: Vec<_> = inputs.iter().map(|i| i.name()).collect();
        return Err(sig(format!(
            "{} inputs {names:?}, the {variant:?} schema has {n}: {:?}",
            inputs.len(),
            INPUTS[..n].iter().map(|i| i.name).collect::<Vec<_>>()
        )));
    }
    for spec in &INPUTS[..n] {
        let Some(input) = inputs.iter().find(|i| i.name() == spec.name) else {
            return Err(sig(format!("input `{}` is missing", spec.name)));
        };
        let Some((ty, dims)) = dims_of(input.dtype()) else {
            return Err(sig(format!("input `{}` is not a tensor", spec.name)));
        };
        let want_ty = if spec.int64 {
            TensorElementType::Int64
        } else {
            TensorElementType::Float32
        };
        if ty != want_ty {
            return Err(sig(format!(
                "input `{}` has element type {ty:?}, expected {want_ty:?}",
                spec.name
            )));
        }
        let want: Vec<i64> = std::iter::once(-1)
            .chain(spec.dims.iter().map(|&d| d as i64))
            .collect();
        if dims.len() != want.len()
            || dims[1..] != want[1..]
            || dims[0] >= 0 && dims[0] != 1 && dims[0] != -1
        {
            return Err(sig(format!(
                "input `{}` has shape {dims:?}, expected {want:?} (-1 = dynamic batch)",
                spec.name
            )));
        }
        if dims[0] != -1 {
            return Err(sig(format!(
                "input `{}` has a fixed batch axis {}; it must be dynamic",
                spec.name, dims[0]
            )));
        }
    }
    let outputs = session.outputs();
    let Some(out) = outputs.iter().find(|o| o.name() == OUTPUT) else {
        let names: Vec<_> = outputs.iter().map(|o| o.name()).collect();
        return Err(sig(format!(
            "output `{OUTPUT}` is missing (outputs: {names:?})"
        )));
    };
    match dims_of(out.dtype()) {
        Some((TensorElementType::Float32, d))
            if d.len() == 3 && d[1] == T_F as i64 && d[2] == 2 => {}
        other => {
            return Err(sig(format!(
                "output `{OUTPUT}` is {other:?}, expected Float32 [-1, {T_F}, 2]"
            )));
        }
    }
    Ok(())
}

fn run_err(e: ort::Error) -> MotionError {
    MotionError::Run(e.to_string())
}

/// The model inputs named `names`, viewing the batch's buffers (no copy).
fn input_values<'b>(
    names: &[&'static str],
    batch: &'b FeatureBatch,
) -> Result<Vec<(&'static str, SessionInputValue<'b>)>, MotionError> {
    let b = batch.rows;
    let mut inputs = Vec::with_capacity(names.len());
    for spec in INPUTS.iter().filter(|s| names.contains(&s.name)) {
        let mut shape = Vec::with_capacity(1 + spec.dims.len());
        shape.push(b as i64);
        shape.extend(spec.dims.iter().map(|&d| d as i64));
        let value: SessionInputValue<'b> = if spec.int64 {
            let data = batch
                .i64_input(spec.name)
                .expect("schema input names are the batch's: this is a bug");
            TensorRef::from_array_view((shape, data))
                .map_err(run_err)?
                .into()
        } else {
            let data = batch
                .f32_input(spec.name)
                .expect("schema input names are the batch's: this is a bug");
            TensorRef::from_array_view((shape, data))
                .map_err(run_err)?
                .into()
        };
        inputs.push((spec.name, value));
    }
    Ok(inputs)
}

/// Checks the output's shape against a batch of `b` rows and copies it into `out`.
fn copy_output(
    outputs: &ort::session::SessionOutputs<'_>,
    b: usize,
    out: &mut Vec<f32>,
) -> Result<(), MotionError> {
    let (shape, data) = outputs[OUTPUT]
        .try_extract_tensor::<f32>()
        .map_err(run_err)?;
    if shape.len() != 3 || shape[0] as usize != b || shape[1] as usize != T_F || shape[2] != 2 {
        return Err(MotionError::OutputShape(shape.iter().copied().collect()));
    }
    out.clear();
    out.extend_from_slice(data);
    Ok(())
}

impl OnnxMotion {
    /// Measurement only (`benches/model.rs`, `docs/ort-tuning.md`): [`MotionModel::run`] with the
    /// output tensor pre-allocated for this batch size and reused while the size repeats
    /// (`OutputSelector::preallocate`). hilod does not use it: such run options are not `Sync`,
    /// so the guard's terminator could not reach them, and it measured no faster.
    pub fn run_preallocated(
        &mut self,
        batch: &FeatureBatch,
        out: &mut Vec<f32>,
    ) -> Result<(), MotionError> {
        let b = batch.rows;
        if self.preallocated.as_ref().is_none_or(|(n, _)| *n != b) {
            let tensor =
                Tensor::<f32>::new(self.session.allocator(), [b, T_F, 2]).map_err(run_err)?;
            let options = RunOptions::new()
                .map_err(run_err)?
                .with_outputs(OutputSelector::default().preallocate(OUTPUT, tensor));
            self.preallocated = Some((b, options));
        }
        let inputs = input_values(&self.names, batch)?;
        let (_, options) = self
            .preallocated
            .as_ref()
            .expect("set above: this is a bug");
        let outputs = self
            .session
            .run_with_options(inputs, options)
            .map_err(run_err)?;
        copy_output(&outputs, b, out)
    }
}

impl MotionModel for OnnxMotion {
    fn id(&self) -> &str {
        &self.id
    }

    fn variant(&self) -> Variant {
        self.variant
    }

    fn run(&mut self, batch: &FeatureBatch, out: &mut Vec<f32>) -> Result<(), MotionError> {
        let inputs = input_values(&self.names, batch)?;
        let outputs = self
            .session
            .run_with_options(inputs, &*self.options)
            .map_err(run_err)?;
        copy_output(&outputs, batch.rows, out)
    }

    fn terminator(&self) -> Option<Box<dyn Terminator>> {
        Some(Box::new(OrtTerminator(self.options.clone())))
    }
}
