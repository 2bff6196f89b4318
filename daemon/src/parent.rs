//! A daemon started by another process for its own use (the SUMO bridge starts one when no daemon
//! answers) ends with that process: it would otherwise live on as an orphan, holding its locked
//! memory and its shared memory for nobody.
//!
//! Two ways, so that neither a missed signal nor a slow poll keeps it alive: the kernel sends
//! SIGTERM when the parent dies (`PR_SET_PDEATHSIG`, which hilod handles as a shutdown request),
//! and the serving loop checks every second that its parent is still the process it was started
//! by (an orphan is given another parent).

/// The process that started hilod, watched.
#[derive(Debug, Clone, Copy)]
pub struct Parent {
    pid: u32,
}

/// The process that started hilod is gone already.
#[derive(Debug, thiserror::Error)]
#[error("the process that started hilod (pid {pid}) is gone: its parent is now pid {now}")]
pub struct ParentGone {
    /// The pid hilod was told to watch.
    pub pid: u32,
    /// Its parent now.
    pub now: u32,
}

impl Parent {
    /// Watches `pid`, which must be hilod's parent: arms the parent-death signal, then checks
    /// that the parent has not died before it was armed.
    pub fn watch(pid: u32) -> Result<Self, ParentGone> {
        // SAFETY: prctl with PR_SET_PDEATHSIG takes a signal number and changes only this
        // process's own death signal.
        unsafe {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong);
        }
        let parent = Self { pid };
        let now = parent_pid();
        if now != pid {
            return Err(ParentGone { pid, now });
        }
        Ok(parent)
    }

    /// Whether the watched process is still hilod's parent.
    pub fn alive(&self) -> bool {
        parent_pid() == self.pid
    }

    /// The watched pid.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// When the watched process is dying (its main thread has exited, the others are still
    /// going), waits up to `limit` until all of it has ended, so that what it held (the lock of
    /// its iceoryx2 node, by which others tell a dead node) is released. Returns at once when it
    /// is alive and well, or gone.
    pub fn wait_until_it_has_ended(&self, limit: std::time::Duration) {
        let until = std::time::Instant::now() + limit;
        while matches!(state(self.pid), Some(State::Dying)) && std::time::Instant::now() < until {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    }
}

/// How a process is, from `/proc`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// Running (or sleeping, stopped: not exiting).
    Alive,
    /// Its main thread is a zombie while some other thread still runs.
    Dying,
    /// A zombie with no thread left, waiting to be reaped: it holds nothing any more.
    Ended,
}

/// The state of process `pid`; `None` when there is no such process.
fn state(pid: u32) -> Option<State> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .map(str::trim)
            .unwrap_or_default()
            .to_string()
    };
    let zombie = field("State:").starts_with(['Z', 'X']);
    let threads: u32 = field("Threads:").parse().unwrap_or(0);
    Some(match (zombie, threads) {
        (false, _) => State::Alive,
        (true, t) if t > 1 => State::Dying,
        (true, _) => State::Ended,
    })
}

fn parent_pid() -> u32 {
    // SAFETY: getppid has no preconditions and cannot fail.
    unsafe { libc::getppid() as u32 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_actual_parent_is_alive_and_another_pid_is_not() {
        let ppid = parent_pid();
        let p = Parent { pid: ppid };
        assert!(p.alive());
        let other = Parent { pid: ppid + 1 };
        assert!(!other.alive());
        let gone = Parent::watch(ppid + 1).unwrap_err();
        assert_eq!((gone.pid, gone.now), (ppid + 1, ppid));
    }

    #[test]
    fn a_living_process_is_alive_and_a_reaped_one_is_gone() {
        assert_eq!(state(std::process::id()), Some(State::Alive));
        let mut child = std::process::Command::new("true").spawn().unwrap();
        child.wait().unwrap();
        assert_eq!(state(child.id()), None);
        // Waiting for a living process returns at once.
        let t = std::time::Instant::now();
        Parent {
            pid: std::process::id(),
        }
        .wait_until_it_has_ended(std::time::Duration::from_secs(5));
        assert!(t.elapsed() < std::time::Duration::from_secs(1));
    }

    #[test]
    fn an_exited_child_not_yet_reaped_has_ended() {
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        let until = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while state(pid) != Some(State::Ended) {
            assert!(
                std::time::Instant::now() < until,
                "watchdog: {:?}",
                state(pid)
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        child.wait().unwrap();
    }
}
