//! The heartbeat email: a regular "monitoring is running" message per structure.
//!
//! An alarm email that never leaves the server (a dead mail relay, a changed password, a full
//! disk on the relay) is noticed by nobody: the operators simply hear nothing, which is also
//! what a quiet dam sounds like. With `heartbeat_every` set, the daemon queues this message for
//! the structure's recipients at that interval, so that silence itself becomes the signal: when
//! the expected heartbeat does not arrive, the monitoring or its email path is down.
//!
//! In: a [`HeartbeatInput`] (what the store says about the structure now). Out: a [`Composed`]
//! message (text and HTML parts) with a stable Message-ID, queued and delivered like any alert
//! email. Pure: no I/O.

use chrono::{DateTime, Utc};
use lettre::message::{Mailbox, MultiPart};
use std::fmt::Write as _;

use super::mail::{Composed, MailError, RecipientLists, escape_html, message_builder, token};
use super::rules::Level;

/// A firing alert as the heartbeat lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct FiringAlert {
    /// Rule id or `system:` id.
    pub alert: String,
    /// Field id (`None`: the structure as a whole).
    pub field: Option<String>,
    /// The rule's level.
    pub level: Level,
    /// Since when it fires.
    pub since: Option<DateTime<Utc>>,
    /// Whether an operator acknowledged it.
    pub acknowledged: bool,
}

/// What the heartbeat of one structure reports.
#[derive(Debug, Clone)]
pub struct HeartbeatInput<'a> {
    /// Structure name.
    pub structure: &'a str,
    /// Heartbeats queued for this structure before this one (makes the Message-ID unique).
    pub sequence: u32,
    /// The configured interval.
    pub every: std::time::Duration,
    /// The previous heartbeat, if any.
    pub previous: Option<DateTime<Utc>>,
    /// Acquisition and processing time of the last accepted epoch, if any.
    pub last_epoch: Option<(DateTime<Utc>, DateTime<Utc>)>,
    /// `expect_every`, if configured.
    pub expect_every: Option<std::time::Duration>,
    /// Epochs accepted, and epochs failed or quarantined, since the previous heartbeat (since
    /// the structure was first watched, for the first one).
    pub accepted_since: u64,
    /// See `accepted_since`.
    pub failed_since: u64,
    /// Alerts firing now.
    pub firing: Vec<FiringAlert>,
    /// Emails of the whole daemon not yet delivered, and the oldest one's queue time.
    pub undelivered: u64,
    /// See `undelivered`.
    pub oldest_undelivered: Option<DateTime<Utc>>,
    /// Emails that failed for good (the server refused them).
    pub failed_emails: u64,
    /// The last database backup recorded (`damwatch backup`): when its copy was in place, and
    /// where.
    pub last_backup: Option<(DateTime<Utc>, String)>,
    /// When the running daemon started (`None`: not recorded, e.g. a heartbeat composed
    /// outside the daemon).
    pub daemon_since: Option<DateTime<Utc>>,
    /// Runs of the daemon started since the previous heartbeat (or since the structure was
    /// first watched) that stopped without a clean stop: crashes, kills, power cuts.
    pub unclean_stops: u64,
    /// When the last email sent went through the fallback relay (`[smtp.fallback]`): why the
    /// first relay did not take it.
    pub fallback_in_use: Option<String>,
    /// Why the daemon runs but does not monitor this structure now (its configured reference
    /// cannot be taken, its drop folder cannot be watched); `None`: it is monitored.
    pub not_monitored: Option<&'a str>,
    /// Sender.
    pub from: &'a Mailbox,
    /// Recipient lists: the heartbeat goes to both.
    pub recipients: &'a RecipientLists,
    /// Now.
    pub date: DateTime<Utc>,
}

/// A SQL `LIKE` pattern that matches the Message-ID of every heartbeat (and of no other email).
pub const HEARTBEAT_MESSAGE_ID_LIKE: &str = "<damwatch.%.heartbeat.%";

/// The Message-ID of heartbeat `sequence` of `structure`.
pub fn heartbeat_message_id(structure: &str, sequence: u32, from: &Mailbox) -> String {
    format!(
        "<damwatch.{}.heartbeat.{sequence}@{}>",
        token(structure),
        from.email.domain()
    )
}

/// A duration as the configuration writes it, in its largest whole unit (`7d`, `12h`, `90s`).
fn short(d: std::time::Duration) -> String {
    let s = d.as_secs();
    for (unit, n) in [("d", 86_400), ("h", 3_600), ("m", 60)] {
        if s >= n && s.is_multiple_of(n) {
            return format!("{}{unit}", s / n);
        }
    }
    format!("{s}s")
}

