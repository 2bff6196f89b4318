//! Keeping a daemon the bridge started alive: when it exits under a running simulation (a crash,
//! a kill), its exit is reaped and logged with the last lines of its log, and it is started again
//! after a back-off that doubles with each exit in quick succession. Meanwhile SUMO's drivers
//! drive; the client reconnects to the new daemon by itself ([`crate::client`]).

use crate::spawn::{DaemonProcess, SpawnConfig, SpawnError, tail};
use std::time::{Duration, Instant};

/// The first wait before a restart.
pub const FIRST_BACKOFF: Duration = Duration::from_millis(200);
/// The longest wait before a restart.
pub const MAX_BACKOFF: Duration = Duration::from_secs(8);
/// A daemon that served this long before it exited is restarted after [`FIRST_BACKOFF`] again.
pub const STABLE_AFTER: Duration = Duration::from_secs(30);

/// Waits between restarts: [`FIRST_BACKOFF`], doubling up to [`MAX_BACKOFF`]; back to the first
/// after a daemon that lived [`STABLE_AFTER`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Backoff {
    next: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            next: FIRST_BACKOFF,
        }
    }
}

impl Backoff {
    /// The wait before restarting a daemon that exited after living `lived`.
    pub fn after_exit(&mut self, lived: Duration) -> Duration {
        if lived >= STABLE_AFTER {
            self.next = FIRST_BACKOFF;
        }
        let wait = self.next;
        self.next = (self.next * 2).min(MAX_BACKOFF);
        wait
    }
}

enum State {
    Running {
        process: DaemonProcess,
        since: Instant,
    },
    Waiting {
        restart_at: Instant,
    },
    Gone,
}

/// What one [`Supervisor::poll`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// The daemon runs (or the restart is not due yet).
    Quiet,
    /// The daemon exited; a restart is due after this wait.
    Exited {
        /// Wait before the restart.
        restart_in: Duration,
    },
    /// The daemon was started again (pid).
    Restarted(u32),
    /// The daemon exited and is not to be restarted.
    Gone,
}

/// A daemon the bridge started, restarted when it exits.
pub struct Supervisor {
    cfg: SpawnConfig,
    restart: bool,
    state: State,
    backoff: Backoff,
    restarts: u64,
}

impl Supervisor {
    /// Supervises `process`, started from `cfg`; restarts it when it exits if `restart`.
    pub fn new(cfg: SpawnConfig, process: DaemonProcess, restart: bool) -> Self {
        Self {
            cfg,
            restart,
            state: State::Running {
                process,
                since: Instant::now(),
            },
            backoff: Backoff::default(),
            restarts: 0,
        }
    }

    /// Restarts so far.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// The running daemon's pid, if one runs.
    pub fn pid(&self) -> Option<u32> {
        match &self.state {
            State::Running { process, .. } => process.pid(),
            State::Waiting { .. } | State::Gone => None,
        }
    }

    /// Reaps a daemon that exited and schedules its restart; starts it when the restart is due.
    /// A restart that fails to start is logged and tried again after the next back-off.
    pub fn poll(&mut self, now: Instant) -> Event {
        match &mut self.state {
            State::Running { process, since } => {
                let Err(err) = process.check_alive() else {
                    return Event::Quiet;
                };
                let why = match err {
                    SpawnError::Exited { status, log, tail } => format!(
                        "hilod exited ({status}) under the running simulation; last lines of {}:\n{tail}",
                        log.display()
                    ),
                    other => other.to_string(),
                };
                if !self.restart {
                    tracing::warn!(
                        "{why}\nnot restarted: SUMO's drivers drive the rest of the run"
                    );
                    self.state = State::Gone;
                    return Event::Gone;
                }
                let wait = self.backoff.after_exit(now.duration_since(*since));
                tracing::warn!(
                    "{why}\nrestarting hilod in {:.1} s; SUMO's drivers drive meanwhile",
                    wait.as_secs_f64()
                );
                self.state = State::Waiting {
                    restart_at: now + wait,
                };
                Event::Exited { restart_in: wait }
            }
            State::Gone => Event::Quiet,
            State::Waiting { restart_at } if now < *restart_at => Event::Quiet,
            State::Waiting { .. } => match DaemonProcess::restart(&self.cfg) {
                Ok(process) => {
                    self.restarts += 1;
                    let pid = process.pid().unwrap_or_default();
                    tracing::info!(
                        "restarted hilod (pid {pid}, restart {}), log {}",
                        self.restarts,
                        self.cfg.log.display()
                    );
                    self.state = State::Running {
                        process,
                        since: now,
                    };
                    Event::Restarted(pid)
                }
                Err(e) => {
                    let wait = self.backoff.after_exit(Duration::ZERO);
                    tracing::warn!(
                        "cannot restart hilod ({e}); trying again in {:.1} s",
                        wait.as_secs_f64()
                    );
                    self.state = State::Waiting {
                        restart_at: now + wait,
                    };
                    Event::Quiet
                }
            },
        }
    }

