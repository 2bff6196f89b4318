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
}
