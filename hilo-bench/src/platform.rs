//! The machine's floor: how late a real-time thread wakes from a short sleep. No daemon can
//! answer more precisely than this (a virtual machine's vCPU can be descheduled by its host; an
//! interrupt storm delays everyone), so the benchmark measures it beside the runs that depend on it.

use hilo_bridge::summary::Percentiles;
use hilo_daemon::priority::{Serving, make_current_thread_realtime};
use serde::Serialize;
use std::time::{Duration, Instant};

/// Wake-up lateness of a SCHED_FIFO thread sleeping `sleep_us` at a time.
#[derive(Debug, Clone, Serialize)]
pub struct WakeJitter {
    /// What the probing thread got: "SCHED_FIFO 10" or the reason it runs normally.
    pub policy: String,
    /// Length of each sleep, µs.
    pub sleep_us: u64,
    /// Sleeps measured.
    pub samples: usize,
    /// How much later than asked the thread woke, ms.
    pub late_ms: Percentiles,
    /// Wake-ups more than 1 ms late.
    pub over_1ms: usize,
}

/// Sleeps `sleep` again and again for `duration` on a thread at SCHED_FIFO priority 10 (the
/// daemon's), and returns how late it woke.
pub fn wake_jitter(duration: Duration, sleep: Duration) -> WakeJitter {
    std::thread::spawn(move || {
        let policy = match make_current_thread_realtime(10) {
            Serving::Realtime(p) => format!("SCHED_FIFO {p}"),
            Serving::Normal => "SCHED_OTHER".to_string(),
            Serving::Refused(why) => format!("SCHED_OTHER (SCHED_FIFO refused: {why})"),
        };
        let mut late = Vec::new();
        let end = Instant::now() + duration;
        while Instant::now() < end {
            let t = Instant::now();
            std::thread::sleep(sleep);
            late.push((t.elapsed().saturating_sub(sleep)).as_secs_f64() * 1e3);
        }
        let over_1ms = late.iter().filter(|&&v| v > 1.0).count();
        WakeJitter {
            policy,
            sleep_us: sleep.as_micros() as u64,
            samples: late.len(),
            late_ms: Percentiles::of(&mut late),
            over_1ms,
        }
    })
    .join()
    .expect("the probe thread does not panic")
}

/// Time the host took from this virtual machine's vCPUs ("steal", summed over every CPU) since
/// boot, in clock ticks; `None` where `/proc/stat` does not tell.
pub fn steal_ticks() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    parse_steal(stat.lines().next()?)
}

/// The steal field (the 8th number) of `/proc/stat`'s `cpu` line.
fn parse_steal(cpu_line: &str) -> Option<u64> {
    let mut fields = cpu_line.split_whitespace();
    (fields.next()? == "cpu").then_some(())?;
    fields.nth(7)?.parse().ok()
}

/// Milliseconds of `ticks` clock ticks (`USER_HZ`, 100 on Linux: one tick is 10 ms).
pub fn ticks_ms(ticks: u64) -> f64 {
    ticks as f64 * 10.0
}

/// Steal since `before` (a [`steal_ticks`] reading), ms; `None` where either is unknown.
pub fn steal_ms_since(before: Option<u64>) -> Option<f64> {
    steal_ticks()
        .zip(before)
        .map(|(now, then)| ticks_ms(now.saturating_sub(then)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_probe_sleeps_and_measures() {
        let j = wake_jitter(Duration::from_millis(50), Duration::from_micros(500));
        assert!(
            j.samples > 10 && j.samples < 101,
            "{} sleeps of 0.5 ms in 50 ms",
            j.samples
        );
        assert!(j.late_ms.p50 >= 0.0 && j.late_ms.max >= j.late_ms.p50);
        assert!(!j.policy.is_empty());
    }

    #[test]
    fn steal_is_the_eighth_number_of_the_cpu_line() {
        let line = "cpu  3960236 144918 306552 1452072 14926 0 8056 12472 0 0";
        assert_eq!(parse_steal(line), Some(12472));
        assert_eq!(parse_steal("cpu0 1 2 3 4 5 6 7 8 9 10"), None);
        assert_eq!(parse_steal("cpu  1 2 3"), None);
        assert!(steal_ticks().is_some(), "this Linux has /proc/stat");
    }
}
