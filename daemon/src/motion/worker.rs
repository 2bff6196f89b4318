//! Runs a motion model on its own thread, so that the serving thread can stop waiting at the
//! budget's deadline: an overrunning run is terminated (ONNX Runtime's RunOptions terminate) and
//! its result, if it still arrives, is discarded when collected.
//!
//! Jobs travel through two [`Mailbox`]es, and the model thread sleeps in `park` between runs:
//! nothing the serving thread does ever waits on a lock or a half-done send of the model thread's.

use super::mailbox::Mailbox;
use super::{MotionError, MotionModel, Terminator, Variant};
use crate::scene::featurizer::FeatureBatch;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long before its deadline [`MotionWorker::wait_until_with`] stops sleeping and spins.
pub const SPIN_BEFORE_DEADLINE: Duration = Duration::from_millis(1);

/// A batch and its output buffer travelling to and from the worker.
pub struct Job {
    /// Input tensors.
    pub batch: Box<FeatureBatch>,
    /// Output rollouts (B × T_F × 2).
    pub out: Vec<f32>,
    /// The result of the run (set by the worker).
    pub result: Result<(), MotionError>,
    /// How long the run took.
    pub elapsed: Duration,
}

impl Job {
    /// An empty job with buffers for later use.
    pub fn new() -> Self {
        Self {
            batch: Box::default(),
            out: Vec::new(),
            result: Ok(()),
            elapsed: Duration::ZERO,
        }
    }
}

impl Default for Job {
    fn default() -> Self {
        Self::new()
    }
}

/// Outcome of waiting for a run.
pub enum Wait {
    /// The run finished in time (successfully or not).
    Done(Job),
    /// The deadline passed; the run was asked to terminate and will be collected later.
    Late,
    /// Nothing was running.
    Idle,
}

/// What the serving thread and the model thread share.
#[derive(Default)]
struct Shared {
    /// The job to run (serving → model).
    inbox: Mailbox<Job>,
    /// The job run (model → serving).
    outbox: Mailbox<Job>,
    /// The worker is being dropped: the model thread ends.
    stop: AtomicBool,
}

/// The model's thread and its mailboxes.
pub struct MotionWorker {
    id: String,
    variant: Variant,
    shared: Arc<Shared>,
    busy: bool,
    terminator: Option<Box<dyn Terminator>>,
    thread: Option<JoinHandle<()>>,
}

impl MotionWorker {
    /// Moves `model` onto a new thread, at niceness `nice` (0 leaves it as started; see
    /// [`crate::priority`]).
    pub fn spawn(mut model: Box<dyn MotionModel>, nice: i32) -> Self {
        let shared = Arc::new(Shared::default());
        let theirs = shared.clone();
        let id = model.id().to_string();
        let variant = model.variant();
        let terminator = model.terminator();
        let thread = std::thread::Builder::new()
            .name("hilod-motion".into())
            .spawn(move || {
                if nice != 0
                    && let Err(e) = crate::priority::set_current_thread_nice(nice)
                {
                    tracing::warn!("cannot make the model thread nicer ({nice}): {e}");
                }
                while !theirs.stop.load(Ordering::Acquire) {
                    // `park` may return without an `unpark`: the inbox says whether there is work.
                    let Some(mut job) = theirs.inbox.take() else {
                        std::thread::park();
                        continue;
                    };
                    let t = Instant::now();
                    job.result = model.run(&job.batch, &mut job.out);
                    job.elapsed = t.elapsed();
                    if theirs.outbox.put(job).is_err() {
                        unreachable!("one job in flight: the outbox was emptied before submit");
                    }
                }
            })
            .expect("spawning the motion thread failed: the process is out of resources");
        Self {
            id,
            variant,
            shared,
            busy: false,
            terminator,
            thread: Some(thread),
        }
    }

    /// The model's id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The model's variant.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// Whether a run is in flight (possibly a late one).
    pub fn busy(&self) -> bool {
        self.busy
    }

    /// Starts a run. Returns the job back if a run is still in flight.
    pub fn submit(&mut self, job: Job) -> Result<(), Job> {
        if self.busy {
            return Err(job);
        }
        if let Some(t) = &self.terminator {
            t.reset();
        }
        let Some(thread) = self.thread.as_ref().filter(|t| !t.is_finished()) else {
            return Err(job);
        };
        self.shared.inbox.put(job)?;
        thread.thread().unpark();
        self.busy = true;
        Ok(())
    }

    /// Waits for the run in flight until `deadline`; past it, terminates the run.
    pub fn wait_until(&mut self, deadline: Instant) -> Wait {
        self.wait_until_with(deadline, Duration::from_micros(200), || {})
    }

