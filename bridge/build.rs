//! Build script: records which Python interpreter pyo3 was built against, so that the embedded
//! interpreter can find the same virtual environment's site-packages at run time, and adds that
//! interpreter's library folder to the binary's run path (so that a system `libpython` of the same
//! minor version is not picked up instead).

use std::path::Path;
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    println!("cargo:rerun-if-changed=build.rs");
    let Ok(python) = std::env::var("PYO3_PYTHON") else {
        return;
    };
    println!("cargo:rustc-env=HILO_BUILD_PYTHON={python}");
    let out = Command::new(&python)
        .args([
            "-c",
            "import sysconfig; print(sysconfig.get_config_var('LIBDIR') or '')",
        ])
        .output();
    if let Ok(out) = out {
        let libdir = String::from_utf8_lossy(&out.stdout).trim().to_string();
        if !libdir.is_empty() && Path::new(&libdir).is_dir() {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{libdir}");
        }
    }
}
