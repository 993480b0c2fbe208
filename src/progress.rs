//! A process-wide count of steps of long-running work, for liveness.
//!
//! The daemon tells systemd's watchdog it is alive. While it works on an epoch its event loop
//! waits for that work, so "alive" has to mean "the work moves": a large LAZ file takes minutes
//! to decode, the trend update of a big structure with a long history minutes more, and a
//! daemon that pinged only from its idle loop would be killed by the watchdog in the middle of
//! such an epoch, restarted, and killed again on the same file, for ever. So the steps of that
//! work [`tick`] this counter (a chunk of points read in a pass, a MiB hashed, a trend series,
//! a store statement, a row of a series read), and the daemon pings during an epoch only when
//! the count moved since its last check. A step that hangs (a read stuck on a dead network
//! mount, a deadlock) stops the count, the pings stop, and the watchdog restarts the daemon as
//! it should.
//!
//! Plain std, no async: the numerical core ticks it from any thread. A tick is one relaxed
//! atomic add, made once per chunk or row, not per point.

use std::sync::atomic::{AtomicU64, Ordering};

static TICKS: AtomicU64 = AtomicU64::new(0);

/// Counts one step of work.
pub fn tick() {
    TICKS.fetch_add(1, Ordering::Relaxed);
}

/// The steps counted so far (only its changes mean anything).
pub fn ticks() -> u64 {
    TICKS.load(Ordering::Relaxed)
}
