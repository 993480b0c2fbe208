#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A LAZ epoch is decoded once into a temporary copy (the spill, in `TMPDIR`). When that copy
//! cannot be written (here: `TMPDIR` names a folder that does not exist; on a site, a full
//! /var/tmp), the machine is at fault, not the scan: through the real `damwatch run` binary the
//! scan is neither failed nor quarantined, it stays in the drop folder and is retried, and once
//! the temporary folder works again it is accepted.

use crate::daemon_support;

use std::path::PathBuf;
use std::time::Duration;

use daemon_support::{Daemon, Site, SiteConfig, wall};
use damwatch::simulate::{SimFormat, write_epoch};

/// A site with the LAS reference and a second epoch as LAZ (through a hidden name and a
/// rename: complete at once), and its configuration: the site, the LAZ file, the configuration
/// and the daemon's log. `None` when the LAS reader cannot run here (said so).
fn site_with_laz(test: &str) -> Option<(Site, PathBuf, PathBuf, PathBuf)> {
    let site = Site::new(test, &wall(0, &[]))?;
    let laz = site.drop.join("2026-01-08T08-00.laz");
    let part = site.drop.join(".2026-01-08T08-00.laz.part");
    write_epoch(&wall(1, &[]), &part, SimFormat::Laz).unwrap();
    std::fs::rename(&part, &laz).unwrap();
    let cfg = site.write_config(&SiteConfig::default());
    let log = site.dir.path().join("daemon.log");
    Some((site, laz, cfg, log))
}

#[test]
fn a_scan_whose_temporary_copy_cannot_be_written_stays_and_is_taken_later() {
    let test = "a_scan_whose_temporary_copy_cannot_be_written_stays_and_is_taken_later";
    let Some((site, laz, cfg, log)) = site_with_laz(test) else {
        return;
    };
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

/// The time-driven checks (the first runs at start) warn before a scan finds no room: when the
/// temporary directory has less free space than the largest decoded scan so far needs for its
/// copy (24 bytes a point), `system:tmp_low` fires and is emailed; LAS scans, read in place,
/// do not count. The scans' point counts are raised in the database (the daemon stopped) to
/// need more than any disk here has: 10¹⁵ points, 24 PB.
#[test]
fn too_little_temporary_space_for_the_largest_decoded_scan_is_an_alert() {
    let test = "too_little_temporary_space_for_the_largest_decoded_scan_is_an_alert";
    let Some((site, _laz, cfg, log)) = site_with_laz(test) else {
        return;
    };
    let tmp = site.dir.path().join("tmp");
    std::fs::create_dir_all(&tmp).unwrap();
    let env = [("TMPDIR", tmp.to_str().unwrap())];
    let alerts = || {
        site.db.rows(
            "SELECT json_extract(transition_json, '$.kind'), \
             json_extract(transition_json, '$.message') FROM alert_transitions \
             WHERE json_extract(transition_json, '$.alert') = 'system:tmp_low' ORDER BY id",
        )
    };
    // Runs the daemon until its checks ran once after start, then a second more.
    let run_once = || {
        let mut d = Daemon::start_with_env(&cfg, &log, &env);
        let starts = d.log_text().matches("damwatch running").count();
        d.wait_for(Duration::from_secs(60), "the daemon did not start", || {
            d.log_text().matches("damwatch running").count() > starts
        });
        std::thread::sleep(Duration::from_secs(1));
        d.stop_ok();
    };
    let mut d = Daemon::start_with_env(&cfg, &log, &env);
    d.wait_for(
        Duration::from_secs(60),
        "both epochs were not accepted",
        || site.accepted() == 2,
    );
    d.stop_ok();
    assert!(alerts().is_empty(), "{:?}", alerts());

    // A huge LAS scan needs no temporary copy: nothing fires.
    site.db
        .exec("UPDATE epochs SET point_count = 1000000000000000 WHERE file_path LIKE '%.las'");
    run_once();
    assert!(alerts().is_empty(), "{:?}", alerts());

    // A huge LAZ scan does.
    site.db
        .exec("UPDATE epochs SET point_count = 1000000000000000 WHERE file_path LIKE '%.laz'");
    run_once();
    let a = alerts();
    assert_eq!(a.len(), 1, "{a:?}");
    assert_eq!(a[0][0], "firing");
    assert!(
        a[0][1].contains(&format!("the temporary directory {}", tmp.display())),
        "{a:?}"
    );
    let subjects: Vec<String> = daemon_support::eml_files(&site.outbox)
        .iter()
        .map(|m| daemon_support::header(m, "Subject"))
        .collect();
    assert!(
        subjects.iter().any(|s| s.contains("temporary space low")),
        "{subjects:?}"
    );

    // Back to the scan's real size (about 24 000 points): resolved.
    site.db
        .exec("UPDATE epochs SET point_count = 24000 WHERE point_count = 1000000000000000");
    run_once();
    let a = alerts();
    assert_eq!(a.len(), 2, "{a:?}");
    assert_eq!(a[1][0], "resolved");
}
