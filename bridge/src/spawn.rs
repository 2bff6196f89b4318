//! Starting `hilod` when no daemon answers, and stopping it at the end of the run.
//!
//! The daemon runs in its own process group, so a Ctrl-C in the terminal reaches only the bridge,
//! which then ends the run cleanly (summary written, session closed) and stops the daemon itself:
//! SIGTERM first, SIGKILL if it has not exited after a grace period. Its output goes to a log
//! file in the run's output folder. It exits by itself when the bridge dies without stopping it
//! (`hilod --exit-with-parent`).

use std::fs::OpenOptions;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// How to start the daemon.
#[derive(Debug, Clone)]
pub struct SpawnConfig {
    /// The `hilod` executable.
    pub hilod: PathBuf,
    /// `--service-prefix`.
    pub service_prefix: String,
    /// `--budget-ms`.
    pub budget_ms: u64,
    /// `--model`, when given.
    pub model: Option<PathBuf>,
    /// `--ort-lib`, when given (otherwise `ORT_DYLIB_PATH` is inherited).
    pub ort_lib: Option<PathBuf>,
    /// File that receives the daemon's stdout and stderr.
    pub log: PathBuf,
    /// Further arguments (record mode's `--record-dataset …`).
    pub extra_args: Vec<String>,
}

/// Failure to start the daemon.
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    /// The executable does not exist.
    #[error(
        "no hilod at {0} (build it with `cargo build --release -p hilo-daemon`, or pass --hilod PATH)"
    )]
    NotFound(PathBuf),
    /// The log file cannot be created.
    #[error("cannot create the daemon log {path}: {source}")]
    Log {
        /// The log file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The process could not be started.
    #[error("cannot start {path}: {source}")]
    Start {
        /// The executable.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The daemon exited before it answered.
    #[error("hilod exited ({status}) before answering; last lines of {log}:\n{tail}")]
    Exited {
        /// Its exit status.
        status: ExitStatus,
        /// The log file.
        log: PathBuf,
        /// The log's last lines.
        tail: String,
    },
    /// The daemon did not answer a status request in time.
    #[error("hilod did not answer within {secs} s; see {log}")]
    Timeout {
        /// Seconds waited.
        secs: u64,
        /// The log file.
        log: PathBuf,
    },
}

/// The `hilod` next to the running executable.
pub fn default_hilod() -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(|d| d.join("hilod")))
        .unwrap_or_else(|| PathBuf::from("hilod"))
}

