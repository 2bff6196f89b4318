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
use std::time::{Duration, Instant};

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
    let priority = priority.min(99);
    match set_policy(libc::SCHED_FIFO, priority) {
        Ok(()) => Serving::Realtime(priority),
        Err(e) => Serving::Refused(e.to_string()),
    }
}

/// Sets the calling thread's policy and priority, with `SCHED_RESET_ON_FORK`.
fn set_policy(policy: libc::c_int, priority: i32) -> io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; `param` outlives the call.
    let r = unsafe { libc::sched_setscheduler(0, policy | libc::SCHED_RESET_ON_FORK, &param) };
    if r == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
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

/// Niceness of a real-time serving thread stepped down to the normal policy (see [`RtBudget`]):
/// under it the thread still outweighs normal threads ten to one.
pub const DEMOTED_NICE: i32 = -10;

/// Puts the calling thread back under the normal policy (`SCHED_OTHER`, niceness unchanged).
pub fn make_current_thread_normal() -> io::Result<()> {
    set_policy(libc::SCHED_OTHER, 0)
}

/// CPU time the calling thread has used (`CLOCK_THREAD_CPUTIME_ID`).
pub fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer for the call.
    let r = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if r != 0 {
        return Duration::ZERO;
    }
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// The kernel's real-time throttle: `SCHED_FIFO` threads of a CPU may run `runtime` in every
/// `period` (`/proc/sys/kernel/sched_rt_{runtime,period}_us`, 0.95 s in 1 s by default); `None`
/// when it is off (`-1`) or cannot be read.
pub fn rt_throttle() -> Option<(Duration, Duration)> {
    let read = |name: &str| -> Option<i64> {
        std::fs::read_to_string(format!("/proc/sys/kernel/{name}"))
            .ok()?
            .trim()
            .parse()
            .ok()
    };
    let runtime = read("sched_rt_runtime_us")?;
    let period = read("sched_rt_period_us")?;
    (runtime >= 0 && period > 0).then(|| {
        (
            Duration::from_micros(runtime as u64),
            Duration::from_micros(period as u64),
        )
    })
}

/// What [`RtBudget::observe`] asks the thread to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtChange {
    /// Leave `SCHED_FIFO` for the normal policy: the thread used most of the real-time runtime
    /// the kernel allows it in the last period.
    Demote,
    /// Go back to `SCHED_FIFO`: its use fell well below that again.
    Promote,
}

/// Keeps a `SCHED_FIFO` serving thread clear of the kernel's real-time throttle.
///
/// When real-time threads use up their runtime (0.95 s of every 1 s by default), the kernel
/// stops them for the rest of the period: a serving thread that is busy nearly all the time (a
/// scene too large for its budget, stepped back to back) would then stall for up to 50 ms in the
/// middle of a step. This tracks the thread's CPU time over a sliding period and has it step
/// down to the normal policy before the throttle is reached (at [`RtBudget::DEMOTE_AT`] of the
/// runtime), and back up when its use has fallen (below [`RtBudget::PROMOTE_BELOW`]). Under the
/// normal policy it still runs, sharing the CPU fairly, instead of not at all.
#[derive(Debug)]
pub struct RtBudget {
    runtime: Duration,
    period: Duration,
    /// (when, the thread's CPU time then), oldest first; one sample older than a period kept.
    samples: std::collections::VecDeque<(Instant, Duration)>,
    demoted: bool,
}

impl RtBudget {
    /// Share of the runtime at which the thread steps down.
    pub const DEMOTE_AT: f64 = 0.8;
    /// Share of the runtime below which it steps back up.
    pub const PROMOTE_BELOW: f64 = 0.6;

    /// A budget for a throttle of `runtime` per `period`.
    pub fn new(runtime: Duration, period: Duration) -> Self {
        Self {
            runtime,
            period,
            samples: std::collections::VecDeque::new(),
            demoted: false,
        }
    }

    /// Whether the thread is stepped down now.
    pub fn demoted(&self) -> bool {
        self.demoted
    }

    /// CPU time used over the last period (or since the first sample, if that is shorter).
    fn used(&self, cpu: Duration) -> Duration {
        self.samples
            .front()
            .map_or(Duration::ZERO, |&(_, c)| cpu.saturating_sub(c))
    }

