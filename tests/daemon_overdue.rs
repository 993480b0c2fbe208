#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `expect_every` through the real `damwatch run` binary: after one accepted epoch and then
//! silence, exactly one overdue email (not one per check); the next accepted epoch resolves it
//! with one more email. And `repeat_every`: a firing alert is reminded by a time-driven email
//! between epochs. Emails go through the file transport (no SMTP server needed).

mod daemon_support;

use std::time::Duration;

use daemon_support::{
    Daemon, Db, drop_epoch, eml_files, header, las_works, plain, wait_until, wall,
};

/// `expect_every` of the test structure, seconds. The daemon checks every tenth of it (300 ms),
/// so the 2 s of silence after the overdue email below span about 6 more checks.
const EXPECT_S: i64 = 3;

#[test]
fn one_overdue_email_after_expect_every_then_resolved_by_the_next_epoch() {
    let test = "one_overdue_email_after_expect_every_then_resolved_by_the_next_epoch";
    let dir = tempfile::tempdir().unwrap();
    let drop = dir.path().join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let first = drop_epoch(&drop, &wall(0, &[]));
    if !las_works(test, &first) {
        return;
    }
    let cfg = dir.path().join("damwatch.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"
version = 1
[store]
path = "damwatch.db"
[daemon]
settle = "100ms"
rescan_every = "1s"
[smtp]
transport = "file"
outbox_dir = "outbox"
from = "damwatch <damwatch@dam.example.org>"
[[structure]]
name = "wall"
drop = "drop"
surface = "concrete"
field_size = 2.0
expect_every = "{EXPECT_S}s"
  [structure.recipients]
  warning = ["eng@dam.example.org"]
"#
        ),
    )
    .unwrap();
    let outbox = dir.path().join("outbox");
    let db = Db::new(&dir.path().join("damwatch.db"));
    let mut d = Daemon::start(&cfg, &dir.path().join("daemon.log"));

    assert!(
        wait_until(Duration::from_secs(60), || db
            .count("SELECT COUNT(*) FROM epochs WHERE status = 'accepted'")
            == 1),
        "the first epoch was not accepted; log:\n{}",
        d.log_text()
    );
    // The reference raises nothing: no email until the structure is overdue.
    assert!(
        wait_until(Duration::from_secs(EXPECT_S as u64 + 15), || eml_files(
            &outbox
        )
        .len()
            == 1),
        "no overdue email; log:\n{}",
        d.log_text()
    );
    std::thread::sleep(Duration::from_secs(2));
    let mails = eml_files(&outbox);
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
    drop_epoch(&drop, &wall(1, &[]));
    assert!(
        wait_until(Duration::from_secs(60), || eml_files(&outbox).len() == 2),
        "no resolution email; log:\n{}",
        d.log_text()
    );
    let st = d.stop(Duration::from_secs(10));
    assert!(st.success(), "exit {st}");
    let mails = eml_files(&outbox);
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
    let dir = tempfile::tempdir().unwrap();
    let drop = dir.path().join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let first = drop_epoch(&drop, &wall(0, &[]));
    if !las_works(test, &first) {
        return;
    }
    // 20 mm against a 10 mm limit: fires (margin derived in daemon_signals).
    drop_epoch(&drop, &wall(1, &[("001_002", 0.020)]));
    let cfg = dir.path().join("damwatch.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"
version = 1
[store]
path = "damwatch.db"
[daemon]
settle = "100ms"
[smtp]
transport = "file"
outbox_dir = "outbox"
from = "damwatch <damwatch@dam.example.org>"
[[structure]]
name = "wall"
drop = "drop"
surface = "concrete"
field_size = 2.0
  [structure.recipients]
  warning = ["eng@dam.example.org"]
  [[structure.rule]]
  name = "moved"
  metric = "offset"
  level = "warning"
  above = 0.01
  repeat_every = "{REPEAT_S}s"
"#
        ),
    )
    .unwrap();
    let outbox = dir.path().join("outbox");
    let db = Db::new(&dir.path().join("damwatch.db"));
    let mut d = Daemon::start(&cfg, &dir.path().join("daemon.log"));
    assert!(
        wait_until(Duration::from_secs(60), || eml_files(&outbox).len() == 2),
        "no firing and reminder emails; log:\n{}",
        d.log_text()
    );
    let st = d.stop(Duration::from_secs(10));
    assert!(st.success(), "exit {st}");
    let mails = eml_files(&outbox);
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
