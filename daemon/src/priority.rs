//! Scheduling priority: the serving thread must get a core the moment its deadline comes, even
//! when the model's thread, the simulator and anything else on the machine want every core.
//!
//! The serving thread asks for `SCHED_FIFO` (it never spins: it sleeps on the wake-up event
//! between steps and on the model's channel until the deadline, so a real-time policy cannot
//! starve the machine). `SCHED_RESET_ON_FORK` makes every thread it starts afterwards (the model
//! thread of a swap, a loader) a normal one again. Where the policy is not granted (no
//! `CAP_SYS_NICE` and no `RLIMIT_RTPRIO`), the model thread is made nicer than the serving thread
//! instead, so that at least the terminated run of an overrunning model yields to it.

use std::io;

/// Niceness of the model thread when the serving thread could not get a real-time policy.
pub const MODEL_NICE_WITHOUT_RT: i32 = 10;

/// What the serving thread got.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Serving {
    /// `SCHED_FIFO` at this priority.
    Realtime(i32),
    /// The normal policy: real time was not asked for.
    Normal,
    /// The normal policy: real time was refused, with the reason.
    Refused(String),
}

impl Serving {
    /// Niceness for the model thread under this outcome.
    pub fn model_nice(&self) -> i32 {
        match self {
            Serving::Realtime(_) | Serving::Normal => 0,
            Serving::Refused(_) => MODEL_NICE_WITHOUT_RT,
        }
    }
}

/// Puts the calling thread under `SCHED_FIFO` at `priority` (1..=99; 0 asks for nothing), with
/// `SCHED_RESET_ON_FORK` so that threads it starts later are normal ones.
pub fn make_current_thread_realtime(priority: i32) -> Serving {
    if priority <= 0 {
        return Serving::Normal;
    }
    let param = libc::sched_param {
        sched_priority: priority.min(99),
    };
    // SAFETY: pid 0 is the calling thread; `param` outlives the call.
    let r = unsafe {
        libc::sched_setscheduler(0, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param)
    };
    if r == 0 {
        Serving::Realtime(param.sched_priority)
    } else {
        Serving::Refused(io::Error::last_os_error().to_string())
    }
}

/// Locks the process's memory, present and future, in RAM (`mlockall`): the serving path then
/// never waits on a page fault for code or data that the page cache let go of (a machine busy
/// writing files evicts clean pages, and reading them back from disk stalls any thread, real-time
/// or not, for tens of milliseconds).
pub fn lock_memory() -> io::Result<()> {
    // SAFETY: mlockall has no memory-safety preconditions.
    let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if r == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Sets the calling thread's niceness (raising it needs no privilege).
pub fn set_current_thread_nice(nice: i32) -> io::Result<()> {
    // SAFETY: gettid has no preconditions.
    let tid = unsafe { libc::gettid() };
    // SAFETY: PRIO_PROCESS with a thread id changes that thread only (Linux).
    let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice) };
    if r == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// The calling thread's policy and niceness, e.g. `("SCHED_FIFO", 0)`.
pub fn current_thread() -> (&'static str, i32) {
    // SAFETY: pid 0 is the calling thread.
    let policy = unsafe { libc::sched_getscheduler(0) } & !libc::SCHED_RESET_ON_FORK;
    let name = match policy {
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        _ => "unknown",
    };
    // SAFETY: gettid has no preconditions; getpriority of a thread id reads that thread's nice.
    let nice = unsafe { libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t) };
    (name, nice)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_started_by_a_realtime_thread_is_a_normal_one() {
        std::thread::spawn(|| {
            match make_current_thread_realtime(5) {
                Serving::Realtime(p) => {
                    assert_eq!(p, 5);
                    assert_eq!(current_thread().0, "SCHED_FIFO");
                    let child = std::thread::spawn(current_thread).join().unwrap();
                    assert_eq!(child, ("SCHED_OTHER", 0));
                }
                // Without the privilege the outcome says why, and the thread stays normal.
                Serving::Refused(why) => {
                    assert!(!why.is_empty());
                    assert_eq!(current_thread().0, "SCHED_OTHER");
                }
                Serving::Normal => panic!("priority 5 asks for real time"),
            }
        })
        .join()
        .unwrap();
    }

    #[test]
    fn niceness_applies_to_the_calling_thread_only() {
        let before = current_thread().1;
        let inner = std::thread::spawn(|| {
            set_current_thread_nice(MODEL_NICE_WITHOUT_RT).unwrap();
            current_thread().1
        })
        .join()
        .unwrap();
        assert_eq!(inner, MODEL_NICE_WITHOUT_RT);
        assert_eq!(current_thread().1, before);
    }

    #[test]
    fn zero_asks_for_nothing() {
        assert_eq!(make_current_thread_realtime(0), Serving::Normal);
        assert_eq!(Serving::Normal.model_nice(), 0);
        assert_eq!(
            Serving::Refused("x".into()).model_nice(),
            MODEL_NICE_WITHOUT_RT
        );
    }
}
