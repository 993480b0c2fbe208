#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A scan that failed can be dropped again after a fix, through the real `damwatch run` binary:
//! a scan whose sidecar is broken is recorded as a failed epoch; dropped again with the sidecar
//! still broken the same way it stores nothing new; dropped again with the sidecar fixed it is
//! accepted with the sidecar's values, and the failed epoch stays in the history. A corrected
//! sidecar dropped with the accepted scan is not applied, and the journal says so.

use crate::daemon_support;

use std::path::Path;
use std::time::Duration;

use daemon_support::{Site, SiteConfig, wall};
use damwatch::simulate::{SimFormat, write_epoch};

/// Puts `bytes` into the drop folder as `name` through a hidden name and a rename (a complete
/// file appears at once, as a new file even where one of that name was), after its sidecar.
fn drop_again(drop: &Path, name: &str, bytes: &[u8], sidecar: &str) {
    std::fs::write(drop.join(format!("{name}.json")), sidecar).unwrap();
    let tmp = drop.join(format!(".{name}.part"));
    std::fs::write(&tmp, bytes).unwrap();
    std::fs::rename(&tmp, drop.join(name)).unwrap();
}

#[test]
fn a_scan_that_failed_is_stored_when_dropped_again_after_a_fix() {
    let test = "a_scan_that_failed_is_stored_when_dropped_again_after_a_fix";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig::default());
    let (drop, db) = (&site.drop, &site.db);
    let mut d = site.start_with_reference(&cfg);

    let scan = site.dir.path().join("scan.las");
    write_epoch(&wall(1, &[]), &scan, SimFormat::Las).unwrap();
    let bytes = std::fs::read(&scan).unwrap();
    let name = "2026-01-08T08-00.las";
    let broken = "{\"water_level\": ";
    let failed = || db.count("SELECT COUNT(*) FROM epochs WHERE status <> 'accepted'");
    drop_again(drop, name, &bytes, broken);
    d.wait_for(
        Duration::from_secs(60),
        "the broken sidecar's epoch not failed",
        || failed() == 1,
    );
    let error = db.rows("SELECT error FROM epochs WHERE status <> 'accepted'");
    assert!(error[0][0].contains("sidecar"), "{error:?}");

    // The same scan and the same broken sidecar: the same failure, nothing new stored.
    let seen = d.log_text().matches("already processed").count();
    drop_again(drop, name, &bytes, broken);
    d.wait_for(
        Duration::from_secs(60),
        "the second drop not processed",
        || d.log_text().matches("already processed").count() > seen,
    );
    assert_eq!(db.count("SELECT COUNT(*) FROM epochs"), 2);

    // Fixed: accepted, with the sidecar's water level; the failed epoch is kept.
    drop_again(drop, name, &bytes, "{\"water_level\": 101.25}");
    d.wait_for(
        Duration::from_secs(60),
        "the fixed scan not accepted",
        || site.accepted() == 2,
    );

    // Once accepted, a corrected sidecar dropped with the same scan is not applied (a stored
    // epoch is not changed), and the journal says so, value by value.
    let seen = d.log_text().matches("already processed").count();
    drop_again(drop, name, &bytes, "{\"water_level\": 101.5}");
    d.wait_for(
        Duration::from_secs(60),
        "the corrected sidecar's drop not processed",
        || d.log_text().matches("already processed").count() > seen,
    );
    let log = d.log_text();
    let line = log
        .lines()
        .find(|l| l.contains("the same content as a stored epoch"))
        .unwrap_or_else(|| panic!("no warning of the sidecar not applied; log:\n{log}"));
    assert!(line.contains("WARN"), "{line}");
    assert!(
        line.contains(&format!(
            "{name}.json says water_level 101.5 (stored: 101.25): not applied"
        )),
        "{line}"
    );
    d.stop_ok();
    let rows = db.rows(
        "SELECT status, COALESCE(water_level_m, ''), substr(sha256, 1, 11) FROM epochs ORDER BY id",
    );
    assert_eq!(rows.len(), 3, "{rows:?}");
    assert_ne!(rows[1][0], "accepted", "{rows:?}");
    assert_eq!(rows[1][2], "superseded:", "{rows:?}");
    assert_eq!(rows[2][0], "accepted", "{rows:?}");
    assert_eq!(rows[2][1].parse::<f64>().unwrap(), 101.25, "{rows:?}");
}