/// An age in days (or hours under two days, minutes under two hours).
fn age(from: DateTime<Utc>, to: DateTime<Utc>) -> String {
    let s = (to - from).num_seconds().max(0);
    if s >= 2 * 86_400 {
        format!("{:.1} days", s as f64 / 86_400.0)
    } else if s >= 2 * 3_600 {
        format!("{:.1} hours", s as f64 / 3_600.0)
    } else {
        format!("{} minutes", s / 60)
    }
}

fn ts(t: DateTime<Utc>) -> String {
    t.format("%Y-%m-%d %H:%M UTC").to_string()
}

/// The lines of the report, shared by the text and HTML parts (the HTML escapes them).
fn lines(input: &HeartbeatInput<'_>) -> (String, Vec<String>, Vec<String>) {
    let now = input.date;
    let mut head = match input.not_monitored {
        None => format!(
            "damwatch is running and watching {}. This message comes every {}: if one does \
             not arrive, the monitoring or its email path is down. Check the server \
             (`systemctl status damwatch`, `damwatch status`).",
            input.structure,
            short(input.every)
        ),
        Some(why) => format!(
            "damwatch is running, but {} is NOT MONITORED: {why}. No scan of it is processed \
             and no alarm can come from it until this is fixed. This message comes every {}.",
            input.structure,
            short(input.every)
        ),
    };
    if input.previous.is_none() {
        head.push_str(" This is the first heartbeat of this structure.");
    }
    let mut facts = Vec::new();
    match input.last_epoch {
        Some((acquired, processed)) => {
            let mut l = format!(
                "Last accepted epoch: acquired {}, processed {} ({} ago).",
                ts(acquired),
                ts(processed),
                age(processed, now)
            );
            if let Some(e) = input.expect_every {
                let due = chrono::TimeDelta::from_std(e)
                    .ok()
                    .and_then(|d| processed.checked_add_signed(d));
                if let Some(due) = due {
                    if due < now {
                        let _ = write!(l, " OVERDUE: the next was expected by {}.", ts(due));
                    } else {
                        let _ = write!(l, " The next is expected by {}.", ts(due));
                    }
                }
            }
            facts.push(l);
        }
        None => facts.push("No epoch has been accepted yet.".to_string()),
    }
    let since = match input.previous {
        Some(p) => format!("since the last heartbeat ({})", ts(p)),
        None => "since the structure was first watched".to_string(),
    };
    facts.push(format!(
        "Epochs {since}: {} accepted, {} failed or quarantined.",
        input.accepted_since, input.failed_since
    ));
    if input.failed_emails > 0 || input.undelivered > 0 {
        let mut l = format!(
            "Emails: {} not yet delivered, {} refused by the mail server.",
            input.undelivered, input.failed_emails
        );
        if let Some(t) = input.oldest_undelivered {
            let _ = write!(l, " The oldest waits since {}.", ts(t));
        }
        l.push_str(" See `damwatch status`.");
        facts.push(l);
    } else {
        facts.push("Emails: every earlier email was delivered.".to_string());
    }
    if let Some(why) = &input.fallback_in_use {
        facts.push(format!(
            "Mail relay: the last email went through the fallback relay, because the first \
             relay failed: {why}. Repair the first relay ([smtp], `damwatch test-email`): until \
             then the fallback is the only way out."
        ));
    }
    if let Some(t) = input.daemon_since {
        let mut l = format!("Daemon: running since {} ({} ago).", ts(t), age(t, now));
        match input.unclean_stops {
            0 => l.push_str(" No run stopped uncleanly since the last heartbeat."),
            n => {
                let _ = write!(
                    l,
                    " {n} run{} since the last heartbeat stopped without a clean stop (a crash, \
                     a kill, a power cut): see `journalctl -u damwatch`.",
                    if n == 1 { "" } else { "s" }
                );
            }
        }
        facts.push(l);
    }
    facts.push(match &input.last_backup {
        Some((at, path)) => format!(
            "Database backup: the last was written {} ({} ago) to {path}.",
            ts(*at),
            age(*at, now)
        ),
        None => "Database backup: none recorded. Enable damwatch-backup.timer or run \
                 `damwatch backup` (operator guide: Backups of the database)."
            .to_string(),
    });
    let alerts = input
        .firing
        .iter()
        .map(|a| {
            let mut l = format!(
                "{} {}{}",
                a.level.name().to_uppercase(),
                a.alert,
                a.field
                    .as_deref()
                    .map(|f| format!(" on field {f}"))
                    .unwrap_or_default()
            );
            if let Some(s) = a.since {
                let _ = write!(l, ", firing since {}", ts(s));
            }
            if a.acknowledged {
                l.push_str(", acknowledged");
            }
            l
        })
        .collect();
    (head, facts, alerts)
}

