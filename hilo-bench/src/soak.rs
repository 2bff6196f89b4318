//! The soak run: a long `hilo-sumo run` with the model (an hour of simulated time by default),
//! the resident memory and open files of the bridge and of the daemon it starts sampled from
//! `/proc` as it goes, and how much each grew from the first minute to the end.

use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// One sample of one process.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Usage {
    /// Resident set size, KiB (`VmRSS`).
    pub rss_kib: u64,
    /// Open file descriptors.
    pub fds: u64,
}

/// `VmRSS` of a `/proc/PID/status` text, KiB.
pub fn rss_kib(status: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|n| n.parse().ok())
}

/// What process `pid` uses now; `None` once it is gone.
pub fn usage(pid: u32) -> Option<Usage> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    Some(Usage {
        rss_kib: rss_kib(&status)?,
        fds,
    })
}

/// How one process's usage went over the run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Growth {
    /// At the end of the warm-up (the first sample after it).
    pub start: Usage,
    /// The last sample.
    pub end: Usage,
    /// The largest of each over the run.
    pub peak: Usage,
    /// RSS growth from start to end, KiB per simulated hour.
    pub rss_kib_per_hour: f64,
    /// Open files gained from start to end.
    pub fds_gained: i64,
}

/// The growth of `samples` ((simulated seconds, usage), in time order), counted from the first
/// sample at or after `warmup_s`.
pub fn growth(samples: &[(f64, Usage)], warmup_s: f64) -> Option<Growth> {
    let first = samples
        .iter()
        .position(|(t, _)| *t >= warmup_s)
        .unwrap_or(0);
    let (t0, start) = *samples.get(first)?;
    let (t1, end) = *samples.last()?;
    let peak = samples.iter().fold(Usage::default(), |p, (_, u)| Usage {
        rss_kib: p.rss_kib.max(u.rss_kib),
        fds: p.fds.max(u.fds),
    });
    let hours = (t1 - t0) / 3600.0;
    let grew = end.rss_kib as f64 - start.rss_kib as f64;
    Some(Growth {
        start,
        end,
        peak,
        rss_kib_per_hour: if hours > 0.0 { grew / hours } else { 0.0 },
        fds_gained: end.fds as i64 - start.fds as i64,
    })
}

/// A soak run.
#[derive(Debug, Clone)]
pub struct Soak {
    /// The hilo-sumo binary.
    pub hilo_sumo: PathBuf,
    /// The hilod binary it starts.
    pub hilod: PathBuf,
    /// The scenario.
    pub scenario: PathBuf,
    /// The model hilod serves.
    pub model: PathBuf,
    /// Which vehicles hilo drives, as `hilo-sumo run --control` takes it.
    pub control: String,
    /// Steps (36,000 at 0.1 s: one simulated hour).
    pub steps: u64,
    /// Wall time between samples.
    pub every: Duration,
    /// Output folder (the run's files under `run/`).
    pub out: PathBuf,
    /// Service prefix of the private daemon.
    pub prefix: String,
}

/// Samples of both processes: (simulated seconds since the scenario began, usage).
#[derive(Debug, Default, Clone)]
pub struct Samples {
    /// The bridge.
    pub bridge: Vec<(f64, Usage)>,
    /// The daemon.
    pub daemon: Vec<(f64, Usage)>,
}

/// The simulated time of the last row of a `steps.csv` (its `sim_time` column), s.
pub fn last_sim_time(csv: &str) -> Option<f64> {
    let mut lines = csv.lines();
    let header = lines.next()?;
    let k = header.split(',').position(|h| h == "sim_time")?;
    // The last complete line: the file is being written.
    csv.lines()
        .rev()
        .skip(1)
        .find_map(|l| l.split(',').nth(k)?.parse().ok())
}

/// The simulated time of the first row of a `steps.csv`, s: where the scenario begins (a RESCO
/// network's hour starts hours into the day).
pub fn first_sim_time(csv: &str) -> Option<f64> {
    let mut lines = csv.lines();
    let k = lines.next()?.split(',').position(|h| h == "sim_time")?;
    let row = lines.next()?;
    // Only a complete line: the file is being written.
    csv.lines().nth(2)?;
    row.split(',').nth(k)?.parse().ok()
}

/// The header line and the last few KiB of a growing CSV file, as one text (the file is read at
/// its two ends only, however long the run has made it).
fn head_and_tail(path: &std::path::Path) -> Option<String> {
    use std::io::{BufRead, Read, Seek, SeekFrom};
    const TAIL: u64 = 4096;
    let mut f = std::io::BufReader::new(std::fs::File::open(path).ok()?);
    let mut header = String::new();
    f.read_line(&mut header).ok()?;
    let len = f.get_ref().metadata().ok()?.len();
    let from = len.saturating_sub(TAIL).max(header.len() as u64);
    f.seek(SeekFrom::Start(from)).ok()?;
    let mut tail = Vec::new();
    f.read_to_end(&mut tail).ok()?;
    let tail = String::from_utf8_lossy(&tail);
    // From the first whole line of the tail on (unless the tail starts right after the header).
    let lines = if from == header.len() as u64 {
        &tail[..]
    } else {
        tail.split_once('\n').map_or("", |(_, rest)| rest)
    };
    Some(format!("{header}{lines}"))
}

/// The pid in the bridge's `started hilod (pid N)` log line.
pub fn daemon_pid(log: &str) -> Option<u32> {
    log.split("started hilod (pid ")
        .nth(1)?
        .split(')')
        .next()?
        .parse()
        .ok()
}

