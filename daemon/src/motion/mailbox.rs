//! A one-slot mailbox between the real-time serving thread and the model thread on which the
//! serving thread never waits for the other side.
//!
//! A channel will not do: `std::sync::mpsc::Receiver::try_recv` spins while a send is half done
//! (the slot claimed, the message not yet marked written). A model thread preempted in that
//! window, on a machine whose other core is busy, leaves the SCHED_FIFO serving thread spinning on
//! its own core — where the model thread cannot run — for as long as the scheduler takes to move
//! it: a hundred milliseconds and more, the whole budget. Here the writer puts the value in,
//! releases the lock and only then raises `full`; the reader looks at `full` first, so it only
//! ever takes a lock nobody holds, and a half-done put reads as "not yet".

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

/// One value in flight at a time, from one writer to one reader.
#[derive(Debug)]
pub struct Mailbox<T> {
    full: AtomicBool,
    slot: Mutex<Option<T>>,
}

impl<T> Default for Mailbox<T> {
    fn default() -> Self {
        Self {
            full: AtomicBool::new(false),
            slot: Mutex::new(None),
        }
    }
}

impl<T> Mailbox<T> {
    /// Puts `value` in. The reader must have taken the previous one (the worker's protocol: one
    /// run in flight); returns the value back if the slot is still full.
    pub fn put(&self, value: T) -> Result<(), T> {
        if self.full.load(Ordering::Acquire) {
            return Err(value);
        }
        match self.slot.lock() {
            Ok(mut s) => *s = Some(value),
            Err(poisoned) => *poisoned.into_inner() = Some(value),
        }
        self.full.store(true, Ordering::Release);
        Ok(())
    }

    /// Takes the value if one was put in completely; never waits.
    pub fn take(&self) -> Option<T> {
        if !self.full.load(Ordering::Acquire) {
            return None;
        }
        let value = match self.slot.try_lock() {
            Ok(mut s) => s.take(),
            Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner().take(),
            // `full` is raised after the lock is released: nobody holds it now.
            Err(std::sync::TryLockError::WouldBlock) => return None,
        };
        self.full.store(false, Ordering::Release);
        value
    }

    /// Whether a value waits to be taken.
    pub fn is_full(&self) -> bool {
        self.full.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn a_value_put_in_is_taken_once() {
        let m = Mailbox::default();
        assert_eq!(m.take(), None::<u32>);
        m.put(7).unwrap();
        assert!(m.is_full());
        assert_eq!(m.put(8), Err(8), "one value in flight at a time");
        assert_eq!(m.take(), Some(7));
        assert_eq!(m.take(), None);
        m.put(9).unwrap();
        assert_eq!(m.take(), Some(9));
    }

    #[test]
    fn values_cross_threads_in_order_and_none_is_lost() {
        let m = Arc::new(Mailbox::default());
        let writer = {
            let m = m.clone();
            std::thread::spawn(move || {
                for i in 0..10_000u32 {
                    let mut v = i;
                    while let Err(back) = m.put(v) {
                        v = back;
                        std::hint::spin_loop();
                    }
                }
            })
        };
        let mut next = 0u32;
        while next < 10_000 {
            if let Some(v) = m.take() {
                assert_eq!(v, next);
                next += 1;
            }
        }
        writer.join().unwrap();
    }
}