/// The last `n` lines of a text file (empty if unreadable).
pub fn tail(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// A daemon started by the bridge; stopped on [`DaemonProcess::stop`] or drop.
#[derive(Debug)]
pub struct DaemonProcess {
    child: Option<Child>,
    log: PathBuf,
}

impl DaemonProcess {
    /// Starts the daemon, its log file created afresh.
    pub fn spawn(cfg: &SpawnConfig) -> Result<Self, SpawnError> {
        Self::start(cfg, false)
    }

    /// Starts the daemon again after it exited, its output appended to the same log.
    pub fn restart(cfg: &SpawnConfig) -> Result<Self, SpawnError> {
        Self::start(cfg, true)
    }

    fn start(cfg: &SpawnConfig, append: bool) -> Result<Self, SpawnError> {
        if !cfg.hilod.is_file() {
            return Err(SpawnError::NotFound(cfg.hilod.clone()));
        }
        let log = OpenOptions::new()
            .create(true)
            .write(true)
            .append(append)
            .truncate(!append)
            .open(&cfg.log)
            .map_err(|source| SpawnError::Log {
                path: cfg.log.clone(),
                source,
            })?;
        let log_err = log.try_clone().map_err(|source| SpawnError::Log {
            path: cfg.log.clone(),
            source,
        })?;
        let mut cmd = Command::new(&cfg.hilod);
        cmd.arg("--service-prefix")
            .arg(&cfg.service_prefix)
            .arg("--budget-ms")
            .arg(cfg.budget_ms.to_string());
        if let Some(m) = &cfg.model {
            cmd.arg("--model").arg(m);
        }
        if let Some(o) = &cfg.ort_lib {
            cmd.arg("--ort-lib").arg(o);
        }
        // It ends with this process (the kernel's parent-death signal and its own check): a
        // bridge killed without its cleanup leaves no orphaned daemon behind.
        cmd.arg("--exit-with-parent")
            .arg(std::process::id().to_string());
        cmd.args(&cfg.extra_args);
        cmd.stdin(Stdio::null())
            .stdout(Stdio::from(log))
            .stderr(Stdio::from(log_err))
            .process_group(0);
        let child = cmd.spawn().map_err(|source| SpawnError::Start {
            path: cfg.hilod.clone(),
            source,
        })?;
        tracing::info!(
            "started hilod (pid {}), log {}",
            child.id(),
            cfg.log.display()
        );
        Ok(Self {
            child: Some(child),
            log: cfg.log.clone(),
        })
    }

    /// The daemon's log file.
    pub fn log(&self) -> &Path {
        &self.log
    }

    /// The process id.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// An error if the daemon has already exited.
    pub fn check_alive(&mut self) -> Result<(), SpawnError> {
        if let Some(c) = self.child.as_mut()
            && let Ok(Some(status)) = c.try_wait()
        {
            self.child = None;
            return Err(SpawnError::Exited {
                status,
                log: self.log.clone(),
                tail: tail(&self.log, 20),
            });
        }
        Ok(())
    }

    /// Stops the daemon: SIGTERM, then SIGKILL after `grace`. Returns its exit status.
    pub fn stop(&mut self, grace: Duration) -> Option<ExitStatus> {
        let mut child = self.child.take()?;
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        // std has no signal other than SIGKILL; ask politely with kill(1) first.
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(child.id().to_string())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        let start = Instant::now();
        while start.elapsed() < grace {
            if let Ok(Some(status)) = child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        child.wait().ok()
    }
}

impl Drop for DaemonProcess {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(3));
    }
}

/// A fake `hilod` for tests: a shell script in `dir` running `body`, and the configuration that
/// starts it with its log in `dir`.
#[cfg(test)]
pub(crate) fn fake_daemon(dir: &Path, body: &str) -> SpawnConfig {
    std::fs::create_dir_all(dir).unwrap();
    let hilod = dir.join("hilod");
    std::fs::write(&hilod, format!("#!/bin/sh\n{body}\n")).unwrap();
    Command::new("chmod")
        .arg("+x")
        .arg(&hilod)
        .status()
        .unwrap();
    SpawnConfig {
        hilod,
        service_prefix: "t".into(),
        budget_ms: 40,
        model: None,
        ort_lib: None,
        log: dir.join("hilod.log"),
        extra_args: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_executable_is_reported_with_a_hint() {
        let cfg = SpawnConfig {
            hilod: PathBuf::from("/nonexistent/hilod"),
            ..fake_daemon(
                &std::env::temp_dir().join("hilo-bridge-spawn-missing"),
                "exit 0",
            )
        };
        let e = DaemonProcess::spawn(&cfg).unwrap_err();
        assert!(matches!(e, SpawnError::NotFound(_)));
        assert!(e.to_string().contains("cargo build"));
    }

    #[test]
    fn a_daemon_that_dies_at_once_is_reported_with_its_log() {
        let dir = std::env::temp_dir().join(format!("hilo-bridge-spawn-{}", std::process::id()));
        let cfg = fake_daemon(&dir, "echo \"bad flag $1\" >&2\nexit 3");
        let mut d = DaemonProcess::spawn(&cfg).unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        let err = loop {
            if let Err(e) = d.check_alive() {
                break e;
            }
            assert!(
                Instant::now() < deadline,
                "watchdog: the fake daemon did not exit"
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        assert!(
            err.to_string().contains("bad flag --service-prefix"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
