//! `hilo-sumo record`: after the run, `manifest.json` lists the shards the daemon wrote
//! (`docs/dataset.md`) with the scenario, seed and steps they came from.

use crate::cli::RecordArgs;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

/// Format id of the dataset (the daemon's `hilo_daemon::dataset::FORMAT`).
pub const FORMAT: &str = "hilo.dataset.v1";

/// Why the manifest could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A shard's `meta.json` is not what the daemon writes.
    #[error("{path}: not a hilo.dataset.v1 shard description: {why}")]
    BadShard {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// The daemon wrote no shard.
    #[error("no shards under {0} (see hilod.log in the same folder)")]
    Empty(PathBuf),
}

/// Totals of a written manifest.
#[derive(Debug, Clone, PartialEq)]
pub struct ManifestTotals {
    /// Shards listed.
    pub shards: usize,
    /// Scenes in them.
    pub scenes: u64,
    /// Rows (agent-steps) in them.
    pub rows: u64,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ManifestError + '_ {
    move |source| ManifestError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `<out>/manifest.json` for the shards under `<out>/shards`, `steps` being the steps run.
pub fn write_manifest(args: &RecordArgs, steps: u64) -> Result<ManifestTotals, ManifestError> {
    let shards_dir = args.out.join("shards");
    let mut names: Vec<String> = std::fs::read_dir(&shards_dir)
        .map_err(io(&shards_dir))?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str().map(str::to_owned))
        .filter(|n| n.starts_with("shard_") && !n.ends_with(".tmp"))
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(ManifestError::Empty(shards_dir));
    }
    let mut shards = Vec::new();
    let (mut scenes, mut rows) = (0u64, 0u64);
    let mut schema = String::new();
    for n in &names {
        let meta_path = shards_dir.join(n).join("meta.json");
        let text = std::fs::read_to_string(&meta_path).map_err(io(&meta_path))?;
        let bad = |why: String| ManifestError::BadShard {
            path: meta_path.clone(),
            why,
        };
        let meta: Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if meta["format"] != FORMAT {
            return Err(bad(format!("format is {}", meta["format"])));
        }
        let count = |key: &str| meta[key].as_u64().ok_or_else(|| bad(format!("no `{key}`")));
        let (s, r) = (count("scenes")?, count("rows")?);
        schema = meta["schema"].as_str().unwrap_or_default().to_owned();
        scenes += s;
        rows += r;
        shards.push(json!({"path": format!("shards/{n}"), "scenes": s, "rows": r}));
    }
    let scenario_name = args.scenario.name();
    let manifest = json!({
        "format": FORMAT,
        "schema": schema,
        "scenario": scenario_name,
        "scenario_path": args.scenario.to_string(),
        "seed": args.seed,
        "steps": steps,
        "record_every": args.every,
        "perturbed": args.perturb,
        "driver": match args.drive {
            crate::cli::RecordDriver::Sumo => "sumo".to_string(),
            crate::cli::RecordDriver::Daemon => args
                .model
                .as_ref()
                .map_or("expert".to_string(), |m| m.display().to_string()),
        },
        "label": args.label.as_arg(),
        "dt": args.dt,
        "scenes": scenes,
        "rows": rows,
        "shards": shards,
    });
    let path = args.out.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest).expect("json of plain values");
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(ManifestTotals {
        shards: names.len(),
        scenes,
        rows,
    })
}
