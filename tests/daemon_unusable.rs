#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A field that loses its data through the real `damwatch run` binary: a field usable in the
//! previous epoch and unusable now raises the system alert `system:field_unusable` (the daemon
//! reads the previous epoch's statuses for it), and it resolves when the field is usable again.
//!
//! Wall of 5 × 3 fields (2 m), no rules. Epochs 0 (reference) and 1 are whole; in epoch 2 an
//! opening covers the middle field 001_002 (u 4–6 m, v 2–4 m: the middle column and row, so
//! the same field whichever way the frame's axes run), which then has no points; epoch 3 is
//! whole again.

mod daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, eml_files, header, plain, wall};
use damwatch::cluster::grid::Rect;

#[test]
fn a_field_that_loses_its_data_raises_a_system_alert_and_resolves_when_it_is_back() {
    let test = "a_field_that_loses_its_data_raises_a_system_alert_and_resolves_when_it_is_back";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig::default());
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
    // The alert transitions stored with the latest epoch.
    let transitions = || -> Vec<(String, String)> {
        db.rows(
            "SELECT json_extract(transition_json, '$.alert'), \
             json_extract(transition_json, '$.kind') FROM alert_transitions \
             WHERE epoch_id = (SELECT MAX(id) FROM epochs) ORDER BY id",
        )
        .into_iter()
        .map(|r| (r[0].clone(), r[1].clone()))
        .collect()
    };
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
