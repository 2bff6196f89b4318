//! Build script: records which Python interpreter pyo3 was built against, so that at run time the
//! embedded interpreter finds that interpreter's standard library (its home, `sys.base_prefix`)
//! and the same virtual environment's site-packages; and adds that interpreter's library folder
//! to the binary's run path, so that a system `libpython` of the same minor version is not picked
//! up instead.

use std::path::Path;
use std::process::Command;

const QUERY: &str = "import sys, sysconfig; print(sysconfig.get_config_var('LIBDIR') or ''); print(sys.base_prefix)";

fn main() {
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    println!("cargo:rerun-if-changed=build.rs");
    let Ok(python) = std::env::var("PYO3_PYTHON") else {
        return;
    };
    println!("cargo:rustc-env=HILO_BUILD_PYTHON={python}");
    let Ok(out) = Command::new(&python).args(["-c", QUERY]).output() else {
        return;
    };
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let mut lines = text.lines().map(str::trim);
    if let Some(libdir) = lines
        .next()
        .filter(|d| !d.is_empty() && Path::new(d).is_dir())
    {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{libdir}");
    }
    if let Some(home) = lines.next().filter(|h| Path::new(h).is_dir()) {
        println!("cargo:rustc-env=HILO_BUILD_PYTHON_HOME={home}");
    }
}
