//! systemd integration: `READY=1` once migrations ran and the watchers are armed, `STATUS=`
//! after each epoch, and watchdog pings when the unit sets `WatchdogSec=`. Outside systemd
//! (no `NOTIFY_SOCKET`) every call is a no-op.

use std::time::Duration;

use sd_notify::NotifyState;

/// Tells systemd the daemon is ready.
pub fn ready() {
    let _ = sd_notify::notify(&[NotifyState::Ready]);
}

/// Sets the status line shown by `systemctl status`.
pub fn status(text: &str) {
    let _ = sd_notify::notify(&[NotifyState::Status(text)]);
}

/// How often, before READY=1, the daemon asks for more start-up time while its work moves.
pub const START_EXTEND_EVERY: Duration = Duration::from_secs(30);

/// How much more start-up time each request asks for: three of its intervals, so one late
/// request does not let the timeout run out.
pub const START_EXTEND_BY: Duration = Duration::from_secs(90);

/// Asks systemd to extend the start timeout to [`START_EXTEND_BY`] from now (a configured
/// reference is processed before READY=1 and may take minutes).
pub fn extend_start_timeout() {
    let usec = u32::try_from(START_EXTEND_BY.as_micros()).unwrap_or(u32::MAX);
    let _ = sd_notify::notify(&[NotifyState::ExtendTimeoutUsec(usec)]);
}

/// Tells systemd the daemon is stopping.
pub fn stopping() {
    let _ = sd_notify::notify(&[NotifyState::Stopping]);
}

/// How often the daemon checks in with the watchdog when `WATCHDOG_USEC` is set: a quarter of
/// the interval (systemd advises pinging at half). Idle, it pings at every check; during an
/// epoch only if the work moved since the previous check ([`crate::progress`]), so a stall of
/// up to three quarters of the interval (a busy database lock: 30 s of a 60 s watchdog) is
/// survived and a longer one restarts the daemon.
pub fn watchdog_interval() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
    (usec > 0).then(|| Duration::from_micros(usec / 4))
}

/// One watchdog ping.
pub fn watchdog() {
    let _ = sd_notify::notify(&[NotifyState::Watchdog]);
}
