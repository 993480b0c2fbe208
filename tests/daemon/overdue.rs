#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `expect_every` through the real `damwatch run` binary: after one accepted epoch and then
//! silence, exactly one overdue email (not one per check); the next accepted epoch resolves it
//! with one more email. And `repeat_every`: a firing alert is reminded by a time-driven email
//! between epochs. Emails go through the file transport (no SMTP server needed).

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, eml_files, header, moved_rule, plain, wall};

/// `expect_every` of the test structure, seconds. The daemon checks every tenth of it (300 ms),
/// so the 2 s of silence after the overdue email below span about 6 more checks.
const EXPECT_S: i64 = 3;

#[test]
fn one_overdue_email_after_expect_every_then_resolved_by_the_next_epoch() {
    let test = "one_overdue_email_after_expect_every_then_resolved_by_the_next_epoch";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let expect_every = format!("{EXPECT_S}s");
    let cfg = site.write_config(&SiteConfig {
        expect_every: Some(&expect_every),
        ..SiteConfig::default()
    });
    let (drop, outbox, db) = (&site.drop, &site.outbox, &site.db);
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "the first epoch was not accepted",
        || site.accepted() == 1,
    );
    // The reference raises nothing: no email until the structure is overdue.
    d.wait_for(
        Duration::from_secs(EXPECT_S as u64 + 15),
        "no overdue email",
        || eml_files(outbox).len() == 1,
    );
    std::thread::sleep(Duration::from_secs(2));
    let mails = eml_files(outbox);
    assert_eq!(mails.len(), 1, "one overdue email, not one per check");
    let subject = header(&mails[0], "Subject");
    assert!(subject.starts_with("[WARNING] wall: overdue"), "{subject}");
    assert!(
        plain(&mails[0]).contains("no accepted epoch since"),
        "{}",
        plain(&mails[0])
    );
    // It fired no earlier than expect_every after the epoch was processed.
    let times = db.rows(
        "SELECT (julianday(t.at) - julianday(e.processed_at)) * 86400.0 \
         FROM alert_transitions t, epochs e WHERE t.transition_json LIKE '%system:overdue%'",
    );
    assert_eq!(times.len(), 1, "{times:?}");
    let late_s: f64 = times[0][0].parse().unwrap();
    assert!(late_s >= EXPECT_S as f64, "fired after {late_s} s");
    // The time-driven email belongs to no epoch.
    assert_eq!(
        db.rows("SELECT epoch_id FROM outbox")
            .iter()
            .map(|r| r[0].clone())
            .collect::<Vec<_>>(),
        vec![String::new()]
    );

    // A new accepted epoch resolves it: one more email, [RESOLVED].
    drop_epoch(drop, &wall(1, &[]));
    d.wait_for(Duration::from_secs(60), "no resolution email", || {
        eml_files(outbox).len() == 2
    });
    d.stop_ok();
    let mails = eml_files(outbox);
    assert_eq!(mails.len(), 2);
    let resolved = mails
        .iter()
        .find(|m| header(m, "Subject").starts_with("[RESOLVED]"))
        .unwrap_or_else(|| panic!("no [RESOLVED] email"));
    assert!(plain(resolved).contains("arrived"), "{}", plain(resolved));
    let kinds: Vec<String> = db
        .rows(
            "SELECT json_extract(transition_json, '$.kind') FROM alert_transitions \
             WHERE json_extract(transition_json, '$.alert') = 'system:overdue' ORDER BY id",
        )
        .into_iter()
        .map(|r| r[0].clone())
        .collect();
    assert_eq!(kinds, ["firing", "resolved"]);
}

/// `repeat_every` of the reminder test, seconds (the daemon checks every 200 ms then).
const REPEAT_S: i64 = 2;

#[test]
fn a_firing_alert_is_reminded_between_epochs_by_a_time_driven_email() {
    let test = "a_firing_alert_is_reminded_between_epochs_by_a_time_driven_email";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // 20 mm against a 10 mm limit: fires (margin derived in daemon_signals).
    drop_epoch(&site.drop, &wall(1, &[("001_002", 0.020)]));
    let repeat_every = format!("{REPEAT_S}s");
    let cfg = site.write_config(&SiteConfig {
        rescan_every: None,
        rules: moved_rule(Some(&repeat_every)),
        ..SiteConfig::default()
    });
    let (outbox, db) = (&site.outbox, &site.db);
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "no firing and reminder emails",
        || eml_files(outbox).len() == 2,
    );
    d.stop_ok();
    let mails = eml_files(outbox);
    let ids: Vec<String> = mails.iter().map(|m| header(m, "Message-ID")).collect();
    let firing = mails
        .iter()
        .find(|m| header(m, "Subject").contains("1 field firing"))
        .unwrap_or_else(|| panic!("no firing email: {ids:?}"));
    let reminder = mails
        .iter()
        .find(|m| header(m, "Subject").contains("1 still firing"))
        .unwrap_or_else(|| panic!("no reminder email: {ids:?}"));
    assert!(!header(firing, "Message-ID").contains(".time."));
    assert!(
        header(reminder, "Message-ID").starts_with("<damwatch.wall.time.0@"),
        "{ids:?}"
    );
    assert!(plain(reminder).contains("001_002"), "{}", plain(reminder));
    // The reminder came no earlier than repeat_every after the firing, and from no epoch.
    let rows = db.rows(
        "SELECT json_extract(transition_json, '$.kind'), epoch_id, \
         (julianday(at) - julianday((SELECT MIN(at) FROM alert_transitions))) * 86400.0 \
         FROM alert_transitions WHERE notify ORDER BY id",
    );
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(
        (rows[0][0].as_str(), rows[1][0].as_str()),
        ("firing", "reminder")
    );
    assert!(!rows[0][1].is_empty() && rows[1][1].is_empty(), "{rows:?}");
    let after_s: f64 = rows[1][2].parse().unwrap();
    assert!(after_s >= REPEAT_S as f64, "reminded after {after_s} s");
}

/// A structure whose scanner never delivers is overdue too: the daemon counts from when it
/// first watched the structure (its row is created at start), not from an epoch that never
/// came.
#[test]
fn a_structure_that_never_got_an_epoch_is_overdue_after_expect_every() {
    let test = "a_structure_that_never_got_an_epoch_is_overdue_after_expect_every";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // Nothing in the drop folder at all.
    std::fs::remove_file(&site.first).unwrap();
    let expect_every = format!("{EXPECT_S}s");
    let cfg = site.write_config(&SiteConfig {
        expect_every: Some(&expect_every),
        ..SiteConfig::default()
    });
    let (outbox, db) = (&site.outbox, &site.db);
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(EXPECT_S as u64 + 15),
        "no overdue email for a structure without epochs",
        || eml_files(outbox).len() == 1,
    );
    d.stop_ok();
    let mails = eml_files(outbox);
    assert_eq!(mails.len(), 1);
    assert!(
        header(&mails[0], "Subject").starts_with("[WARNING] wall: overdue"),
        "{}",
        header(&mails[0], "Subject")
    );
    // No earlier than expect_every after the structure's row was made at start.
    let times = db.rows(
        "SELECT (julianday(t.at) - julianday(s.created_at)) * 86400.0 \
         FROM alert_transitions t, structures s WHERE t.transition_json LIKE '%system:overdue%'",
    );
    assert_eq!(times.len(), 1, "{times:?}");
    let late_s: f64 = times[0][0].parse().unwrap();
    assert!(late_s >= EXPECT_S as f64, "fired after {late_s} s");
    assert!(db.rows("SELECT id FROM epochs").is_empty());
}
