//! SIGINT/SIGTERM flag for loops that do not sleep in a WaitSet (the real-time plant, the
//! launcher).

use std::sync::atomic::{AtomicBool, Ordering};
static TERM: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    TERM.store(true, Ordering::SeqCst);
}

/// Installs handlers for SIGINT and SIGTERM that set the flag.
pub fn install() {
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

pub fn terminated() -> bool {
    TERM.load(Ordering::SeqCst)
}

pub fn request() {
    TERM.store(true, Ordering::SeqCst);
}
