//! SIGINT and SIGTERM (and SIGHUP): the first asks the process to stop where
//! it can, a second one later quits it at once.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Exit status of a process quit by a second signal (128 + SIGINT).
pub const EXIT_SIGNALLED: i32 = 130;

/// Signals this close after the first count as the same one: Ctrl-C reaches
/// a whole process group, and a script or supervisor in it then forwards a
/// SIGTERM of its own within milliseconds.
pub const SAME_SIGNAL: Duration = Duration::from_secs(1);

/// Sets `stop` on the first SIGINT, SIGTERM or SIGHUP, and exits on one
/// that comes [`SAME_SIGNAL`] or more after it: the way out of a stretch
/// that does not look at the flag (a long episode, a validation, a full
/// queue). What was being written then is lost, but no file is left
/// half-written: each is written whole to a temporary file and renamed over
/// the old one.
pub fn on_signals(stop: Arc<AtomicBool>) -> Result<(), ctrlc::Error> {
    let first: Mutex<Option<Instant>> = Mutex::new(None);
    ctrlc::set_handler(move || {
        let mut first = first.lock().unwrap_or_else(|e| e.into_inner());
        match *first {
            None => *first = Some(Instant::now()),
            Some(at) if at.elapsed() >= SAME_SIGNAL => {
                crate::say!("a second signal: quitting at once");
                std::process::exit(EXIT_SIGNALLED);
            }
            Some(_) => {}
        }
        stop.store(true, Ordering::SeqCst);
    })
}
