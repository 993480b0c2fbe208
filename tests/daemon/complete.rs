#![allow(clippy::unwrap_used, clippy::expect_used)]
//! When a dropped scan is complete, through the real `damwatch run` binary on a temp drop folder
//! and a real SQLite file: a sidecar written just after its scan was renamed into place is read
//! with it; a sidecar that arrives after its scan was taken is warned about, naming both files,
//! and nothing is processed again (whether the scan stayed or was archived); a stale `.done`
//! marker does not make a file overwritten in place ready; a text scan cut inside its last line
//! fails naming the file and why, while one that only lacks its final line end is accepted.

use crate::daemon_support;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, drop_epoch_as, wall};
use damwatch::simulate::{SimFormat, write_epoch};

/// The log line of a sidecar that arrived after its scan was taken, the scan still there.
const LATE: &str = "a sidecar arrived or changed after its scan was taken";
/// The same, the scan filed away.
const LATE_FILED: &str = "a sidecar arrived after its scan was processed and filed away";

/// Epoch `k` of the test wall as LAS bytes, made outside the drop folder.
fn las_bytes(site: &Site, k: u32) -> Vec<u8> {
    let p = site.dir.path().join(format!("made-{k}.las"));
    write_epoch(&wall(k, &[]), &p, SimFormat::Las).unwrap();
    std::fs::read(&p).unwrap()
}

/// Puts `bytes` into the drop folder as `name` through a hidden name and a rename.
fn rename_in(drop: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let tmp = drop.join(format!(".{name}.part"));
    std::fs::write(&tmp, bytes).unwrap();
    let path = drop.join(name);
    std::fs::rename(&tmp, &path).unwrap();
    path
}

/// `path` + `suffix`.
fn beside(path: &Path, suffix: &str) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

/// The log lines that contain every one of `needles`.
fn lines_with(log: &str, needles: &[&str]) -> usize {
    log.lines()
        .filter(|l| needles.iter().all(|n| l.contains(n)))
        .count()
}

