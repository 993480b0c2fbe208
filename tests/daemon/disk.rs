#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The disk-low system alert through the real `damwatch run` binary. The test cannot fill a
//! disk, so it moves the limit instead: with `[store] min_free_mb` above any real free space
//! the first time-driven check (at start) fires `system:disk_low` and emails it; restarted with
//! the default limit (1 GiB, which this machine's disk has half as much again of, or the test
//! says it skipped), the alert resolves and that is emailed too.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, header, mail_with, plain, wall};

#[test]
fn too_little_free_space_for_the_database_is_emailed_and_resolves() {
    let test = "too_little_free_space_for_the_database_is_emailed_and_resolves";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let free = rustix::fs::statvfs(site.dir.path()).unwrap();
    let free_bytes = free.f_bavail * free.f_frsize;
    if free_bytes < 3 << 29 {
        println!("{test}: skipped: the test's disk has less than 1.5 GiB free");
        return;
    }
    // 1 EiB in MiB: more than any disk.
    let low = site.write_config(&SiteConfig {
        store: "min_free_mb = 1099511627776\n",
        ..SiteConfig::default()
    });
    let (outbox, db) = (&site.outbox, &site.db);
    let mut d = site.start(&low);
    d.wait_for(Duration::from_secs(60), "no disk-low email", || {
        mail_with(outbox, "disk low").is_some()
    });
    d.stop_ok();
    let m = &mail_with(outbox, "disk low").unwrap();
    assert!(header(m, "Subject").starts_with("[WARNING] wall: disk low"));
    let text = plain(m);
    assert!(text.contains("MiB free, less than the"), "{text}");
    assert_eq!(
        db.count(
            "SELECT COUNT(*) FROM alert_states WHERE alert = 'system:disk_low' \
             AND state_json LIKE '%firing%'"
        ),
        1
    );

    let normal = site.write_config(&SiteConfig::default());
    let mut d = site.start(&normal);
    d.wait_for(Duration::from_secs(60), "no resolution email", || {
        mail_with(outbox, "resolved").is_some()
    });
    d.stop_ok();
    let resolved = mail_with(outbox, "resolved").unwrap();
    assert!(plain(&resolved).contains("MiB free again"));
}
