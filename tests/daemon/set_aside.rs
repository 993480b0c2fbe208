#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A file on which the daemon dies is set aside, through the real `damwatch run` binary.
//!
//! A scan that kills the process (a hang the watchdog ends, the out-of-memory killer) would be
//! taken first again after every restart, until systemd stops restarting the unit and nothing
//! is monitored any more. The test plays that death with SIGKILL while the daemon processes a
//! dense scan: after the second such death, the next start records the scan as a failed epoch,
//! quarantines it without reading it, emails the "epoch failed" alert and goes on with the
//! next scan. A clean stop (SIGTERM) in the middle of a scan does not count as a death, and a
//! single death is forgotten once the file goes through.

use crate::daemon_support;

use std::path::{Path, PathBuf};
use std::time::Duration;

use daemon_support::{Daemon, Site, SiteConfig, drop_epoch, mail_with, plain, wall};
use damwatch::simulate::{SimFormat, write_epoch};
use damwatch::store::attempts::STOPS_BEFORE_SET_ASIDE;

/// `line` without its terminal colour codes (ESC [ ... m).
fn uncoloured(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Lines of the log where the pipeline began processing `file`.
fn began(d: &Daemon, file: &Path) -> usize {
    let name = file.file_name().unwrap().to_str().unwrap();
    d.log_text()
        .lines()
        .map(uncoloured)
        .filter(|l| l.contains("pipeline: processing ") && l.contains(name))
        .count()
}

/// A dense scan of the test wall as LAZ (3 mm spacing: about 6.7 M points, whose decoding
/// takes a second or more, as in daemon_watchdog), epoch `k`, renamed into the drop folder.
fn drop_dense(drop: &Path, k: u32) -> PathBuf {
    let mut dense = wall(k, &[]);
    dense.spacing_m = 0.003;
    let name = format!("{}.laz", dense.acquired_at.format("%Y-%m-%dT%H-%M"));
    let tmp = drop.join(format!(".{name}.part"));
    write_epoch(&dense, &tmp, SimFormat::Laz).unwrap();
    let path = drop.join(name);
    std::fs::rename(&tmp, &path).unwrap();
    path
}

/// Waits for the daemon to begin processing `file` for the `n`-th time (counted over the whole
/// log, which restarts append to).
fn wait_began(d: &Daemon, file: &Path, n: usize) {
    d.wait_for(
        Duration::from_secs(120),
        &format!("processing of {} did not begin", file.display()),
        || began(d, file) >= n,
    );
}

#[test]
fn a_file_the_daemon_dies_on_is_set_aside_and_a_clean_stop_does_not_count() {
    let test = "a_file_the_daemon_dies_on_is_set_aside_and_a_clean_stop_does_not_count";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig::default());
    let mut d = site.start_with_reference(&cfg);
    d.stop_ok();

    // Dense, so that its processing lasts long enough to be interrupted: the test checks below
    // that it was.
    let fatal = drop_dense(&site.drop, 1);
    let after = drop_epoch(&site.drop, &wall(2, &[]));

    for death in 1..=STOPS_BEFORE_SET_ASIDE {
        let mut d = site.start(&cfg);
        wait_began(&d, &fatal, death);
        d.signal("KILL");
        d.wait_for_exit(Duration::from_secs(10))
            .expect("the daemon ends on SIGKILL");
        assert_eq!(
            site.db.count("SELECT COUNT(*) FROM epochs"),
            1,
            "the dense epoch was stored before the kill; the test needs a longer one"
        );
        assert_eq!(
            site.db
                .count("SELECT COUNT(*) FROM file_attempts WHERE failed_epoch_id IS NULL"),
            i64::try_from(death).unwrap(),
            "each death leaves its attempt"
        );
    }

    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(120),
        "the scan after the fatal one was not accepted",
        || site.accepted() == 2,
    );
    d.stop_ok();
    let text = d.log_text();
    assert_eq!(
        text.matches("an earlier run of the daemon stopped while processing this file")
            .count(),
        1 + 2,
        "said once after the first death and twice (one per death) after the second: {text}"
    );
    // Set aside: never read again on the third start.
    assert_eq!(began(&d, &fatal), STOPS_BEFORE_SET_ASIDE + 1, "{text}");
    let failed = site.db.rows(
        "SELECT id, sha256, error, file_path FROM epochs WHERE status <> 'accepted' ORDER BY id",
    );
    assert_eq!(failed.len(), 1, "{failed:?}");
    let [id, sha, why, path] = &failed[0][..] else {
        panic!("{failed:?}")
    };
    assert!(path.ends_with(fatal.file_name().unwrap().to_str().unwrap()));
    assert!(sha.starts_with("set-aside:"), "{sha}");
    assert!(
        why.contains(&format!("damwatch stopped {STOPS_BEFORE_SET_ASIDE} times"))
            && why.contains("set aside"),
        "{why}"
    );
    assert_eq!(
        site.db.rows("SELECT failed_epoch_id FROM file_attempts"),
        vec![vec![id.clone()]; STOPS_BEFORE_SET_ASIDE],
        "the deaths are kept with the failed epoch, and no other attempt is left"
    );
    assert!(!fatal.exists());
    let quarantined = site
        .drop
        .join("quarantine")
        .join(fatal.file_name().unwrap());
    assert!(quarantined.is_file(), "{}", quarantined.display());
    let note = std::fs::read_to_string(quarantined.with_extension("laz.error.txt")).unwrap();
    assert!(note.contains("stopped"), "{note}");
    assert!(after.is_file(), "the next scan was processed and kept");
    let mail = mail_with(&site.outbox, "epoch failed").expect("an epoch-failed email");
    assert!(plain(&mail).contains("set aside"), "{}", plain(&mail));

    // Moved back without a real fix, the file kills the daemon twice again and is set aside
    // again, with a failed epoch of its own: not taken for the first one.
    std::fs::rename(&quarantined, &fatal).unwrap();
    for death in 1..=STOPS_BEFORE_SET_ASIDE {
        let d = site.start(&cfg);
        wait_began(&d, &fatal, STOPS_BEFORE_SET_ASIDE + 1 + death);
        d.signal("KILL");
        drop(d);
    }
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "the file was not set aside again",
        || {
            site.db
                .count("SELECT COUNT(*) FROM epochs WHERE status <> 'accepted'")
                == 2
        },
    );
    d.stop_ok();
    // Quarantined again; the first quarantine's note is still there, so the file is filed
    // under a name of its own (`NAME.epoch-ID.laz`, never over an older note).
    let scans: Vec<_> = std::fs::read_dir(site.drop.join("quarantine"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "laz"))
        .collect();
    assert_eq!(scans.len(), 1, "quarantined again: {scans:?}");
    let quarantined = scans[0].clone();
    assert!(
        quarantined.with_extension("laz.error.txt").is_file(),
        "{}",
        quarantined.display()
    );

    // After a fix, it is moved back (operator.md) and processed as a new file. A clean stop
    // in the middle of it removes its attempt, so that never adds up.
    let began_so_far = 2 * STOPS_BEFORE_SET_ASIDE + 2;
    std::fs::rename(&quarantined, &fatal).unwrap();
    let mut d = site.start(&cfg);
    wait_began(&d, &fatal, began_so_far + 1);
    d.stop_ok();
    assert!(
        d.log_text().contains("stopping during this file"),
        "the stop came during the file: {}",
        d.log_text()
    );
    assert_eq!(
        site.db
            .count("SELECT COUNT(*) FROM file_attempts WHERE failed_epoch_id IS NULL"),
        0
    );
    // One death on it (a power cut, say), then a run that gets through: that death is over
    // and leaves nothing behind.
    let mut d = site.start(&cfg);
    wait_began(&d, &fatal, began_so_far + 2);
    d.signal("KILL");
    d.wait_for_exit(Duration::from_secs(10)).unwrap();
    assert_eq!(
        site.db
            .count("SELECT COUNT(*) FROM file_attempts WHERE failed_epoch_id IS NULL"),
        1
    );
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(120),
        "the file moved back was not accepted",
        || site.accepted() == 3,
    );
    d.stop_ok();
    assert_eq!(
        site.db
            .count("SELECT COUNT(*) FROM file_attempts WHERE failed_epoch_id IS NULL"),
        0,
        "the death before the file went through is cleared"
    );
    assert_eq!(
        site.db
            .count("SELECT COUNT(*) FROM epochs WHERE status <> 'accepted'"),
        2,
        "set aside twice, no more"
    );
}
