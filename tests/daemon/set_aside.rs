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

use daemon_support::{
    Daemon, Site, SiteConfig, drop_epoch, eml_files, header, mail_with, plain, wall, wall_with,
};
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
    let name = format!("{}.laz", wall(k, &[]).acquired_at.format("%Y-%m-%dT%H-%M"));
    let path = drop.join(name);
    put_dense(&path, k);
    path
}

/// Writes the dense scan `k` of [`drop_dense`] as `path`, through a hidden temporary name.
fn put_dense(path: &Path, k: u32) {
    let mut dense = wall(k, &[]);
    dense.spacing_m = 0.003;
    let name = path.file_name().unwrap().to_str().unwrap();
    let tmp = path.with_file_name(format!(".{name}.part"));
    write_epoch(&dense, &tmp, SimFormat::Laz).unwrap();
    std::fs::rename(&tmp, path).unwrap();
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

/// The configured reference (`reference = FILE`) is read at every start until it is the
/// reference, and it stays where it is: a reference that kills the daemon would do so at every
/// start, until systemd gives up and no structure is monitored. After the second death it is
/// set aside like a dropped scan (a failed epoch, the "epoch failed" email), without being
/// read; at later starts it is not read again while it is unchanged (and not told again), and
/// once it changes it is read.
#[test]
fn a_configured_reference_the_daemon_dies_on_is_set_aside_until_it_changes() {
    let test = "a_configured_reference_the_daemon_dies_on_is_set_aside_until_it_changes";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    std::fs::remove_file(&site.first).unwrap();
    let reference = site.dir.path().join("ref").join("ref.laz");
    std::fs::create_dir_all(reference.parent().unwrap()).unwrap();
    put_dense(&reference, 0);
    let cfg = site.write_config(&SiteConfig {
        structure: "reference = \"ref/ref.laz\"\n",
        ..SiteConfig::default()
    });
    // A second structure, so that the daemon has one to monitor while the wall is held (with
    // none it stops, and damwatch-down.service tells that).
    let gate_drop = site.dir.path().join("drop-b");
    std::fs::create_dir_all(&gate_drop).unwrap();
    drop_epoch(&gate_drop, &wall_with(0, 999, Default::default()));
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text.push_str(
        "[[structure]]\nname = \"gate\"\ndrop = \"drop-b\"\nsurface = \"concrete\"\n\
         field_size = 2.0\n[structure.recipients]\nwarning = [\"eng@dam.example.org\"]\n",
    );
    std::fs::write(&cfg, text).unwrap();
    let failed = "SELECT COUNT(*) FROM epochs WHERE status <> 'accepted'";
    let wall_accepted = || {
        site.db.count(
            "SELECT COUNT(*) FROM epochs e JOIN structures s ON s.id = e.structure_id \
             WHERE s.name = 'wall' AND e.status = 'accepted'",
        )
    };
    let epoch_failed_mails = || {
        eml_files(&site.outbox)
            .iter()
            .filter(|m| header(m, "Subject").contains("epoch failed"))
            .count()
    };

    for death in 1..=STOPS_BEFORE_SET_ASIDE {
        let mut d = site.start(&cfg);
        wait_began(&d, &reference, death);
        d.signal("KILL");
        d.wait_for_exit(Duration::from_secs(10))
            .expect("the daemon ends on SIGKILL");
        assert_eq!(
            site.db.count(failed) + wall_accepted(),
            0,
            "the dense reference was stored before the kill; the test needs a longer one"
        );
    }

    let set_aside = "died while processing this configured reference";
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "the reference was not set aside",
        || site.db.count(failed) == 1 && epoch_failed_mails() == 1 && site.accepted() == 1,
    );
    d.stop_ok();
    assert_eq!(wall_accepted(), 0, "not read: {}", d.log_text());
    let why = site
        .db
        .rows("SELECT sha256, error, file_path FROM epochs WHERE status <> 'accepted'");
    let [sha, why, path] = &why[0][..] else {
        panic!("{why:?}")
    };
    assert!(sha.starts_with("set-aside:"), "{sha}");
    assert!(path.ends_with("ref.laz"), "{path}");
    assert!(
        why.contains("set aside") && why.contains("touch it"),
        "the advice fits a file left in place: {why}"
    );
    assert!(reference.is_file(), "a configured reference is not moved");
    assert_eq!(d.log_text().matches(set_aside).count(), 1);

    // The next start: still set aside, not read, not told again.
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "the reference was not found set aside at the next start",
        || d.log_text().matches(set_aside).count() == 2,
    );
    // One rescan more (every second): a held reference is looked at again, and must not be
    // read while unchanged.
    std::thread::sleep(Duration::from_millis(2500));
    assert_eq!(wall_accepted(), 0, "read again: {}", d.log_text());
    assert_eq!(site.db.count(failed), 1);
    assert_eq!(epoch_failed_mails(), 1, "told once");

    // Changed (here only its modification time, as the advice says): read, and taken.
    let later = std::time::SystemTime::now() + Duration::from_secs(5);
    std::fs::File::options()
        .write(true)
        .open(&reference)
        .unwrap()
        .set_modified(later)
        .unwrap();
    d.wait_for(
        Duration::from_secs(120),
        "the changed reference was not taken",
        || wall_accepted() == 1,
    );
    d.stop_ok();
    assert!(
        d.log_text()
            .contains("the configured reference is the reference now"),
        "{}",
        d.log_text()
    );
}
