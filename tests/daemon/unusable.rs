#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A field that loses its data through the real `damwatch run` binary: a field usable in the
//! previous epoch and unusable now raises the system alert `system:field_unusable` (the daemon
//! reads the previous epoch's statuses for it), and it resolves when the field is usable again.
//!
//! Wall of 5 × 3 fields (2 m), no rules. Epochs 0 (reference) and 1 are whole; in epoch 2 an
//! opening covers the middle field 001_002 (u 4–6 m, v 2–4 m: the middle column and row, so
//! the same field whichever way the frame's axes run), which then has no points; epoch 3 is
//! whole again.
//!
//! The alert is a warning by default (to the engineers only); `unusable_field = "alarm"` makes
//! it an alarm, to the alarm list as well, for a structure whose surface is always in view.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, eml_files, header, mail_with, plain, wall};
use damwatch::cluster::grid::Rect;

#[test]
fn a_field_that_loses_its_data_raises_a_system_alert_and_resolves_when_it_is_back() {
    loses_its_data(
        "a_field_that_loses_its_data_raises_a_system_alert_and_resolves_when_it_is_back",
        None,
    );
}

#[test]
fn a_field_that_loses_its_data_is_an_alarm_where_so_configured() {
    loses_its_data(
        "a_field_that_loses_its_data_is_an_alarm_where_so_configured",
        Some("alarm"),
    );
}

/// The scenario of the file's doc, with `unusable_field` set to `level` (`None`: not set,
/// warning) and alarm recipients configured.
fn loses_its_data(test: &str, level: Option<&str>) {
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let keys = level.map_or(String::new(), |l| format!("unusable_field = \"{l}\"\n"));
    let cfg = site.write_config(&SiteConfig {
        structure: &keys,
        alarm_recipients: true,
        ..SiteConfig::default()
    });
    let (drop, outbox, db) = (&site.drop, &site.outbox, &site.db);
    let mut d = site.start_with_reference(&cfg);
    drop_epoch(drop, &wall(1, &[]));
    d.wait_for(Duration::from_secs(60), "epoch 1 not accepted", || {
        site.accepted() == 2
    });
    // Nothing changed and no rules: no email.
    assert!(eml_files(outbox).is_empty());

    let mut covered = wall(2, &[]);
    covered.holes.push(Rect {
        u0: 4.0,
        v0: 2.0,
        u1: 6.0,
        v1: 4.0,
    });
    drop_epoch(drop, &covered);
    d.wait_for(Duration::from_secs(60), "epoch 2 not reported", || {
        site.accepted() == 3 && eml_files(outbox).len() == 1
    });
    let m = &eml_files(outbox)[0];
    let t = plain(m);
    assert!(t.contains("001_002"), "names the field: {t}");
    let (to, subject) = (header(m, "To"), header(m, "Subject"));
    assert!(subject.contains("1 field unusable"), "{subject}");
    if level == Some("alarm") {
        assert!(
            to.contains("safety@dam.example.org"),
            "to the alarm list: {to}"
        );
        assert!(subject.starts_with("[ALARM]"), "{subject}");
    } else {
        assert!(!to.contains("safety@"), "not to the alarm list: {to}");
        assert!(subject.starts_with("[WARNING]"), "{subject}");
    }
    // The alert transitions stored with the latest epoch.
    let transitions = || db.latest_transitions();
    let t2 = transitions();
    assert_eq!(
        t2,
        [("system:field_unusable".to_string(), "firing".to_string())],
        "subject {:?}",
        header(m, "Subject")
    );

    drop_epoch(drop, &wall(3, &[]));
    d.wait_for(Duration::from_secs(60), "epoch 3 not reported", || {
        site.accepted() == 4 && eml_files(outbox).len() == 2
    });
    d.stop_ok();
    assert_eq!(
        transitions(),
        [("system:field_unusable".to_string(), "resolved".to_string())]
    );
}

#[test]
fn an_epoch_with_no_point_in_any_field_fails_and_stays_out_of_the_trends() {
    let test = "an_epoch_with_no_point_in_any_field_fails_and_stays_out_of_the_trends";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig::default());
    let (drop, db) = (&site.drop, &site.db);
    let mut d = site.start_with_reference(&cfg);
    drop_epoch(drop, &wall(1, &[]));
    d.wait_for(Duration::from_secs(60), "epoch 1 not accepted", || {
        site.accepted() == 2
    });
    let trends_before = db.count("SELECT COUNT(*) FROM field_trends");
    // A scan of somewhere else (another structure's, or one not registered to the site's
    // coordinates): the same wall 1 km further along x, so no point lies in any field.
    let mut elsewhere = wall(2, &[]);
    elsewhere.origin[0] += 1000.0;
    let path = drop_epoch(drop, &elsewhere);
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    d.wait_for(Duration::from_secs(60), "the epoch was not failed", || {
        db.count("SELECT COUNT(*) FROM epochs WHERE status = 'failed'") == 1
    });
    // The epoch-failed alert tells the operators, naming the file.
    d.wait_for(Duration::from_secs(30), "no epoch-failed email", || {
        mail_with(&site.outbox, "epoch failed").is_some()
    });
    d.stop_ok();
    let rows = db.rows("SELECT id, error FROM epochs WHERE status = 'failed'");
    let (id, error) = (&rows[0][0], &rows[0][1]);
    assert!(error.contains(&name), "{error}");
    assert!(
        error.contains("lies in a field of the structure"),
        "{error}"
    );
    let mail = plain(&mail_with(&site.outbox, "epoch failed").unwrap());
    assert!(mail.contains(&name), "{mail}");
    // Nothing of it is stored as a measurement, and the trends are those of before.
    assert_eq!(site.accepted(), 2);
    assert_eq!(
        db.count("SELECT COUNT(*) FROM field_results r JOIN epochs e ON e.id = r.epoch_id WHERE e.status = 'failed'"),
        0
    );
    assert_eq!(db.count("SELECT COUNT(*) FROM field_trends"), trends_before);
    let at_failed: i64 = db.count(
        "SELECT COUNT(*) FROM field_trends t JOIN epochs e ON e.id = t.computed_at_epoch_id \
         WHERE e.status = 'failed'",
    );
    assert_eq!(at_failed, 0, "epoch {id} entered the trends");
    // It is quarantined with its reason.
    let note =
        std::fs::read_to_string(drop.join("quarantine").join(format!("{name}.error.txt"))).unwrap();
    assert!(note.contains("nothing was measured"), "{note}");
}