/// Composes the heartbeat email. Fails only if the message cannot be built.
pub fn compose_heartbeat(input: &HeartbeatInput<'_>) -> Result<Composed, MailError> {
    let (head, facts, alerts) = lines(input);
    let firing = input.firing.len();
    let subject = format!(
        "[HEARTBEAT] {}: {}, {}",
        input.structure,
        if input.not_monitored.is_some() {
            "NOT MONITORED"
        } else {
            "monitoring running"
        },
        match firing {
            0 => "no alert firing".to_string(),
            1 => "1 alert firing".to_string(),
            n => format!("{n} alerts firing"),
        }
    );
    let mut text = format!("{head}\n\n");
    for f in &facts {
        let _ = writeln!(text, "{f}");
    }
    text.push('\n');
    if alerts.is_empty() {
        text.push_str("Alerts firing: none.\n");
    } else {
        let _ = writeln!(text, "Alerts firing ({firing}):");
        for a in &alerts {
            let _ = writeln!(text, "  {a}");
        }
    }
    let _ = writeln!(
        text,
        "\nSent by damwatch {} at {}.",
        env!("CARGO_PKG_VERSION"),
        ts(input.date)
    );
    let mut html = format!("<p>{}</p>\n<ul>\n", escape_html(&head));
    for f in &facts {
        let _ = writeln!(html, "<li>{}</li>", escape_html(f));
    }
    html.push_str("</ul>\n");
    if alerts.is_empty() {
        html.push_str("<p>Alerts firing: none.</p>\n");
    } else {
        let _ = writeln!(html, "<p>Alerts firing ({firing}):</p>\n<ul>");
        for a in &alerts {
            let _ = writeln!(html, "<li>{}</li>", escape_html(a));
        }
        html.push_str("</ul>\n");
    }
    let _ = writeln!(
        html,
        "<p>Sent by damwatch {} at {}.</p>",
        env!("CARGO_PKG_VERSION"),
        escape_html(&ts(input.date))
    );

    // Everyone who gets any of the structure's emails: the path to each must be alive.
    let mut to: Vec<Mailbox> = Vec::new();
    for m in input
        .recipients
        .warning
        .iter()
        .chain(&input.recipients.alarm)
    {
        if !to.iter().any(|t| t.email == m.email) {
            to.push(m.clone());
        }
    }
    let message_id = heartbeat_message_id(input.structure, input.sequence, input.from);
    let message = message_builder(input.from, &subject, &message_id, input.date, &to)
        .multipart(MultiPart::alternative_plain_html(
            text.clone(),
            html.clone(),
        ))
        .map_err(|source| MailError::Build {
            structure: input.structure.to_string(),
            about: "a heartbeat email".to_string(),
            source,
        })?;
    Ok(Composed {
        message,
        message_id,
        subject,
        level: None,
        to,
        text,
        html,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input<'a>(from: &'a Mailbox, lists: &'a RecipientLists) -> HeartbeatInput<'a> {
        let t = |s: &str| DateTime::parse_from_rfc3339(s).map(|d| d.with_timezone(&Utc));
        HeartbeatInput {
            structure: "wall",
            sequence: 3,
            every: std::time::Duration::from_secs(7 * 86_400),
            previous: t("2026-12-01T08:00:00Z").ok(),
            last_epoch: t("2026-12-05T07:00:00Z")
                .ok()
                .zip(t("2026-12-05T07:10:00Z").ok()),
            expect_every: Some(std::time::Duration::from_secs(86_400)),
            accepted_since: 4,
            failed_since: 1,
            firing: vec![FiringAlert {
                alert: "tilt-trend-alarm".into(),
                field: Some("001_002".into()),
                level: Level::Alarm,
                since: t("2026-12-03T09:00:00Z").ok(),
                acknowledged: true,
            }],
            undelivered: 2,
            oldest_undelivered: t("2026-12-07T10:00:00Z").ok(),
            failed_emails: 0,
            last_backup: t("2026-12-08T03:15:00Z").ok().map(|at| {
                (
                    at,
                    "/var/backups/damwatch/damwatch-20261208T031500Z.db".into(),
                )
            }),
            daemon_since: t("2026-12-02T06:00:00Z").ok(),
            unclean_stops: 2,
            fallback_in_use: Some("sending to mail.example.org:587 failed at auth".into()),
            not_monitored: None,
            from,
            recipients: lists,
            date: t("2026-12-08T08:00:00Z").unwrap_or_default(),
        }
    }

    #[test]
    fn a_heartbeat_says_what_the_store_says_and_goes_to_every_recipient_once() {
        let from: Mailbox = "damwatch <damwatch@dam.example.org>".parse().unwrap();
        let a: Mailbox = "a@example.org".parse().unwrap();
        let b: Mailbox = "b@example.org".parse().unwrap();
        let lists = RecipientLists {
            warning: vec![a.clone()],
            alarm: vec![a.clone(), b.clone()],
        };
        let c = compose_heartbeat(&input(&from, &lists)).unwrap();
        assert_eq!(
            c.subject,
            "[HEARTBEAT] wall: monitoring running, 1 alert firing"
        );
        assert_eq!(c.message_id, "<damwatch.wall.heartbeat.3@dam.example.org>");
        assert_eq!(c.to, vec![a, b]);
        for want in [
            "comes every 7d",
            // 12-05 07:10 to 12-08 08:00: 3 days and 50 minutes.
            "processed 2026-12-05 07:10 UTC (3.0 days ago)",
            // Expected a day after the last one was processed: overdue by now.
            "OVERDUE: the next was expected by 2026-12-06 07:10 UTC",
            "since the last heartbeat (2026-12-01 08:00 UTC): 4 accepted, 1 failed",
            "2 not yet delivered, 0 refused",
            "ALARM tilt-trend-alarm on field 001_002, firing since 2026-12-03 09:00 UTC, acknowledged",
            // 03:15 to 08:00: 4 h 45 min.
            "Database backup: the last was written 2026-12-08 03:15 UTC (4.8 hours ago) to /var/backups/damwatch/damwatch-20261208T031500Z.db.",
            "Daemon: running since 2026-12-02 06:00 UTC (6.1 days ago). 2 runs since the last heartbeat stopped without a clean stop",
            "Mail relay: the last email went through the fallback relay, because the first relay failed: sending to mail.example.org:587 failed at auth.",
        ] {
            assert!(c.text.contains(want), "{want:?} not in:\n{}", c.text);
        }
        let raw = String::from_utf8(c.message.formatted()).unwrap();
        assert!(raw.contains("Message-ID: <damwatch.wall.heartbeat.3@dam.example.org>"));
    }

    #[test]
    fn a_heartbeat_of_a_structure_not_monitored_says_so_first() {
        let from: Mailbox = "damwatch@dam.example.org".parse().unwrap();
        let lists = RecipientLists {
            warning: vec!["a@example.org".parse().unwrap()],
            alarm: vec![],
        };
        let mut i = input(&from, &lists);
        let why = "its configured reference cannot be taken (ref.las: truncated)";
        i.not_monitored = Some(why);
        let c = compose_heartbeat(&i).unwrap();
        assert_eq!(c.subject, "[HEARTBEAT] wall: NOT MONITORED, 1 alert firing");
        assert!(
            c.text
                .contains("wall is NOT MONITORED: its configured reference")
        );
        assert!(c.text.contains("ref.las: truncated"));
        assert!(!c.text.contains("running and watching"));
    }

    #[test]
    fn a_quiet_first_heartbeat_says_so() {
        let from: Mailbox = "damwatch@dam.example.org".parse().unwrap();
        let lists = RecipientLists {
            warning: vec!["a@example.org".parse().unwrap()],
            alarm: vec![],
        };
        let mut i = input(&from, &lists);
        i.previous = None;
        i.last_epoch = None;
        i.firing.clear();
        i.undelivered = 0;
        i.oldest_undelivered = None;
        i.last_backup = None;
        i.unclean_stops = 0;
        i.fallback_in_use = None;
        let c = compose_heartbeat(&i).unwrap();
        assert_eq!(
            c.subject,
            "[HEARTBEAT] wall: monitoring running, no alert firing"
        );
        for want in [
            "first heartbeat",
            "No epoch has been accepted yet.",
            "since the structure was first watched",
            "every earlier email was delivered",
            "Alerts firing: none.",
            "Database backup: none recorded.",
            "No run stopped uncleanly since the last heartbeat.",
        ] {
            assert!(c.text.contains(want), "{want:?} not in:\n{}", c.text);
        }
        assert!(c.html.contains("<li>No epoch has been accepted yet.</li>"));
        assert!(!c.text.contains("Mail relay:"), "{}", c.text);
    }
}
