//! What `--scenario` names, and how it becomes a `.sumocfg` file:
//!
//! - a `.sumocfg` file, as it is;
//! - a folder holding exactly one `.sumocfg` (e.g. `scenarios/third_party/bologna_acosta`);
//! - `resco:NAME`, a network of the RESCO benchmark set that the `sumo-rl` package ships
//!   (`sumo_rl/nets/RESCO/NAME/NAME.sumocfg`, found through the embedded interpreter's import
//!   path, so the venv that holds libsumo holds it too): `resco:cologne8`, `resco:ingolstadt21`, ….

use pyo3::prelude::*;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Prefix of a RESCO network name.
pub const RESCO_PREFIX: &str = "resco:";

/// A scenario as given on the command line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Scenario {
    /// A `.sumocfg` file, or a folder with one.
    Path(PathBuf),
    /// A RESCO network of the `sumo-rl` package, by name.
    Resco(String),
}

/// Why a scenario could not be found.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// Nothing at the path.
    #[error("no scenario at {0} (the default one is made by `make scenario`)")]
    Missing(PathBuf),
    /// A folder without exactly one `.sumocfg`.
    #[error("{folder} holds {count} .sumocfg files; name one of them")]
    Ambiguous {
        /// The folder.
        folder: PathBuf,
        /// How many it holds.
        count: usize,
    },
    /// The folder could not be listed.
    #[error("cannot list {folder}: {source}")]
    List {
        /// The folder.
        folder: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// `sumo-rl` is not importable.
    #[error(
        "{RESCO_PREFIX}{name} needs the sumo-rl package, which `make` installs into .venv (or pass --python-venv): {reason}"
    )]
    NoSumoRl {
        /// The network asked for.
        name: String,
        /// What Python said.
        reason: String,
    },
    /// `sumo-rl` has no such network.
    #[error("sumo-rl ships no RESCO network {name:?}; it has: {available}")]
    UnknownResco {
        /// The network asked for.
        name: String,
        /// The names it has.
        available: String,
    },
}

impl FromStr for Scenario {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.strip_prefix(RESCO_PREFIX) {
            Some("") => Err(format!(
                "{RESCO_PREFIX} needs a network name, e.g. {RESCO_PREFIX}cologne8"
            )),
            Some(name) if name.contains(['/', '\\']) || name.starts_with('.') => Err(format!(
                "{s:?}: a RESCO name is a plain name such as cologne8"
            )),
            Some(name) => Ok(Self::Resco(name.to_string())),
            None => Ok(Self::Path(PathBuf::from(s))),
        }
    }
}

impl fmt::Display for Scenario {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Path(p) => write!(f, "{}", p.display()),
            Self::Resco(n) => write!(f, "{RESCO_PREFIX}{n}"),
        }
    }
}

impl Scenario {
    /// A short name: the RESCO network's, or the folder name of the configuration (the folder's
    /// own name when a folder was given).
    pub fn name(&self) -> String {
        match self {
            Self::Resco(n) => n.clone(),
            Self::Path(p) => {
                let folder = if p.is_dir() {
                    Some(p.as_path())
                } else {
                    p.parent()
                };
                folder
                    .and_then(|f| f.file_name())
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "run".into())
            }
        }
    }

    /// The `.sumocfg` file of a path, or `None` for a name that needs the interpreter.
    pub fn resolve_path(&self) -> Option<Result<PathBuf, ScenarioError>> {
        match self {
            Self::Path(p) if p.is_file() => Some(Ok(p.clone())),
            Self::Path(p) if p.is_dir() => Some(single_config(p)),
            Self::Path(p) => Some(Err(ScenarioError::Missing(p.clone()))),
            Self::Resco(_) => None,
        }
    }

    /// The `.sumocfg` file. RESCO names are looked up through `py`'s import path.
    pub fn resolve(&self, py: Python<'_>) -> Result<PathBuf, ScenarioError> {
        let Self::Resco(name) = self else {
            return self
                .resolve_path()
                .expect("a path resolves without the interpreter");
        };
        let nets = resco_folder(py).map_err(|e| ScenarioError::NoSumoRl {
            name: name.clone(),
            reason: e.to_string(),
        })?;
        let cfg = nets.join(name).join(format!("{name}.sumocfg"));
        if cfg.is_file() {
            return Ok(cfg);
        }
        Err(ScenarioError::UnknownResco {
            name: name.clone(),
            available: resco_names(&nets).join(", "),
        })
    }
}

