//! Telling the operators that monitoring is interrupted, when the database is what failed.
//!
//! Every alert email goes through the outbox, a table of the database, so that none is lost.
//! When an epoch cannot be processed at all because storing fails (a full disk, a damaged or
//! read-only database file, a lock held for longer than the busy timeout), that path is closed
//! too: nothing is recorded, the file stays and is retried every `rescan_every`, and without
//! this module nobody would hear of it until someone read the journal. Here the daemon sends a
//! plain-text email **directly** (not through the outbox) to every recipient of the structure,
//! alarm and warning lists both: when the retry of a failed epoch fails too (one failure alone
//! may be a passing lock, or a re-baseline made while the epoch was compared; the retry comes
//! `rescan_every` later), then at most once every [`RESEND_EVERY`] while it lasts, and one
//! "resumed" email when an epoch of the structure is processed again. These emails carry no result (there is none to trace); the journal has the
//! same lines. A failed send is logged and tried again at the next failure.
//!
//! The time-driven checks (overdue, reminders, disk space) run on their own clock and can fail
//! while no scan arrives; they have their own state and emails ("the periodic checks fail"),
//! since a check that reads fine says nothing about epochs that fail to be written.
//!
//! Files rejected for what they contain are not this: they are stored as failed epochs and
//! reported through the outbox (`system:epoch_failed`).

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};

use chrono::{DateTime, Utc};
use lettre::Message;
use lettre::message::Mailbox;

use crate::alert::mail::{RecipientLists, token};
use crate::alert::rules::fmt_span;

/// `d` as the alert messages say spans.
fn span(d: Duration) -> String {
    fmt_span(chrono::TimeDelta::from_std(d).unwrap_or(chrono::TimeDelta::MAX))
}

/// How often the interruption email is repeated while processing keeps failing.
pub const RESEND_EVERY: Duration = Duration::from_secs(24 * 3600);

/// The interruption state of one structure.
#[derive(Debug, Default)]
pub struct Interruption {
    /// When the current run of failures began (wall clock, for the email).
    since: Option<DateTime<Utc>>,
    /// Failures in the current run.
    failures: u64,
    /// When the last interruption email was handed to the mailer.
    last_sent: Option<Instant>,
    /// Set by the sending task when that email failed: the next failure tries again.
    send_failed: Arc<AtomicBool>,
}

impl Interruption {
    /// Records a failure; true when an interruption email is due now: from the second failure
    /// of a run on (the retry failed too), if none was sent yet or [`RESEND_EVERY`] has passed
    /// since the last one.
    pub fn failed(&mut self, now: Instant) -> bool {
        self.since.get_or_insert_with(Utc::now);
        self.failures += 1;
        if self.send_failed.swap(false, Ordering::Relaxed) {
            self.last_sent = None;
        }
        self.failures >= 2
            && self
                .last_sent
                .is_none_or(|t| now.duration_since(t) >= RESEND_EVERY)
    }

    /// Notes that the interruption email was handed over at `now`; returns the flag its
    /// sender sets when the email fails (the next failure then sends again).
    pub fn sent(&mut self, now: Instant) -> Arc<AtomicBool> {
        self.last_sent = Some(now);
        self.send_failed.clone()
    }

    /// When the current run of failures began and how many failures it has: `None` when
    /// processing works.
    pub fn current(&self) -> Option<(DateTime<Utc>, u64)> {
        self.since.map(|s| (s, self.failures))
    }

    /// Records a success: the run of failures, if any, is over. Returns whether an
    /// interruption email had gone out for it (then a "resumed" email is due).
    pub fn succeeded(&mut self) -> bool {
        let told = self.since.is_some()
            && self.last_sent.is_some()
            && !self.send_failed.load(Ordering::Relaxed);
        *self = Self::default();
        told
    }
}

/// Every address of `lists`, alarm list first, each once.
fn everyone(lists: &RecipientLists) -> Vec<Mailbox> {
    let mut to: Vec<Mailbox> = Vec::new();
    for m in lists.alarm.iter().chain(&lists.warning) {
        if !to.iter().any(|t| t.email == m.email) {
            to.push(m.clone());
        }
    }
    to
}

fn build(
    from: &Mailbox,
    lists: &RecipientLists,
    subject: String,
    tag: &str,
    body: String,
) -> Result<Message, lettre::error::Error> {
    direct_message(
        from,
        &everyone(lists),
        subject,
        tag,
        body,
        SystemTime::now(),
    )
}

/// A plain-text email sent directly, not through the outbox (this module's emails, and the
/// one of `damwatch notify-down`): Message-ID `<damwatch.TAG.MILLISECONDS@FROM-DOMAIN>`,
/// dated `at`.
pub fn direct_message(
    from: &Mailbox,
    to: &[Mailbox],
    subject: String,
    tag: &str,
    body: String,
    at: SystemTime,
) -> Result<Message, lettre::error::Error> {
    let stamp = at
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    let mut b = Message::builder()
        .from(from.clone())
        .subject(subject)
        .message_id(Some(format!(
            "<damwatch.{tag}.{stamp}@{}>",
            from.email.domain()
        )))
        .date(at)
        .user_agent(format!("damwatch {}", env!("CARGO_PKG_VERSION")));
    for m in to {
        b = b.to(m.clone());
    }
    b.body(body)
}