    /// [`MotionWorker::wait_until`], calling `between` every `every` while it waits (the serving
    /// thread takes in requests that arrive meanwhile, so that their budget starts on time).
    ///
    /// It polls the outbox (then sleeps `every`) rather than blocking: a blocking wait would
    /// share a lock or a wake-up with the model thread, and a model thread preempted in the middle
    /// of it (a busy machine) would hold up the real-time serving thread: a priority inversion.
    /// Polling the [`Mailbox`] never waits for the model thread. The last
    /// [`SPIN_BEFORE_DEADLINE`] it spins instead of sleeping: a sleeping vCPU halts, and waking it
    /// again can take milliseconds on a virtual machine whose host is busy.
    pub fn wait_until_with(
        &mut self,
        deadline: Instant,
        every: Duration,
        mut between: impl FnMut(),
    ) -> Wait {
        if !self.busy {
            return Wait::Idle;
        }
        loop {
            if let Some(job) = self.shared.outbox.take() {
                self.busy = false;
                return Wait::Done(job);
            }
            if self.thread.as_ref().is_none_or(|t| t.is_finished()) {
                // The model thread is gone (it panicked): nothing will come.
                self.busy = false;
                return Wait::Idle;
            }
            let now = Instant::now();
            if now >= deadline {
                if let Some(t) = &self.terminator {
                    t.terminate();
                }
                return Wait::Late;
            }
            let left = deadline - now;
            if left > SPIN_BEFORE_DEADLINE {
                std::thread::sleep((left - SPIN_BEFORE_DEADLINE).min(every));
            } else {
                std::hint::spin_loop();
            }
            between();
        }
    }

    /// Collects a finished late run without waiting (its buffers come back for reuse).
    pub fn collect(&mut self) -> Option<Job> {
        if !self.busy {
            return None;
        }
        let job = self.shared.outbox.take()?;
        self.busy = false;
        Some(job)
    }
}

impl Drop for MotionWorker {
    fn drop(&mut self) {
        if let Some(t) = &self.terminator {
            t.terminate();
        }
        self.shared.stop.store(true, Ordering::Release);
        if let Some(h) = self.thread.take() {
            h.thread().unpark();
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    /// A deterministic model double that sleeps for a fixed time unless terminated.
    struct Slow {
        delay: Duration,
        stop: Arc<AtomicBool>,
    }

    struct Stop(Arc<AtomicBool>);

    impl Terminator for Stop {
        fn terminate(&self) {
            self.0.store(true, Ordering::SeqCst);
        }
        fn reset(&self) {
            self.0.store(false, Ordering::SeqCst);
        }
    }

    impl MotionModel for Slow {
        fn id(&self) -> &str {
            "slow"
        }
        fn variant(&self) -> Variant {
            Variant::Command
        }
        fn run(&mut self, batch: &FeatureBatch, out: &mut Vec<f32>) -> Result<(), MotionError> {
            let t = Instant::now();
            while t.elapsed() < self.delay {
                if self.stop.load(Ordering::SeqCst) {
                    return Err(MotionError::Run("terminated".into()));
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            out.clear();
            out.resize(batch.rows * crate::schema::T_F * 2, 0.5);
            Ok(())
        }
        fn terminator(&self) -> Option<Box<dyn Terminator>> {
            Some(Box::new(Stop(self.stop.clone())))
        }
    }

    fn worker(delay_ms: u64) -> MotionWorker {
        MotionWorker::spawn(
            Box::new(Slow {
                delay: Duration::from_millis(delay_ms),
                stop: Arc::new(AtomicBool::new(false)),
            }),
            0,
        )
    }

    fn job(rows: usize) -> Job {
        Job {
            batch: Box::new(FeatureBatch::zeros(rows)),
            ..Job::new()
        }
    }

    #[test]
    fn a_run_within_the_deadline_returns_its_output() {
        let mut w = worker(1);
        w.submit(job(3)).ok().unwrap();
        match w.wait_until(Instant::now() + Duration::from_secs(5)) {
            Wait::Done(j) => {
                assert!(j.result.is_ok());
                assert_eq!(j.out.len(), 3 * crate::schema::T_F * 2);
            }
            _ => panic!("expected the run to finish"),
        }
    }

    #[test]
    fn an_overrunning_run_is_terminated_and_collected_later() {
        let mut w = worker(10_000);
        w.submit(job(1)).ok().unwrap();
        assert!(matches!(
            w.wait_until(Instant::now() + Duration::from_millis(5)),
            Wait::Late
        ));
        assert!(w.busy());
        // A second job is refused while the first is in flight.
        assert!(w.submit(job(1)).is_err());
        let t = Instant::now();
        let late = loop {
            if let Some(j) = w.collect() {
                break j;
            }
            assert!(
                t.elapsed() < Duration::from_secs(5),
                "terminated run never came back"
            );
            std::thread::sleep(Duration::from_millis(1));
        };
        assert!(late.result.is_err());
        assert!(!w.busy());
    }
}
