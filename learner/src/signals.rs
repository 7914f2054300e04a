//! SIGINT, SIGTERM and SIGHUP as one flag that every long command of the process
//! watches (a process may install only one handler, and a campaign runs
//! training and evaluation in turn).

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, OnceLock};

/// A command that stores nothing, stopped by SIGINT or SIGTERM (exit 130).
#[derive(Debug, thiserror::Error)]
#[error("stopped by a signal: {0}")]
pub struct Stopped(pub &'static str);

static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// Whether a signal has asked this process to stop (false where nothing
/// watches for one: no handler is installed by asking).
pub fn stop_requested() -> bool {
    FLAG.get()
        .is_some_and(|f| f.load(std::sync::atomic::Ordering::SeqCst))
}

/// The process's stop flag, set by SIGINT or SIGTERM; the handler is
/// installed on the first call.
pub fn stop_flag() -> Arc<AtomicBool> {
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        if let Err(e) = actor::signals::on_signals(f) {
            tracing::warn!("cannot catch SIGINT/SIGTERM: {e}");
        }
        flag
    })
    .clone()
}