/// The email saying that epochs of `structure` cannot be processed (`file`: the epoch that
/// failed), or, without a file, that its time-driven checks fail.
#[allow(clippy::too_many_arguments)]
pub fn interrupted_message(
    from: &Mailbox,
    lists: &RecipientLists,
    structure: &str,
    file: Option<&Path>,
    error: &str,
    since: DateTime<Utc>,
    failures: u64,
    retry_every: Duration,
) -> Result<Message, lettre::error::Error> {
    let Some(file) = file else {
        let subject =
            format!("[SYSTEM] {structure}: monitoring interrupted: the periodic checks fail");
        let body = format!(
            "damwatch cannot run its periodic checks of {structure} (overdue scans, reminders of \
             firing alerts, free disk space): a missing scan or a full disk would not be \
             reported.\n\n\
             Error:   {error}\n\
             Since:   {} ({failures} failed checks)\n\n\
             The checks run again every {}. Check the database file of damwatch and its disk \
             (`damwatch status`, `journalctl -u damwatch`).\n\
             This message is sent directly, not through the database; it is repeated every {} \
             hours while the problem lasts, and a message follows when the checks work again.\n",
            since.format("%Y-%m-%d %H:%M UTC"),
            span(retry_every),
            RESEND_EVERY.as_secs() / 3600,
        );
        return build(
            from,
            lists,
            subject,
            &format!("checks-interrupted.{}", token(structure)),
            body,
        );
    };
    let subject =
        format!("[SYSTEM] {structure}: monitoring interrupted: epochs cannot be processed");
    let body = format!(
        "damwatch cannot process the epochs of {structure}: no new results are stored and no \
         deformation alarm can be raised for it until this is fixed.\n\n\
         File:    {}\n\
         Error:   {error}\n\
         Since:   {} ({failures} failed attempt{})\n\n\
         The file is kept in the drop folder and tried again every {}. Check the disk space and \
         the database file of damwatch (`damwatch status`, `journalctl -u damwatch`). If the \
         error is about this one file rather than the database, move the file out of the drop \
         folder (later scans are processed meanwhile) and tell the engineer.\n\
         This message is sent directly, not through the database; it is repeated every {} \
         hours while the problem lasts, and a message follows when processing works again.\n",
        file.display(),
        since.format("%Y-%m-%d %H:%M UTC"),
        if failures == 1 { "" } else { "s" },
        span(retry_every),
        RESEND_EVERY.as_secs() / 3600,
    );
    build(
        from,
        lists,
        subject,
        &format!("interrupted.{}", token(structure)),
        body,
    )
}

/// The email saying that processing of `structure` works again (`file`: the epoch stored), or,
/// without a file, that its time-driven checks work again.
pub fn resumed_message(
    from: &Mailbox,
    lists: &RecipientLists,
    structure: &str,
    file: Option<&Path>,
) -> Result<Message, lettre::error::Error> {
    let Some(file) = file else {
        return build(
            from,
            lists,
            format!("[SYSTEM] {structure}: monitoring resumed: the periodic checks work again"),
            &format!("checks-resumed.{}", token(structure)),
            format!(
                "damwatch runs its periodic checks of {structure} again (overdue scans, \
                 reminders, free disk space).\n"
            ),
        );
    };
    let subject = format!("[SYSTEM] {structure}: monitoring resumed");
    let body = format!(
        "damwatch processes the epochs of {structure} again: {} was stored. Epochs that \
         arrived meanwhile are processed in order of acquisition; their alerts are emailed as \
         usual.\n",
        file.display()
    );
    build(
        from,
        lists,
        subject,
        &format!("resumed.{}", token(structure)),
        body,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_retry_sends_then_once_a_day_and_success_ends_the_run() {
        let t0 = Instant::now();
        let later = |s: u64| t0 + Duration::from_secs(s);
        let mut i = Interruption::default();
        assert!(!i.failed(t0), "one failure alone is not reported");
        assert!(i.failed(later(600)), "its retry failed too");
        i.sent(later(600));
        assert!(!i.failed(later(1200)));
        assert!(i.failed(later(600) + RESEND_EVERY));
        assert_eq!(i.current().map(|c| c.1), Some(4));
        assert!(
            i.succeeded(),
            "a run that was emailed asks for a resumed email"
        );
        assert!(i.current().is_none());
        // A send that failed: the next failure sends again, and a run whose only email failed
        // ends without a resumed email.
        assert!(!i.failed(t0));
        assert!(i.failed(t0));
        let flag = i.sent(t0);
        assert!(!i.failed(t0));
        flag.store(true, Ordering::Relaxed);
        assert!(i.failed(t0), "the email failed: sent again");
        i.sent(t0).store(true, Ordering::Relaxed);
        assert!(!i.succeeded());
        // A run that was not emailed (a passing failure) ends without a resumed email.
        assert!(!i.failed(t0));
        assert!(!i.succeeded());
        assert!(!i.failed(t0));
        assert!(i.failed(t0));
        assert!(!i.succeeded());
    }
}
