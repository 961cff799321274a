//! Fault injection for tests (cargo feature `fault-injection`, off in release builds): a test
//! arms a panic for one frame of a named session, and the engine job that tracks that frame
//! panics as a bug in the engine would. Nothing a client sends can arm it.

use std::sync::Mutex;

/// Armed faults: (session name, frame sequence).
static ARMED: Mutex<Vec<(String, u64)>> = Mutex::new(Vec::new());

/// Makes the engine job that tracks frame `sequence` of the session named `session_name` panic
/// (once).
pub fn panic_on_frame(session_name: &str, sequence: u64) {
    ARMED.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push((session_name.to_string(), sequence));
}

/// Panics when a fault is armed for this frame (called inside the engine job).
pub(crate) fn check_frame(session_name: &str, sequence: u64) {
    let mut armed = ARMED.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some(position) = armed.iter().position(|(name, s)| name == session_name && *s == sequence) {
        armed.remove(position);
        drop(armed);
        panic!("injected fault: session {session_name:?}, frame {sequence}");
    }
}