#[test]
fn a_sidecar_written_just_after_its_scan_was_renamed_in_is_read_with_it() {
    let test = "a_sidecar_written_just_after_its_scan_was_renamed_in_is_read_with_it";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // settle 2 s: the settle check runs every 500 ms (settle / 4), and a renamed scan without
    // a sidecar waits min(2 s, settle) = 2 s for one.
    let cfg = site.write_config(&SiteConfig {
        settle: "2s",
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    let scan = drop_epoch(&site.drop, &wall(1, &[]));
    // 1 s after the rename: after the first check that follows it (at most 500 ms later), at
    // which the scan used to be taken and read at once, without a sidecar; and 1 s before the
    // grace of 2 s ends.
    std::thread::sleep(Duration::from_secs(1));
    std::fs::write(
        beside(&scan, ".json"),
        r#"{"acquired_at": "2026-01-08T09:30:00Z", "water_level": 402.35}"#,
    )
    .unwrap();
    d.wait_for(Duration::from_secs(60), "the scan was not accepted", || {
        site.accepted() == 2
    });
    d.stop_ok();
    let rows = site.db.rows(
        "SELECT COALESCE(water_level_m, ''), acquired_at_source, acquired_at FROM epochs ORDER BY id",
    );
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(rows[1][0].parse::<f64>().ok(), Some(402.35), "{rows:?}");
    assert_eq!(rows[1][1], "sidecar", "{rows:?}");
    assert_eq!(rows[1][2], "2026-01-08T09:30:00.000Z", "{rows:?}");
    assert_eq!(lines_with(&d.log_text(), &[LATE]), 0);
}

#[test]
fn a_sidecar_that_arrives_after_its_scan_was_taken_is_warned_about_not_processed() {
    let test = "a_sidecar_that_arrives_after_its_scan_was_taken_is_warned_about_not_processed";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // settle 1 s: checks every 250 ms; a renamed scan waits 1 s for its sidecar; a late
    // sidecar is warned about once it stayed 1 s without a new version of its scan.
    let cfg = site.write_config(&SiteConfig {
        settle: "1s",
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    // A scanner that always exports `scan.las`.
    let scan = drop_epoch_as(&site.drop, "scan.las", &wall(1, &[]));
    let sidecar = beside(&scan, ".json");
    d.wait_for(Duration::from_secs(60), "the scan was not accepted", || {
        site.accepted() == 2
    });
    // Its sidecar, too late: told, naming both files; nothing stored again.
    std::fs::write(&sidecar, r#"{"water_level": 401.0}"#).unwrap();
    let (scan_s, side_s) = (scan.display().to_string(), sidecar.display().to_string());
    d.wait_for(
        Duration::from_secs(30),
        "the late sidecar was not warned about",
        || lines_with(&d.log_text(), &[LATE, &scan_s, &side_s]) == 1,
    );

    // The next export: its sidecar first, then the scan renamed over the old one. That
    // sidecar is the new scan's, not a late one of the old.
    let next = las_bytes(&site, 2);
    std::fs::write(&sidecar, r#"{"water_level": 402.5}"#).unwrap();
    rename_in(&site.drop, "scan.las", &next);
    d.wait_for(
        Duration::from_secs(60),
        "the next scan was not accepted",
        || site.accepted() == 3,
    );
    // Past the time a late sidecar would be told (settle, checked every 250 ms), with room.
    std::thread::sleep(Duration::from_millis(2500));
    d.stop_ok();
    let log = d.log_text();
    assert_eq!(lines_with(&log, &[LATE]), 1, "{log}");
    let rows = site
        .db
        .rows("SELECT status, COALESCE(water_level_m, '') FROM epochs ORDER BY id");
    assert_eq!(rows.len(), 3, "{rows:?}");
    assert_eq!(rows[1], ["accepted", ""], "{rows:?}");
    assert_eq!(rows[2][1].parse::<f64>().ok(), Some(402.5), "{rows:?}");
}

#[test]
fn a_sidecar_that_arrives_after_its_scan_was_archived_is_warned_about() {
    let test = "a_sidecar_that_arrives_after_its_scan_was_archived_is_warned_about";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig {
        settle: "1s",
        daemon: "on_done = \"archive\"\n",
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    let scan = drop_epoch(&site.drop, &wall(1, &[]));
    let name = scan.file_name().unwrap().to_string_lossy().into_owned();
    d.wait_for(
        Duration::from_secs(60),
        "the scan was not accepted and archived",
        || site.accepted() == 2 && site.drop.join("archive").join(&name).exists(),
    );
    let sidecar = beside(&scan, ".json");
    std::fs::write(&sidecar, r#"{"water_level": 401.0}"#).unwrap();
    let (scan_s, side_s) = (scan.display().to_string(), sidecar.display().to_string());
    d.wait_for(
        Duration::from_secs(30),
        "the late sidecar was not warned about",
        || lines_with(&d.log_text(), &[LATE_FILED, &scan_s, &side_s]) == 1,
    );
    d.stop_ok();
    assert_eq!(site.db.count("SELECT COUNT(*) FROM epochs"), 2);
    assert!(sidecar.exists(), "the sidecar is left where it is");
}

#[test]
fn a_stale_done_marker_does_not_make_a_scan_overwritten_in_place_ready() {
    let test = "a_stale_done_marker_does_not_make_a_scan_overwritten_in_place_ready";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // settle 4 s: the settle check runs every 1 s (settle / 4).
    let cfg = site.write_config(&SiteConfig {
        settle: "4s",
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    // The first `scan.las`, written and then marked done: taken at once.
    let scan = site.drop.join("scan.las");
    std::fs::write(&scan, las_bytes(&site, 1)).unwrap();
    std::fs::write(beside(&scan, ".done"), b"").unwrap();
    d.wait_for(
        Duration::from_secs(60),
        "the marked scan was not accepted",
        || site.accepted() == 2,
    );
    // The next one copied over it in place, the marker left from the first: half, a stall of
    // 2.5 s, the rest. The stall spans at least two checks (1 s apart), at the first of which
    // the half file used to be taken on the old marker; it is 1.5 s shorter than settle.
    let next = las_bytes(&site, 2);
    {
        let mut f = std::fs::File::create(&scan).unwrap();
        let (a, b) = next.split_at(next.len() / 2);
        f.write_all(a).unwrap();
        f.flush().unwrap();
        std::thread::sleep(Duration::from_millis(2500));
        f.write_all(b).unwrap();
        f.flush().unwrap();
    }
    d.wait_for(
        Duration::from_secs(60),
        "the overwritten scan was neither accepted nor failed",
        || site.db.count("SELECT COUNT(*) FROM epochs") >= 3,
    );
    d.stop_ok();
    let rows = site
        .db
        .rows("SELECT status, size_bytes, COALESCE(error, '') FROM epochs ORDER BY id");
    assert_eq!(rows.len(), 3, "{rows:?}");
    assert_eq!(rows[2][0], "accepted", "{rows:?}");
    assert_eq!(rows[2][1], next.len().to_string(), "{rows:?}");
}

/// Epoch `k` of the test wall as `x y z` text (4 decimals on every line), its final line end
/// removed.
fn xyz_without_final_line_end(site: &Site, k: u32) -> Vec<u8> {
    let p = site.dir.path().join(format!("made-{k}.xyz"));
    write_epoch(&wall(k, &[]), &p, SimFormat::Xyz).unwrap();
    let mut bytes = std::fs::read(&p).unwrap();
    assert_eq!(bytes.pop(), Some(b'\n'));
    bytes
}

#[test]
fn a_text_scan_cut_inside_its_last_line_fails_and_one_only_missing_its_line_end_is_read() {
    let test =
        "a_text_scan_cut_inside_its_last_line_fails_and_one_only_missing_its_line_end_is_read";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig {
        settle: "500ms",
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    // Cut inside the last number: `... 1.2345` becomes `... 1.23`, a number still, on a line
    // as wide as the others.
    let mut cut = xyz_without_final_line_end(&site, 1);
    cut.truncate(cut.len() - 2);
    let cut_name = "2026-01-08T08-00.xyz";
    let cut_path = rename_in(&site.drop, cut_name, &cut);
    d.wait_for(
        Duration::from_secs(60),
        "the cut scan was not failed",
        || {
            site.db
                .count("SELECT COUNT(*) FROM epochs WHERE status <> 'accepted'")
                == 1
        },
    );
    let whole_name = "2026-01-15T08-00.xyz";
    rename_in(
        &site.drop,
        whole_name,
        &xyz_without_final_line_end(&site, 2),
    );
    d.wait_for(
        Duration::from_secs(60),
        "the scan without its final line end was not accepted",
        || site.accepted() == 2,
    );
    d.stop_ok();
    let rows = site
        .db
        .rows("SELECT file_path, status, COALESCE(error, '') FROM epochs ORDER BY id");
    assert_eq!(rows.len(), 3, "{rows:?}");
    let error = &rows[1][2];
    assert!(rows[1][0].ends_with(cut_name), "{rows:?}");
    assert!(
        error.contains(&cut_path.display().to_string())
            && error.contains("the file ends inside this line")
            && error.contains("has 2 digits after the decimal point where that field has 4"),
        "{error}"
    );
    let note = std::fs::read_to_string(
        site.drop
            .join("quarantine")
            .join(format!("{cut_name}.error.txt")),
    )
    .unwrap();
    assert!(note.contains("the file ends inside this line"), "{note}");
    assert!(rows[2][0].ends_with(whole_name), "{rows:?}");
    assert_eq!(rows[2][1], "accepted", "{rows:?}");
}