    /// Stops the running daemon (SIGTERM, SIGKILL after `grace`).
    pub fn stop(&mut self, grace: Duration) {
        if let State::Running { process, .. } = &mut self.state
            && let Some(status) = process.stop(grace)
            && !status.success()
        {
            tracing::debug!(
                "hilod stopped: {status}; last lines of {}:\n{}",
                self.cfg.log.display(),
                tail(&self.cfg.log, 5)
            );
        }
    }

    /// An error if the daemon exited while the bridge waits for its first answer.
    pub fn check_started(&mut self) -> Result<(), SpawnError> {
        match &mut self.state {
            State::Running { process, .. } => process.check_alive(),
            State::Waiting { .. } | State::Gone => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spawn::fake_daemon;

    #[test]
    fn the_backoff_doubles_up_to_its_limit_and_starts_over_after_a_stable_daemon() {
        let mut b = Backoff::default();
        let quick = Duration::from_millis(100);
        let waits: Vec<Duration> = (0..8).map(|_| b.after_exit(quick)).collect();
        assert_eq!(waits[0], FIRST_BACKOFF);
        assert_eq!(waits[1], FIRST_BACKOFF * 2);
        assert_eq!(waits[2], FIRST_BACKOFF * 4);
        assert_eq!(*waits.last().unwrap(), MAX_BACKOFF);
        assert!(waits.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(b.after_exit(STABLE_AFTER), FIRST_BACKOFF);
        assert_eq!(b.after_exit(quick), FIRST_BACKOFF * 2);
    }

    #[test]
    fn a_daemon_that_exits_is_reaped_and_started_again_after_the_backoff() {
        let dir = std::env::temp_dir().join(format!("hilo-supervisor-{}", std::process::id()));
        // Each start appends a line to its log and exits at once.
        let cfg = fake_daemon(&dir, "echo started; exit 7");
        let first = DaemonProcess::spawn(&cfg).unwrap();
        let mut s = Supervisor::new(cfg, first, true);
        let deadline = Instant::now() + Duration::from_secs(20);
        let mut events = Vec::new();
        while events.len() < 5 {
            assert!(
                Instant::now() < deadline,
                "watchdog: events so far {events:?}"
            );
            match s.poll(Instant::now()) {
                Event::Quiet => std::thread::sleep(Duration::from_millis(5)),
                e => events.push(e),
            }
        }
        assert!(
            matches!(
                events[..],
                [
                    Event::Exited { restart_in: a },
                    Event::Restarted(_),
                    Event::Exited { restart_in: b },
                    Event::Restarted(_),
                    Event::Exited { restart_in: c },
                ] if a == FIRST_BACKOFF && b == 2 * FIRST_BACKOFF && c == 4 * FIRST_BACKOFF
            ),
            "{events:?}"
        );
        assert_eq!(s.restarts(), 2);
        // The restarts' output goes to the same log, after the first's.
        let log = std::fs::read_to_string(dir.join("hilod.log")).unwrap();
        assert_eq!(log.matches("started").count(), 3, "{log}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_daemon_not_to_be_restarted_is_reaped_and_left_gone() {
        let dir = std::env::temp_dir().join(format!("hilo-supervisor-gone-{}", std::process::id()));
        let cfg = fake_daemon(&dir, "exit 0");
        let first = DaemonProcess::spawn(&cfg).unwrap();
        let mut s = Supervisor::new(cfg, first, false);
        let deadline = Instant::now() + Duration::from_secs(20);
        while s.poll(Instant::now()) != Event::Gone {
            assert!(
                Instant::now() < deadline,
                "watchdog: the script did not exit"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(FIRST_BACKOFF * 2);
        assert_eq!(s.poll(Instant::now()), Event::Quiet);
        assert_eq!((s.restarts(), s.pid()), (0, None));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
