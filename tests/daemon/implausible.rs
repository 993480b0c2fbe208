#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Through the real `damwatch run` binary: a field that moves by a collapse-sized amount, and a
//! field lost in the first epoch after the reference.
//!
//! A field whose change fails the plausibility check (ALGORITHM.md step 8: change N over
//! `change_max`, 1 m by default) gets status `error` and raises no deformation alarm. Both its
//! fits are good, though, and a collapse looks exactly like this, so the daemon tells it as the
//! data-quality alert `system:implausible_change` at alarm level (to the alarm recipients).
//!
//! Wall of 5 × 3 fields (2 m), no rules; the middle field 001_002 (the same field whichever way
//! the frame's axes run).

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, eml_files, header, plain, wall};
use damwatch::cluster::grid::Rect;

#[test]
fn a_collapse_sized_movement_is_told_at_alarm_level() {
    let test = "a_collapse_sized_movement_is_told_at_alarm_level";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig {
        alarm_recipients: true,
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    // 1.5 m along the normal: change N = s = 1.5 m > change_max = 1 m (the angle is 0), well
    // clear of the limit whatever the 1 mm noise does.
    drop_epoch(&site.drop, &wall(1, &[("001_002", 1.5)]));
    d.wait_for(Duration::from_secs(60), "epoch 1 not reported", || {
        site.accepted() == 2 && !eml_files(&site.outbox).is_empty()
    });
    d.stop_ok();
    let t = site.db.latest_transitions();
    assert!(
        t.contains(&(
            "system:implausible_change".to_string(),
            "firing".to_string()
        )),
        "{t:?}"
    );
    let status = site.db.rows(
        "SELECT status, reason FROM comparisons WHERE field_id = '001_002' \
         AND against = 'reference' AND epoch_id = (SELECT MAX(id) FROM epochs)",
    );
    assert_eq!(status[0][0], "error", "{status:?}");
    assert!(status[0][1].contains("change_max"), "{status:?}");
    let mails = eml_files(&site.outbox);
    assert_eq!(mails.len(), 1);
    let m = &mails[0];
    let to = header(m, "To");
    assert!(
        to.contains("safety@dam.example.org"),
        "to the alarm list: {to}"
    );
    let text = plain(m);
    assert!(text.contains("001_002"), "{text}");
    assert!(text.contains("inspect"), "{text}");
}

#[test]
fn a_field_lost_in_the_first_epoch_after_the_reference_is_told() {
    let test = "a_field_lost_in_the_first_epoch_after_the_reference_is_told";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig::default());
    let mut d = site.start_with_reference(&cfg);
    // An opening over the middle field: no points there (as in tests/daemon/unusable.rs, but in
    // the first epoch compared with the reference, which has no previous epoch of its own).
    let mut covered = wall(1, &[]);
    covered.holes.push(Rect {
        u0: 4.0,
        v0: 2.0,
        u1: 6.0,
        v1: 4.0,
    });
    drop_epoch(&site.drop, &covered);
    d.wait_for(Duration::from_secs(60), "epoch 1 not reported", || {
        site.accepted() == 2 && !eml_files(&site.outbox).is_empty()
    });
    d.stop_ok();
    assert_eq!(
        site.db.latest_transitions(),
        [("system:field_unusable".to_string(), "firing".to_string())]
    );
    assert!(plain(&eml_files(&site.outbox)[0]).contains("001_002"));
}
