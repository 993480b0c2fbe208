#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A LAZ epoch is decoded once into a temporary copy (the spill, in `TMPDIR`). When that copy
//! cannot be written (here: `TMPDIR` names a folder that does not exist; on a site, a full
//! /var/tmp), the machine is at fault, not the scan: through the real `damwatch run` binary the
//! scan is neither failed nor quarantined, it stays in the drop folder and is retried, and once
//! the temporary folder works again it is accepted.

mod daemon_support;

use std::time::Duration;

use daemon_support::{Daemon, Site, SiteConfig, wall};
use damwatch::simulate::{SimFormat, write_epoch};

#[test]
fn a_scan_whose_temporary_copy_cannot_be_written_stays_and_is_taken_later() {
    let test = "a_scan_whose_temporary_copy_cannot_be_written_stays_and_is_taken_later";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // The second epoch as LAZ, through a hidden name and a rename (complete at once).
    let laz = site.drop.join("2026-01-08T08-00.laz");
    let part = site.drop.join(".2026-01-08T08-00.laz.part");
    write_epoch(&wall(1, &[]), &part, SimFormat::Laz).unwrap();
    std::fs::rename(&part, &laz).unwrap();
    let cfg = site.write_config(&SiteConfig::default());
    let log = site.dir.path().join("daemon.log");
    let missing = site.dir.path().join("no-such-tmp");
    let mut d = Daemon::start_with_env(&cfg, &log, &[("TMPDIR", missing.to_str().unwrap())]);
    d.wait_for(
        Duration::from_secs(60),
        "the LAS reference was not accepted",
        || site.accepted() == 1,
    );
    // Tried and refused at least twice (the rescan offers it again every second).
    d.wait_for(
        Duration::from_secs(60),
        "the LAZ epoch was not tried twice",
        || {
            d.log_text()
                .matches("cannot use the temporary copy of")
                .count()
                >= 2
        },
    );
    d.stop_ok();
    let text = d.log_text();
    assert!(
        text.contains("epoch not processed; retried at the next rescan"),
        "{text}"
    );
    // Nothing was failed or quarantined, and the scan is still where it was dropped.
    assert_eq!(
        site.db
            .count("SELECT COUNT(*) FROM epochs WHERE status <> 'accepted'"),
        0
    );
    assert!(laz.is_file(), "the scan left the drop folder");
    assert!(
        !site.drop.join("quarantine").exists(),
        "something was quarantined"
    );

    // With a temporary folder that works, the same scan is accepted.
    let tmp = site.dir.path().join("tmp");
    std::fs::create_dir_all(&tmp).unwrap();
    let mut d = Daemon::start_with_env(&cfg, &log, &[("TMPDIR", tmp.to_str().unwrap())]);
    d.wait_for(
        Duration::from_secs(60),
        "the LAZ epoch was not accepted once TMPDIR worked",
        || site.accepted() == 2,
    );
    d.stop_ok();
    assert_eq!(
        site.db
            .count("SELECT COUNT(*) FROM epochs WHERE status <> 'accepted'"),
        0
    );
}