impl Soak {
    fn start(&self) -> Result<Child> {
        let run = self.out.join("run");
        std::fs::create_dir_all(&run).with_context(|| format!("creating {}", run.display()))?;
        let log = std::fs::File::create(self.out.join("bridge.log"))?;
        Command::new(&self.hilo_sumo)
            .arg("run")
            .args(["--control", &self.control, "--no-progress"])
            .arg("--scenario")
            .arg(&self.scenario)
            .arg("--steps")
            .arg(self.steps.to_string())
            .arg("--model")
            .arg(&self.model)
            .arg("--out")
            .arg(&run)
            .arg("--hilod")
            .arg(&self.hilod)
            .arg("--service-prefix")
            .arg(&self.prefix)
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {}", self.hilo_sumo.display()))
    }

    /// Runs the scenario to the end, sampling both processes every `every`; each sample is
    /// appended to `soak.csv` as it is taken (a run stopped early leaves what it measured).
    pub fn run(&self) -> Result<Samples> {
        let csv_path = self.out.join("soak.csv");
        let mut csv = std::io::BufWriter::new(
            std::fs::File::create(&csv_path)
                .with_context(|| format!("creating {}", csv_path.display()))?,
        );
        writeln!(csv, "process,sim_time_s,rss_kib,fds")?;
        let mut child = self.start()?;
        let bridge = child.id();
        let log = self.out.join("bridge.log");
        let steps_csv = self.out.join("run/steps.csv");
        let mut daemon = None;
        let mut begin = None;
        let mut samples = Samples::default();
        let started = Instant::now();
        loop {
            if let Some(status) = child.try_wait()? {
                if !status.success() {
                    bail!("hilo-sumo failed ({status}); see {}", log.display());
                }
                return Ok(samples);
            }
            if daemon.is_none() {
                daemon = daemon_pid(&std::fs::read_to_string(&log).unwrap_or_default());
            }
            if begin.is_none() {
                begin = std::fs::read_to_string(&steps_csv)
                    .ok()
                    .and_then(|text| first_sim_time(&text));
            }
            let t = head_and_tail(&steps_csv).and_then(|text| last_sim_time(&text));
            // Simulated seconds since the scenario began.
            if let (Some(t), Some(begin)) = (t, begin) {
                let t = t - begin;
                for (name, pid, series) in [
                    ("bridge", Some(bridge), &mut samples.bridge),
                    ("daemon", daemon, &mut samples.daemon),
                ] {
                    if let Some(u) = pid.and_then(usage) {
                        series.push((t, u));
                        writeln!(csv, "{name},{t:.1},{},{}", u.rss_kib, u.fds)?;
                    }
                }
                csv.flush()?;
            }
            if started.elapsed() > Duration::from_secs(6 * 3600) {
                let _ = child.kill();
                bail!("the soak run took more than 6 h; stopped");
            }
            std::thread::sleep(self.every);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rss_is_read_from_the_status_file() {
        let status = "Name:\thilod\nVmPeak:\t  900 kB\nVmRSS:\t  209716 kB\nThreads:\t4\n";
        assert_eq!(rss_kib(status), Some(209_716));
        assert_eq!(rss_kib("Name:\tx\n"), None);
    }

    #[test]
    fn this_process_has_memory_and_open_files() {
        let u = usage(std::process::id()).unwrap();
        assert!(u.rss_kib > 0 && u.fds >= 3, "{u:?}");
    }

    #[test]
    fn growth_counts_from_the_end_of_the_warm_up_per_simulated_hour() {
        let s = |rss, fds| Usage { rss_kib: rss, fds };
        let samples = [
            (0.0, s(100, 5)),
            (60.0, s(1000, 9)),
            (1860.0, s(1500, 9)),
            (3660.0, s(1200, 10)),
        ];
        let g = growth(&samples, 60.0).unwrap();
        assert_eq!(
            (g.start, g.end, g.peak),
            (s(1000, 9), s(1200, 10), s(1500, 10))
        );
        assert!((g.rss_kib_per_hour - 200.0).abs() < 1e-9);
        assert_eq!(g.fds_gained, 1);
        assert_eq!(growth(&[], 60.0), None);
    }

    #[test]
    fn the_run_s_time_and_the_daemon_s_pid_are_read_from_its_files() {
        let csv = "step,sim_time,vehicles\n0,0.0,3\n1,0.1,3\n2,0.2,4\n3,0.";
        assert_eq!(last_sim_time(csv), Some(0.2));
        assert_eq!(last_sim_time(""), None);
        assert_eq!(first_sim_time(csv), Some(0.0));
        let late = "step,sim_time\n0,25200.1\n1,25200.2\n";
        assert_eq!(first_sim_time(late), Some(25200.1));
        assert_eq!(first_sim_time("step,sim_time\n0,25200.1"), None);
        let dir = std::env::temp_dir().join(format!("hilo-soak-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("steps.csv");
        let mut long = String::from("step,sim_time,vehicles\n");
        for k in 0..5000 {
            long += &format!("{k},{:.1},{}\n", k as f64 * 0.1, k % 7);
        }
        long += "5000,500.";
        std::fs::write(&path, &long).unwrap();
        let text = head_and_tail(&path).unwrap();
        assert!(text.len() < 5000, "{} bytes read", text.len());
        assert_eq!(last_sim_time(&text), Some(499.9));
        std::fs::write(&path, csv).unwrap();
        assert_eq!(last_sim_time(&head_and_tail(&path).unwrap()), Some(0.2));
        std::fs::remove_dir_all(&dir).unwrap();
        let log = "INFO map: …\nINFO started hilod (pid 4242), log out/hilod.log\n";
        assert_eq!(daemon_pid(log), Some(4242));
        assert_eq!(daemon_pid("INFO nothing"), None);
    }
}
