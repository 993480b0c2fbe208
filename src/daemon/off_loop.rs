//! File-system work on a drop folder, off the event loop and with a time limit.
//!
//! Listing a drop folder and looking at its files' sizes (the settler) are quick on a local
//! disk, but on a network share that hangs (a NAS that went away, a mount without `soft`) a
//! `read_dir` or `stat` can block for minutes or for ever. Run on the event loop, that would
//! stop everything else: the time-driven checks (including the alert that the drop folder
//! cannot be read), the watchdog ping, the other structures. So the work runs on a blocking
//! thread, and the loop waits for it at most a time limit. A call that did not return keeps the
//! value it works on (the settler) with it; until it returns, later calls say
//! [`Outcome::Busy`] at once instead of starting another thread that would hang the same way.
//! When it returns at last, the value comes back and the next call goes ahead.

use std::time::Duration;

use tokio::task::JoinHandle;

/// How long the loop waits for one call.
pub const FOLDER_IO_LIMIT: Duration = Duration::from_secs(10);

/// What became of a call.
#[derive(Debug, PartialEq, Eq)]
pub enum Outcome<R> {
    /// It returned in time.
    Done(R),
    /// An earlier call has not returned yet: nothing was done.
    Busy,
    /// It did not return within the limit: it goes on on its own, and later calls are
    /// [`Outcome::Busy`] until it returns.
    TimedOut,
    /// It panicked: the value it worked on was replaced by a fresh one.
    Panicked,
}

enum Slot<T> {
    Here(T),
    Away(JoinHandle<T>),
    /// Only while a call is being started.
    Gone,
}

/// A value that file-system work runs on, off the event loop (see the module doc).
pub struct OffLoop<T: Send + 'static> {
    slot: Slot<T>,
    fresh: Box<dyn Fn() -> T + Send + Sync>,
}

impl<T: Send + 'static> OffLoop<T> {
    /// Holds `value`; `fresh` makes a new one if a call panics with it.
    pub fn new(value: T, fresh: impl Fn() -> T + Send + Sync + 'static) -> Self {
        Self {
            slot: Slot::Here(value),
            fresh: Box::new(fresh),
        }
    }

    /// The value, for work that does no I/O; `None` while a call that timed out still has it.
    pub fn here(&mut self) -> Option<&mut T> {
        match &mut self.slot {
            Slot::Here(v) => Some(v),
            _ => None,
        }
    }

    /// True while a call that timed out has not returned.
    pub fn is_away(&self) -> bool {
        matches!(self.slot, Slot::Away(_))
    }

    /// Runs `work` on the value on a blocking thread and waits for it at most `limit`.
    pub async fn run<R: Send + 'static>(
        &mut self,
        limit: Duration,
        work: impl FnOnce(&mut T) -> R + Send + 'static,
    ) -> Outcome<R> {
        if let Slot::Away(h) = &mut self.slot {
            if !h.is_finished() {
                return Outcome::Busy;
            }
            // Finished: this returns at once.
            let back = h.await;
            self.slot = Slot::Here(back.unwrap_or_else(|_| (self.fresh)()));
        }
        let Slot::Here(mut value) = std::mem::replace(&mut self.slot, Slot::Gone) else {
            return Outcome::Busy;
        };
        let (tx, rx) = std::sync::mpsc::channel();
        let mut handle = tokio::task::spawn_blocking(move || {
            let r = work(&mut value);
            let _ = tx.send(r);
            value
        });
        match tokio::time::timeout(limit, &mut handle).await {
            Ok(Ok(v)) => {
                self.slot = Slot::Here(v);
                match rx.try_recv() {
                    Ok(r) => Outcome::Done(r),
                    Err(_) => Outcome::Panicked,
                }
            }
            Ok(Err(_)) => {
                self.slot = Slot::Here((self.fresh)());
                Outcome::Panicked
            }
            Err(_) => {
                self.slot = Slot::Away(handle);
                Outcome::TimedOut
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_call_that_hangs_does_not_hold_up_the_caller_nor_start_another() {
        let mut v = OffLoop::new(0u32, || 100);
        assert_eq!(v.run(FOLDER_IO_LIMIT, |n| *n + 1).await, Outcome::Done(1));
        // A call that "hangs" (blocks until released) times out after the limit.
        let (release, wait) = std::sync::mpsc::channel::<()>();
        let started = Arc::new(AtomicUsize::new(0));
        let s = started.clone();
        let t = std::time::Instant::now();
        let out = v
            .run(Duration::from_millis(100), move |n| {
                s.fetch_add(1, Ordering::SeqCst);
                let _ = wait.recv();
                *n = 7;
            })
            .await;
        assert_eq!(out, Outcome::TimedOut);
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "the caller waited only the limit"
        );
        assert!(v.is_away() && v.here().is_none());
        // While it hangs, later calls do nothing and return at once.
        let s = started.clone();
        let out = v
            .run(FOLDER_IO_LIMIT, move |_| {
                s.fetch_add(1, Ordering::SeqCst);
            })
            .await;
        assert_eq!(out, Outcome::Busy);
        assert_eq!(
            started.load(Ordering::SeqCst),
            1,
            "no second thread started"
        );
        // Once it returns, the value comes back with what the late call did, and work goes on.
        release.send(()).unwrap();
        let t = std::time::Instant::now();
        while v.run(FOLDER_IO_LIMIT, |n| *n).await == Outcome::Busy {
            assert!(t.elapsed() < Duration::from_secs(5));
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert_eq!(v.run(FOLDER_IO_LIMIT, |n| *n).await, Outcome::Done(7));
        assert!(!v.is_away());
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_call_that_panics_gets_a_fresh_value() {
        let mut v = OffLoop::new(5u32, || 100);
        let out = v
            .run(FOLDER_IO_LIMIT, |_| -> u32 { panic!("a broken settler") })
            .await;
        assert_eq!(out, Outcome::Panicked);
        assert_eq!(v.run(FOLDER_IO_LIMIT, |n| *n).await, Outcome::Done(100));
    }
}
