#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `[store] backup_every` through the real `damwatch run` binary: with no backup recorded, the
//! time-driven check fires `system:backup_stale` 1.5 intervals after the structure was first
//! watched and emails it ("backup overdue"); a `damwatch backup` run beside the daemon resolves
//! it at the next check, and that is emailed too.

use crate::daemon_support;

use std::process::Command;
use std::time::{Duration, Instant};

use daemon_support::{Site, SiteConfig, bin, header, mail_with, plain, wall};

/// `backup_every` of the test, seconds: the alert is due 1.5 × this after the start, and due
/// again 1.5 × this after the backup, long after the test has stopped the daemon.
const EVERY_S: u64 = 3;

#[test]
fn an_overdue_backup_is_emailed_and_the_next_backup_resolves_it() {
    let test = "an_overdue_backup_is_emailed_and_the_next_backup_resolves_it";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let store = format!("backup_every = \"{EVERY_S}s\"\n");
    let cfg = site.write_config(&SiteConfig {
        store: &store,
        ..SiteConfig::default()
    });
    let started = Instant::now();
    let mut d = site.start_with_reference(&cfg);
    let outbox = &site.outbox;
    d.wait_for(Duration::from_secs(60), "no backup-overdue email", || {
        mail_with(outbox, "backup overdue").is_some()
    });
    // Not before 1.5 intervals: the structure's row is made at start, after `started`.
    assert!(
        started.elapsed() >= Duration::from_millis(EVERY_S * 1500),
        "fired after {:?}",
        started.elapsed()
    );
    let m = mail_with(outbox, "backup overdue").unwrap();
    assert!(
        header(&m, "Subject").starts_with("[WARNING] wall: backup overdue"),
        "{}",
        header(&m, "Subject")
    );
    let text = plain(&m);
    assert!(text.contains("no database backup is recorded"), "{text}");

    let o = Command::new(bin())
        .args(["backup", "--config"])
        .arg(&cfg)
        .arg("--to")
        .arg(site.dir.path().join("copy.db"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    d.wait_for(Duration::from_secs(60), "no resolution email", || {
        mail_with(outbox, "resolved").is_some()
    });
    d.stop_ok();
    let resolved = mail_with(outbox, "resolved").unwrap();
    assert!(
        plain(&resolved).contains("a database backup was written"),
        "{}",
        plain(&resolved)
    );
    assert_eq!(
        site.db.count(
            "SELECT COUNT(*) FROM alert_states WHERE alert = 'system:backup_stale' \
             AND state_json LIKE '%resolved%'"
        ),
        1
    );
}