    /// Takes a sample (`now`, the thread's CPU time `cpu`) between two steps and says whether
    /// the thread should change its policy (the caller applies it and reports back through
    /// [`RtBudget::changed`]).
    pub fn observe(&mut self, now: Instant, cpu: Duration) -> Option<RtChange> {
        self.samples.push_back((now, cpu));
        // Keep exactly one sample at least a period old: the window then spans a period or more,
        // which overestimates the use (the safe side).
        while self.samples.len() > 2
            && self
                .samples
                .get(1)
                .is_some_and(|&(t, _)| now.duration_since(t) >= self.period)
        {
            self.samples.pop_front();
        }
        let used = self.used(cpu).as_secs_f64();
        let runtime = self.runtime.as_secs_f64();
        if !self.demoted && used > Self::DEMOTE_AT * runtime {
            Some(RtChange::Demote)
        } else if self.demoted && used < Self::PROMOTE_BELOW * runtime {
            Some(RtChange::Promote)
        } else {
            None
        }
    }

    /// The change asked for was made.
    pub fn changed(&mut self, change: RtChange) {
        self.demoted = change == RtChange::Demote;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_busy_nearly_all_the_time_steps_down_before_the_throttle_and_back_up_later() {
        let (runtime, period) = (Duration::from_millis(950), Duration::from_secs(1));
        let mut b = RtBudget::new(runtime, period);
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        // Busy 30 of every 31 ms (a scene too large, stepped back to back).
        let mut cpu = Duration::ZERO;
        let mut demoted_at = None;
        for k in 1..=40u64 {
            cpu += ms(30);
            if let Some(c) = b.observe(t0 + ms(31 * k), cpu) {
                assert_eq!(c, RtChange::Demote);
                b.changed(c);
                demoted_at = Some(k);
                break;
            }
        }
        let k = demoted_at.expect("it steps down");
        // Down as soon as the use since the first sample (all within a period) passed 0.8 x 950
        // ms, one step of 30 ms past it at most: far from the throttle's 950.
        let used = cpu - ms(30);
        assert!(
            used > ms(760) && used <= ms(790),
            "{used:?} after {k} steps"
        );
        assert!(b.demoted());
        // Still busy: stays down.
        let mut t = t0 + ms(31 * k);
        for _ in 0..10 {
            t += ms(31);
            cpu += ms(30);
            assert_eq!(b.observe(t, cpu), None);
        }
        // Light steps (5 of every 100 ms): back up once the last second's use fell below 0.6 x.
        let mut promoted = false;
        for _ in 0..30 {
            t += ms(100);
            cpu += ms(5);
            if let Some(c) = b.observe(t, cpu) {
                assert_eq!(c, RtChange::Promote);
                b.changed(c);
                promoted = true;
                break;
            }
        }
        assert!(promoted && !b.demoted());
    }

    #[test]
    fn a_thread_busy_a_third_of_the_time_never_steps_down() {
        let mut b = RtBudget::new(Duration::from_millis(950), Duration::from_secs(1));
        let t0 = Instant::now();
        let mut cpu = Duration::ZERO;
        for k in 1..=1000u64 {
            cpu += Duration::from_millis(33);
            assert_eq!(b.observe(t0 + Duration::from_millis(100 * k), cpu), None);
        }
    }

    #[test]
    fn stepping_down_and_up_changes_the_policy() {
        std::thread::spawn(|| {
            if let Serving::Realtime(_) = make_current_thread_realtime(3) {
                make_current_thread_normal().unwrap();
                assert_eq!(current_thread().0, "SCHED_OTHER");
                assert_eq!(make_current_thread_realtime(3), Serving::Realtime(3));
                assert_eq!(current_thread().0, "SCHED_FIFO");
            }
            let a = thread_cpu_time();
            let mut x = 0u64;
            for i in 0..2_000_000u64 {
                x = x.wrapping_mul(31).wrapping_add(i);
            }
            std::hint::black_box(x);
            assert!(thread_cpu_time() > a, "the thread's CPU time advances");
        })
        .join()
        .unwrap();
    }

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
