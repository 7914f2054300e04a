//! SIGINT and SIGTERM: the first asks the process to stop where it can, the
//! second quits it at once.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Exit status of a process quit by a second signal (128 + SIGINT).
pub const EXIT_SIGNALLED: i32 = 130;

/// Sets `stop` on the first SIGINT or SIGTERM, and exits on the second: the
/// way out of a stretch that does not look at the flag (a long episode, a
/// validation, a full queue). What was being written then is lost, but no
/// file is left half-written: each is written whole to a temporary file and
/// renamed over the old one.
pub fn on_signals(stop: Arc<AtomicBool>) -> Result<(), ctrlc::Error> {
    let signalled = AtomicBool::new(false);
    ctrlc::set_handler(move || {
        if signalled.swap(true, Ordering::SeqCst) {
            eprintln!("a second signal: quitting at once");
            std::process::exit(EXIT_SIGNALLED);
        }
        stop.store(true, Ordering::SeqCst);
    })
}
