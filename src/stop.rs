//! A request to stop long work at its next safe point: training after the step it is
//! on (with a checkpoint written, so `--resume` goes on from there), `prepare` after the
//! snippet it is writing (a second run lists the finished snippets and goes on).
//!
//! One flag for the process, as a signal is one for the process: the Python package
//! sets it when Python sees Ctrl-C while a job runs on another thread; nothing in the
//! library sets it by itself.

use std::sync::atomic::{AtomicBool, Ordering};

static STOP_REQUESTED: AtomicBool = AtomicBool::new(false);

/// Asks the running job (and any started before [`clear_stop_request`]) to stop at its
/// next safe point with [`crate::Error::Interrupted`].
pub fn request_stop() {
    STOP_REQUESTED.store(true, Ordering::SeqCst);
}

/// Withdraws a stop request: call it before starting a job.
pub fn clear_stop_request() {
    STOP_REQUESTED.store(false, Ordering::SeqCst);
}

/// Whether a stop has been requested since the last [`clear_stop_request`].
pub fn stop_requested() -> bool {
    STOP_REQUESTED.load(Ordering::SeqCst)
}
