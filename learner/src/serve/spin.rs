//! Keeps a core awake while calls keep coming, so that the next call does
//! not wait for an idle CPU to wake.
//!
//! On virtual machines (this project's 2-core CI and laptops' VMs alike) a
//! vCPU that idles for more than a few microseconds is descheduled by the
//! host, and waking it for the next packet costs about 80 µs: more than the
//! whole call. A thread that spins while calls arrive keeps the vCPU
//! running; it yields at every turn, so runnable work gets the CPU at once.
//! (Under SCHED_IDLE it would not help: the kernel treats a CPU running only
//! such a thread as idle.) It parks as soon as calls stop for `window`, so
//! an idle server burns nothing.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::Thread;
use std::time::{Duration, Instant};

#[derive(Debug)]
pub struct Spinner {
    epoch: Instant,
    /// Nanoseconds after `epoch` of the latest call.
    last: AtomicU64,
    parked: AtomicBool,
    window: Duration,
    thread: Thread,
}

impl Spinner {
    /// Starts the spinning thread; it spins for `window` after each `poke`.
    pub fn start(window: Duration) -> std::io::Result<Arc<Spinner>> {
        let (tx, rx) = std::sync::mpsc::channel::<Arc<Spinner>>();
        let handle = std::thread::Builder::new()
            .name("spin".into())
            .spawn(move || {
                if let Ok(s) = rx.recv() {
                    s.run();
                }
            })?;
        let s = Arc::new(Spinner {
            epoch: Instant::now(),
            last: AtomicU64::new(0),
            parked: AtomicBool::new(false),
            window,
            thread: handle.thread().clone(),
        });
        tx.send(s.clone()).expect("the spinner waits for its state");
        Ok(s)
    }

    fn now(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }

    /// A call arrived: spin for the next one.
    pub fn poke(&self) {
        self.last.store(self.now(), Ordering::SeqCst);
        if self.parked.load(Ordering::SeqCst) {
            self.thread.unpark();
        }
    }

    fn run(self: Arc<Self>) {
        let window = self.window.as_nanos() as u64;
        loop {
            // Only this thread holds no other handle once the server is gone.
            if Arc::strong_count(&self) == 1 {
                return;
            }
            if self.now().saturating_sub(self.last.load(Ordering::SeqCst)) < window {
                std::thread::yield_now();
                continue;
            }
            self.parked.store(true, Ordering::SeqCst);
            // A poke between the check above and here must not be slept through.
            if self.now().saturating_sub(self.last.load(Ordering::SeqCst)) >= window {
                std::thread::park_timeout(Duration::from_secs(1));
            }
            self.parked.store(false, Ordering::SeqCst);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parks_when_calls_stop_and_ends_with_its_owner() {
        let s = Spinner::start(Duration::from_millis(5)).unwrap();
        s.poke();
        // Polled, with deadlines: on two busy cores the spinner thread may
        // not run for a while, and a fixed sleep would race it.
        let until = |want_parked: bool, poke: bool| {
            let t = Instant::now();
            while s.parked.load(Ordering::SeqCst) != want_parked {
                assert!(
                    t.elapsed() < Duration::from_secs(10),
                    "parked never became {want_parked}"
                );
                if poke {
                    s.poke();
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        };
        until(true, false);
        until(false, true);
        until(true, false);
        let weak = Arc::downgrade(&s);
        drop(s);
        let t = Instant::now();
        while weak.upgrade().is_some() {
            assert!(t.elapsed() < Duration::from_secs(10), "the thread ends");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}
