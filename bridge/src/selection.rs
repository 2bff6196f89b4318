//! Which vehicles hilo controls (`--control all|fraction:F|ids:FILE`); the rest stay driven by
//! SUMO and are sent as context.
//!
//! `fraction:F` decides per SUMO vehicle id from a hash of the id and the run's seed, so the same
//! vehicles are chosen in every run with the same seed, whatever the order in which they appear.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// The `--control` argument.
#[derive(Debug, Clone, PartialEq)]
pub enum ControlSpec {
    /// Every vehicle.
    All,
    /// Each vehicle with probability `F` (0..=1), deterministically by id and seed.
    Fraction(f64),
    /// The SUMO vehicle ids listed in a file (one per line; `#` starts a comment).
    Ids(PathBuf),
}

/// A malformed `--control` value or an unreadable id file.
#[derive(Debug, thiserror::Error)]
pub enum SelectionError {
    /// The value is not `all`, `fraction:F` or `ids:FILE`.
    #[error("--control must be all, fraction:F (0 ≤ F ≤ 1) or ids:FILE, not {0:?}")]
    Syntax(String),
    /// The id file cannot be read.
    #[error("cannot read the id file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

impl FromStr for ControlSpec {
    type Err = SelectionError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "all" {
            return Ok(Self::All);
        }
        if let Some(f) = s.strip_prefix("fraction:") {
            return match f.parse::<f64>() {
                Ok(f) if (0.0..=1.0).contains(&f) => Ok(Self::Fraction(f)),
                _ => Err(SelectionError::Syntax(s.into())),
            };
        }
        if let Some(p) = s.strip_prefix("ids:").filter(|p| !p.is_empty()) {
            return Ok(Self::Ids(PathBuf::from(p)));
        }
        Err(SelectionError::Syntax(s.into()))
    }
}

impl std::fmt::Display for ControlSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::All => write!(f, "all"),
            Self::Fraction(x) => write!(f, "fraction:{x}"),
            Self::Ids(p) => write!(f, "ids:{}", p.display()),
        }
    }
}

/// Decides, per SUMO vehicle id, whether hilo controls the vehicle.
#[derive(Debug, Clone)]
pub enum Selector {
    /// Every vehicle.
    All,
    /// Hash of (seed, id) below the threshold.
    Fraction {
        /// The fraction as a `u64` threshold.
        threshold: u64,
        /// The seed.
        seed: u64,
    },
    /// A fixed set of ids.
    Ids(HashSet<String>),
}

/// FNV-1a over the seed's and the id's bytes, then a splitmix64 finaliser: stable across
/// platforms and Rust versions (unlike `std`'s hasher).
fn stable_hash(seed: u64, id: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in seed.to_le_bytes().iter().chain(id.as_bytes()) {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    hilo_wire::rng::mix(h)
}

/// Reads an id file: one id per line, blank lines and `#` comments ignored.
pub fn read_ids(path: &Path) -> Result<HashSet<String>, SelectionError> {
    let text = std::fs::read_to_string(path).map_err(|source| SelectionError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(text
        .lines()
        .map(|l| l.split('#').next().unwrap_or("").trim())
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect())
}

impl Selector {
    /// The selector for `spec` and `seed` (reads the id file of `ids:FILE`).
    pub fn new(spec: &ControlSpec, seed: u64) -> Result<Self, SelectionError> {
        Ok(match spec {
            ControlSpec::All => Self::All,
            ControlSpec::Fraction(f) => Self::Fraction {
                threshold: if *f >= 1.0 {
                    u64::MAX
                } else {
                    (f * u64::MAX as f64) as u64
                },
                seed,
            },
            ControlSpec::Ids(path) => Self::Ids(read_ids(path)?),
        })
    }

    /// Whether hilo controls the vehicle with SUMO id `id`.
    pub fn controls(&self, id: &str) -> bool {
        match self {
            Self::All => true,
            Self::Fraction { threshold, seed } => {
                *threshold == u64::MAX || stable_hash(*seed, id) < *threshold
            }
            Self::Ids(ids) => ids.contains(id),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_values_parse() {
        assert_eq!("all".parse::<ControlSpec>().unwrap(), ControlSpec::All);
        assert_eq!(
            "fraction:0.25".parse::<ControlSpec>().unwrap(),
            ControlSpec::Fraction(0.25)
        );
        assert_eq!(
            "ids:some/file.txt".parse::<ControlSpec>().unwrap(),
            ControlSpec::Ids("some/file.txt".into())
        );
        for bad in [
            "",
            "half",
            "fraction:",
            "fraction:1.5",
            "fraction:-0.1",
            "fraction:x",
            "ids:",
        ] {
            assert!(bad.parse::<ControlSpec>().is_err(), "{bad:?} parsed");
        }
    }

    #[test]
    fn a_fraction_picks_the_same_vehicles_for_the_same_seed() {
        let ids: Vec<String> = (0..5000).map(|i| format!("veh{i}")).collect();
        let pick = |seed| {
            let s = Selector::new(&ControlSpec::Fraction(0.3), seed).unwrap();
            ids.iter()
                .filter(|id| s.controls(id))
                .cloned()
                .collect::<Vec<_>>()
        };
        let a = pick(7);
        assert_eq!(a, pick(7));
        assert_ne!(a, pick(8));
        let share = a.len() as f64 / ids.len() as f64;
        assert!((share - 0.3).abs() < 0.03, "share {share}");
    }

    #[test]
    fn fractions_zero_and_one_take_none_and_all() {
        let none = Selector::new(&ControlSpec::Fraction(0.0), 1).unwrap();
        let all = Selector::new(&ControlSpec::Fraction(1.0), 1).unwrap();
        for i in 0..1000 {
            let id = i.to_string();
            assert!(!none.controls(&id));
            assert!(all.controls(&id));
        }
    }

    #[test]
    fn an_id_file_lists_the_controlled_vehicles() {
        let dir =
            std::env::temp_dir().join(format!("hilo-bridge-selection-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("ids.txt");
        std::fs::write(&file, "# controlled\nveh1\n  veh2  # trailing comment\n\n").unwrap();
        let s = Selector::new(&ControlSpec::Ids(file.clone()), 0).unwrap();
        assert!(s.controls("veh1") && s.controls("veh2"));
        assert!(!s.controls("veh3"));
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(Selector::new(&ControlSpec::Ids(file), 0).is_err());
    }
}