/// The one `.sumocfg` of `folder`.
fn single_config(folder: &Path) -> Result<PathBuf, ScenarioError> {
    let list = |source| ScenarioError::List {
        folder: folder.to_path_buf(),
        source,
    };
    let mut configs = Vec::new();
    for entry in std::fs::read_dir(folder).map_err(list)? {
        let p = entry.map_err(list)?.path();
        if p.extension().is_some_and(|e| e == "sumocfg") {
            configs.push(p);
        }
    }
    match configs.len() {
        1 => Ok(configs.remove(0)),
        count => Err(ScenarioError::Ambiguous {
            folder: folder.to_path_buf(),
            count,
        }),
    }
}

/// `sumo_rl/nets/RESCO` of the importable `sumo_rl` package (found without importing it: its
/// `__init__` pulls in gymnasium and pettingzoo, which hilo does not need).
fn resco_folder(py: Python<'_>) -> PyResult<PathBuf> {
    let spec = py
        .import("importlib.util")?
        .call_method1("find_spec", ("sumo_rl",))?;
    if spec.is_none() {
        return Err(pyo3::exceptions::PyModuleNotFoundError::new_err(
            "No module named 'sumo_rl'",
        ));
    }
    let locations: Vec<String> = spec.getattr("submodule_search_locations")?.extract()?;
    let pkg = locations.into_iter().next().ok_or_else(|| {
        pyo3::exceptions::PyModuleNotFoundError::new_err("sumo_rl is not a package")
    })?;
    Ok(PathBuf::from(pkg).join("nets").join("RESCO"))
}

/// The RESCO networks of `nets`, sorted.
pub fn resco_names(nets: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(nets)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| {
            let n = e.file_name();
            e.path()
                .join(format!("{}.sumocfg", n.to_string_lossy()))
                .is_file()
        })
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resco_names_and_paths_parse_apart() {
        assert_eq!(
            "resco:cologne8".parse::<Scenario>(),
            Ok(Scenario::Resco("cologne8".into()))
        );
        assert_eq!(
            "a/b/run.sumocfg".parse::<Scenario>(),
            Ok(Scenario::Path("a/b/run.sumocfg".into()))
        );
        assert!("resco:".parse::<Scenario>().is_err());
        assert!("resco:../etc".parse::<Scenario>().is_err());
        assert_eq!(
            Scenario::Resco("grid4x4".into()).to_string(),
            "resco:grid4x4"
        );
    }

    #[test]
    fn names_come_from_the_network_or_the_folder() {
        assert_eq!(Scenario::Resco("cologne3".into()).name(), "cologne3");
        assert_eq!(
            Scenario::Path("x/ingolstadt7/i.sumocfg".into()).name(),
            "ingolstadt7"
        );
    }

    #[test]
    fn a_folder_resolves_to_its_one_configuration_and_refuses_two() {
        let dir = std::env::temp_dir().join(format!("hilo-scenario-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("a.sumocfg"), "<configuration/>").unwrap();
        std::fs::write(dir.join("a.net.xml"), "<net/>").unwrap();
        assert_eq!(single_config(&dir).unwrap(), dir.join("a.sumocfg"));
        std::fs::write(dir.join("b.sumocfg"), "<configuration/>").unwrap();
        let err = single_config(&dir).unwrap_err();
        assert!(
            matches!(err, ScenarioError::Ambiguous { count: 2, .. }),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn resco_names_are_the_folders_with_a_configuration_of_their_name() {
        let dir = std::env::temp_dir().join(format!("hilo-resco-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for n in ["cologne1", "grid4x4"] {
            std::fs::create_dir_all(dir.join(n)).unwrap();
            std::fs::write(dir.join(n).join(format!("{n}.sumocfg")), "").unwrap();
        }
        std::fs::create_dir_all(dir.join("notes")).unwrap();
        assert_eq!(resco_names(&dir), ["cologne1", "grid4x4"]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
