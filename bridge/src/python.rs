//! The embedded CPython interpreter: finds the virtual environment whose `site-packages` hold
//! `libsumo` and puts it at the front of `sys.path`, so that `hilo-sumo` works without an
//! activated venv (for example when started from `make`).
//!
//! The venv is, in order: the one given explicitly (`--python-venv` / `HILO_PYTHON_VENV`), the
//! one whose interpreter pyo3 was built against (`PYO3_PYTHON` at build time, recorded by
//! `build.rs`: its libpython is the one linked), and the active one (`VIRTUAL_ENV`).
//!
//! The standard library is that of the interpreter the bridge was built against: `hilo-sumo`
//! sets `PYTHONHOME` to [`build_time_home`] when it is not set (otherwise CPython derives its home
//! from the first `python3` on `PATH`, which may be another installation).

use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::{Path, PathBuf};

/// Failure to prepare the embedded interpreter.
#[derive(Debug, thiserror::Error)]
pub enum PythonError {
    /// The venv folder has no `lib/python3.X/site-packages` for the embedded interpreter's version.
    #[error("no site-packages for Python {version} under {venv}")]
    NoSitePackages {
        /// The venv folder.
        venv: PathBuf,
        /// The embedded interpreter's `major.minor`.
        version: String,
    },
    /// A Python call failed.
    #[error("python: {0}")]
    Call(#[from] PyErr),
}

/// The home (`sys.base_prefix`) of the interpreter pyo3 was built against: where the standard
/// library of the linked `libpython` lives.
pub fn build_time_home() -> Option<&'static str> {
    option_env!("HILO_BUILD_PYTHON_HOME")
}

/// The venv of the interpreter pyo3 was built against, if it was built against a venv.
pub fn build_time_venv() -> Option<PathBuf> {
    let python = option_env!("HILO_BUILD_PYTHON")?;
    venv_of_interpreter(Path::new(python))
}

/// The venv folder that holds `interpreter` (`<venv>/bin/python3`), if there is a `pyvenv.cfg`.
pub fn venv_of_interpreter(interpreter: &Path) -> Option<PathBuf> {
    let venv = interpreter.parent()?.parent()?;
    venv.join("pyvenv.cfg")
        .is_file()
        .then(|| venv.to_path_buf())
}

/// Picks the venv: `explicit`, else the build-time one, else `VIRTUAL_ENV`.
pub fn find_venv(explicit: Option<&Path>) -> Option<PathBuf> {
    if let Some(p) = explicit {
        return Some(p.to_path_buf());
    }
    build_time_venv().or_else(|| {
        std::env::var_os("VIRTUAL_ENV")
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    })
}

/// Adds `venv`'s site-packages (with its `.pth` files) to the front of `sys.path`.
///
/// Returns the site-packages folder that was added, or `None` when no venv is given (then the
/// interpreter's own `sys.path` must already find libsumo).
pub fn prepare(py: Python<'_>, venv: Option<&Path>) -> Result<Option<PathBuf>, PythonError> {
    let Some(venv) = venv else {
        return Ok(None);
    };
    let sys = py.import("sys")?;
    let vi = sys.getattr("version_info")?;
    let (major, minor): (u32, u32) = (
        vi.getattr("major")?.extract()?,
        vi.getattr("minor")?.extract()?,
    );
    let version = format!("{major}.{minor}");
    let site_packages = venv
        .join("lib")
        .join(format!("python{version}"))
        .join("site-packages");
    if !site_packages.is_dir() {
        return Err(PythonError::NoSitePackages {
            venv: venv.to_path_buf(),
            version,
        });
    }
    // site.addsitedir appends the folder and what its .pth files name; move those to the front
    // so that the venv wins over the base interpreter's own site-packages.
    let scope = PyDict::new(py);
    scope.set_item("site_dir", site_packages.to_string_lossy().as_ref())?;
    py.run(
        c"import sys, site\nbefore = list(sys.path)\nsite.addsitedir(site_dir)\nadded = [p for p in sys.path if p not in before]\nsys.path[:] = added + before\n",
        Some(&scope),
        None,
    )?;
    Ok(Some(site_packages))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_interpreter_outside_a_venv_has_no_venv() {
        assert_eq!(venv_of_interpreter(Path::new("/usr/bin/python3")), None);
    }

    #[test]
    fn an_explicit_venv_wins() {
        let p = PathBuf::from("/some/venv");
        assert_eq!(find_venv(Some(&p)), Some(p));
    }
}
