#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A late scan does not undo an alarm, through the real `damwatch run` binary: the scan of
//! 15 January moves field 001_002 by 20 mm and fires the `moved` rule (offset above 10 mm);
//! the scan of 8 January, before the movement, arrives afterwards. It is stored and compared
//! (it is history), but the alerts follow the structure's latest state, so the alert stays
//! firing and no "resolved" email goes out.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, eml_files, moved_rule, wall};

#[test]
fn a_scan_acquired_before_the_latest_does_not_resolve_its_alarm() {
    let test = "a_scan_acquired_before_the_latest_does_not_resolve_its_alarm";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig {
        rules: moved_rule(None),
        ..SiteConfig::default()
    });
    let (drop, outbox, db) = (&site.drop, &site.outbox, &site.db);
    let mut d = site.start_with_reference(&cfg);
    // wall(2): 2026-01-15, field 001_002 20 mm out: twice the rule's limit.
    drop_epoch(drop, &wall(2, &[("001_002", 0.02)]));
    d.wait_for(
        Duration::from_secs(60),
        "the moved epoch not reported",
        || site.accepted() == 2 && eml_files(outbox).len() == 1,
    );
    // wall(1): 2026-01-08, nothing moved; a late delivery.
    drop_epoch(drop, &wall(1, &[]));
    d.wait_for(Duration::from_secs(60), "the late epoch not stored", || {
        site.accepted() == 3
    });
    d.stop_ok();
    let firing = db.rows(
        "SELECT json_extract(transition_json, '$.kind') FROM alert_transitions \
         WHERE json_extract(transition_json, '$.alert') = 'moved' ORDER BY id",
    );
    assert_eq!(firing, [["firing".to_string()]], "{firing:?}");
    assert_eq!(db.count("SELECT COUNT(*) FROM outbox"), 1);
    assert_eq!(eml_files(outbox).len(), 1);
    assert!(
        d.log_text()
            .contains("acquired before an epoch already accepted"),
        "the journal says why the alerts did not move"
    );
    // The late epoch is compared like any other: its 'previous' is the reference, and the
    // later epoch got a new 'previous' comparison against it.
    assert!(
        db.count(
            "SELECT COUNT(*) FROM comparisons WHERE against = 'previous' \
             AND other_epoch_id = (SELECT MAX(id) FROM epochs)"
        ) > 0
    );
}
